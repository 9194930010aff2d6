"""Test data and real processes shared by the tests."""

from __future__ import annotations

import base64
import json
import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from urllib.parse import urljoin

import httpx
import numpy as np

from e4p.data import Chunks, Frames

ROOT = Path(__file__).resolve().parent.parent
ADMIN = "e4p_test_admin_key"


def make_frames(n_episodes: int = 4, length: int = 30, d: int = 3, k: int = 2, seed: int = 0,
                lengths: list[int] | None = None) -> Frames:
    rng = np.random.default_rng(seed)
    lengths = lengths or [length] * n_episodes
    ep = np.concatenate([np.full(n, i) for i, n in enumerate(lengths)])
    fr = np.concatenate([np.arange(n) for n in lengths])
    return Frames(rng.normal(size=(len(ep), d)).astype(np.float32), rng.normal(size=(len(ep), k)).astype(np.float32),
                  ep.astype(np.int64), fr.astype(np.int64))


def gaussian_chunks(n_episodes: int, per_episode: int, horizon: int, dim: int, scale: float, seed: int,
                    offset_scale: float = 0.0, offset_mean: float = 0.0) -> Chunks:
    """Chunks of N(0, scale²) actions; with an offset, each episode adds its own N(mean, offset_scale²) shift."""
    rng = np.random.default_rng(seed)
    n = n_episodes * per_episode
    a = rng.normal(0, scale, (n, horizon, dim))
    if offset_scale or offset_mean:
        off = rng.normal(offset_mean, offset_scale, (n_episodes, 1, dim)) if offset_scale else \
            np.full((n_episodes, 1, dim), offset_mean)
        a = a + np.repeat(off, per_episode, 0)
    return Chunks.from_arrays(a, episode=np.repeat(np.arange(n_episodes), per_episode))


def gaussian_frames(n_episodes: int, length: int, dim: int, scale: float, seed: int, k: int = 2) -> Frames:
    """Frames whose H-chunks are i.i.d. N(0, scale²) per step (for end-to-end t_pm checks)."""
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    return Frames(rng.normal(0, scale, (n, dim)).astype(np.float32), rng.normal(size=(n, k)).astype(np.float32),
                  np.repeat(np.arange(n_episodes), length), np.tile(np.arange(length), n_episodes))


def tus_url(server: str, location: str) -> str:
    """A tus Location (a path) as a client resolves it: against the creation URL it POSTed to."""
    return urljoin(server.rstrip("/") + "/api/v1/uploads", location)


