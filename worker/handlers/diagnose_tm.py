"""`diagnose_tm`: the reliance curves of a pt-trained policy and t_tm.

Without `run_id` it first trains the project's pt-only policy as a child run
(purpose 'probe') and probes that, as the paper does with its target policy.
"""

from __future__ import annotations

from app.models import Run
from e4p.policy import FlowPolicy
from e4p.reliance import diagnose_tm

from ..runner import JobFailed
from .common import already_read, load_chunks, load_project, progress_hook, resolve_ids, store_diagnosis, stored
from .train import ensure_run, train_run


def probe_params(p: dict, pt_ids: list[int]) -> dict:
    return {"datasets": {"pt": pt_ids}, "admission": "native", "windows": {"pt": [0.0, 1.0]}, "boundary_ids": {},
            "source_weights": None, "loss_weights": None, "steps": p["train_steps"], "batch_size": p["batch_size"],
            "lr": 1e-3, "seed": p["seed"], "nproc": 1, "time_law": "uniform", "val_fraction": 0.1,
            "checkpoint_every": 500, "log_every": 50}


def _result(t_tm: float, ci: list[float], boundary_id: int, curve_id: int, run_id: int | None, curve: dict,
            pt_ids: list[int]) -> dict:
    return {"t_tm": t_tm, "t_tm_ci": list(ci), "boundary_id": boundary_id, "curve_id": curve_id, "run_id": run_id,
            "curve": curve, "dataset_ids": {"pt": pt_ids}}


def run(ctx) -> dict:
    p = ctx.params
    project = load_project(ctx)
    pt_ids = resolve_ids(ctx, project, "pt", p.get("pt_dataset_ids"))
    settings = {k: p[k] for k in ("n_chunks", "n_partner_maps", "n_flow_times", "n_bootstrap", "seed")}
    if p.get("run_id") is None:  # the probe's training is part of what t_tm is read with
        settings.update(train_steps=p["train_steps"], batch_size=p["batch_size"])
    if (same := already_read(ctx, project, "t_tm", {"pt": pt_ids}, settings)) is not None:
        b, curve = same
        # short: a job's message is a cell of the jobs table
        ctx.progress(1.0, f"t_tm = {b.value:.4f} [{b.ci_low:.4f}, {b.ci_high:.4f}], up to date (boundary {b.id})")
        return _result(b.value, [b.ci_low, b.ci_high], b.id, b.curve_id, b.run_id, curve, pt_ids)
    if p.get("run_id") is not None:
        with ctx.db.read() as s:
            run_row = s.get(Run, p["run_id"])
        if run_row is None or run_row.checkpoint_sha256 is None:
            raise JobFailed(f"run {p['run_id']} has no checkpoint to probe")
        run_id = run_row.id
        policy = FlowPolicy.load(stored(ctx, run_row.checkpoint_sha256, f"run {run_id}'s checkpoint"))
        lo = 0.05
    else:
        ctx.progress(0.01, "training the pt-only policy to probe")
        run_id = ensure_run(ctx, project, probe_params(p, pt_ids), "probe")
        policy, _ = train_run(ctx, project, run_id, probe_params(p, pt_ids), 0.0, 0.7)
        lo = 0.7
    ctx.check()
    pt = load_chunks(ctx, project, pt_ids)
    # the probe works in the policy's own (pt-normalised) action space
    chunks = pt.with_frames(policy.normalizer.normalize(pt.frames))
    res = diagnose_tm(policy.velocity, chunks, n_chunks=p["n_chunks"], n_partner_maps=p["n_partner_maps"],
                      n_flow_times=p["n_flow_times"], seed=p["seed"], n_bootstrap=p["n_bootstrap"],
                      progress=progress_hook(ctx, lo, 0.98))
    curve = res.to_dict()
    curve_id, boundary_id = store_diagnosis(ctx, project, "reliance", curve, {
        "kind": "t_tm", "value": res.t_tm, "ci_low": res.t_tm_ci[0], "ci_high": res.t_tm_ci[1], "sigma": None,
        "run_id": run_id, "dataset_ids": {"pt": pt_ids}, "settings": settings, "warnings": res.warnings})
    ctx.progress(1.0, f"t_tm = {res.t_tm:.4f} [{res.t_tm_ci[0]:.4f}, {res.t_tm_ci[1]:.4f}]")
    return _result(res.t_tm, res.t_tm_ci, boundary_id, curve_id, run_id, curve, pt_ids)
