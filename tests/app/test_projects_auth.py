import pytest

import e4p


def make_key(api, scopes, projects=None):
    r = api.post("/keys", json={"name": f"station-{'-'.join(scopes)}", "scopes": scopes, "projects": projects})
    assert r.status_code == 201, r.text
    return r.json()["key"]


def test_project_lifecycle(api):
    r = api.post("/projects", json={"name": "atx", "action_horizon": 10, "context_keys": ["observation.state"]})
    assert r.status_code == 201
    body = r.json()
    assert body["name"] == "atx" and body["sigma"] == 0.05 and body["n_flow_times"] == 24
    assert api.post("/projects", json={"name": "atx"}).status_code == 409
    assert api.get("/projects/atx").json()["action_horizon"] == 10
    assert [p["name"] for p in api.get("/projects").json()] == ["atx"]
    r = api.get("/projects/nope")
    assert r.status_code == 404 and "no project named 'nope'" in r.json()["detail"]


@pytest.mark.parametrize("body", [{"name": "../x"}, {"name": ""}, {"name": "a", "sigma": 0.7},
                                  {"name": "a", "action_horizon": 0}, {"name": "a", "bogus": 1}])
def test_bad_project_bodies_are_422(api, body):
    r = api.post("/projects", json=body)
    assert r.status_code == 422
    if body.get("name") in ("../x", ""):  # the rule in words, not pydantic's regular expression
        assert "a project name is 1 to 100 letters, digits" in r.json()["detail"][0]["msg"], r.text
    assert api.get("/projects").json() == []


@pytest.mark.parametrize("headers", [{"Content-Type": "application/x-www-form-urlencoded"}, {"Content-Type": "text/plain"},
                                     {}])
