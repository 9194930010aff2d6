"""What the benchmarks share: a real server process, data files, peak RSS."""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.helpers import ADMIN, Proc, Service, free_port  # noqa: E402  (the same real-process harness the tests use)

__all__ = ["ADMIN", "Proc", "Service", "ROOT", "free_port", "cpu_seconds_tree", "discard_server", "in_turns",
           "machine_line", "peak_rss_mb", "rss_tree_mb", "servers_of", "trees_against", "ts"]


def ts(s: str) -> float:
    """A job's timestamp as the API gives it (ISO 8601 UTC with a Z) in seconds."""
    return datetime.fromisoformat(s.rstrip("Z")).timestamp()


def peak_rss_mb(pid: int) -> float:
    """VmHWM: the peak resident set of one process since it started."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def rss_tree_mb(pid: int) -> float:
    total = 0.0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            total += int(line.split()[1]) / 1024
    for child in Path(f"/proc/{pid}/task/{pid}/children").read_text().split():
        try:
            total += rss_tree_mb(int(child))
        except (FileNotFoundError, ProcessLookupError):
            pass
    return total


def cpu_seconds_tree(pid: int) -> float:
    """User + system CPU seconds of a process and its live descendants so far."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        children = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except (FileNotFoundError, ProcessLookupError):
        return 0.0
    total = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime
    return total + sum(cpu_seconds_tree(int(c)) for c in children)


def server_pid(service: Service) -> int:
    return service.server.p.pid


def fmt_bytes(n: float) -> str:
    return f"{n / 2**20:.0f} MiB" if n < 2**30 else f"{n / 2**30:.1f} GiB"


def _python_loop_s(n: int = 10**6) -> float:
    t0, total = time.perf_counter(), 0
    for i in range(n):
        total += i
    return time.perf_counter() - t0


def machine_line() -> str:
    """The VM of the day, for comparing figures across days: the project's VMs of one kind differ
    2-3x in how fast they run Python (what the API's event loop spends its time in) and some lend
    part of their CPU to other guests (steal), and the service's figures follow both."""
    model = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor() or "unknown CPU")
    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    stolen = ticks[7] / sum(ticks[:8]) if len(ticks) > 7 else float("nan")  # user … softirq, steal
    loop_ms = 1000 * min(_python_loop_s() for _ in range(7))  # the best of 7: a single loop wanders 2x
    return (f"machine: {model}, {os.cpu_count()} cores; a Python loop of 10^6 additions in {loop_ms:.1f} ms "
            f"(best of 7); {stolen:.1%} of the CPU stolen by the host since boot")


@contextmanager
def discard_server(work: Path):
    """uvicorn serving bench/discard_app.py (reads a body and drops it, answers a GET at once); yields its URL."""
    port = free_port()
    proc = Proc(["uvicorn", "--app-dir", str(ROOT / "bench"), "discard_app:app", "--port", str(port),
                 "--log-level", "warning"], dict(os.environ), work / "discard.log").start()
    url = f"http://127.0.0.1:{port}/"
    try:
        proc.wait_serving(url, timeout=30)
        yield url
    finally:
        proc.stop(10)


@contextmanager
def trees_against(ref: str, prefix: str):
    """`ref` checked out in a temporary git worktree beside this working tree, for an A/B bench:
    yields ({its short hash: its folder, "working tree": ROOT}, a scratch folder); both are removed
    at the end."""
    work = Path(tempfile.mkdtemp(prefix=prefix, dir=Path.cwd()))
    tree = work / "ref"
    try:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(tree), ref], check=True)
        label = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                               text=True, check=True).stdout.strip()
        yield {label: tree, "working tree": ROOT}, work
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False,
                       capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


@contextmanager
def servers_of(trees: dict[str, Path], work: Path, **env):
    """Each tree's server (no worker) on a data folder of its own under `work`: yields {name: Service}."""
    services = {name: Service(work / f"var-{i}", root=tree, **env) for i, (name, tree) in enumerate(trees.items())}
    try:
        for svc in services.values():
            svc.start_server(workers=0)
        yield services
    finally:
        for svc in services.values():
            svc.close()


def in_turns(names: list[str], round_: int) -> list[str]:
    """The order of an A/B bench's round: A B, then B A, so that neither always goes first."""
    return list(names) if round_ % 2 == 0 else list(names)[::-1]
