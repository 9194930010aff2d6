"""The worker loop and the process that runs N of them.

Each worker process claims one job at a time, runs its handler with a
heartbeat thread, and finishes it only while it still holds the lease. On
SIGTERM it stops claiming; a running handler is asked to stop (ctx.stopping)
and its claim is released back to the queue without spending an attempt.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import signal
import socket
import threading
import time
import traceback
import uuid
from pathlib import Path

from app.db import get_database
from app.settings import Settings, get_settings

from .context import Heartbeat, JobContext, Stop
from .queue import Queue
from .registry import KINDS, load_plugins

log = logging.getLogger("e4p.worker")


class JobFailed(Exception):
    """A handler's permanent failure (bad input): fail now, do not retry."""


def execute(queue: Queue, claimed, worker_id: str, settings: Settings, shutdown: threading.Event) -> str:
    ctx = JobContext(claimed.id, claimed.kind, claimed.params or {}, claimed.project_id, claimed.attempts,
                     settings, queue.db, shutdown=shutdown)
    hb = Heartbeat(queue, ctx, worker_id, settings.heartbeat_seconds)
    hb.start()
    outcome = "failed"
    try:
        handler = KINDS[claimed.kind].load()
        result = handler(ctx)
        hb.done.set()
        hb.join()
        p = ctx.take_progress()
        queue.finish(claimed.id, worker_id, "succeeded", result=result or {},
                     message=p[1] if p else "done")
        outcome = "succeeded"
    except Stop:
        hb.done.set()
        hb.join()
        if ctx.lost.is_set():
            outcome = "lost"
        elif ctx.cancel.is_set():
            queue.finish(claimed.id, worker_id, "cancelled", message="cancelled")
            outcome = "cancelled"
        else:
            queue.release(claimed.id, worker_id)
            outcome = "released"
    except (JobFailed, ValueError) as e:
        # e4p raises ValueError for inputs it cannot use: retrying would fail the same way
        hb.done.set()
        hb.join()
        queue.finish(claimed.id, worker_id, "failed", error=f"{type(e).__name__}: {e}", message="failed")
    except Exception as e:
        hb.done.set()
        hb.join()
        queue.retry(claimed.id, worker_id, f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=8)}")
    finally:
        hb.done.set()
    log.info(json.dumps({"event": "job", "job_id": claimed.id, "kind": claimed.kind, "attempt": claimed.attempts,
                         "outcome": outcome, "worker": worker_id}))
    return outcome


def work(settings: Settings | None = None, *, worker_id: str | None = None, stop: threading.Event | None = None,
         max_jobs: int | None = None) -> int:
    """Claim and run jobs until `stop` is set (or `max_jobs` have run). Returns jobs run."""
    settings = settings or get_settings()
    load_plugins(settings.plugins)
    db = get_database(settings.db_url)
    queue = Queue(db, settings.lease_seconds)
    worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
    stop = stop or threading.Event()
    done = 0
    last_reap = 0.0
    while not stop.is_set() and (max_jobs is None or done < max_jobs):
        try:
            if time.monotonic() - last_reap > settings.heartbeat_seconds:
                queue.reap()
                last_reap = time.monotonic()
            claimed = queue.claim(worker_id, sorted(KINDS))
        except Exception as e:  # database unavailable for a moment: wait and retry
            log.warning(json.dumps({"event": "claim_error", "error": str(e)}))
            stop.wait(settings.poll_seconds * 4)
            continue
        if claimed is None:
            stop.wait(settings.poll_seconds)
            continue
        execute(queue, claimed, worker_id, settings, stop)
        done += 1
    return done


def lower_session_priority(nice: int) -> bool:
    """Give this process's session the CPU weight of `nice` when the session is its own.

    With the kernel's autogroups (sched(7), on by default in most distributions)
    a process's nice value ranks it only against processes of its own session;
    between sessions the CPU is shared equally. A worker started in a session of
    its own (systemd, a container, `setsid`, a test harness) would so take a full
    share from the API however nice its job processes are. Writing the session's
    autogroup nice fixes that. A worker sharing a session (`e4p serve`) leaves it
    alone, since there the API is in the same autogroup and plain nice works.
    Returns whether it was set.
    """
    if os.getsid(0) != os.getpid():
        return False
    try:
        Path("/proc/self/autogroup").write_text(str(nice))
    except OSError:  # no autogroups (kernel option off, not Linux): plain nice is all there is
        return False
    return True


def _child(index: int) -> None:
    settings = get_settings()
    logging.basicConfig(level=settings.log_level, format="%(message)s")
    # below the API's priority: a training job must not make station polls wait for a core
    os.nice(settings.worker_nice)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    work(stop=stop)


def run_workers(concurrency: int = 1) -> None:
    """Run `concurrency` worker processes until SIGINT/SIGTERM, then stop them all."""
    if concurrency < 1:
        raise ValueError("concurrency must be at least 1")
    settings = get_settings()
    logging.basicConfig(level=settings.log_level, format="%(message)s")
    autogroup = lower_session_priority(settings.worker_nice)
    ctx = mp.get_context("spawn")  # fresh interpreters: no torch or DB state shared through fork
    procs = [ctx.Process(target=_child, args=(i,), name=f"e4p-worker-{i}") for i in range(concurrency)]
    for p in procs:
        p.start()
    stopping = threading.Event()

    def _stop(*_):
        stopping.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    log.info(json.dumps({"event": "workers_started", "concurrency": concurrency, "pids": [p.pid for p in procs],
                         "nice": settings.worker_nice, "session_autogroup_nice": autogroup}))
    while not stopping.is_set() and any(p.is_alive() for p in procs):
        stopping.wait(0.5)
    for p in procs:
        if p.is_alive():
            os.kill(p.pid, signal.SIGTERM)
    for p in procs:
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
            p.join()
        if p.exitcode:  # a job process that crashed or was killed may have left its claim running
            log.warning(json.dumps({"event": "worker_exit", "pid": p.pid, "exitcode": p.exitcode}))
