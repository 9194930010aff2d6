"""The job queue across real processes: end to end, crashes, cancel, shutdown, concurrency."""

import contextlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from e4p.data import write_lerobot, write_parquet, write_zarr, zip_folder

from ..helpers import ADMIN, ROOT, Proc, Service, make_frames, postgres_service, running, wait_job, wait_until


def _project(c, name="p"):
    body = {"name": name, "action_horizon": 5, "auto_diagnose": False}
    assert c.post("/projects", json=body).status_code == 201


def _sleep_job(c, seconds, project="p", **kw):
    r = c.post(f"/projects/{project}/jobs", json={"kind": "sleep", "params": {"seconds": seconds}, **kw})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _wait_status(c, job_id, status, timeout=30):
    return wait_until(lambda: (lambda j: j if j["status"] == status else None)(c.get(f"/jobs/{job_id}").json()),
                      timeout, f"job {job_id} to be {status}", interval=0.1)


def test_upload_then_describe_end_to_end(service, tmp_path):
    service.start_server(workers=1)
    with service.client() as c:
        _project(c)
        body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
        ds = c.post("/projects/p/datasets", params={"source": "pt", "name": "a"}, content=body).json()
        # as a database from before episode prints (migration 0006): the dataset has none
        db = sqlite3.connect(service.data_dir / "e4p.sqlite3")
        with db:
            assert db.execute("DELETE FROM episode_prints WHERE dataset_id = ?", (ds["id"],)).rowcount == 4
        r = c.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": ds["id"]}})
        assert r.status_code == 202 and r.json()["status"] == "queued"
        job = wait_job(c, r.json()["id"])
        assert job["status"] == "succeeded" and job["attempts"] == 1 and job["progress"] == 1.0
        assert job["result"]["description"]["n_frames"] == 120
        assert "episode_prints" not in job["result"]["description"]
        assert job["message"] == "4 episodes, 120 frames"
        # describe gave it its prints back: the same frames in other bytes are found in it again
        assert db.execute("SELECT episode FROM episode_prints WHERE dataset_id = ? ORDER BY episode",
                          (ds["id"],)).fetchall() == [(0,), (1,), (2,), (3,)]
        assert job["result"]["also_held_by"] == []
        again = write_parquet(make_frames(), tmp_path / "b.parquet", row_group_size=50).read_bytes()
        assert again != body
        r = c.post("/projects/p/datasets", params={"source": "pt", "name": "b"}, content=again)
        assert r.status_code == 409 and "in pt dataset 1 ('a': this file's 0–3 are its 0–3)" in r.text, r.text
        # two datasets stored before the prints, holding the same recordings: describing one names the other
        with db:
            db.execute("DELETE FROM episode_prints")
        b = c.post("/projects/p/datasets", params={"source": "pt", "name": "b"}, content=again).json()
        job = wait_job(c, c.post("/projects/p/jobs", json={"kind": "describe",
                                                           "params": {"dataset_id": ds["id"]}}).json()["id"])
        assert job["result"]["also_held_by"] == [{"dataset_id": b["id"], "episodes": 4}], job
        assert job["message"] == (f"4 episodes, 120 frames; 4 of them also in dataset {b['id']} (stored before "
                                  "uploads were checked for them: delete one of the two copies)"), job
        db.close()
        # the worker's log line of it: the outcome and how long it ran
        ended = wait_until(lambda: [e for e in service.server.events("job") if e["job_id"] == job["id"]], 10,
                           "the job's log line")
        assert ended[0]["outcome"] == "succeeded" and 0 < ended[0]["seconds"] < 60 and "error" not in ended[0]
        r = c.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": 999}})
        assert r.status_code == 422 and "does not exist" in r.json()["detail"]
        r = c.post("/projects/p/jobs", json={"kind": "fly", "params": {}})
        assert r.status_code == 422 and "unknown job kind 'fly'" in r.json()["detail"]


def test_the_worker_reads_each_dataset_with_the_task_it_was_given_at_upload(service, tmp_path):
    """A LeRobot pt (task_index 2), a UMI zarr pm (no task column, given pt's task at upload) and a
    LeRobot tm renumbered at upload: every job kind that reads datasets sees the tasks given."""
    service.start_server(workers=1)
    with service.client() as c:
        _project(c)
        pt = zip_folder(write_lerobot(make_frames(n_episodes=8, seed=1), tmp_path / "pt", task_id=2), tmp_path / "pt.zip")
        assert c.post("/projects/p/datasets", params={"source": "pt"}, content=pt.read_bytes()).status_code == 201
        umi = write_zarr(make_frames(n_episodes=8, seed=2), tmp_path / "umi.zarr.zip")
        pm = c.post("/projects/p/datasets", params={"source": "pm"}, content=umi.read_bytes()).json()
        assert pm["task_index"] == 2
        # another task's LeRobot data, numbered from 0 like pt's: renumbered to task 5 at upload
        plug = zip_folder(write_lerobot(make_frames(n_episodes=8, seed=3), tmp_path / "tm", task_id=2),
                          tmp_path / "tm.zip")
        tm = c.post("/projects/p/datasets", params={"source": "tm", "task_index": 5}, content=plug.read_bytes()).json()
        assert tm["task_index"] == 5
        jobs = [c.post("/projects/p/jobs", json={"kind": kind, "params": params}).json()["id"] for kind, params in [
            ("describe", {"dataset_id": pm["id"]}), ("describe", {"dataset_id": tm["id"]}),
            ("diagnose_pm", {"steps": 50, "n_bootstrap": 10, "n_flow_times": 4}),
            ("train", {"admission": "native", "steps": 20, "batch_size": 16, "log_every": 10})]]
        describe, describe_tm, diagnose, train = (wait_job(c, j, timeout=180) for j in jobs)
        assert [j["status"] for j in (describe, describe_tm, diagnose, train)] == ["succeeded"] * 4, \
            [describe, describe_tm, diagnose, train]
        for job, ds, task in ((describe, pm, 2), (describe_tm, tm, 5)):
            d = job["result"]["description"]
            assert d["task_index"] == task and d["context_dim"] == 3
            assert d["context_stats"]["min"][-1] == d["context_stats"]["max"][-1] == task
            got = c.get(f"/datasets/{ds['id']}").json()  # the recomputed stats are those of the upload
            assert {**got["stats"], "tasks": got["tasks"]} == d and d["tasks"][0]["task_index"] == task
        assert c.get("/projects/p/boundaries").json()["t_pm"]["dataset_ids"] == {"pt": [1], "pm": [pm["id"]]}
        assert set(train["result"]["windows"]) == {"pt", "pm", "tm"}


