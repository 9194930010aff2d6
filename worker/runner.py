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

from sqlalchemy.exc import OperationalError

from app.db import get_database
from app.settings import Settings, get_settings

from .context import Heartbeat, JobContext, Stop
from .processes import clean_scratch, die_with_parent
from .queue import Queue, failed_message
from .registry import KINDS, load_plugins

log = logging.getLogger("e4p.worker")


class JobFailed(Exception):
    """A handler's permanent failure (bad input): fail now, do not retry."""


# how long a job process keeps trying to write a job's outcome through a database outage (a
# PostgreSQL restart or failover) before it gives up and dies, leaving the job to its lease
SETTLE_FOR_S = 120.0


def _settle(write, *args, **kw):
    """Write a job's outcome, retrying while the database is away for a moment. The work is done:
    dying here (as a job process did) sent the job back to be run again from its start."""
    deadline = time.monotonic() + SETTLE_FOR_S
    delay = 0.5
    while True:
        try:
            return write(*args, **kw)
        except OperationalError as e:
            if time.monotonic() + delay > deadline:
                raise
            log.warning(json.dumps({"event": "settle_retry", "write": write.__name__,
                                    "error": str(e).strip().splitlines()[0]}))
            time.sleep(delay)
            delay = min(delay * 2, 5.0)


def execute(queue: Queue, claimed, worker_id: str, settings: Settings, shutdown: threading.Event) -> str:
    ctx = JobContext(claimed.id, claimed.kind, claimed.params or {}, claimed.project_id, claimed.attempts,
                     settings, queue.db, shutdown=shutdown)
    hb = Heartbeat(queue, ctx, worker_id, settings.heartbeat_seconds)
    hb.start()
    outcome, error, started = "failed", None, time.monotonic()
    try:
        handler = KINDS[claimed.kind].load()
        result = handler(ctx)
        hb.done.set()
        hb.join()
        # the last progress message, even one a heartbeat wrote already: else a job whose last report
        # happened to be written before it returned said "done" where its twin said its final loss
        _settle(queue.finish, claimed.id, worker_id, "succeeded", result=result or {}, message=ctx.final_message())
        outcome = "succeeded"
    except Stop:
        hb.done.set()
        hb.join()
        if ctx.lost.is_set():
            outcome = "lost"
        elif ctx.cancel.is_set():
            _settle(queue.finish, claimed.id, worker_id, "cancelled", message="cancelled")
            outcome = "cancelled"
        else:
            _settle(queue.release, claimed.id, worker_id)
            outcome = "released"
    except (JobFailed, ValueError) as e:
        # e4p raises ValueError for inputs it cannot use: retrying would fail the same way
        hb.done.set()
        hb.join()
        # a JobFailed is the handler's own reason, said in words; an exception's name says what failed
        error = str(e) if isinstance(e, JobFailed) else f"{type(e).__name__}: {e}"
        _settle(queue.finish, claimed.id, worker_id, "failed", error=error)  # its message: the error's first line
    except Exception as e:
        hb.done.set()
        hb.join()
        error = f"{type(e).__name__}: {e}"
        # the queue decides whether the attempt goes back (attempts left) or the job fails: say which it did
        settled = _settle(queue.retry, claimed.id, worker_id, f"{error}\n{traceback.format_exc(limit=8)}")
        outcome = "retried" if settled == "queued" else "failed"
    finally:
        hb.done.set()
    # how long it ran and, where it failed, why: what an operator reading the logs asks first
    log.info(json.dumps({"event": "job", "job_id": claimed.id, "kind": claimed.kind, "attempt": claimed.attempts,
                         "outcome": outcome, "seconds": round(time.monotonic() - started, 3), "worker": worker_id,
                         **({"error": failed_message(error)} if error else {})}))
    return outcome


def work(settings: Settings | None = None, *, worker_id: str | None = None, stop: threading.Event | None = None,
         max_jobs: int | None = None, kinds: list[str] | None = None) -> int:
    """Claim and run jobs of `kinds` (default: every registered kind) until `stop` is set (or
    `max_jobs` have run). Returns jobs run."""
    settings = settings or get_settings()
    load_plugins(settings.plugins)
    db = get_database(settings.db_url)
    queue = Queue(db, settings.lease_seconds)
    worker_id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:6]}"
    stop = stop or threading.Event()
    clean_scratch(settings.scratch_dir)
    kinds = sorted(kinds or KINDS)
    done = 0
    last_reap = 0.0
    try:
        while not stop.is_set() and (max_jobs is None or done < max_jobs):
            try:
                if time.monotonic() - last_reap > settings.heartbeat_seconds:
                    queue.seen(worker_id, kinds)  # while a job runs, its heartbeat says so
                    queue.reap()
                    last_reap = time.monotonic()
                claimed = queue.claim(worker_id, kinds)
            except Exception as e:  # database unavailable for a moment: wait and retry
                log.warning(json.dumps({"event": "claim_error", "error": str(e)}))
                stop.wait(settings.poll_seconds * 4)
                continue
            if claimed is None:
                stop.wait(settings.poll_seconds)
                continue
            execute(queue, claimed, worker_id, settings, stop)
            done += 1
    finally:
        try:
            queue.gone(worker_id)
        except Exception:  # database away: the row ages out of `alive` within a lease
            pass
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


