"""`evaluate`: offline action error of a run's sampled chunks on held-out pt datasets."""

from __future__ import annotations

from app.models import Run, iso, utcnow
from app.storage import BlobStore
from e4p.policy import FlowPolicy
from e4p.train import action_error

from ..runner import JobFailed
from .common import load_chunks, load_project


def run(ctx) -> dict:
    p = ctx.params
    project = load_project(ctx)
    with ctx.db.read() as s:
        row = s.get(Run, p["run_id"])
    if row is None or row.checkpoint_sha256 is None:
        raise JobFailed(f"run {p['run_id']} has no checkpoint to evaluate")
    policy = FlowPolicy.load(BlobStore(ctx.settings).path_for(row.checkpoint_sha256))
    ctx.progress(0.1, f"reading held-out pt datasets {p['dataset_ids']}")
    chunks = load_chunks(ctx, project, p["dataset_ids"])
    ctx.check()
    ctx.progress(0.4, f"sampling {min(p['n_chunks'], len(chunks))} chunks with {p['steps']} Euler steps")
    figures = {**action_error(policy, chunks, steps=p["steps"], seed=p["seed"], n=p["n_chunks"]),
               "dataset_ids": p["dataset_ids"], "kind": "offline", "evaluated_at": iso(utcnow())}
    with ctx.db.write() as s:
        r = s.get(Run, p["run_id"])
        r.evaluation = {**(r.evaluation or {}), str(ctx.job_id): figures}  # keyed by job: a re-run replaces it
    ctx.progress(1.0, f"action MSE {figures['action_mse']:.4f}")
    return {"run_id": p["run_id"], **figures}
