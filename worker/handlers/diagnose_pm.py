"""`diagnose_pm`: the separability curve AUC(t) of pm against pt, and t_pm."""

from __future__ import annotations

from e4p.separability import diagnose_pm

from .common import already_read, load_chunks, load_project, progress_hook, resolve_ids, store_diagnosis


def run(ctx) -> dict:
    p = ctx.params
    project = load_project(ctx)
    pt_ids = resolve_ids(ctx, project, "pt", p.get("pt_dataset_ids"))
    pm_ids = resolve_ids(ctx, project, "pm", p.get("pm_dataset_ids"))
    ids = {"pt": pt_ids, "pm": pm_ids}
    # a job queued before `folds` existed held the single split, and one before `repeats` one repeat.
    # `left_out_unlearned`: diagnose_pm leaves out the classifiers that never beat chance (2026-12-21),
    # and `p_value`: its permutation test counts only AUC above chance, and its warning of none reads
    # the smallest p-value adjusted for the grid (2026-12-21, session 34). A boundary read before
    # either, which lacks the key, is not what an auto-diagnosis would read now
    settings = {**{k: p[k] for k in ("n_flow_times", "sigma", "n_bootstrap", "steps", "seed")},
                "folds": p.get("folds", 1), "repeats": p.get("repeats", 1), "left_out_unlearned": True,
                "p_value": "one-sided, adjusted for the grid"}
    if (same := already_read(ctx, project, "t_pm", ids, settings)) is not None:
        b, curve = same
        # short: a job's message is a cell of the jobs table
        ctx.progress(1.0, f"t_pm = {b.value:.4f} [{b.ci_low:.4f}, {b.ci_high:.4f}], up to date (boundary {b.id})")
        return _result(b.value, [b.ci_low, b.ci_high], b.id, b.curve_id, curve, ids)
    ctx.progress(0.01, f"reading pt datasets {pt_ids} and pm datasets {pm_ids}")
    pt, pm = load_chunks(ctx, project, pt_ids), load_chunks(ctx, project, pm_ids)
    ctx.check()
    res = diagnose_pm(pt, pm, n_flow_times=p["n_flow_times"], sigma=p["sigma"], n_bootstrap=p["n_bootstrap"],
                      seed=p["seed"], steps=p["steps"], folds=settings["folds"], repeats=settings["repeats"],
                      progress=progress_hook(ctx, 0.05, 0.98))
    curve = res.to_dict()
    settings.update(fit=res.fit, n_chunks=res.n_chunks, n_episodes=res.n_episodes)
    curve_id, boundary_id = store_diagnosis(ctx, project, "auc", curve, {
        "kind": "t_pm", "value": res.t_pm, "ci_low": res.t_pm_ci[0], "ci_high": res.t_pm_ci[1], "sigma": res.sigma,
        "dataset_ids": ids, "settings": settings, "warnings": res.warnings})
    ctx.progress(1.0, f"t_pm = {res.t_pm:.4f} [{res.t_pm_ci[0]:.4f}, {res.t_pm_ci[1]:.4f}]")
    return _result(res.t_pm, res.t_pm_ci, boundary_id, curve_id, curve, ids)


def _result(t_pm: float, ci, boundary_id: int, curve_id: int, curve: dict, ids: dict) -> dict:
    return {"t_pm": t_pm, "t_pm_ci": list(ci), "boundary_id": boundary_id, "curve_id": curve_id, "curve": curve,
            "dataset_ids": ids}