def job_threads(setting: int, concurrency: int) -> int:
    """CPU threads for each of `concurrency` job processes.

    torch's OpenMP pool defaults to every core in every process, and its threads
    wait on one another at each parallel region: with more runnable threads than
    cores a thread that loses its core stalls the rest. On this project's 2-core
    machine two 2-thread trainings side by side took 3.8× as long as two 1-thread
    ones. So the job processes share the cores: E4P_JOB_THREADS, else an explicit
    OMP_NUM_THREADS, else CPUs // concurrency, at least 1. None is kept back for
    the API: one job alone on two cores ran the ATX pipeline in 71 s on one thread
    against 52 s on two (docs/benchmarks.md).
    """
    if setting:
        return setting
    if os.environ.get("OMP_NUM_THREADS", "").isdigit() and int(os.environ["OMP_NUM_THREADS"]) > 0:
        return int(os.environ["OMP_NUM_THREADS"])
    # the CPUs this process may run on: its affinity, and a container's CPU quota (docker --cpus, a
    # Kubernetes limit), which the affinity does not show: a 2-CPU pod on a 64-core host gave each
    # job 64 threads, throttled to 2 cores' time
    from joblib import cpu_count

    return max(1, cpu_count() // concurrency)


def stop_on_signals(stop: threading.Event) -> None:
    """Set `stop` on SIGTERM or SIGINT, from a thread of its own rather than the signal handler.

    `stop.set()` inside a handler deadlocks when the signal lands while the main thread holds
    the event's lock: inside `stop.wait()`, or inside the handler's own `set()` when a second
    signal follows the first (killpg, systemd and `docker stop` signal the worker and its job
    processes at once, and the worker then signals each job process itself). A job process hung
    so until it was killed, spending the attempt its release was to save. Here the interpreter's
    C-level handler writes the signal's number to a pipe, and a thread that reads it sets `stop`.
    Call from the main thread."""
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: None)  # instead of the default (exit at once); takes no lock

    def watch() -> None:
        wanted = {int(signal.SIGTERM), int(signal.SIGINT)}
        while not wanted & set(os.read(r, 64)):
            pass
        stop.set()

    threading.Thread(target=watch, daemon=True, name="signals").start()


# what torch's OpenMP and the BLAS libraries read for their thread pools
THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def visible_gpus() -> list[str]:
    """This host's GPUs as CUDA numbers them, without loading CUDA (the supervisor never imports
    torch): CUDA_VISIBLE_DEVICES where it is set; in a container given some GPUs (docker --gpus,
    a Kubernetes GPU limit: NVIDIA_VISIBLE_DEVICES), as many as it was given, numbered from 0;
    else one per GPU the NVIDIA driver lists."""
    if (given := os.environ.get("CUDA_VISIBLE_DEVICES")) is not None:
        return [d.strip() for d in given.split(",") if d.strip()]
    granted = os.environ.get("NVIDIA_VISIBLE_DEVICES", "all").strip()
    if granted in ("none", "void", ""):
        return []
    if granted != "all":
        return [str(i) for i in range(len([d for d in granted.split(",") if d.strip()]))]
    try:
        return [str(i) for i in range(len(os.listdir("/proc/driver/nvidia/gpus")))]
    except OSError:  # no NVIDIA driver: no GPU
        return []


def gpu_share(index: int, concurrency: int, gpus: list[str]) -> list[str] | None:
    """The GPUs job process `index` of `concurrency` is given. Each job took "cuda", device 0: on an
    8-GPU host `--concurrency 4` ran every job on the first GPU and left seven idle. Now each process
    gets its own share (whole GPUs, so that a torchrun job's ranks each have one), or, with fewer GPUs
    than processes, one in turn. None for a lone process, or where there is no GPU: it keeps what
    it was started with."""
    if concurrency <= 1 or not gpus:
        return None
    if len(gpus) >= concurrency:
        per = len(gpus) // concurrency
        return gpus[index * per:(index + 1) * per]
    return [gpus[index % len(gpus)]]


def _child(index: int, worker_id: str, threads: int, supervisor: int, gpus: list[str] | None = None,
           kinds: list[str] | None = None) -> None:
    # before anything imports torch (handlers load on first use): OpenMP sizes its pool once
    for var in THREAD_VARS:
        os.environ[var] = str(threads)
    if gpus is not None:  # and CUDA reads which devices it may see once, when it starts
        os.environ["CUDA_VISIBLE_DEVICES"] = ",".join(gpus)
    settings = get_settings()
    logging.basicConfig(level=settings.log_level, format="%(message)s")
    # below the API's priority: a training job must not make station polls wait for a core
    os.nice(settings.worker_nice)
    stop = threading.Event()
    stop_on_signals(stop)
    die_with_parent(supervisor)  # after the handler: a supervisor gone stops this one as a shutdown does
    work(worker_id=worker_id, stop=stop, kinds=kinds)


