"""Peak memory of a job's data path: reading chunks, diagnose_pm, and train_policy's set-up.

A source's chunks written out are H times its frames (every frame starts a chunk of H
actions), so what a job holds of them is what limits the dataset a worker machine can
take. Each phase runs in a fresh process on the same Parquet files (d = 10 action and
context values, 600-frame episodes, H = 50) and prints its peak RSS against the bytes
of the chunks written out (which a job reads from the frames, a batch at a time). `--code DIR` runs the phases on another checkout's e4p (a
`git worktree` of an earlier commit) for a before/after comparison.

    .venv/bin/python bench/job_memory.py [--pm-episodes 600] [--pt-episodes 200] [--code DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from common import ROOT

from e4p.data import write_parquet
from tests.helpers import gaussian_frames

PHASE = r"""
import json, resource, sys, time
sys.path.insert(0, sys.argv[1])
from e4p.data import Keys, read_chunks
phase, pt_path, pm_path, horizon = sys.argv[2], sys.argv[3], sys.argv[4], int(sys.argv[5])
t0 = time.perf_counter()
keys = Keys("action", ("observation.state",))
pt, pm = read_chunks([pt_path], keys, horizon), read_chunks([pm_path], keys, horizon)
if phase == "diagnose_pm":
    from e4p.separability import diagnose_pm
    diagnose_pm(pt, pm, steps=100, n_bootstrap=10, n_flow_times=6, max_eval_chunks=2000)
elif phase == "train":
    from e4p.admission import AdmissionWindows
    from e4p.train import TrainConfig, train_policy
    train_policy({"pt": pt, "pm": pm}, AdmissionWindows.native(["pt", "pm"]), config=TrainConfig(steps=20))
# the chunks' size written out, N·H·d float32 (read off the shape: an e4p whose chunks are views
# of their frames would write them out to give .actions)
size = lambda c: 4 * c.shape[0] * c.shape[1] * c.shape[2] if hasattr(c, "frames") else c.actions.nbytes
print(json.dumps({"chunk_bytes": size(pt) + size(pm), "seconds": time.perf_counter() - t0,
                  "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pm-episodes", type=int, default=600)
    ap.add_argument("--pt-episodes", type=int, default=200)
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--code", type=Path, default=ROOT, help="the checkout whose e4p runs the phases")
    ap.add_argument("--quick", action="store_true", help="60 pm and 20 pt episodes")
    a = ap.parse_args()
    if a.quick:
        a.pm_episodes, a.pt_episodes = 60, 20
    with tempfile.TemporaryDirectory() as tmp:
        pt = write_parquet(gaussian_frames(a.pt_episodes, 600, 10, 1.0, seed=1, k=10), Path(tmp) / "pt.parquet")
        pm = write_parquet(gaussian_frames(a.pm_episodes, 600, 10, 1.5, seed=2, k=10), Path(tmp) / "pm.parquet")
        print(f"e4p from {a.code}; pt {a.pt_episodes} and pm {a.pm_episodes} episodes of 600 frames, "
              f"d = 10, H = {a.horizon}")
        print(f"{'phase':<12} {'chunks':>10} {'peak RSS':>10} {'RSS / chunks':>13} {'seconds':>8}")
        for phase in ("read", "diagnose_pm", "train"):
            out = subprocess.run([sys.executable, "-c", PHASE, str(a.code.resolve()), phase, str(pt), str(pm),
                                  str(a.horizon)], capture_output=True, text=True, check=True, cwd=tmp)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{phase:<12} {r['chunk_bytes'] / 1e9:>8.2f} GB {r['peak_rss'] / 1e9:>7.2f} GB "
                  f"{r['peak_rss'] / r['chunk_bytes']:>13.2f} {r['seconds']:>8.1f}")


if __name__ == "__main__":
    main()
