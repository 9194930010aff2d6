"""`e4p serve` as `make run` starts it: what a user sees when it cannot start."""

import gc
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import weakref
from pathlib import Path

import httpx
import pytest

from app.cli.service import _StopOnSignal
from app.db import upgrade
from app.settings import Settings

from ..helpers import ROOT, Proc, Service, running, wait_until


def test_serve_on_a_port_in_use_says_so_and_starts_nothing(tmp_path):
    with socket.socket() as taken:  # another service (or another e4p serve) already on the port
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}
        r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--workers", "1"],
                           env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    assert f"cannot listen on 127.0.0.1:{port}: Address already in use" in r.stderr
    assert "make run PORT=N" in r.stderr and "Traceback" not in r.stderr
    # before, it upgraded the database, created the admin key, started a worker and printed the
    # dashboard's address, and only then failed to bind
    assert "dashboard" not in r.stdout and "workers_started" not in r.stdout + r.stderr
    assert not (tmp_path / "var" / "e4p.sqlite3").exists() and not (tmp_path / "var" / "admin.key").exists()


def test_serve_and_worker_refuse_impossible_numbers_before_starting(tmp_path):
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}
    for args, says in ((["serve", "--port", "70000"], "'--port'"),  # was an OverflowError traceback from bind
                       (["serve", "--workers", "-1"], "'--workers'"),
                       (["worker", "--concurrency", "0"], "'--concurrency'")):  # was a ValueError traceback
        r = subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "var" / "e4p.sqlite3").exists()


@pytest.mark.parametrize("env,says", [
    ({"E4P_UPLOAD_EXPIRY_HOURS": "0"}, "e4p: E4P_UPLOAD_EXPIRY_HOURS=0: Input should be greater than 0"),
    ({"E4P_LEASE_SECONDS": "abc"}, "e4p: E4P_LEASE_SECONDS=abc: Input should be a valid number"),
    # these started: a busy-looping worker, jobs taken from healthy workers, jobs that never ran
    ({"E4P_POLL_SECONDS": "-1"}, "e4p: E4P_POLL_SECONDS=-1: Input should be greater than 0"),
    ({"E4P_LEASE_SECONDS": "1", "E4P_HEARTBEAT_SECONDS": "2"},
     "e4p: E4P_HEARTBEAT_SECONDS (2) must be below E4P_LEASE_SECONDS (1)"),
    ({"E4P_MAX_ATTEMPTS": "0"}, "e4p: E4P_MAX_ATTEMPTS=0: Input should be greater than or equal to 1"),
    ({"E4P_LOG_LEVEL": "verbose"}, "e4p: E4P_LOG_LEVEL=VERBOSE: Input should be 'CRITICAL'"),
    # was a traceback after serve printed its address, and a worker restarting its job processes for good
    ({"E4P_PLUGINS": "tests.plugins.sleepy, my_lab.kinds"}, "e4p: E4P_PLUGINS=tests.plugins.sleepy, my_lab.kinds: "
                                                          "no module 'my_lab.kinds' to import"),
])
def test_a_setting_it_cannot_use_is_named_by_its_variable_before_anything_starts(tmp_path, env, says):
    """An E4P_ variable out of range was a pydantic traceback (or, for most, started anyway)."""
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT), **env}
    for args in (["serve", "--port", str(_free_port())], ["worker"], ["upgrade"]):
        r = subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 2 and says in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "var").exists()


def _free_port(family=socket.AF_INET, host="127.0.0.1") -> int:
    with socket.socket(family) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _serve_and_read_address(tmp_path, host: str, port: int) -> str:
    """Start `e4p serve --workers 0` on host:port; the dashboard address it prints, then stop it."""
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--host", host, "--port", str(port),
                             "--workers", "0"], env=env, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if line.startswith("e4p: dashboard "):
                return line
        raise AssertionError("e4p serve exited without printing its address")
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_a_first_start_says_what_it_upgraded_without_alembics_plugin_lines(tmp_path):
    """`make run`'s first start printed seven "setup plugin alembic.autogenerate.…" lines before
    the migrations: the CLI imported alembic before it quieted that logger."""
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(_free_port()), "--workers", "0"],
                            env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    said = []
    try:
        for line in proc.stdout:
            said.append(line)
            if line.startswith("e4p: dashboard "):
                break
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert any(line.startswith("Running upgrade 0004 -> 0005") for line in said), said
    assert not [line for line in said if "setup plugin" in line]


