"""Training jobs side by side through the real worker (`--concurrency N`, N jobs at
once): each job process with torch's default thread pool (every core:
`E4P_JOB_THREADS` = the CPU count, how the worker ran before it set a budget)
against the worker's default budget (CPUs // N, at least 1; with N = 1 the two are
the same).

torch sizes its OpenMP pool to every core in every process, and the pool's threads
wait for one another at each parallel region, so two jobs on two cores stall each
other. Prints each setting's wall time
from queueing the jobs to all finished, alternating the settings.

    .venv/bin/python bench/job_threads.py [--steps 400] [--repeats 2] [--concurrency 2 3] [--quick]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from common import ADMIN, Service, ts

from e4p.client import Client
from e4p.data import write_parquet
from tests.helpers import gaussian_frames


def run_jobs(work: Path, job_threads: int, n: int, steps: int, data: Path) -> tuple[float, list[float]]:
    """Seconds from queueing `n` train jobs in an `n`-process worker to all succeeded, and each job's run time."""
    var = Path(tempfile.mkdtemp(prefix="var-", dir=work))
    svc = Service(var, E4P_JOB_THREADS=job_threads, E4P_POLL_SECONDS=0.1)
    svc.env.pop("OMP_NUM_THREADS", None)
    try:
        svc.start_server(workers=0)
        with Client(svc.url, ADMIN, state_dir=var / "state") as c:
            c.create_project("p", action_horizon=10, auto_diagnose=False)
            c.upload(data, "p", "pt", resumable=False)
            w = svc.start_worker(concurrency=n)
            t0 = time.perf_counter()
            jobs = [c.train("p", "native", steps=steps, batch_size=256, log_every=100) for _ in range(n)]
            done = [c.wait(j, timeout=1800) for j in jobs]
            wall = time.perf_counter() - t0
            assert all(j["status"] == "succeeded" for j in done), done
            threads = w.events("workers_started")[-1]["threads_per_job"]
            assert threads == (job_threads or max(1, len(os.sched_getaffinity(0)) // n)), threads
            runs = [ts(j["finished_at"]) - ts(j["started_at"]) for j in done]
        return wall, runs
    finally:
        svc.close()
        shutil.rmtree(var, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--concurrency", type=int, nargs="+", default=[2])
    ap.add_argument("--quick", action="store_true", help="100 steps, two jobs, once each")
    args = ap.parse_args()
    steps, repeats, ns = (100, 1, [2]) if args.quick else (args.steps, args.repeats, args.concurrency)
    cpus = len(os.sched_getaffinity(0))
    work = Path(tempfile.mkdtemp(prefix="e4p-bench-threads-", dir=Path.cwd()))
    try:
        data = write_parquet(gaussian_frames(100, 60, 14, 1.0, seed=1), work / "pt.parquet")
        summary = []
        for n in ns:
            settings = {f"every core ({cpus} threads per job)": cpus, f"budget ({max(1, cpus // n)} per job)": 0}
            walls: dict[str, list[float]] = {k: [] for k in settings}
            ran: dict[str, list[float]] = {k: [] for k in settings}
            for _ in range(repeats):
                for name, value in settings.items():
                    wall, runs = run_jobs(work, value, n, steps, data)
                    walls[name].append(wall)
                    ran[name] += runs
                    print(f"{n} job(s), {name:>28}: all done in {wall:6.1f} s (each ran "
                          f"{', '.join(f'{r:.1f}' for r in runs)} s)", flush=True)
            old, new = (float(np.median(v)) for v in walls.values())
            old_run, new_run = (float(np.median(v)) for v in ran.values())
            summary.append(f"{n} job(s) at once, {steps} steps each, median of {repeats}: all done in {old:.1f} s "
                           f"with every core, {new:.1f} s with the budget ({old / new:.2f}x as fast); a job's own "
                           f"run {old_run:.1f} s vs {new_run:.1f} s ({old_run / new_run:.2f}x)")
        print(f"\n{cpus} CPUs")
        print("\n".join(summary))
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