@pytest.mark.parametrize("database", ["sqlite", "postgres"])
def test_a_result_holding_nan_or_infinity_is_recorded_and_served_as_null(service, tmp_path, database):
    """JSON has no NaN or Infinity: PostgreSQL's json type refused the worker's write of such a
    result (the job ran again and failed), and on SQLite every poll of the job was a 500."""
    with (postgres_service(tmp_path) if database == "postgres" else contextlib.nullcontext(service)) as svc:
        svc.start_server(workers=1)
        with svc.client() as c:
            _project(c)
            r = c.post("/projects/p/jobs", json={"kind": "not_finite"})
            assert r.status_code == 202, r.text
            job = wait_job(c, r.json()["id"], timeout=60)
            assert job["status"] == "succeeded" and job["attempts"] == 1, job
            assert job["result"] == {"loss": None, "curve": [0.5, None, None], "steps": 3}
            assert c.get("/jobs", params={"project": "p"}).json()[0]["result"]["loss"] is None


def test_a_finished_job_keeps_its_last_progress_message_once_a_heartbeat_has_written_it(service):
    # the heartbeat (every 0.5 s here) writes the last report during the quiet second that follows it;
    # the job's message then read "done", where a twin that returned sooner said its final loss
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        service.start_worker()
        r = c.post("/projects/p/jobs", json={"kind": "sleep", "params": {"seconds": 0.2, "quiet": 1.5}})
        job = wait_job(c, r.json()["id"], timeout=30)
        assert (job["status"], job["message"]) == ("succeeded", "slept 0.2s"), job


def test_sigkilled_worker_job_is_reclaimed_with_one_result(service):
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        first = service.start_worker()
        jid = _sleep_job(c, 4)
        assert _wait_status(c, jid, "running")["attempts"] == 1
        time.sleep(0.5)
        first.kill()  # SIGKILL: no chance to release the claim
        service.start_worker()
        job = wait_job(c, jid, timeout=60)
        assert job["status"] == "succeeded" and job["attempts"] == 2
        assert job["result"] == {"slept": 4.0, "attempt": 2}


def test_a_dead_job_process_is_replaced_and_its_job_runs_again_at_once(tmp_path):
    # a lease far longer than the test: only the supervisor handing the job back can explain a quick retry
    svc = Service(tmp_path / "var", E4P_LEASE_SECONDS=300, E4P_HEARTBEAT_SECONDS=0.5, E4P_POLL_SECONDS=0.1,
                  E4P_PLUGINS="tests.plugins.sleepy")
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            _project(c)
            w = svc.start_worker(concurrency=1)
            jid = _sleep_job(c, 2)
            _wait_status(c, jid, "running")
            [child] = w.job_pids()
            os.kill(child, signal.SIGKILL)  # the job process alone, as the out-of-memory killer would
            job = wait_job(c, jid, timeout=60)  # far inside the 300 s lease
            assert job["status"] == "succeeded" and job["attempts"] == 2, job
            assert job["result"] == {"slept": 2.0, "attempt": 2}
            assert w.p.poll() is None  # the supervisor carries on
            pids = w.job_pids()
            assert len(pids) == 2 and pids[1] != child
            exits = w.events("worker_exit")
            assert [(e["pid"], e["jobs_abandoned"]) for e in exits] == [(child, 1)]
            assert "killed by SIGKILL" in exits[0]["how"]
            # the replacement keeps working
            assert wait_job(c, _sleep_job(c, 0.1), timeout=30)["status"] == "succeeded"
    finally:
        svc.close()


