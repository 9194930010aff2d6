"""The job poll's fast path (app/fastpoll.py) answers exactly as the route does,
and hands every case other than a plain success to the route; the access log
leaves successful reads out by default."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

import app.fastpoll
from app.db import get_database
from app.models import Job, Project
from app.routers.jobs import enqueue, job_out
from app.settings import Settings

from ..helpers import ROOT
from .test_projects_auth import make_key


@pytest.fixture
def fast_calls(monkeypatch):
    """Counts the polls the fast path looked up (the route's own lookups are not counted)."""
    calls = []
    real = app.fastpoll.poll_job

    def counted(db, job_id):
        calls.append(job_id)
        return real(db, job_id)

    monkeypatch.setattr(app.fastpoll, "poll_job", counted)
    return calls


def _queue_jobs(api) -> dict[str, int]:
    for name in ("a", "b"):
        assert api.post("/projects", json={"name": name, "action_horizon": 5}).status_code == 201
    ids = {}
    with get_database(api.app_settings.db_url).write() as s:
        for name in ("a", "b"):
            project = s.query(Project).filter_by(name=name).one()
            ids[name] = enqueue(s, project, "describe", {"dataset_id": 1}).id
    return ids


def _expected(api, job_id: int) -> dict:
    with get_database(api.app_settings.db_url).read() as s:
        job = s.get(Job, job_id)
        return job_out(job, s.get(Project, job.project_id).name)


def test_fast_path_answers_a_cached_key_with_the_routes_exact_bytes(api, fast_calls):
    ids = _queue_jobs(api)
    station = {"Authorization": f"Bearer {make_key(api, ['read'], ['a'])}"}
    first = api.get(f"/jobs/{ids['a']}", headers=station)  # the key is not cached yet: the route answers
    assert first.status_code == 200 and fast_calls == []
    second = api.get(f"/jobs/{ids['a']}", headers=station)  # now cached: the fast path answers
    assert second.status_code == 200 and fast_calls == [ids["a"]]
    assert second.content == first.content
    assert second.headers["content-type"] == first.headers["content-type"] == "application/json"
    assert second.json() == json.loads(json.dumps(_expected(api, ids["a"])))
    assert second.json()["project"] == "a" and second.json()["status"] == "queued"
    # counted under the route's label, like every other request
    text = api.get("/metrics").text
    assert 'e4p_http_requests_total{method="GET",route="/api/v1/jobs/{job_id}",status="200"} 2.0' in text


def test_a_job_holding_a_non_finite_number_is_served_with_null_by_both_paths(api, fast_calls):
    """JSON has no NaN or Infinity: a result holding one (a diverged run's loss) was a 500 on
    every poll of the job and on every listing of its project's jobs."""
    ids = _queue_jobs(api)
    with get_database(api.app_settings.db_url).write() as s:
        job = s.get(Job, ids["a"])
        job.status, job.result = "succeeded", {"final_loss": float("nan"), "curve": [0.5, float("inf")], "steps": 3}
    for query in ("", "?by=route"):  # the fast path answers the plain poll, the route one with a query
        r = api.get(f"/jobs/{ids['a']}{query}")
        assert r.status_code == 200, r.text
        assert r.json()["result"] == {"final_loss": None, "curve": [0.5, None], "steps": 3}
    assert fast_calls == [ids["a"]]
    listed = api.get("/jobs", params={"project": "a"})
    assert listed.status_code == 200 and listed.json()[0]["result"]["curve"] == [0.5, None]


@pytest.mark.parametrize("case", ["other project", "no such job", "id too large", "query string",
                                  "no key", "unknown key", "no read scope"])
def test_everything_but_a_plain_success_gets_the_routes_answer(api, fast_calls, case):
    ids = _queue_jobs(api)
    station_key = make_key(api, ["read"], ["a"])
    uploader_key = make_key(api, ["upload"], ["a"])
    for k in (station_key, uploader_key):  # warm the key cache, so the fast path sees both keys
        api.get("/projects", headers={"Authorization": f"Bearer {k}"})
    station = {"Authorization": f"Bearer {station_key}"}
    path, headers, status, detail = {
        "other project": (f"/jobs/{ids['b']}", station, 403, "not allowed on project 'b'"),
        "no such job": ("/jobs/999", station, 404, "no job with id 999"),
        "id too large": (f"/jobs/{2**63}", station, 422, None),
        "query string": (f"/jobs/{ids['a']}?x=1", station, 200, None),
        "no key": (f"/jobs/{ids['a']}", {"Authorization": ""}, 401, "missing API key"),
        "unknown key": (f"/jobs/{ids['a']}", {"Authorization": "Bearer e4p_nope"}, 401, "invalid"),
        "no read scope": (f"/jobs/{ids['a']}", {"Authorization": f"Bearer {uploader_key}"}, 403,
                          "lacks the 'read' scope"),
    }[case]
    r = api.get(path, headers=headers)
    assert r.status_code == status, r.text
    if detail is not None:
        assert detail in r.json()["detail"]
    if status == 200:  # answered by the route, the same body the fast path would give
        assert r.json() == json.loads(json.dumps(_expected(api, ids["a"])))
    # the fast path looked up only the jobs a cached reading key asked for, and answered none
    assert fast_calls == {"other project": [ids["b"]], "no such job": [999]}.get(case, [])


@pytest.mark.parametrize("settings, logged", [
    ({"access_log": "changes"}, {("POST", 201), ("GET", 404)}),
    ({"access_log": "all"}, {("POST", 201), ("GET", 200), ("GET", 404)}),
    ({"access_log": "off"}, set()),
], indirect=["settings"])
def test_access_log_modes(api, caplog, logged):
    with caplog.at_level(logging.INFO, logger="e4p.http"):
        assert api.post("/projects", json={"name": "a"}).status_code == 201
        assert api.get("/projects").status_code == 200
        assert api.get("/projects/nope").status_code == 404
    lines = [json.loads(r.message) for r in caplog.records if r.name == "e4p.http"]
    assert {(line["method"], line["status"]) for line in lines} == logged
    assert all(line["event"] == "request" and line["ms"] >= 0 for line in lines)


def test_bad_access_log_setting_is_refused(tmp_path):
    with pytest.raises(ValueError, match="access_log"):
        Settings(data_dir=tmp_path, access_log="some")


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="kernel without autogroups")
@pytest.mark.parametrize("own_session", [True, False])
def test_worker_lowers_its_sessions_autogroup_only_when_the_session_is_its_own(own_session):
    # The child prints whether it set the nice and its autogroup line. That line is empty for a
    # session in the kernel's root group (a container's init session, where CI may run), so the
    # shared-session case compares it with this process's line instead of parsing it.
    code = ("from worker.runner import lower_session_priority as f; import sys; "
            "ok = f(7); sys.stdout.write(f'{ok}\\n' + open('/proc/self/autogroup').read())")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         start_new_session=own_session, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run.returncode == 0, run.stderr
    ok, _, autogroup = run.stdout.partition("\n")
    assert ok == str(own_session)
    if own_session:
        assert autogroup.split()[-1] == "7"
    else:
        assert autogroup == Path("/proc/self/autogroup").read_text()


