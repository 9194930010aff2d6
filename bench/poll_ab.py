"""The job poll of this working tree against another commit's, in turns on one machine.

Two runs of `bench/poll.py` minutes apart differ by as much as this VM's speed wanders
(docs/benchmarks.md), more than most changes to the poll. This runs both servers at once,
each on a data folder of its own, and polls them in turns (A B, then B A, ...), closed
loop, beside one CPU-heavy job run by a worker of this tree, as `bench/poll.py` does.
Each round gives the two a like share of the VM's moods; the medians over the rounds
and the per-round ratios are what to quote.

    .venv/bin/python bench/poll_ab.py REF [--rounds 6] [--seconds 10] [--pollers 64]

REF is any commit (`HEAD`: the working tree's changes against its last commit); it is
checked out in a temporary worktree, removed at the end.
"""

from __future__ import annotations

import argparse
import asyncio

import numpy as np

from common import in_turns, machine_line, servers_of, trees_against
from poll import poll, queued_job, run_busy_job


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ref", help="the commit to compare the working tree with")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--pollers", type=int, default=64)
    args = ap.parse_args()
    print(machine_line())
    with trees_against(args.ref, "e4p-bench-poll-ab-") as (trees, work):
        label = next(iter(trees))
        with servers_of(trees, work, E4P_PLUGINS="bench.plugins.burn") as services:
            # one busy job beside both, run by this tree's worker; the other's job stays queued
            jobs = {label: queued_job(services[label], 1),
                    "working tree": run_busy_job(services["working tree"], 2 * args.rounds * (args.seconds + 2) + 60)[0]}
            print(f"{args.pollers} closed-loop pollers, {args.seconds:.0f} s a turn, beside a CPU-heavy job:")
            results: dict[str, list[tuple[float, float]]] = {name: [] for name in services}
            for r in range(args.rounds):
                for name in in_turns(list(services), r):
                    url = f"{services[name].url}/api/v1/jobs/{jobs[name]}"
                    lat, errors = asyncio.run(poll(url, args.pollers, args.seconds, None))
                    rps, p99 = len(lat) / args.seconds, float(np.percentile(lat, 99) * 1000)
                    results[name].append((rps, p99))
                    print(f"  round {r + 1} {name:<13} {rps:6.0f} req/s   p99 {p99:6.1f} ms   errors {errors}")
    runs = {name: np.array(v).T for name, v in results.items()}  # name: (req/s, p99) by round
    for name, (rps, p99) in runs.items():
        print(f"{name:<13} median {np.median(rps):6.0f} req/s [{rps.min():.0f}-{rps.max():.0f}]   "
              f"p99 median {np.median(p99):6.1f} ms [{p99.min():.1f}-{p99.max():.1f}]")
    rps_ratio, p99_ratio = runs["working tree"] / runs[label]
    print(f"working tree / {label}, round by round: throughput {np.median(rps_ratio):.2f} "
          f"[{rps_ratio.min():.2f}-{rps_ratio.max():.2f}], p99 {np.median(p99_ratio):.2f} "
          f"[{p99_ratio.min():.2f}-{p99_ratio.max():.2f}] (medians [ranges])")


if __name__ == "__main__":
    main()
