"""`e4p upload` from this working tree against another commit's, in turns: resumably (its
default), or in one POST with `--one-shot`.

Two runs of `bench/upload.py` minutes apart differ by as much as this VM's speed wanders
(docs/benchmarks.md). This starts each tree's server on a data folder of its own, then has
each tree's client (`e4p.client`, in a process of its own, as a station runs it) upload the
same Parquet file to its own server in turns (A B, then B A, ...), deleting the dataset after
each so that every upload is stored anew. The medians over the rounds and the per-round
ratios are what to quote.

    .venv/bin/python bench/upload_ab.py REF [--rounds 5] [--size-mib 1024] [--one-shot]

`--one-shot` has each client upload as `e4p upload --no-resumable` does.

REF is any commit (`HEAD`: the working tree's changes against its last commit); it is
checked out in a temporary worktree, removed at the end.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from common import ADMIN, Service, in_turns, machine_line, servers_of, trees_against
from upload import write_frames

# run by each tree's Python: the upload as a station makes it, timed from the call to the dataset
STATION = """
import json, sys, time
from e4p.client import Client
url, key, path, state, resumable = sys.argv[1:]
with Client(url, key, state_dir=state) as c:
    t0 = time.perf_counter()
    ds = c.upload(path, "bench", "pt", progress=False, resumable=resumable == "resumable")
    took = time.perf_counter() - t0
    c.delete_dataset(ds["id"])  # so the next round's upload is new bytes to the server, not a dedup
print(json.dumps({"s": took, "sha256": ds["sha256"]}))
"""


def upload(tree: Path, svc: Service, data: Path, state: Path, resumable: bool) -> dict:
    out = subprocess.run([sys.executable, "-c", STATION, svc.url, ADMIN, str(data), str(state),
                          "resumable" if resumable else "one-shot"], cwd=tree,
                         env={**svc.env, "PYTHONPATH": str(tree)}, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"the upload from {tree} failed:\n{out.stderr}")
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ref", help="the commit to compare the working tree with")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--size-mib", type=int, default=1024)
    ap.add_argument("--one-shot", action="store_true", help="upload in one POST, not resumably")
    args = ap.parse_args()
    print(machine_line())
    with trees_against(args.ref, "e4p-bench-upload-ab-") as (trees, work):
        label = next(iter(trees))
        data = work / "frames.parquet"
        write_frames(data, args.size_mib * 2**20)
        with servers_of(trees, work, E4P_MAX_UPLOAD_BYTES=4 * data.stat().st_size) as services:
            for svc in services.values():
                with svc.client() as c:
                    assert c.post("/projects", json={"name": "bench", "action_horizon": 50}).status_code == 201
            how = "in one POST (e4p upload --no-resumable)" if args.one_shot else "resumably (tus, as e4p upload does)"
            print(f"each tree's client uploads {data.stat().st_size / 2**30:.2f} GiB to its own server, {how}, in turns:")
            took: dict[str, list[float]] = {name: [] for name in services}
            digests = set()
            for r in range(args.rounds):
                for name in in_turns(list(services), r):
                    got = upload(trees[name], services[name], data, work / f"state-{name}", not args.one_shot)
                    took[name].append(got["s"])
                    digests.add(got["sha256"])
                    print(f"  round {r + 1} {name:<13} {got['s']:6.2f} s")
    assert len(digests) == 1, digests  # both stored the file as it is
    for name, s in took.items():
        print(f"{name:<13} median {np.median(s):.2f} s [{min(s):.2f}-{max(s):.2f}]")
    ratio = np.array(took["working tree"]) / np.array(took[label])
    print(f"working tree / {label}, round by round: time {np.median(ratio):.2f} "
          f"[{ratio.min():.2f}-{ratio.max():.2f}] (median [range])")


if __name__ == "__main__":
    main()