def test_a_restarted_api_leaves_a_running_jobs_unpacked_archive_and_a_dead_jobs_is_removed(service, tmp_path):
    # the API empties tmp/ when it starts; the workers unpacked archives there, so restarting the
    # API (docker compose's api, `e4p serve --workers 0` beside `e4p worker`) removed the files a
    # running job was reading, and the job failed on a file that had vanished
    import socket
    import subprocess

    scratch = service.data_dir / "scratch"
    dead = subprocess.Popen(["true"])
    dead.wait()
    left = scratch / f"{socket.gethostname()}-{dead.pid}"  # a SIGKILLed job process's leftovers
    left.mkdir(parents=True)
    (left / "unpacked").write_text("x")
    elsewhere = scratch / f"another-host-{dead.pid}"  # that host's to clean
    elsewhere.mkdir()
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        service.start_worker()
        r = c.post("/projects/p/jobs", json={"kind": "scratch", "params": {"seconds": 6}})
        jid = r.json()["id"]
        _wait_status(c, jid, "running")
        assert not left.exists() and elsewhere.exists()
        service.server.stop()
        service.start_server(workers=0)  # the API starts again while the job holds its files
        job = wait_job(c, jid, timeout=60)
        assert job["status"] == "succeeded" and job["result"]["kept"] is True, job
        assert Path(job["result"]["folder"]).parent == scratch


def test_the_server_knows_which_worker_processes_are_alive(service):
    """What a station waiting on a queued job needs: is anything there to run it."""
    _alive_workers(service)


def test_the_server_knows_which_worker_processes_are_alive_postgres(tmp_path):
    with postgres_service(tmp_path) as svc:
        _alive_workers(svc)


def _alive_workers(service):
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)

        def alive():
            return httpx.get(service.url + "/healthz").json()["workers"]

        def metric():
            text = httpx.get(service.url + "/metrics").text
            return float(next(ln for ln in text.splitlines() if ln.startswith("e4p_workers_alive ")).split()[1])

        assert (alive(), metric(), c.get("/workers").json()) == (0, 0.0, [])
        w = service.start_worker(concurrency=2)
        rows = wait_until(lambda: (lambda r: r if len(r) == 2 else None)(c.get("/workers").json()), 30, "2 workers")
        assert {r["pid"] for r in rows} == set(w.job_pids()) and all(r["alive"] for r in rows)
        assert (alive(), metric()) == (2, 2.0)
        jid = _sleep_job(c, 30)
        _wait_status(c, jid, "running")
        busy = wait_until(lambda: [r for r in c.get("/workers").json() if r["job_id"] == jid], 10, "the job shown")
        assert busy[0]["id"] == c.get(f"/jobs/{jid}").json()["worker_id"]
        w.stop()  # SIGTERM: each process releases its claim and says it is gone
        assert (alive(), c.get("/workers").json()) == (0, [])
        assert c.get(f"/jobs/{jid}").json()["status"] == "queued"

        w = service.start_worker()
        wait_until(lambda: alive() == 1, 30, "a worker")
        w.kill()  # SIGKILL, supervisor and all: nothing says goodbye, the rows age out within a lease (3 s)
        assert alive() == 1
        [row] = wait_until(lambda: (lambda r: r if not r[0]["alive"] else None)(c.get("/workers").json()), 10,
                           "the killed worker to be not alive")
        assert row["pid"] == w.job_pids()[0] and alive() == 0 and metric() == 0.0
        assert c.get("/workers", headers={"Authorization": "Bearer nope"}).status_code == 401


@pytest.mark.parametrize("skew_s", [60, -60])
def test_hosts_whose_clocks_disagree_keep_each_others_jobs_and_see_each_other_alive_postgres(tmp_path, skew_s):
    """Workers on several hosts share one PostgreSQL, and each judged leases and presence by its own
    clock: a host a minute ahead saw every running job's lease as expired and took the job from its
    worker; one a minute behind wrote leases the others took as expired, and was not alive to the API."""
    from datetime import timedelta

    from app.db import Database, upgrade
    from app.models import Project, utcnow
    from app.routers.jobs import enqueue
    from app.settings import Settings
    from app.workers import count_alive
    from worker.queue import Queue

    from ..helpers import pg_database_or_skip

    url, drop = pg_database_or_skip()
    hosts = []
    try:
        settings = Settings(data_dir=tmp_path / "var", database_url=url)
        upgrade(settings)
        api = Database(settings.db_url)  # the API's host, its clock right
        on_time = Database(settings.db_url)
        off = Database(settings.db_url, clock=lambda: utcnow() + timedelta(seconds=skew_s))
        hosts = [api, on_time, off]
        with api.write() as s:
            s.add(Project(name="p", context_keys=[], action_horizon=5, auto_diagnose=False))
            s.flush()
            job_id = enqueue(s, s.query(Project).filter_by(name="p").one(), "sleep", {"seconds": 60}, max_attempts=3).id
        # the worker that claims first is the one whose leases the other would take as expired
        (first, a), (second, b) = ((Queue(on_time, 30), "on-time"), (Queue(off, 30), "off"))[::1 if skew_s > 0 else -1]
        first.seen(a, ["sleep"])
        assert first.claim(a).id == job_id
        assert first.heartbeat(job_id, a) == (True, False)
        second.seen(b, ["sleep"])
        assert second.claim(b) is None  # the lease it holds has 30 s to run, whoever looks
        assert first.heartbeat(job_id, a) == (True, False)
        with api.read() as s:
            assert count_alive(s, api, 30) == 2  # both seen now, by the API's clock
        assert abs((off.now() - on_time.now()).total_seconds()) < 1  # both read the database's clock
    finally:
        for db in hosts:
            db.dispose()
        drop()


def _rows_an_api_writes(db) -> tuple[int, int, int]:
    """A project, a job queued in it and an API key revoked, written through `db`: their ids."""
    from app.auth import create_key, revoke_key
    from app.models import Project
    from app.routers.jobs import enqueue

    with db.write() as s:
        project = Project(name="p", context_keys=[], action_horizon=5, auto_diagnose=False)
        s.add(project)
        s.flush()
        job_id = enqueue(s, project, "sleep", {"seconds": 1}).id
        _, key = create_key(s, "station", ["read"])
    with db.write() as s:
        assert revoke_key(s, key.id)
    return project.id, job_id, key.id