def test_serve_prints_an_address_a_browser_can_open(tmp_path):
    port = _free_port()
    line = _serve_and_read_address(tmp_path, "0.0.0.0", port)  # a station's machine cannot open 0.0.0.0
    assert line.startswith(f"e4p: dashboard http://{socket.gethostname()}:{port}/ ")
    assert "listening on every interface, 0.0.0.0" in line
    if not socket.has_ipv6:
        return
    try:
        port = _free_port(socket.AF_INET6, "::1")
    except OSError:
        return  # no IPv6 loopback here
    line = _serve_and_read_address(tmp_path, "::1", port)
    assert line.startswith(f"e4p: dashboard http://[::1]:{port}/ ")  # was http://::1:port, not a URL


def test_an_uptime_monitor_asking_with_head_finds_the_server_up(tmp_path):
    # UptimeRobot's HTTP monitor and `curl -I` ask with HEAD: a 405 there read as the service down
    svc = Service(tmp_path / "var")
    try:
        svc.start_server(workers=0)
        for path in ("/healthz", "/api/v1/healthz", "/"):
            r = httpx.head(svc.url + path)
            assert r.status_code == 200 and r.content == b"", (path, r.status_code)
            assert int(r.headers["content-length"]) == len(httpx.get(svc.url + path).content) > 0, path
    finally:
        svc.close()


def test_a_new_e4p_admin_key_replaces_the_one_before_and_a_revoked_one_is_refused(tmp_path):
    # an operator rotates a leaked admin key by setting E4P_ADMIN_KEY anew: the leaked one stayed valid
    leaked, fresh = "e4p_" + "l" * 43, "e4p_" + "f" * 43
    first = Service(tmp_path / "var", E4P_ADMIN_KEY=leaked)
    try:
        first.start_server()
        with first.client(leaked) as c:
            assert c.post("/keys", json={"name": "station", "scopes": ["upload"]}).status_code == 201
    finally:
        first.close()
    second = Service(tmp_path / "var", E4P_ADMIN_KEY=fresh)
    try:
        second.start_server()
        with second.client(leaked) as c:
            assert c.get("/projects").status_code == 401
        with second.client(fresh) as c:
            keys = {k["name"]: k for k in c.get("/keys").json()}
            assert keys["station"]["revoked_at"] is None  # only the variable's own key is replaced
            assert [k["revoked_at"] is None for k in c.get("/keys").json() if k["name"] == "admin (E4P_ADMIN_KEY)"] \
                == [False, True]
        second.close()
        assert "revoked key 1, the E4P_ADMIN_KEY set before this one" in second.server.output()
        # set back to the revoked one (a restart with the old environment): refused, not made valid again
        env = {**second.env, "E4P_ADMIN_KEY": leaked}
        r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(_free_port()), "--workers", "0"],
                           env=env, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "E4P_ADMIN_KEY is key 1 ('admin (E4P_ADMIN_KEY)'), which was revoked" in r.stderr
        assert "Traceback" not in r.stderr, r.stderr
    finally:
        second.close()


def _children(pid: int) -> list[int]:
    return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def test_serve_stops_with_its_workers_on_sigterm_at_any_point_of_startup(tmp_path):
    # `make run` under systemd or docker gets SIGTERM whenever it is stopped, startup included. The
    # handler used to raise SystemExit wherever the main thread was; a CI run saw it land in a
    # logging finaliser, where Python prints "Exception ignored" and goes on: serve never stopped
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "PYTHONPATH": str(ROOT)}
    for delay in (0.0, 0.05, 0.2, 0.5, 1.0, None):  # None: once it answers /healthz
        port = _free_port()
        log = tmp_path / "serve.log"
        with log.open("w") as err:  # a file: a pipe nobody reads could fill and stall serve
            proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", "--port", str(port),
                                     "--workers", "1"], env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=err,
                                    text=True)
        try:
            assert any(line.startswith("e4p: dashboard ") for line in proc.stdout)
            workers = _children(proc.pid)
            assert workers, "serve started no worker process"
            if delay is None:
                wait_until(lambda: _answers(f"http://127.0.0.1:{port}/healthz"), 60, "serve answering")
            else:
                time.sleep(delay)
            proc.terminate()
            code = proc.wait(timeout=60)
        finally:
            proc.kill()
            proc.wait()
        err = log.read_text()
        assert code == 128 + signal.SIGTERM, f"delay {delay}: exit {code}\n{err}"
        assert "Exception ignored" not in err and "Traceback" not in err, err
        assert not any(running(w) for w in workers), f"delay {delay}: worker left running"