def test_a_json_body_sent_without_its_content_type_says_to_send_it(api, headers):
    # curl -d '{...}' without -H 'Content-Type: application/json', as a new user first types it
    r = api.post("/projects", content=b'{"name": "atx"}', headers=headers)
    assert r.status_code == 415 and "Content-Type: application/json" in r.json()["detail"], r.text
    assert api.get("/projects").json() == []
    r = api.post("/projects", content=b'{"name": "atx"', headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"][0]["type"] == "json_invalid"  # broken JSON: FastAPI's word


@pytest.mark.parametrize("keys,message", [
    ({"context_keys": ["action"]}, "the action column 'action' cannot also be context"),
    ({"action_key": "q", "context_keys": ["observation.state", "q"]}, "the action column 'q' cannot also be context"),
    ({"context_keys": ["observation.state", "observation.state"]}, "name a column more than once"),
    ({"context_keys": ["observation.state", "task_index"]}, "task_index is added to the context by itself"),
    ({"context_keys": ["episode_index"]}, "cannot include ['episode_index']"),
    ({"context_keys": [""]}, "must not be empty"),
])
def test_a_project_whose_context_would_leak_or_repeat_a_column_is_refused(api, keys, message):
    r = api.post("/projects", json={"name": "atx", **keys})
    assert r.status_code == 422, r.text
    assert message in r.json()["detail"][0]["msg"]
    assert api.get("/projects").json() == []


def test_keys_scopes_and_project_limits(api):
    for name in ("a", "b"):
        api.post("/projects", json={"name": name, "action_horizon": 5})
    station = make_key(api, ["upload", "read"], ["a"])
    reader = make_key(api, ["read"])
    h = lambda k: {"Authorization": f"Bearer {k}"}  # noqa: E731
    assert api.get("/projects", headers={"Authorization": ""}).status_code == 401
    r = api.get("/projects", headers=h("e4p_wrong"))
    assert r.status_code == 401 and "invalid" in r.json()["detail"]
    assert [p["name"] for p in api.get("/projects", headers=h(station)).json()] == ["a"]
    r = api.get("/projects/b", headers=h(station))
    assert r.status_code == 403 and "not allowed on project 'b'; it may use 'a'" in r.json()["detail"]
    r = api.get("/jobs?project=b", headers=h(station))
    assert r.status_code == 403
    r = api.post("/projects", json={"name": "c"}, headers=h(station))
    assert r.status_code == 403 and "'admin' scope" in r.json()["detail"]
    r = api.post("/projects/a/datasets?source=pt", content=b"x", headers=h(reader))
    assert r.status_code == 403 and "'upload' scope" in r.json()["detail"]
    keys = api.get("/keys").json()
    assert {k["name"] for k in keys} >= {"station-upload-read", "station-read"}
    assert all("key" not in k and "key_hash" not in k for k in keys)
    sid = next(k["id"] for k in keys if k["name"] == "station-read")
    assert api.post(f"/keys/{sid}/revoke").json()["revoked_at"] is not None
    assert api.get("/projects", headers=h(reader)).status_code == 401


def test_a_projects_admin_key_manages_only_that_projects_keys(api):
    # a lab's project lead holds an admin key limited to its project: it cancels jobs, deletes
    # datasets and makes station keys there, and must not make itself a key on every project
    for name in ("a", "b"):
        api.post("/projects", json={"name": name, "action_horizon": 5})
    lead = {"Authorization": f"Bearer {make_key(api, ['admin'], ['a'])}"}
    other = make_key(api, ["read"], ["b"])
    for projects in (None, ["b"], ["a", "b"]):
        r = api.post("/keys", json={"name": "x", "scopes": ["admin"], "projects": projects}, headers=lead)
        assert r.status_code == 403 and "limited to projects ['a']" in r.json()["detail"], r.text
    r = api.post("/keys", json={"name": "station", "scopes": ["upload", "upload"], "projects": ["a", "a"]},
                 headers=lead)
    assert r.status_code == 201 and r.json()["projects"] == ["a"] and r.json()["scopes"] == ["upload"], r.text
    station = r.json()["id"]
    assert [k["name"] for k in api.get("/keys", headers=lead).json()] == ["station-admin", "station"]
    everyone = {k["name"]: k["id"] for k in api.get("/keys").json()}
    assert set(everyone) == {"admin (E4P_ADMIN_KEY)", "station-admin", "station-read", "station"}
    for kid in (everyone["admin (E4P_ADMIN_KEY)"], everyone["station-read"]):
        r = api.post(f"/keys/{kid}/revoke", headers=lead)
        assert r.status_code == 403 and f"key {kid} is not" in r.json()["detail"], r.text
    assert api.get("/projects", headers={"Authorization": f"Bearer {other}"}).status_code == 200  # still valid
    assert api.post(f"/keys/{station}/revoke", headers=lead).json()["revoked_at"] is not None
    r = api.post("/projects", json={"name": "c"}, headers=lead)
    assert r.status_code == 403 and "creating a project needs an admin key on every" in r.json()["detail"]
    r = api.get("/workers", headers=lead)
    assert r.status_code == 403 and "GET /healthz" in r.json()["detail"]
    assert api.get("/workers").status_code == 200
    # a list emptied by mistake is not a key on every project, nor one on none
    r = api.post("/keys", json={"name": "x", "scopes": ["read"], "projects": []})
    assert r.status_code == 422 and "at least one project" in r.json()["detail"], r.text
    assert "x" not in {k["name"] for k in api.get("/keys").json()}


def test_health_and_metrics(api):
    assert api.get("/healthz").json() == {"status": "ok", "workers": 0, "version": e4p.__version__}
    api.get("/projects")
    text = api.get("/metrics").text
    assert 'e4p_http_requests_total{method="GET",route="/api/v1/projects",status="200"}' in text
    assert 'e4p_jobs{status="queued"} 0.0' in text
    assert "\ne4p_workers_alive 0.0\n" in text
    assert "e4p_upload_bytes_total" in text


def test_the_api_process_does_not_load_torch():
    # the API never computes; importing torch would cost ~200 MB of RSS and seconds of start-up
    import subprocess
    import sys

    code = "import sys, app.main; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_keys_on_the_command_line(api, tmp_path):
    import json
    import os
    import re
    import subprocess
    import sys

    from ..helpers import ROOT

    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}

    def e4p(*args, env=env):
        return subprocess.run([sys.executable, "-m", "app.cli", "keys", *args], env=env, capture_output=True,
                              text=True, cwd=ROOT)

    # run away from the server's data folder: refused, where it made a database of its own and a key
    # no server knew
    elsewhere = tmp_path / "elsewhere"
    r = e4p("create", "--name", "station-1", env={**env, "E4P_DATA_DIR": str(elsewhere)})
    assert r.returncode == 1 and f"no e4p database at {elsewhere / 'e4p.sqlite3'}" in r.stderr, r.stderr
    assert not elsewhere.exists() and "e4p_" not in r.stdout

    # mistakes are usage errors naming them, and create nothing: a key for a misspelt project could do nothing
    for args, says in ((["--projects", "atx"], "no project named 'atx' (the projects are [])"),
                       (["--scopes", "uplod"], "scopes must be a non-empty subset"),
                       # --projects "$PROJECT" with the variable unset: not a key on every project
                       (["--projects", ""], "projects must name at least one project"),
                       (["--projects", " , "], "projects must name at least one project")):
        r = e4p("create", "--name", "station-1", *args)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    r = api.post("/keys", json={"name": "s", "scopes": ["read"], "projects": ["atx"]})  # and over HTTP
    assert r.status_code == 422 and "no project named 'atx'" in r.json()["detail"]
    assert api.post("/projects", json={"name": "atx"}).status_code == 201
    made = json.loads(e4p("create", "--name", "station-1", "--scopes", "upload,read", "--projects", "atx",
                          "--json").stdout)
    assert made["key"].startswith("e4p_") and made["scopes"] == ["upload", "read"] and made["projects"] == ["atx"]
    listed = json.loads(e4p("list", "--json").stdout)
    assert [k["name"] for k in listed] == ["admin (E4P_ADMIN_KEY)", "station-1"] and "key" not in listed[1]
    # at a terminal, as every other command: a record and the secret on a line of its own, which the
    # server never shows again; the keys as a table, every project where a key names none
    shown = e4p("create", "--name", "station-2", "--scopes", "read")
    assert shown.returncode == 0 and re.search(r"^ *scopes +read *$", shown.stdout, re.M), shown.stdout
    [secret] = [line.removeprefix("key: ") for line in shown.stdout.splitlines() if line.startswith("key: e4p_")]
    assert "shown once" in shown.stderr
    assert api.get("/whoami", headers={"Authorization": f"Bearer {secret}"}).json()["name"] == "station-2"
    table = e4p("list").stdout
    assert re.search(r"^1 +admin \(E4P_ADMIN_KEY\) +\S+ +admin +all +False *$", table, re.M), table
    assert re.search(rf"^{made['id']} +station-1 +{made['key'][:10]} +upload,read +atx +False *$", table, re.M), table
    assert e4p("revoke", str(made["id"])).returncode == 0
    assert json.loads(e4p("list", "--json").stdout)[1]["revoked"] is True
    again = e4p("revoke", str(made["id"]))
    assert again.returncode != 0 and "no active key" in again.stderr