@pytest.fixture
def db(tmp_path, engine):
    """A migrated Database on a SQLite file or a fresh PostgreSQL database (skipped where there is
    none), as the test's `engine` parameter says; disposed and dropped after the test."""
    from app.db import Database, upgrade

    from ..helpers import pg_database_or_skip

    drop = lambda: None  # noqa: E731
    if engine == "postgres":
        url, drop = pg_database_or_skip()
    else:
        url = f"sqlite:///{tmp_path / 'e4p.sqlite3'}"
    settings = Settings(data_dir=tmp_path / "var", database_url=url)
    upgrade(settings)
    db = Database(settings.db_url)
    try:
        yield db
    finally:
        db.dispose()  # its connections closed before PostgreSQL's database can be dropped
        drop()


def _project(session) -> Project:
    project = Project(name="p", action_key="action", context_keys=["observation.state"], action_horizon=5)
    session.add(project)
    session.flush()
    return project


@pytest.mark.parametrize("engine", ["sqlite", "postgres"])
def test_the_prepared_liveness_count_binds_its_cutoff_as_the_orm_does(db, engine, monkeypatch):
    # /healthz counts the workers seen since a cutoff datetime, run past SQLAlchemy's execution
    # with the cutoff bound as its column's type binds it: the same count at the lease's edge
    from datetime import timedelta

    import app.workers
    from app.models import Worker, utcnow

    now = utcnow().replace(microsecond=0)  # a whole second: the text forms differ most there
    with db.write() as s:
        for i, ago in enumerate([0, 5, 29.999999, 30, 30.000001, 60]):
            s.add(Worker(id=f"w{i}", host="h", pid=i, kinds=[], started_at=now, seen_at=now - timedelta(seconds=ago)))
    monkeypatch.setattr(app.workers, "_cutoff", lambda db, lease: now - timedelta(seconds=lease))
    for lease, alive in ((0, 1), (5, 2), (29.999999, 3), (30, 4), (30.000001, 5), (60, 6)):
        with db.read() as s:
            assert app.workers.count_alive(s, db, lease) == alive
        assert app.workers.count_alive_probe(db, lease) == alive, lease


