"""`e4p serve` as `make run` starts it: what a user sees when it cannot start."""

import os
import socket
import subprocess
import sys

from ..helpers import ROOT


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