def test_the_times_a_database_writes_are_its_clocks(tmp_path):
    """Rows were stamped by the models' default, this host's clock, whatever Database wrote them:
    `Database.now` only reached the queue's own times. With every host's clock given as one instant,
    each time written reads as that instant."""
    from datetime import datetime

    from app.db import Database, upgrade
    from app.models import ApiKey, Job, Project
    from app.settings import Settings

    settings = Settings(data_dir=tmp_path / "var")
    upgrade(settings)
    then = datetime(2031, 5, 4, 3, 2, 1, 123456)
    db = Database(settings.db_url, clock=lambda: then)
    try:
        project_id, job_id, key_id = _rows_an_api_writes(db)
        with db.read() as s:
            stamped = (s.get(Project, project_id).created_at, s.get(Job, job_id).created_at,
                       s.get(ApiKey, key_id).created_at, s.get(ApiKey, key_id).revoked_at)
        assert stamped == (then,) * 4
    finally:
        db.dispose()


@pytest.mark.parametrize("skew_s", [60, -60])
def test_a_job_queued_on_a_host_whose_clock_is_off_was_created_before_it_started_postgres(tmp_path, skew_s):
    """Its created_at was the API host's clock and its started_at the database's: a job queued on a
    host a minute ahead was created a minute after its worker had started it. The API's Database is
    given a clock a minute off, as its host's would be; what it writes reads the database's clock."""
    from datetime import timedelta

    from app.db import Database, upgrade
    from app.models import ApiKey, Job, Project, utcnow
    from app.settings import Settings
    from worker.queue import Queue

    from ..helpers import pg_database_or_skip

    url, drop = pg_database_or_skip()
    hosts = []
    try:
        settings = Settings(data_dir=tmp_path / "var", database_url=url)
        upgrade(settings)
        api = Database(settings.db_url, clock=lambda: utcnow() + timedelta(seconds=skew_s))
        on_time = Database(settings.db_url)
        hosts = [api, on_time]
        project_id, job_id, key_id = _rows_an_api_writes(api)
        queue = Queue(on_time, 30)
        assert queue.claim("w1").id == job_id
        queue.finish(job_id, "w1", "succeeded", result={})
        now = on_time.now()
        with on_time.read() as s:
            job = s.get(Job, job_id)
            assert job.created_at <= job.started_at <= job.finished_at <= now
            for written in (s.get(Project, project_id).created_at, job.created_at, s.get(ApiKey, key_id).revoked_at):
                assert abs((written - now).total_seconds()) < 10  # the database's clock, not 60 s off it
    finally:
        for db in hosts:
            db.dispose()
        drop()


def test_lease_expiry_past_max_attempts_fails_with_the_reason(service):
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        w = service.start_worker()
        jid = _sleep_job(c, 30, max_attempts=1)
        _wait_status(c, jid, "running")
        w.kill()
        service.start_worker()
        job = wait_job(c, jid, timeout=30)
        assert job["status"] == "failed" and job["attempts"] == 1
        assert "lease expired on attempt 1 of 1" in job["error"]
        assert job["message"].startswith("lease expired on attempt 1 of 1: the worker stopped heartbeating")


def test_cancel_queued_and_running_jobs(service):
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        queued = _sleep_job(c, 1)
        r = c.post(f"/jobs/{queued}/cancel")
        assert r.status_code == 200 and r.json()["status"] == "cancelled"
        running = _sleep_job(c, 60)
        service.start_worker()
        _wait_status(c, running, "running")
        t0 = time.time()
        c.post(f"/jobs/{running}/cancel")
        job = _wait_status(c, running, "cancelled", timeout=10)
        assert time.time() - t0 < 5
        assert c.get(f"/jobs/{queued}").json()["started_at"] is None  # never started
        r = c.post(f"/jobs/{running}/cancel")
        assert r.status_code == 409 and "already cancelled" in r.json()["detail"]
        assert job["attempts"] == 1


_SIGNAL_UNDER_THE_LOCK = """
import os, signal, threading, time
from worker.runner import stop_on_signals
stop = threading.Event()
{install}
with stop._cond:  # this thread inside the event's lock, as inside stop.wait() or stop.set()
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(0.2)  # the Python-level handler runs here, still under the lock
print("stopped" if stop.wait(10) else "not stopped")
"""


def test_a_sigterm_that_lands_while_the_stop_event_is_locked_still_stops_the_worker():
    # A job process once hung on SIGTERM until killed: its handler called stop.set() while the
    # interrupted thread held the event's lock (a second SIGTERM, from killpg then the worker,
    # nested in the first handler's set()). The handler now takes no lock; a thread sets `stop`.
    import subprocess
    import sys

    from ..helpers import ROOT

    def run(install: str, timeout: float) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", _SIGNAL_UNDER_THE_LOCK.format(install=install)], cwd=ROOT,
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True,
                              timeout=timeout)

    r = run("stop_on_signals(stop)", 30)
    assert r.returncode == 0 and r.stdout.strip() == "stopped", r.stderr
    with pytest.raises(subprocess.TimeoutExpired):  # the way it was: the process never gets past the lock
        run("signal.signal(signal.SIGTERM, lambda *_: stop.set())", 5)


