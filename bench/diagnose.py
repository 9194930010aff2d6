"""Cost of the two offline diagnostics, and what they replace.

Prints wall time of `diagnose_pm` (24 flow times, 200 bootstrap resamples) and
of the reliance probe (256 chunks, 5 partner maps, 24 flow times) on chunks of
H=50, d=14 for 1k, 10k and 100k chunks per source, and the cost of both as a
ratio to the boundary sweep they replace: one training run per candidate
boundary at the paper's 5 candidates, for each of the two boundaries.

With --fit-accuracy it instead measures, on the exact Gaussian cases, how far
t_pm read off the raw AUC curve and off its monotone fit land from the closed
form (the choice of `diagnose_pm`'s default).

    .venv/bin/python bench/diagnose.py [--sizes 1000 10000 100000] [--train-steps 10000] [--quick]
    .venv/bin/python bench/diagnose.py --fit-accuracy [--seeds 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy import stats

import common  # noqa: F401  (puts the repository on sys.path)
from e4p.admission import AdmissionWindows
from e4p.data import Chunks
from e4p.policy import FlowPolicy, PolicyConfig
from e4p.reliance import diagnose_tm
from e4p.separability import diagnose_pm
from e4p.train import TrainConfig, train_policy

H, D = 50, 14


def chunks(n: int, scale: float, seed: int, per_episode: int = 100) -> Chunks:
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, H, D), dtype=np.float32) * scale
    c = rng.standard_normal((n, 8), dtype=np.float32)
    return Chunks.from_arrays(a, c, np.arange(n) // per_episode)


def cost(sizes: list[int], train_steps: int) -> None:
    torch.manual_seed(0)
    policy = FlowPolicy(PolicyConfig(horizon=H, action_dim=D, context_dim=8)).eval()
    print(f"chunks H={H}, d={D}; {torch.get_num_threads()} torch threads")
    print(f"{'chunks/source':>13} {'t_pm s':>8} {'probe s':>8}")
    rows = []
    for n in sizes:
        pt, pm = chunks(n, 1.0, 1), chunks(n, 1.3, 2)
        t0 = time.perf_counter()
        diagnose_pm(pt, pm, n_flow_times=24, n_bootstrap=200)
        t_pm = time.perf_counter() - t0
        t0 = time.perf_counter()
        diagnose_tm(policy.velocity, pt, n_chunks=256, n_partner_maps=5, n_flow_times=24)
        t_probe = time.perf_counter() - t0
        rows.append((n, t_pm, t_probe))
        print(f"{n:>13} {t_pm:>8.1f} {t_probe:>8.1f}")
    # the sweep: a training run of the built-in policy per candidate boundary
    pt = chunks(min(sizes[-1], 20000), 1.0, 3)
    probe_steps = 200
    t0 = time.perf_counter()
    train_policy({"pt": pt}, AdmissionWindows.native(["pt"]), config=TrainConfig(steps=probe_steps, log_every=100))
    per_step = (time.perf_counter() - t0) / probe_steps
    run = per_step * train_steps
    sweep = 2 * 5 * run
    print(f"one training run of the built-in policy: {train_steps} steps x {per_step * 1000:.1f} ms = {run:.0f} s; "
          f"a 5-candidate sweep of both boundaries = 10 runs = {sweep:.0f} s")
    for n, t_pm, t_probe in rows:
        print(f"  {n:>7} chunks: diagnostics {t_pm + t_probe:.1f} s = {(t_pm + t_probe) / sweep:.4f} of the sweep "
              f"({sweep / (t_pm + t_probe):.0f}x cheaper)")
    print("goals: t_pm at 100k chunks < 120 s; probe at 256 chunks < 30 s. (For a VLA the sweep's runs take "
          "GPU-hours each, so the real ratio is far smaller still.)")


def fit_accuracy(seeds: int) -> None:
    grid = np.linspace(0, 1, 200001)
    cases = [(1.0, 1.5, 4, 2), (0.5, 1.0, 2, 2), (2.0, 2.6, 8, 2), (1.0, 1.2, 8, 2)]
    err = {"raw": [], "monotone": []}
    print(f"{'case (s1, s2, H, d)':>20} {'exact':>7} {'raw':>14} {'monotone':>14}")
    for s1, s2, h, d in cases:
        v1 = grid**2 + (1 - grid) ** 2
        v2 = grid**2 + (1 - grid) ** 2 * (s2 / s1) ** 2
        exact = grid[np.argmax(np.abs(stats.f.sf(v1 / v2, h * d, h * d) - 0.5) <= 0.05)]
        raw, mono = [], []
        for seed in range(seeds):
            rng = np.random.default_rng(100 + seed)
            pt = Chunks.from_arrays(rng.normal(0, s1, (4000, h, d)), episode=np.repeat(np.arange(200), 20))
            pm = Chunks.from_arrays(rng.normal(0, s2, (4000, h, d)), episode=np.repeat(np.arange(200), 20))
            r = diagnose_pm(pt, pm, seed=seed, n_bootstrap=20)
            raw.append(abs(r.t_pm_raw - exact))
            mono.append(abs(r.t_pm_monotone - exact))
        err["raw"] += raw
        err["monotone"] += mono
        print(f"{str((s1, s2, h, d)):>20} {exact:>7.3f} {np.mean(raw):>8.4f}±{np.std(raw):.3f} "
              f"{np.mean(mono):>8.4f}±{np.std(mono):.3f}")
    print(f"mean |t_pm - exact| over {len(err['raw'])} runs: raw {np.mean(err['raw']):.4f}, "
          f"monotone {np.mean(err['monotone']):.4f}; max: raw {np.max(err['raw']):.4f}, "
          f"monotone {np.max(err['monotone']):.4f}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 100000])
    ap.add_argument("--train-steps", type=int, default=10000)
    ap.add_argument("--fit-accuracy", action="store_true")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    if args.fit_accuracy:
        fit_accuracy(2 if args.quick else args.seeds)
    else:
        cost([1000] if args.quick else args.sizes, args.train_steps)


if __name__ == "__main__":
    main()