def tus_metadata(**fields) -> str:
    """An Upload-Metadata header: each key with its value as base64 of UTF-8 text."""
    return ",".join(f"{k} {base64.b64encode(str(v).encode()).decode()}" for k, v in fields.items())


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A real `e4p` process (server or workers) in its own process group."""

    def __init__(self, args: list[str], env: dict, log: Path, root: Path = ROOT):
        self.args, self.env, self.log, self.root = args, env, log, root
        self.p: subprocess.Popen | None = None

    def start(self) -> "Proc":
        self._fh = open(self.log, "ab")
        self.p = subprocess.Popen([sys.executable, "-m", *self.args], cwd=self.root, env=self.env, stdout=self._fh,
                                  stderr=subprocess.STDOUT, start_new_session=True)
        return self

    def signal(self, sig) -> None:
        if self.p and self.p.poll() is None:
            os.killpg(self.p.pid, sig)

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        if self.p:
            self.p.wait(10)

    def stop(self, timeout: float = 30) -> int | None:
        if self.p is None:
            return None
        self.signal(signal.SIGTERM)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            return None

    def output(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def events(self, name: str) -> list[dict]:
        """This process's JSON log lines with "event": `name` (a line still being written is skipped)."""
        out = []
        for line in self.output().splitlines():
            try:
                ev = json.loads(line) if line.startswith("{") else None
            except json.JSONDecodeError:
                continue
            if ev and ev.get("event") == name:
                out.append(ev)
        return out

    def job_pids(self) -> list[int]:
        """A worker's job processes, from its log: those it started, then its restarts."""
        return ([pid for ev in self.events("workers_started") for pid in ev["pids"]]
                + [ev["pid"] for ev in self.events("worker_restarted")])

    def wait_serving(self, url: str, timeout: float = 60) -> None:
        """Wait until GET `url` answers 200; raise with the process's output if it exits or never does."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            try:
                if httpx.get(url, timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.args[0]} exited:\n" + self.output())
            time.sleep(0.2)
        raise RuntimeError(f"{self.args[0]} did not come up:\n" + self.output())


class Service:
    """The real server (uvicorn) and worker processes on one temporary data folder, run from the
    source tree at `root` (another commit's checkout, for a benchmark comparing the two)."""

    def __init__(self, data_dir: Path, root: Path = ROOT, **env):
        self.data_dir, self.root = data_dir, root
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {**os.environ, "E4P_DATA_DIR": str(data_dir), "E4P_ADMIN_KEY": ADMIN,
                    "PYTHONPATH": str(root), **{k: str(v) for k, v in env.items()}}
        self.server: Proc | None = None
        self.workers: list[Proc] = []

    def start_server(self, workers: int = 0) -> "Service":
        self.server = Proc(["app.cli", "serve", "--port", str(self.port), "--workers", str(workers)], self.env,
                           self.data_dir.parent / f"server-{self.port}.log", self.root).start()
        self.server.wait_serving(self.url + "/healthz")
        return self

    def start_worker(self, concurrency: int = 1) -> Proc:
        w = Proc(["worker", "--concurrency", str(concurrency)], self.env,
                 self.data_dir.parent / f"worker-{len(self.workers)}.log", self.root).start()
        self.workers.append(w)
        return w

    def client(self, key: str = ADMIN) -> httpx.Client:
        return httpx.Client(base_url=self.url + "/api/v1", headers={"Authorization": f"Bearer {key}"}, timeout=60)

    def close(self) -> None:
        for w in self.workers:
            w.stop(10)
        if self.server:
            self.server.stop(20)


NGINX = next((p for p in ("/usr/sbin/nginx", "/usr/bin/nginx") if Path(p).exists()), None)


class Nginx:
    """A real nginx in front of a server, serving it under `prefix` with the prefix stripped off
    (`location /e4p/ { proxy_pass http://127.0.0.1:PORT/; }`), as a lab's reverse proxy does."""

    def __init__(self, folder: Path, upstream_port: int, prefix: str = "/e4p"):
        folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}{prefix}"
        temp = " ".join(f"{kind}_temp_path {folder / kind};" for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi"))
        (folder / "nginx.conf").write_text(f"""
            {"user root;" if os.geteuid() == 0 else ""}
            worker_processes 1; daemon off; pid {folder / 'nginx.pid'}; error_log {folder / 'error.log'};
            events {{ worker_connections 256; }}
            http {{
                access_log off; {temp}
                server {{
                    listen 127.0.0.1:{self.port};
                    location {prefix}/ {{
                        proxy_pass http://127.0.0.1:{upstream_port}/;
                        proxy_set_header Host $host:$server_port;
                        proxy_http_version 1.1; client_max_body_size 0;
                        proxy_request_buffering off; proxy_buffering off;
                    }}
                }}
            }}""")
        self.p = subprocess.Popen([NGINX, "-p", str(folder), "-c", str(folder / "nginx.conf")],
                                  stdout=subprocess.DEVNULL, stderr=open(folder / "stderr.log", "ab"))
        wait_until(lambda: self.p.poll() is not None or _listening(self.port), 20, "nginx to listen")
        if self.p.poll() is not None:
            raise RuntimeError("nginx exited:\n" + (folder / "stderr.log").read_text()
                               + (folder / "error.log").read_text(errors="replace"))

    def stop(self) -> None:
        self.p.terminate()
        self.p.wait(10)


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def running(pid: int) -> bool:
    """Whether process `pid` exists and is not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def processes_with(*words: str) -> list[int]:
    """Pids of the processes whose command line contains every one of `words`."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if all(w in cmd for w in words):
                pids.append(int(d.name))
    return pids


def wait_until(predicate, timeout: float, what: str, interval: float = 0.2):
    """Poll `predicate` until it returns something truthy; return that."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        got = predicate()
        if got:
            return got
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def wait_job(client: httpx.Client, job_id: int, timeout: float = 120, until=("succeeded", "failed", "cancelled")):
    deadline = time.time() + timeout
    while time.time() < deadline:
        job = client.get(f"/jobs/{job_id}").json()
        if job["status"] in until:
            return job
        time.sleep(0.2)
    raise AssertionError(f"job {job_id} still {job['status']} after {timeout}s: {job}")


def cancel_the_probe(client, project: str) -> None:
    """Cancel, through an `e4p.client.Client`, the diagnose_tm that a project's first pt upload
    queued, for a test that reads only t_pm: the probe policy it trains would keep the one worker
    from t_pm's diagnosis for ~15 s."""
    [job] = client.jobs(project, kind="diagnose_tm")
    client.wait(client.cancel(job["id"]), timeout=60)


PG_ADMIN_URL = os.environ.get("E4P_TEST_PG", "postgresql://postgres@127.0.0.1:5432/test")


def pg_database():
    """Create a fresh PostgreSQL database for one test; returns (url, drop) or None if unreachable."""
    import uuid

    try:
        import psycopg

        conn = psycopg.connect(PG_ADMIN_URL, autocommit=True, connect_timeout=3)
    except Exception:
        return None
    name = f"e4p_test_{uuid.uuid4().hex[:10]}"
    conn.execute(f'CREATE DATABASE "{name}"')
    base = PG_ADMIN_URL.rsplit("/", 1)[0]

    def drop():
        conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        conn.close()

    return f"{base.replace('postgresql://', 'postgresql+psycopg://')}/{name}", drop


def pg_database_or_skip():
    """`pg_database()`'s (url, drop), or the test skipped where PostgreSQL is not reachable."""
    import pytest

    pg = pg_database()
    if pg is None:
        pytest.skip("PostgreSQL is not reachable on 127.0.0.1:5432")
    return pg


@contextmanager
def postgres_service(tmp_path: Path):
    """A `Service` with the `service` fixture's settings on a fresh database of the machine's
    PostgreSQL, or the test skipped where there is none."""
    url, drop = pg_database_or_skip()
    svc = Service(tmp_path / "var", E4P_DATABASE_URL=url, E4P_LEASE_SECONDS=3, E4P_HEARTBEAT_SECONDS=0.5,
                  E4P_POLL_SECONDS=0.1, E4P_PLUGINS="tests.plugins.sleepy")
    try:
        yield svc
    finally:
        svc.close()
        drop()