def test_sigterm_releases_the_claim_without_spending_an_attempt(service):
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        w = service.start_worker()
        jid = _sleep_job(c, 60)
        _wait_status(c, jid, "running")
        w.signal(signal.SIGTERM)
        assert w.p.wait(60) == 0  # generous: a loaded CI machine once took over 20 s to exit
        # polled, not read once: a loaded CI machine once answered 'running' right after the exit
        try:
            job = wait_until(lambda: (j := c.get(f"/jobs/{jid}").json())["status"] != "running" and j, 15,
                             "the released job to be visible as queued")
        except AssertionError as e:  # say how the job process ended (a full suite once saw this, once)
            raise AssertionError(f"{e}; the job: {c.get(f'/jobs/{jid}').json()}; the worker's log:\n"
                                 f"{w.output()[-4000:]}") from None
        assert job["status"] == "queued" and job["attempts"] == 0 and "released" in job["message"], job
        assert "worker_exit" not in w.output()  # every job process exited cleanly


@pytest.mark.parametrize("sig,to", [(signal.SIGTERM, "serve"), (signal.SIGKILL, "serve"), (signal.SIGKILL, "supervisor")])
def test_serve_or_its_supervisor_stopped_alone_stops_their_workers_and_releases_the_job(service, sig, to):
    """`kill <serve pid>` (not the process group, as a terminal's Ctrl-C is): serve stops the
    worker processes it started before it exits, and their running job goes back to the queue.
    SIGKILL (or the out-of-memory killer) leaves no one to pass a SIGTERM on: serve killed so left
    its worker supervisor and job process claiming jobs on their own, reparented to init (three
    such, busy on one core, outlived the tests that started them), and a supervisor killed so
    left its job process. The kernel now sends each a SIGTERM when its parent ends."""
    service.start_server(workers=1)
    with service.client() as c:
        _project(c)
        jid = _sleep_job(c, 120)
        _wait_status(c, jid, "running")
        serve = service.server.p
        [supervisor] = [int(x) for x in Path(f"/proc/{serve.pid}/task/{serve.pid}/children").read_text().split()]
        [job] = service.server.job_pids()
        os.kill(serve.pid if to == "serve" else supervisor, sig)
        left = [supervisor, job] if to == "serve" else [job]
        if sig == signal.SIGTERM:  # serve waits for them before it exits
            assert serve.wait(60) in (0, 128 + signal.SIGTERM)
            assert not [p for p in left if running(p)], "serve exited and left its workers running"
        else:
            wait_until(lambda: not [p for p in left if running(p)], 30, f"the workers to stop after {to}'s SIGKILL")
        if to == "serve":
            serve.wait(10)
            service.start_server(workers=0)
        released = c.get(f"/jobs/{jid}").json()
        assert released["status"] == "queued" and released["attempts"] == 0 and "released" in released["message"]


def test_a_job_no_live_worker_takes_says_so_when_queued(service, tmp_path):
    """A kind the API knows from its E4P_PLUGINS but the workers do not load (or workers of an
    older e4p) stays queued for good, and its message said only "queued"."""
    service.start_server(workers=0)
    env = {k: v for k, v in service.env.items() if k != "E4P_PLUGINS"}
    w = Proc(["worker"], env, tmp_path / "plain-worker.log").start()
    try:
        with service.client() as c:
            _project(c)
            wait_until(lambda: c.get("/healthz").json()["workers"] == 1, 30, "the worker to be seen")
            r = c.post("/projects/p/jobs", json={"kind": "sleep", "params": {"seconds": 0.1}})
            assert r.status_code == 202
            assert r.json()["message"] == ("queued: none of the 1 live worker processes takes 'sleep' jobs (they "
                                           "take describe, diagnose_pm, diagnose_tm, evaluate, train): start one "
                                           "that does (e4p worker --kinds sleep, or without --kinds), or, for a "
                                           "plugin's kind, give them the server's E4P_PLUGINS")
            time.sleep(1.0)
            assert c.get(f"/jobs/{r.json()['id']}").json()["status"] == "queued"
            # a kind the worker takes is queued as before, and runs
            body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
            ds = c.post("/projects/p/datasets", params={"source": "pt"}, content=body).json()
            described = c.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": ds["id"]}})
            assert described.status_code == 202 and described.json()["message"] == "queued"
            assert wait_job(c, described.json()["id"], timeout=60)["status"] == "succeeded"
    finally:
        w.stop(10)


