"""Job polling under load: 64 concurrent pollers on GET /api/v1/jobs/{id} for 20 s
while a worker keeps a core busy, against GET /healthz under the same load.

Two client models are measured, since they answer different questions:
closed-loop pollers (each sends its next request as soon as the last returns:
the server's capacity, where latency ≈ pollers / throughput) and paced pollers
(each polls every 100 ms, or every 1 s as a station's poll loop does: the latency a
station sees). On 2 cores the client, the server and the busy worker share the machine.
The closed loop is also run against a bare uvicorn app that answers at once
(`discard_app.py`): what any app on this uvicorn gets on this machine that day.

    .venv/bin/python bench/poll.py [--seconds 20] [--pollers 64] [--quick]
"""

from __future__ import annotations

import argparse
import asyncio
import shutil
import time

import aiohttp
import numpy as np

from common import ADMIN, Proc, Service, cpu_seconds_tree, discard_server, machine_line


async def poll(url: str, n: int, seconds: float, pace: float | None) -> tuple[np.ndarray, int]:
    lat: list[float] = []
    errors = 0
    deadline = time.perf_counter() + seconds
    conn = aiohttp.TCPConnector(limit=n)
    async with aiohttp.ClientSession(connector=conn, headers={"Authorization": f"Bearer {ADMIN}"}) as s:
        async def one(i: int):
            nonlocal errors
            await asyncio.sleep((pace or 0) * i / n)  # spread paced pollers over the period
            while time.perf_counter() < deadline:
                t0 = time.perf_counter()
                async with s.get(url) as r:
                    await r.read()
                    if r.status != 200:
                        errors += 1
                dt = time.perf_counter() - t0
                lat.append(dt)
                if pace:
                    await asyncio.sleep(max(0.0, pace - dt))

        await asyncio.gather(*(one(i) for i in range(n)))
    return np.asarray(lat), errors


def queued_job(svc: Service, seconds: float) -> int:
    """A project and a `burn` job of `seconds` on `svc`, queued: what the pollers poll."""
    with svc.client() as c:
        c.post("/projects", json={"name": "bench", "action_horizon": 5}).raise_for_status()
        r = c.post("/projects/bench/jobs", json={"kind": "burn", "params": {"seconds": seconds}})
        r.raise_for_status()
        return r.json()["id"]


def run_busy_job(svc: Service, seconds: float) -> tuple[int, Proc]:
    """`queued_job`, run by a worker started for it: the CPU-heavy job the pollers poll beside."""
    job_id = queued_job(svc, seconds)
    worker = svc.start_worker()
    with svc.client() as c:
        while c.get(f"/jobs/{job_id}").json()["status"] != "running":
            time.sleep(0.1)
    return job_id, worker


def report(name: str, lat: np.ndarray, seconds: float, errors: int, worker_cores: float) -> dict:
    p50, p99 = np.percentile(lat, [50, 99]) * 1000
    rps = len(lat) / seconds
    print(f"  {name:<28} {rps:6.0f} req/s   p50 {p50:6.1f} ms   p99 {p99:6.1f} ms   errors {errors}   "
          f"worker {worker_cores:4.2f} cores")
    return {"rps": rps, "p50": p50, "p99": p99}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--pollers", type=int, default=64)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    seconds = 5 if args.quick else args.seconds
    print(machine_line())  # before the busy job starts
    import tempfile
    from pathlib import Path

    work = Path(tempfile.mkdtemp(prefix="e4p-bench-poll-"))
    svc = Service(work / "var", E4P_PLUGINS="bench.plugins.burn")
    try:
        svc.start_server(workers=0)
        job_id, worker = run_busy_job(svc, 8 * seconds + 60)
        print(f"{args.pollers} pollers, {seconds:.0f} s each, worker busy with a CPU-heavy job (2-core machine):")
        res = {}
        modes = ((None, "closed-loop"), (0.1, "paced 100 ms"), (1.0, "paced 1 s"))
        routes = ((svc.url + f"/api/v1/jobs/{job_id}", "GET /jobs/{id}"), (svc.url + "/healthz", "GET /healthz"))
        with discard_server(work) as bare_url:
            for pace, label in modes:
                # the bare app only in the closed loop: the floor of any app on this uvicorn and machine
                for url, name in routes + (((bare_url, "bare uvicorn app"),) if pace is None else ()):
                    cpu0, t0 = cpu_seconds_tree(worker.p.pid), time.perf_counter()
                    lat, err = asyncio.run(poll(url, args.pollers, seconds, pace))
                    worker_cores = (cpu_seconds_tree(worker.p.pid) - cpu0) / (time.perf_counter() - t0)
                    res[(label, name)] = report(f"{label}: {name}", lat, seconds, err, worker_cores)
        for _, label in modes:
            j, h = res[(label, "GET /jobs/{id}")], res[(label, "GET /healthz")]
            print(f"  {label}: jobs/healthz throughput ratio {j['rps'] / h['rps']:.2f}, "
                  f"p99 ratio {j['p99'] / h['p99']:.2f}")
        j, b = res[("closed-loop", "GET /jobs/{id}")], res[("closed-loop", "bare uvicorn app")]
        print(f"  closed-loop: jobs/bare throughput ratio {j['rps'] / b['rps']:.2f}, p99 ratio {j['p99'] / b['p99']:.2f}")
        print("goal: p99 < 50 ms for GET /jobs/{id}. 'worker' is the CPU the busy job got meanwhile: it runs\n"
              "at E4P_WORKER_NICE (10) in its own session's autogroup, so polling comes first. The bare uvicorn\n"
              "app (bench/discard_app.py, a fixed answer) is what the same pollers get from uvicorn alone here")
    finally:
        svc.close()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