def describe_exit(code: int | None) -> str:
    """How a process ended, for a log line or a job's message."""
    if code is not None and code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        hint = " (often the kernel's out-of-memory killer)" if -code == signal.SIGKILL else ""
        return f"was killed by {name}{hint}"
    return f"exited with code {code}"


class _Slot:
    """One of the N job processes, restarted when it dies (crash, out-of-memory kill)."""

    # a process that dies this soon after starting is crash-looping: back off
    QUICK_S, MAX_BACKOFF_S = 10.0, 60.0

    def __init__(self, ctx, index: int, threads: int, gpus: list[str] | None = None, kinds: list[str] | None = None):
        self.ctx, self.index, self.threads, self.gpus, self.kinds = ctx, index, threads, gpus, kinds
        self.quick_deaths = 0
        self.restart_at: float | None = None
        self.start()

    def start(self) -> None:
        self.worker_id = f"{socket.gethostname()}:{os.getpid()}.{self.index}:{uuid.uuid4().hex[:6]}"
        self.proc = self.ctx.Process(target=_child, args=(self.index, self.worker_id, self.threads, os.getpid(),
                                                          self.gpus, self.kinds), name=f"e4p-worker-{self.index}")
        self.proc.start()
        self.started, self.restart_at = time.monotonic(), None

    def hand_back(self, queue: Queue) -> None:
        """Log how the process ended and put the job it held back in the queue now."""
        how = describe_exit(self.proc.exitcode)
        try:
            abandoned = queue.abandon(self.worker_id, f"its worker process {self.proc.pid} {how}")
            queue.gone(self.worker_id)
        except Exception as e:  # database away: the lease still runs out on its own
            abandoned = None
            log.warning(json.dumps({"event": "abandon_error", "error": str(e)}))
        log.warning(json.dumps({"event": "worker_exit", "pid": self.proc.pid, "exitcode": self.proc.exitcode,
                                "how": how, "jobs_abandoned": abandoned}))

    def died(self, queue: Queue) -> None:
        self.hand_back(queue)
        self.quick_deaths = self.quick_deaths + 1 if time.monotonic() - self.started < self.QUICK_S else 0
        self.restart_at = time.monotonic() + min(self.MAX_BACKOFF_S, 2.0 ** self.quick_deaths - 1)


def run_workers(concurrency: int = 1, kinds: list[str] | None = None) -> None:
    """Run `concurrency` worker processes, taking jobs of `kinds` (default: every kind), until
    SIGINT/SIGTERM, then stop them all.

    A process that dies meanwhile (a handler's crash, the out-of-memory killer)
    is replaced, and the job it held goes back to the queue at once instead of
    when its lease runs out."""
    if concurrency < 1:
        raise ValueError("concurrency must be at least 1")
    settings = get_settings()
    logging.basicConfig(level=settings.log_level, format="%(message)s")
    autogroup = lower_session_priority(settings.worker_nice)
    queue = Queue(get_database(settings.db_url), settings.lease_seconds)
    ctx = mp.get_context("spawn")  # fresh interpreters: no torch or DB state shared through fork
    stopping = threading.Event()
    stop_on_signals(stopping)
    threads = job_threads(settings.job_threads, concurrency)
    gpus = visible_gpus()
    shares = [gpu_share(i, concurrency, gpus) for i in range(concurrency)]
    slots = [_Slot(ctx, i, threads, shares[i], kinds) for i in range(concurrency)]
    log.info(json.dumps({"event": "workers_started", "concurrency": concurrency, "kinds": kinds or "all",
                         "pids": [s.proc.pid for s in slots], "threads_per_job": threads, "nice": settings.worker_nice,
                         "session_autogroup_nice": autogroup, **({"gpus_per_job": shares} if gpus else {})}))
    while not stopping.wait(0.5):
        for slot in slots:
            if slot.proc.is_alive():
                continue
            if slot.restart_at is None:
                slot.died(queue)
            elif time.monotonic() >= slot.restart_at:
                slot.start()
                log.info(json.dumps({"event": "worker_restarted", "index": slot.index, "pid": slot.proc.pid}))
    for slot in slots:
        if slot.proc.is_alive():
            os.kill(slot.proc.pid, signal.SIGTERM)
    for slot in slots:
        p = slot.proc
        p.join(timeout=30)
        if p.is_alive():
            p.kill()
            p.join()
        if p.exitcode and slot.restart_at is None:  # killed, or crashed on the way out, holding its claim
            slot.hand_back(queue)