def _answers(url: str) -> bool:
    try:
        return httpx.get(url, timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def test_a_sigterm_landing_in_a_finaliser_still_stops_serve():
    # what the CI run hit, made certain: the signal arrives while a finaliser runs (there, a logging
    # handler's weakref callback during uvicorn's logging setup). An exception raised there is
    # printed as "Exception ignored" and dropped, so the old handler's SystemExit lost the signal
    stop = _StopOnSignal()
    previous = signal.signal(signal.SIGTERM, stop)
    try:
        obj = type("Handler", (), {})()
        weakref.finalize(obj, signal.raise_signal, signal.SIGTERM)
        del obj
        gc.collect()
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert stop.signum == signal.SIGTERM


def test_a_database_or_data_folder_it_cannot_use_is_named_not_a_traceback(tmp_path):
    # a deployment's first try: the database down, its name misspelt, another engine
    cases = (("postgresql+psycopg://e4p:secret@127.0.0.1:1/e4p", "Connection refused"),
             ("mysql://e4p@db/e4p", "e4p runs on SQLite or PostgreSQL"))
    for url, says in cases:
        env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "var"), "E4P_DATABASE_URL": url, "PYTHONPATH": str(ROOT)}
        for args in (["serve", "--port", str(_free_port()), "--workers", "1"], ["worker"], ["upgrade"],
                     ["keys", "list"]):
            r = subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, cwd=ROOT, capture_output=True,
                               text=True, timeout=60)
            assert r.returncode == 1 and "cannot use the database" in r.stderr and says in r.stderr, r.stderr
            assert "Traceback" not in r.stderr and "secret" not in r.stderr and "dashboard" not in r.stdout
    # a database a newer e4p upgraded, this one rolled back onto it
    newer = Settings(data_dir=tmp_path / "newer")
    upgrade(newer)
    with sqlite3.connect(newer.data_dir / "e4p.sqlite3") as conn:
        conn.execute("UPDATE alembic_version SET version_num = '0099'")
    env = {**os.environ, "E4P_DATA_DIR": str(newer.data_dir), "PYTHONPATH": str(ROOT)}
    for args in (["serve", "--port", str(_free_port())], ["worker"], ["upgrade"]):
        r = subprocess.run([sys.executable, "-m", "app.cli", *args], env=env, cwd=ROOT, capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 1 and "Can't locate revision identified by '0099'" in r.stderr, r.stderr
        assert "a newer e4p upgraded it" in r.stderr and "Traceback" not in r.stderr, r.stderr
    # a data folder that cannot be made: under a file
    (tmp_path / "file").write_text("")
    env = {**os.environ, "E4P_DATA_DIR": str(tmp_path / "file" / "var"), "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(_free_port())], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and f"cannot use the data folder {tmp_path / 'file' / 'var'} (E4P_DATA_DIR)" in r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_a_worker_started_away_from_its_servers_database_waits_for_it_and_says_so(tmp_path):
    # from another folder than the server's, `e4p worker` made a database of its own under ./var
    # and idled on it for good without a word; beside a server still starting, it may just be early
    svc = Service(tmp_path / "var")
    worker = Proc(["app.cli", "worker"], svc.env, tmp_path / "worker.log").start()
    try:
        wait_until(lambda: "waiting for `e4p serve` or `e4p upgrade`" in worker.output(), 60, "the worker waiting")
        assert f"give it that server's E4P_DATA_DIR (here {tmp_path / 'var'})" in worker.output()
        time.sleep(1.5)
        assert not (tmp_path / "var").exists()  # no database, no folder of its own
        svc.start_server(workers=0)
        wait_until(lambda: httpx.get(svc.url + "/healthz").json()["workers"] == 1, 60,
                   "the server counting the worker that waited")
    finally:
        worker.stop(20)
        svc.close()
    assert "Traceback" not in worker.output()


def test_a_second_serve_on_a_data_folder_in_use_is_refused_and_leaves_the_first_ones_uploads(tmp_path):
    """`make run` while an earlier server still served the folder (on another port): it started,
    and emptied tmp/ under the first one's uploads and their validation."""
    first = Service(tmp_path / "var").start_server()
    second = Service(tmp_path / "var")
    try:
        in_flight = tmp_path / "var" / "tmp" / "upload-in-flight.part"  # what a one-shot upload streams into
        in_flight.write_bytes(b"PAR1 half a file")
        r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--port", str(second.port), "--workers", "1"],
                           env=second.env, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert r.returncode == 1, r.stdout + r.stderr
        assert (f"e4p: e4p serve (pid {first.server.p.pid} on {socket.gethostname()}, port {first.port}) serves the "
                f"data folder {tmp_path / 'var'} already") in r.stderr
        assert "another E4P_DATA_DIR" in r.stderr and "dashboard" not in r.stdout and "workers_started" not in r.stderr
        assert in_flight.exists() and httpx.get(first.url + "/healthz").status_code == 200
        first.server.kill()  # however it ends, the folder is free again: the next one cleans up after it
        second.start_server()
        assert not in_flight.exists()
    finally:
        second.close()
        first.close()