def test_a_postgres_cut_off_under_a_running_server_is_a_503_then_recovers(tmp_path):
    # the real server on PostgreSQL, a station's key cached and its job polled on the fast path;
    # then the database refuses every connection (a restart or failover), then comes back
    import psycopg

    from ..helpers import PG_ADMIN_URL, Service, pg_database_or_skip

    url, drop = pg_database_or_skip()
    name = url.rsplit("/", 1)[1]
    svc = Service(tmp_path / "var", E4P_DATABASE_URL=url, E4P_PLUGINS="tests.plugins.sleepy")
    admin = psycopg.connect(PG_ADMIN_URL, autocommit=True)
    try:
        svc.start_server(workers=0)
        with svc.client() as c:
            assert c.post("/projects", json={"name": "p"}).status_code == 201
            job = c.post("/projects/p/jobs", json={"kind": "sleep", "params": {"seconds": 1}})
            assert job.status_code == 202, job.text
            job_id = job.json()["id"]
            assert c.get(f"/jobs/{job_id}").status_code == 200  # the key cached: later polls take the fast path
            admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
            admin.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))
            paths = ["/projects", "/projects/p", f"/jobs/{job_id}"]
            for path in paths:
                r = c.get(path)
                assert r.status_code == 503, (path, r.text)  # was a 500 "internal error"
                assert "database is unavailable" in r.json()["detail"] and r.headers["Retry-After"] == "5"
            admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
            for path in paths:  # the pool reconnects: no restart needed
                assert c.get(path).status_code == 200, path
        assert "Traceback" not in svc.server.output() and svc.server.events("database_unavailable")
    finally:
        svc.close()
        admin.execute(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
        admin.close()
        drop()


def test_a_database_that_is_away_is_a_503_saying_to_try_again(tmp_path, caplog):
    # PostgreSQL restarting or failing over: nothing listens where the database should be
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    from ..helpers import ADMIN, free_port

    settings = Settings(data_dir=tmp_path / "var", admin_key=ADMIN,
                        database_url=f"postgresql+psycopg://postgres@127.0.0.1:{free_port()}/e4p")
    with TestClient(create_app(settings), base_url="http://testserver/api/v1",
                    headers={"Authorization": f"Bearer {ADMIN}"}) as c:
        for r in (c.get("/projects"), c.get("/jobs/1"), c.post("/projects", json={"name": "p"})):
            assert r.status_code == 503, r.text  # was a 500 "internal error"
            assert "database is unavailable" in r.json()["detail"] and r.headers["Retry-After"] == "5"
    assert "database_unavailable" in caplog.text and "Traceback" not in caplog.text


def test_a_body_too_large_for_any_call_is_refused_before_it_is_read(api, tmp_path):
    # FastAPI reads a JSON body before it checks the key: without a cap, anyone reaching the port
    # could make the server hold gigabytes (300 MB took it from 0.37 to 1.25 GB, then a 401)
    big = b'{"name": "' + b"a" * (2 << 20) + b'"}'
    for headers in ({}, {"Authorization": "Bearer nobody"}):
        r = api.post("/projects", content=big, headers={"Content-Type": "application/json", **headers})
        assert r.status_code == 413 and "more than any call but a dataset upload takes" in r.json()["detail"]
    chunked = api.post("/projects", content=iter([big[:1 << 20], big[1 << 20:]]),  # no Content-Length
                       headers={"Content-Type": "application/json"})
    assert chunked.status_code == 413 and "dataset upload" in chunked.json()["detail"], chunked.text
    assert api.get("/projects").json() == []
    # the dataset routes take bodies of any size up to E4P_MAX_UPLOAD_BYTES: one-shot and tus
    from e4p.data import write_parquet

    from ..helpers import gaussian_frames, tus_metadata

    assert api.post("/projects", json={"name": "p", "action_horizon": 2, "auto_diagnose": False}).status_code == 201
    body = write_parquet(gaussian_frames(40, 400, 14, 1.0, 1), tmp_path / "pt.parquet").read_bytes()
    assert len(body) > 1 << 20  # over the cap the other routes have
    assert api.post("/projects/p/datasets", params={"source": "pt"}, content=body).status_code == 201
    body = write_parquet(gaussian_frames(40, 400, 14, 1.5, 2), tmp_path / "pm.parquet").read_bytes()
    made = api.post("/uploads", headers={"Tus-Resumable": "1.0.0", "Upload-Length": str(len(body)),
                                         "Upload-Metadata": tus_metadata(project="p", source="pm")})
    r = api.patch(made.headers["location"].removeprefix("/api/v1"), content=body,
                  headers={"Tus-Resumable": "1.0.0", "Upload-Offset": "0",
                           "Content-Type": "application/offset+octet-stream"})
    assert r.status_code == 204, r.text


def test_e4p_version_is_the_installed_distributions_and_the_servers(api):
    # one number: the distribution's metadata is read from e4p.__version__, which the API reports too
    from importlib.metadata import version

    from typer.testing import CliRunner

    from app.cli import cli

    out = CliRunner().invoke(cli, ["--version"])
    assert (out.exit_code, out.output) == (0, f"e4p {version('e4p')}\n")
    assert version("e4p") == e4p.__version__
    assert api.get("/healthz").json()["version"] == e4p.__version__
    docs = api.get("http://testserver/openapi.json").json()
    assert docs["info"]["version"] == e4p.__version__, "the API docs name it too"
