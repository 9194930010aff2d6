"""Training throughput of the built-in policy with ε4P admission against native
co-training: admission only changes where t is drawn, so it must cost nothing
measurable (goal: steps/s ratio ≥ 0.98).

Runs alternate (native, e4p, native, e4p, …) so that drift in machine load hits
both alike; prints the median of each. Whole-run rates on a shared 2-core VM
wander by ±20 %, so it also times the one thing admission changes, the flow-time
sampler, directly, as a fraction of a training step.

    .venv/bin/python bench/train.py [--steps 300] [--repeats 5] [--quick]
"""

from __future__ import annotations

import argparse
import time
import timeit

import numpy as np

import common  # noqa: F401
import torch

from e4p.admission import AdmissionWindows, TimeSampler
from e4p.data import Chunks
from e4p.train import TrainConfig, train_policy

H, D = 50, 14


def source(n: int, seed: int) -> Chunks:
    rng = np.random.default_rng(seed)
    return Chunks.from_arrays(rng.standard_normal((n, H, D), dtype=np.float32),
                              rng.standard_normal((n, 8), dtype=np.float32), np.arange(n) // 100)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    steps, repeats = (100, 2) if args.quick else (args.steps, args.repeats)
    srcs = {"pt": source(6000, 0), "pm": source(2000, 1), "tm": source(2000, 2)}
    windows = {"native": AdmissionWindows.native(), "e4p": AdmissionWindows.e4p(t_pm=0.7, t_tm=0.43)}
    rates: dict[str, list[float]] = {k: [] for k in windows}
    cfg = TrainConfig(steps=steps, batch_size=256, log_every=steps, val_every=10**9, checkpoint_every=10**9)
    train_policy(srcs, windows["native"], config=TrainConfig(steps=20, log_every=20))  # warm-up
    for _ in range(repeats):
        for name, w in windows.items():
            t0 = time.perf_counter()
            train_policy(srcs, w, config=cfg)
            rates[name].append(steps / (time.perf_counter() - t0))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    for k, v in rates.items():
        print(f"{k:>7}: {med[k]:6.1f} steps/s (runs: {', '.join(f'{x:.1f}' for x in v)}), batch 256, H={H}, d={D}")
    print(f"e4p / native steps/s = {med['e4p'] / med['native']:.3f} (goal ≥ 0.98)")
    src = torch.multinomial(torch.tensor([0.6, 0.2, 0.2]), 256, replacement=True)
    gen = torch.Generator().manual_seed(0)
    step_us = 1e6 / float(np.median(rates["native"] + rates["e4p"]))
    for name, w in windows.items():
        sampler = TimeSampler(w, ["pt", "pm", "tm"])
        n = 20000
        us = timeit.timeit(lambda: sampler.sample(src, gen), number=n) / n * 1e6
        print(f"  time sampler, {name:>6} windows: {us:.1f} µs per batch of 256 = {us / step_us:.4%} of a step")


if __name__ == "__main__":
    main()
