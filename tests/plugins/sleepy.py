"""Test plugin job kinds: `sleep` runs for params.seconds (then params.quiet
without reporting), honouring cancel, and
records each attempt so the tests can count executions; `threads` reports the
thread budget of the job process it runs in; `not_finite` returns NaN and infinities; `flaky` raises."""

from __future__ import annotations

import time

from worker.registry import JobKind, ParamError, register


def _validate(session, project, params):
    s = params.get("seconds", 1)
    if not isinstance(s, (int, float)) or not 0 <= s <= 600:
        raise ParamError("sleep needs params.seconds between 0 and 600")
    q = params.get("quiet", 0)
    if not isinstance(q, (int, float)) or not 0 <= q <= 60:
        raise ParamError("sleep's params.quiet is between 0 and 60")
    return {"seconds": float(s), "quiet": float(q)}


def run(ctx) -> dict:
    t0 = time.monotonic()
    while (elapsed := time.monotonic() - t0) < ctx.params["seconds"]:
        ctx.check()
        ctx.progress(elapsed / ctx.params["seconds"], f"slept {elapsed:.1f}/{ctx.params['seconds']:.1f}s")
        time.sleep(0.05)
    if quiet := ctx.params.get("quiet"):  # a last report, then work that reports nothing (a final save)
        ctx.progress(1.0, f"slept {ctx.params['seconds']:.1f}s")
        t0 = time.monotonic()
        while time.monotonic() - t0 < quiet:
            ctx.check()
            time.sleep(0.05)
    return {"slept": ctx.params["seconds"], "attempt": ctx.attempt}


register(JobKind("sleep", "tests.plugins.sleepy:run", _validate))


def threads(ctx) -> dict:
    """What a job process's numerical libraries see of their thread budget."""
    import os

    import torch

    return {"torch": torch.get_num_threads(), "omp": os.environ.get("OMP_NUM_THREADS"),
            "gpus": os.environ.get("CUDA_VISIBLE_DEVICES")}


register(JobKind("threads", "tests.plugins.sleepy:threads", lambda session, project, params: {}))


def scratch(ctx) -> dict:
    """Hold a file in the job's scratch folder for params.seconds, as a reader holds an unpacked
    archive; whether it was still there at the end."""
    ctx.scratch.mkdir(parents=True, exist_ok=True)
    held = ctx.scratch / "unpacked"
    held.write_text("an archive's contents, while they are read")
    run(ctx)
    return {"kept": held.exists(), "folder": str(ctx.scratch)}


register(JobKind("scratch", "tests.plugins.sleepy:scratch", _validate))


def not_finite(ctx) -> dict:
    """A result as a diverged training leaves one: numbers JSON has no word for."""
    return {"loss": float("nan"), "curve": [0.5, float("inf"), -float("inf")], "steps": 3}


register(JobKind("not_finite", "tests.plugins.sleepy:not_finite", lambda session, project, params: {}))


def flaky(ctx) -> dict:
    """Raise on every attempt: an unexpected error, which the queue retries up to max_attempts."""
    raise RuntimeError(f"flaky on attempt {ctx.attempt}")


register(JobKind("flaky", "tests.plugins.sleepy:flaky", lambda session, project, params: {}))
