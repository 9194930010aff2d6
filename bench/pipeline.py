"""From the first upload to both boundaries over HTTP, for a project of the paper's
ATX size: 300 pt, 100 pm and 100 tm episodes of 300 frames, d = 14, H = 50.

Drives a real server and one worker (`e4p serve --workers 1`) the way a station
does: create the project with auto_diagnose on, upload three Parquet files,
poll GET /boundaries until t_pm and t_tm are there. Prints the wall time of
each stage, read from the job timestamps.

    .venv/bin/python bench/pipeline.py [--quick]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from common import Service, ts
from e4p.data import Frames, write_parquet

D, K, H = 14, 14, 50


def frames(n_episodes: int, length: int, seed: int, *, offset=0.0, jitter=0.0, task=0) -> Frames:
    """Smooth reaching motions toward a per-episode goal in the context; pm adds a
    per-episode calibration offset and jitter, tm follows another task's mapping."""
    rng = np.random.default_rng(seed)
    w = np.random.default_rng(100 + task).normal(size=(K, D)) / np.sqrt(K)
    goal = rng.normal(size=(n_episodes, K))
    phase = np.linspace(0, 1, length)[None, :, None]
    target = (goal @ w)[:, None, :]
    act = target * (1 - np.exp(-5 * phase)) + 0.01 * rng.normal(size=(n_episodes, length, D))
    act += offset * rng.normal(size=(n_episodes, 1, D)) + jitter * rng.normal(size=(n_episodes, length, D))
    ctx = np.concatenate([np.repeat(goal[:, None, :], length, 1)[..., : K - 1], np.repeat(phase, n_episodes, 0)], -1)
    n = n_episodes * length
    return Frames(act.reshape(n, D).astype(np.float32), ctx.reshape(n, K).astype(np.float32),
                  np.repeat(np.arange(n_episodes), length), np.tile(np.arange(length), n_episodes))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="a tenth of the episodes")
    args = ap.parse_args()
    scale = 10 if args.quick else 1
    work = Path(tempfile.mkdtemp(prefix="e4p-bench-pipeline-"))
    files = {"pt": frames(300 // scale, 300, 1), "pm": frames(100 // scale, 300, 2, offset=0.3, jitter=0.2),
             "tm": frames(100 // scale, 300, 3, task=1)}
    paths = {s: write_parquet(f, work / f"{s}.parquet") for s, f in files.items()}
    svc = Service(work / "var")
    try:
        svc.start_server(workers=1)
        with svc.client() as c:
            c.post("/projects", json={"name": "atx", "action_horizon": H})
            t0 = time.time()
            up = {}
            for s, p in paths.items():
                t = time.time()
                r = c.post("/projects/atx/datasets", params={"source": s, "name": s}, content=p.read_bytes())
                assert r.status_code == 201, r.text
                up[s] = (time.time() - t, p.stat().st_size, r.json()["n_episodes"], r.json()["n_frames"])
            while True:
                b = c.get("/projects/atx/boundaries").json()
                if b["t_pm"] and b["t_tm"] and not b["t_tm"]["stale"]:
                    break
                time.sleep(1)
            total = time.time() - t0
            jobs = {j["id"]: j for j in c.get("/jobs", params={"project": "atx"}).json()}
            pm_job, tm_job = jobs[b["t_pm"]["job_id"]], jobs[b["t_tm"]["job_id"]]
            probe = c.get(f"/runs/{b['t_tm']['run_id']}").json()
        print(f"ATX-sized project{' (quick: a tenth)' if args.quick else ''}: H={H}, d={D}, 300 frames per episode")
        for s, (dt, size, eps, n) in up.items():
            print(f"  upload {s}: {eps} episodes, {n} frames, {size / 2**20:.0f} MiB in {dt:.1f} s")
        for name, j in (("diagnose_pm", pm_job), ("diagnose_tm", tm_job)):
            print(f"  {name} (job {j['id']}): waited {ts(j['started_at']) - ts(j['created_at']):.1f} s, "
                  f"ran {ts(j['finished_at']) - ts(j['started_at']):.1f} s")
        print(f"    of which the pt-only probe policy: {probe['step']} steps "
              f"({ts(probe['finished_at']) - ts(probe['created_at']):.1f} s)")
        print(f"  t_pm = {b['t_pm']['value']:.3f} [{b['t_pm']['ci_low']:.3f}, {b['t_pm']['ci_high']:.3f}], "
              f"t_tm = {b['t_tm']['value']:.3f} [{b['t_tm']['ci_low']:.3f}, {b['t_tm']['ci_high']:.3f}]")
        for kind in ("t_pm", "t_tm"):  # what the diagnostics could not vouch for
            for w in b[kind]["warnings"]:
                print(f"  warning: {kind}: {w}")
        print(f"first upload to both boundaries over HTTP: {total:.1f} s "
              f"({len([j for j in jobs.values() if j['kind'].startswith('diagnose')])} diagnosis jobs ran, "
              "coalesced by auto_diagnose)")
    finally:
        svc.close()


if __name__ == "__main__":
    main()
