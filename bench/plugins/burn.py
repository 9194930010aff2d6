"""A benchmark-only job kind, `burn`: keeps one core busy with matrix products for
params.seconds, as a training step loop would, checking for cancel between them."""

from __future__ import annotations

import time

import numpy as np

from worker.registry import JobKind, register


def _validate(session, project, params):
    return {"seconds": float(params.get("seconds", 30))}


def run(ctx) -> dict:
    a = np.random.default_rng(0).standard_normal((512, 512))
    t0, n = time.monotonic(), 0
    while time.monotonic() - t0 < ctx.params["seconds"]:
        ctx.check()
        a = np.tanh(a @ a.T / 512)
        n += 1
        ctx.progress((time.monotonic() - t0) / ctx.params["seconds"], f"{n} products")
    return {"products": n}


register(JobKind("burn", "bench.plugins.burn:run", _validate))