def test_a_worker_started_with_kinds_takes_only_those(service, tmp_path):
    """A GPU host trains while the CPU hosts diagnose: a worker takes the kinds it is given (it took
    every kind, so a diagnosis could hold the GPU host's only slot)."""
    bad = subprocess.run([sys.executable, "-m", "worker", "--kinds", "describe,trian"], env=service.env,
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and "'trian': the job kinds are describe, diagnose_pm" in bad.stderr, bad.stderr
    service.start_server(workers=0)
    w = Proc(["worker", "--kinds", "describe"], service.env, tmp_path / "describe-worker.log").start()
    try:
        with service.client() as c:
            _project(c)
            wait_until(lambda: c.get("/healthz").json()["workers"] == 1, 30, "the worker to be seen")
            (seen,) = c.get("/workers").json()
            assert seen["kinds"] == ["describe"]
            body = write_parquet(make_frames(), tmp_path / "a.parquet").read_bytes()
            ds = c.post("/projects/p/datasets", params={"source": "pt"}, content=body).json()
            train = c.post("/projects/p/jobs", json={"kind": "train", "params": {"admission": "native", "steps": 5}})
            assert train.status_code == 202 and train.json()["message"].startswith(
                "queued: none of the 1 live worker processes takes 'train' jobs (they take describe): start one "
                "that does (e4p worker --kinds train"), train.json()["message"]
            described = c.post("/projects/p/jobs", json={"kind": "describe", "params": {"dataset_id": ds["id"]}})
            assert wait_job(c, described.json()["id"], timeout=60)["status"] == "succeeded"
            assert c.get(f"/jobs/{train.json()['id']}").json()["status"] == "queued"  # queued after it, not taken
            # the diagnoses an upload queues say so too: they said "queued by auto_diagnose", for good
            assert c.post("/projects", json={"name": "auto", "action_horizon": 5}).status_code == 201
            assert c.post("/projects/auto/datasets", params={"source": "pt"}, content=body).status_code == 201
            queued = {j["kind"]: j["message"] for j in c.get("/jobs", params={"project": "auto"}).json()}
            assert queued == {"diagnose_tm": "queued by auto_diagnose: none of the 1 live worker processes takes "
                                             "'diagnose_tm' jobs (they take describe): start one that does (e4p "
                                             "worker --kinds diagnose_tm, or without --kinds), or, for a plugin's "
                                             "kind, give them the server's E4P_PLUGINS"}, queued  # no pm: no t_pm
            more = write_parquet(make_frames(seed=1), tmp_path / "b.parquet")
            r = subprocess.run([sys.executable, "-m", "app.cli", "upload", "auto", str(more), "--source", "pt"],
                               env={**service.env, "E4P_URL": service.url, "E4P_API_KEY": ADMIN}, cwd=ROOT,
                               capture_output=True, text=True, timeout=60)
            (tm,) = c.get("/jobs", params={"project": "auto"}).json()  # the upload's, which covers this one
            assert r.returncode == 0 and f"e4p: diagnose_tm job {tm['id']} is {tm['message']}\n" in r.stderr, r.stderr
    finally:
        w.stop(10)


def _run_many(service, n_jobs=50, concurrency=4):
    with service.client() as c:
        _project(c)
        ids = [_sleep_job(c, 0.05) for _ in range(n_jobs)]
        service.start_worker(concurrency)
        deadline = time.time() + 120
        while time.time() < deadline:
            jobs = c.get("/jobs", params={"project": "p", "limit": 1000}).json()
            if all(j["status"] == "succeeded" for j in jobs):
                break
            time.sleep(0.3)
    assert sorted(j["id"] for j in jobs) == sorted(ids)
    assert all(j["status"] == "succeeded" and j["attempts"] == 1 for j in jobs), jobs
    log = "".join(w.output() for w in service.workers)
    assert "database is locked" not in log and "claim_error" not in log
    assert len({j["worker_id"] for j in jobs}) > 1  # the work really was shared


def test_four_workers_fifty_jobs_each_exactly_once_sqlite(service):
    service.start_server(workers=0)
    _run_many(service)


def test_four_workers_fifty_jobs_each_exactly_once_postgres(tmp_path):
    with postgres_service(tmp_path) as svc:
        svc.start_server(workers=0)
        _run_many(svc)


def test_each_job_process_gets_its_share_of_the_cores(service):
    """torch in every job process would otherwise size its thread pool to every core: N jobs
    oversubscribe the CPU and stall each other (worker.runner.job_threads)."""
    service.start_server(workers=0)
    cpus = len(os.sched_getaffinity(0))
    with service.client() as c:
        _project(c)
        env = {k: v for k, v in service.env.items()
               if k not in ("OMP_NUM_THREADS", "E4P_JOB_THREADS", "CUDA_VISIBLE_DEVICES")}
        for concurrency, extra, want in ((2, {}, max(1, cpus // 2)),
                                         (1, {"OMP_NUM_THREADS": "2"}, 2),  # an explicit OpenMP setting is kept
                                         (1, {"OMP_NUM_THREADS": "2", "E4P_JOB_THREADS": "1"}, 1)):
            w = Proc(["worker", "--concurrency", str(concurrency)], {**env, **extra},
                     service.data_dir.parent / f"threads-{concurrency}-{len(extra)}.log").start()
            try:
                r = c.post("/projects/p/jobs", json={"kind": "threads", "params": {}})
                job = wait_job(c, r.json()["id"], timeout=60)
                assert job["result"]["torch"] == min(want, cpus) and job["result"]["omp"] == str(want), (extra, job)
                assert w.events("workers_started")[0]["threads_per_job"] == want
            finally:
                w.stop(20)


def test_each_job_process_gets_its_own_gpus(service):
    """Every job took "cuda", device 0: `e4p worker --concurrency 4` on an 8-GPU host ran all four on
    the first GPU. The GPUs here are the ones CUDA_VISIBLE_DEVICES names, as on a host that has them
    (this machine has none; the split is the same)."""
    service.start_server(workers=0)
    with service.client() as c:
        _project(c)
        bare = {k: v for k, v in service.env.items() if k not in ("CUDA_VISIBLE_DEVICES", "NVIDIA_VISIBLE_DEVICES")}
        for n, (concurrency, visible, want, shares) in enumerate((
                (2, {"CUDA_VISIBLE_DEVICES": "0,1,2,3"}, {"0,1", "2,3"}, [["0", "1"], ["2", "3"]]),
                # fewer GPUs than processes: one each, in turn
                (3, {"CUDA_VISIBLE_DEVICES": "4,5"}, {"4", "5"}, [["4"], ["5"], ["4"]]),
                # a container given two of the host's GPUs (docker --gpus '"device=2,3"'): CUDA numbers them 0, 1
                (2, {"NVIDIA_VISIBLE_DEVICES": "GPU-5f1c,GPU-9a2e"}, {"0", "1"}, [["0"], ["1"]]),
                (1, {"CUDA_VISIBLE_DEVICES": "0,1,2,3"}, {"0,1,2,3"}, [None]))):  # a lone process keeps them all
            w = Proc(["worker", "--concurrency", str(concurrency)], {**bare, **visible},
                     service.data_dir.parent / f"gpus-{n}.log").start()
            try:
                seen = set()
                for _ in range(4 * concurrency):  # jobs side by side, so that every process takes some
                    ids = [c.post("/projects/p/jobs", json={"kind": "threads", "params": {}}).json()["id"]
                           for _ in range(concurrency)]
                    seen |= {wait_job(c, i, timeout=60)["result"]["gpus"] for i in ids}
                    if seen >= want:
                        break
                assert seen == want, (concurrency, visible, seen)
                assert w.events("workers_started")[0]["gpus_per_job"] == shares
            finally:
                w.stop(20)


IN_CGROUP = """#!/bin/sh
# run "$@" in the cgroup $E4P_TEST_CGROUP, seen from inside as a container sees its own: a cgroup
# namespace rooted there, and the cpu hierarchy mounted again in a mount namespace of its own
echo $$ > "$E4P_TEST_CGROUP/cgroup.procs"
exec unshare --cgroup --mount --propagation private sh -c \\
  'umount /sys/fs/cgroup/cpu && mount -t cgroup -o cpu cgroup /sys/fs/cgroup/cpu && exec "$0" "$@"' "$@"
"""


def test_a_containers_cpu_limit_sizes_each_jobs_threads(service, tmp_path):
    """A container's CPU quota (docker --cpus, a Kubernetes CPU limit) does not show in the CPU
    affinity: in a 1-CPU container on this 2-core machine each job got 2 threads, throttled to one
    core's time (on a 64-core host, 64). Here the worker runs in a cgroup of its own limited to one
    CPU, which it sees as a container sees its own."""
    root = Path("/sys/fs/cgroup/cpu")
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("needs 2 CPUs to limit to 1")
    if os.geteuid() != 0 or not (root / "cpu.cfs_quota_us").exists() or not shutil.which("unshare"):
        pytest.skip("needs root, cgroup v1's cpu controller and unshare to make a container's CPU limit")
    cgroup = root / f"e4p-test-{os.getpid()}"
    try:
        cgroup.mkdir()
    except OSError as e:  # a container's read-only cgroup tree
        pytest.skip(f"cannot make a cgroup here: {e}")
    wrapper = tmp_path / "in-cgroup.sh"
    wrapper.write_text(IN_CGROUP)
    wrapper.chmod(0o755)
    env = {k: v for k, v in service.env.items() if k not in ("OMP_NUM_THREADS", "E4P_JOB_THREADS")}
    log = tmp_path / "limited-worker.log"
    try:
        (cgroup / "cpu.cfs_quota_us").write_text("100000")  # one period's time per period: one CPU
        tried = subprocess.run([str(wrapper), "true"], env={**env, "E4P_TEST_CGROUP": str(cgroup)},
                               capture_output=True, text=True)
        if tried.returncode != 0:  # no namespaces to make (a container without CAP_SYS_ADMIN)
            pytest.skip(f"cannot run a process as a container's here: {tried.stderr.strip()}")
        service.start_server(workers=0)
        with open(log, "ab") as out:
            p = subprocess.Popen([str(wrapper), sys.executable, "-m", "worker"], cwd=ROOT, stdout=out,
                                 stderr=subprocess.STDOUT, env={**env, "E4P_TEST_CGROUP": str(cgroup)},
                                 start_new_session=True)
        try:
            with service.client() as c:
                _project(c)
                job = wait_job(c, c.post("/projects/p/jobs", json={"kind": "threads", "params": {}}).json()["id"], 60)
                assert (job["result"]["torch"], job["result"]["omp"]) == (1, "1"), (job, log.read_text())
        finally:
            os.killpg(p.pid, signal.SIGTERM)
            p.wait(30)
        started = [json.loads(ln) for ln in log.read_text().splitlines() if '"workers_started"' in ln]
        assert started[0]["threads_per_job"] == 1
    finally:
        wait_until(lambda: not (cgroup / "cgroup.procs").read_text().strip(), 30, "the cgroup to empty")
        cgroup.rmdir()


def test_a_run_ends_with_its_job_however_the_job_ends(api):
    """A run is marked running by its handler, which can only mark the ends it sees. A job
    that failed its last attempt, whose worker was lost past max_attempts, or that was cancelled
    while queued again after a failed attempt left its run 'running' for good."""
    from datetime import timedelta

    from app.db import get_database
    from app.models import Job, Project, Run, utcnow
    from app.routers.jobs import enqueue
    from worker.queue import Queue

    assert api.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
    db = get_database(api.app_settings.db_url)
    queue = Queue(db, lease_seconds=30)

    def job_with_run(max_attempts: int) -> tuple[int, int]:
        with db.write() as s:
            job = enqueue(s, s.query(Project).filter_by(name="p").one(), "sleep", {"seconds": 1},
                          max_attempts=max_attempts)
            s.flush()
            run = Run(project_id=job.project_id, job_id=job.id, admission="native", windows={}, config={},
                      dataset_ids={})
            s.add(run)
            s.flush()
            return job.id, run.id

    def run_status(run_id: int) -> tuple[str, bool]:
        with db.read() as s:
            run = s.get(Run, run_id)
            return run.status, run.finished_at is not None

    last, last_run = job_with_run(max_attempts=1)  # its one attempt raises: retry fails it
    assert queue.claim("w1").id == last
    assert queue.retry(last, "w1", "RuntimeError: boom\nTraceback ...") and run_status(last_run) == ("failed", True)
    with db.read() as s:  # why, where every list shows it (it kept the last progress, e.g. "claimed")
        assert s.get(Job, last).message == "attempt 1 of 1: RuntimeError: boom"

    lost, lost_run = job_with_run(max_attempts=1)  # its worker stops heartbeating
    assert queue.claim("w1").id == lost
    with db.write() as s:
        s.get(Job, lost).lease_expires_at = utcnow() - timedelta(seconds=1)
    assert queue.reap() == 1 and run_status(lost_run) == ("failed", True)

    again, again_run = job_with_run(max_attempts=3)  # failed once, queued again, then cancelled
    assert queue.claim("w1").id == again
    assert queue.retry(again, "w1", "RuntimeError: boom") and run_status(again_run) == ("running", False)
    assert api.post(f"/jobs/{again}/cancel").json()["status"] == "cancelled"
    assert run_status(again_run) == ("stopped", True)


def test_a_claim_that_waited_for_sqlites_write_lock_is_timed_when_it_took_the_job(api):
    """The claim read its clock, then waited at BEGIN IMMEDIATE for the writer before it: a job
    whose queuing held the lock 2 s (the API importing torch) read as started 2 s before it was
    created. The finish and the heartbeat's lease were as early."""
    import sqlite3
    import threading
    from datetime import timedelta

    from app.db import get_database
    from app.models import Job, Project, utcnow
    from app.routers.jobs import enqueue
    from worker.queue import Queue

    assert api.post("/projects", json={"name": "p", "action_horizon": 5}).status_code == 201
    db = get_database(api.app_settings.db_url)
    queue = Queue(db, lease_seconds=30)
    with db.write() as s:
        job_id = enqueue(s, s.query(Project).filter_by(name="p").one(), "sleep", {"seconds": 1}).id
    holder = sqlite3.connect(api.app_settings.data_dir / "e4p.sqlite3", isolation_level=None)

    def under_the_lock(call):
        """`call` run while another writer holds the database for 1 s; the time it let go."""
        holder.execute("BEGIN IMMEDIATE")
        t = threading.Thread(target=call)
        t.start()
        time.sleep(1.0)
        released = utcnow()
        holder.execute("COMMIT")
        t.join(30)
        return released

    claimed = []
    released = under_the_lock(lambda: claimed.append(queue.claim("w1")))
    assert claimed[0].id == job_id
    with db.read() as s:
        job = s.get(Job, job_id)
        assert job.started_at >= released and job.heartbeat_at >= released
        assert job.lease_expires_at >= released + timedelta(seconds=30)
    released = under_the_lock(lambda: queue.heartbeat(job_id, "w1", 0.5))
    with db.read() as s:
        assert s.get(Job, job_id).lease_expires_at >= released + timedelta(seconds=30)
    released = under_the_lock(lambda: queue.finish(job_id, "w1", "succeeded", result={}))
    with db.read() as s:
        job = s.get(Job, job_id)
        assert job.status == "succeeded" and job.finished_at >= released >= job.started_at >= job.created_at
    holder.close()


def test_each_attempt_of_a_job_is_logged_with_its_outcome_and_why(service):
    service.start_server(workers=1)
    with service.client() as c:
        _project(c)
        r = c.post("/projects/p/jobs", json={"kind": "flaky", "params": {}, "max_attempts": 2})
        job = wait_job(c, r.json()["id"])
        assert job["status"] == "failed" and job["attempts"] == 2
        logged = wait_until(lambda: (lambda e: e if len(e) == 2 else None)(
            [e for e in service.server.events("job") if e["job_id"] == job["id"]]), 10, "both attempts' lines")
        # the first attempt went back to the queue: it said "failed", as the last one did
        assert [(e["attempt"], e["outcome"], e["error"]) for e in logged] == [
            (1, "retried", "RuntimeError: flaky on attempt 1"), (2, "failed", "RuntimeError: flaky on attempt 2")]


def test_a_long_reason_is_cut_at_a_word_in_the_message_and_says_so():
    from worker.queue import MESSAGE_CHARS, failed_message

    reason = "dataset 1's file is not in this worker's data folder " + "and more words " * 40
    message = failed_message(reason + "\nTraceback (most recent call last): ...")
    assert message.endswith("…") and len(message) <= MESSAGE_CHARS and reason.startswith(message[:-1])
    assert message[-2] != " " and reason[len(message) - 1] == " "  # cut between words
    assert failed_message("RuntimeError: boom\nTraceback ...") == "RuntimeError: boom"
    assert failed_message("  \n") == "no reason given"
