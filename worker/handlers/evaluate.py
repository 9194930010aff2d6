"""`evaluate`: a run's policy scored offline (action error of sampled chunks on the
pt episodes its training held out, or on pt datasets named) or in closed loop on a
simulated task (success rate)."""

from __future__ import annotations

from app.models import Run, iso
from e4p.policy import FlowPolicy
from e4p.train import action_error

from ..runner import JobFailed
from ..training import split_validation
from .common import load_chunks, load_project, stored


def _offline(ctx, policy: FlowPolicy, p: dict, run: Run) -> dict:
    project = load_project(ctx)
    held_out = p.get("held_out", False)
    ctx.progress(0.1, f"reading {'the held-out episodes of ' if held_out else ''}pt datasets {p['dataset_ids']}")
    chunks = load_chunks(ctx, project, p["dataset_ids"])
    if held_out:  # the episodes the run's validation loss was measured on: never trained on
        _, chunks = split_validation(chunks, run.config["val_fraction"], run.config["seed"])
        if chunks is None:
            raise JobFailed(f"run {run.id}'s pt data has too few episodes for any to have been held out: "
                            "name held-out pt datasets in params.dataset_ids")
    ctx.check()
    ctx.progress(0.4, f"sampling {min(p['n_chunks'], len(chunks))} chunks with {p['steps']} Euler steps")
    figures = action_error(policy, chunks, steps=p["steps"], seed=p["seed"], n=p["n_chunks"])
    n_episodes = int(len(set(chunks.episode.tolist())))
    trained_on = p.get("trained_on") or []
    # the run and the episodes in the message every job list shows: two evaluate jobs' "action MSE" read alike
    seen = ("" if not trained_on else ", which it trained on" if set(trained_on) == set(p["dataset_ids"])
            else f"; it trained on {trained_on}")
    on = (f"{n_episodes} held-out pt episodes" if held_out else
          f"pt datasets {p['dataset_ids']} ({n_episodes} episodes{seen})")
    ctx.progress(1.0, f"run {run.id}: action MSE {figures['action_mse']:.4f} on {on}")
    return {**figures, "dataset_ids": p["dataset_ids"], "held_out": held_out, "trained_on": trained_on,
            "n_episodes": n_episodes, "steps": p["steps"], "kind": "offline"}


def _simulated(ctx, policy: FlowPolicy, sim: dict, run: Run) -> dict:
    from e4p.sim import FULL, NARROW, evaluate, get_task, policy_mismatch, policy_sampler

    c = policy.config
    if why := policy_mismatch(c.action_dim, c.context_dim):  # queued when the run's datasets were gone
        raise JobFailed(f"this run's policy {why}")
    ctx.progress(0.1, f"{sim['episodes']} closed-loop episodes of {sim['task']!r}")
    res = evaluate(policy_sampler(policy, steps=sim["steps"], seed=sim["seed"]), get_task(sim["task"]),
                   episodes=sim["episodes"], execute=min(sim["execute"], c.horizon), seed=sim["seed"],
                   conditions=FULL if sim["conditions"] == "full" else NARROW, context_dim=c.context_dim)
    # to 3 digits, as runs compare gives it: 1 of 200 read [0.00, 0.03]
    ctx.progress(1.0, f"run {run.id}: success {res.successes}/{res.episodes} [{res.ci_low:.3f}, {res.ci_high:.3f}] "
                      f"on {sim['task']!r}")
    return {**res.to_dict(), "conditions": sim["conditions"], "kind": "simulator"}


def run(ctx) -> dict:
    p = ctx.params
    with ctx.db.read() as s:
        row = s.get(Run, p["run_id"])
    if row is None or row.checkpoint_sha256 is None:
        raise JobFailed(f"run {p['run_id']} has no checkpoint to evaluate")
    policy = FlowPolicy.load(stored(ctx, row.checkpoint_sha256, f"run {row.id}'s checkpoint"))
    figures = _simulated(ctx, policy, p["simulator"], row) if "simulator" in p else _offline(ctx, policy, p, row)
    figures["evaluated_at"] = iso(ctx.db.now())
    with ctx.db.write() as s:
        r = s.get(Run, p["run_id"])
        r.evaluation = {**(r.evaluation or {}), str(ctx.job_id): figures}  # keyed by job: a re-run replaces it
    return {"run_id": p["run_id"], **figures}