@pytest.mark.parametrize("engine", ["sqlite", "postgres"])
def test_the_prepared_poll_reads_a_job_as_the_orm_does(db, engine):
    # the poll runs its compiled query on the DBAPI connection, with each column's own type
    # conversion: JSON params and results, datetimes (text in SQLite), NULLs, on both databases
    from datetime import datetime

    import sqlalchemy.exc
    from sqlalchemy import select

    from app.routers.jobs import poll_job

    with db.write() as s:
        project = _project(s)
        done = enqueue(s, project, "describe", {"dataset_id": 1, "nested": {"x": [1.5, None, "é"]}})
        done.status, done.progress, done.attempts, done.worker_id = "succeeded", 1.0, 2, "host:1:abc"
        done.started_at, done.finished_at = datetime(2026, 12, 16, 1, 2, 3, 456789), datetime(2026, 12, 16, 1, 3)
        done.result, done.error = {"t_pm": 0.8125, "curve": [0.5, 0.25]}, None
        queued = enqueue(s, project, "describe", {"dataset_id": 2})
        orphan = Job(kind="describe", params={}, message="queued")  # a job of no project
        s.add(orphan)
        s.flush()
        ids = [done.id, queued.id, orphan.id]
    with db.read() as s:
        for job_id in ids:
            job = s.get(Job, job_id)
            name = s.scalar(select(Project.name).where(Project.id == job.project_id)) if job.project_id else None
            assert poll_job(db, job_id) == job_out(job, name)
    assert poll_job(db, max(ids) + 1) is None
    with db.write() as s:  # a driver error reaches the app as SQLAlchemy's, which answers it with a 503
        s.execute(__import__("sqlalchemy").text("ALTER TABLE jobs RENAME TO jobs_away"))
    with pytest.raises(sqlalchemy.exc.DBAPIError):
        poll_job(db, ids[0])


@pytest.mark.parametrize("engine", ["sqlite", "postgres"])
def test_reads_on_an_event_loop_keep_one_connection_that_sees_every_commit_and_holds_no_lock(db, engine):
    # the poll and the liveness probe read on a connection the event loop keeps (app.db.LoopConnections):
    # each read must see what was committed since, leave no transaction open (a PostgreSQL connection
    # idle in one blocks every ALTER TABLE), survive the server closing it, and go at shutdown
    import asyncio
    import threading

    from sqlalchemy import text

    from app.routers.jobs import poll_job

    with db.write() as s:
        project = _project(s)
        job_id = enqueue(s, project, "describe", {"dataset_id": 1}).id

    def set_status(status):
        with db.write() as s:
            s.get(Job, job_id).status = status

    async def on_the_loop():
        for status in ("running", "succeeded", "failed"):
            set_status(status)
            assert poll_job(db, job_id)["status"] == status
        assert len(db.loop_connections) == 1
        with db.write() as s:  # waits on a lock a kept transaction would hold; fails fast instead
            if engine == "postgres":
                s.execute(text("SET LOCAL lock_timeout = '5s'"))
            s.execute(text("ALTER TABLE jobs ADD COLUMN probe INTEGER"))
        if engine == "postgres":  # the server ends every other session: a restart, as the poll sees it
            with db.write() as s:
                assert s.scalar(text("SELECT count(*) FROM pg_stat_activity WHERE datname = current_database() "
                                     "AND state LIKE 'idle in transaction%'")) == 0
                s.execute(text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                               "WHERE datname = current_database() AND pid <> pg_backend_pid()"))
            assert poll_job(db, job_id)["status"] == "failed"  # on a new connection, no error
            assert len(db.loop_connections) == 1

    asyncio.run(on_the_loop())
    elsewhere = []  # a thread without a loop (the threadpool's) reads on the pool's connections
    thread = threading.Thread(target=lambda: elsewhere.append(poll_job(db, job_id)["status"]))
    thread.start()
    thread.join()
    assert elsewhere == ["failed"] and len(db.loop_connections) == 1
    db.dispose()
    assert len(db.loop_connections) == 0


@pytest.mark.parametrize("settings", [{"root_path": "/e4p"}], indirect=True)
def test_under_a_proxys_path_the_fast_path_answers_either_path_a_proxy_sends(api, fast_calls):
    ids = _queue_jobs(api)
    station = {"Authorization": f"Bearer {make_key(api, ['read'], ['a'])}"}
    paths = [f"http://testserver{under}/api/v1/jobs/{ids['a']}" for under in ("/e4p", "")]  # passed on, stripped
    first = api.get(paths[0], headers=station)  # caches the key, by the route
    assert first.status_code == 200 and fast_calls == []
    for path in paths:
        r = api.get(path, headers=station)
        assert r.status_code == 200 and r.content == first.content
    assert fast_calls == [ids["a"], ids["a"]]
    assert api.get(f"http://testserver/e4pp/api/v1/jobs/{ids['a']}", headers=station).status_code == 404
    assert fast_calls == [ids["a"], ids["a"]]


def test_a_poll_with_a_body_is_left_to_the_app(api, fast_calls):
    # a GET's body is never read, but a declared one is the JSON body cap's to judge, as for any call
    ids = _queue_jobs(api)
    assert api.get(f"/jobs/{ids['a']}").status_code == 200 and fast_calls == [ids["a"]]  # its key cached
    fast_calls.clear()
    assert api.request("GET", f"/jobs/{ids['a']}", content=b"{}").status_code == 200
    too_large = api.request("GET", f"/jobs/{ids['a']}", content=b"x" * (2 << 20))
    assert too_large.status_code == 413 and "over 1048576 bytes" in too_large.json()["detail"]
    assert fast_calls == []
    assert api.get(f"/jobs/{ids['a']}").status_code == 200 and fast_calls == [ids["a"]]
