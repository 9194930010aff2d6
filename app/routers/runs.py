"""Training runs: windows, π, loss curves, checkpoints, evaluations, and their comparison."""

from __future__ import annotations

import base64
import shutil
from typing import Annotated

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse
from sqlalchemy import select

from ..deps import CurrentKey, DbDep, ReadSession, RowId, SettingsDep, get_project, require, visible
from ..ingest import release_blob
from ..models import Job, Project, Run, RunMetric, iso
from ..storage import BlobStore, not_in_data_folder, run_folder

router = APIRouter(tags=["runs"])


def run_out(r: Run, project: str) -> dict:
    return {"id": r.id, "project": project, "job_id": r.job_id, "purpose": r.purpose, "status": r.status,
            "admission": r.admission, "windows": r.windows, "pi": r.pi, "loss_weights": r.loss_weights,
            "boundary_ids": r.boundary_ids, "dataset_ids": r.dataset_ids, "config": r.config, "step": r.step,
            "t_histograms": r.t_histograms, "t_ranges": r.t_ranges, "checkpoint_sha256": r.checkpoint_sha256,
            "checkpoint_size": r.checkpoint_size, "evaluation": r.evaluation or {},
            "created_at": iso(r.created_at), "finished_at": iso(r.finished_at)}


def _run(session, run_id: int, key) -> tuple[Run, str]:
    r = session.get(Run, run_id)
    if r is None:
        raise HTTPException(404, f"no run with id {run_id}")
    name = session.get(Project, r.project_id).name
    require(key, "read", name)
    return r, name


@router.get("/runs")
def list_runs(key: CurrentKey, session: ReadSession, project: Annotated[str | None, Query()] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
    """Training runs newest first (the t_tm probes among them, purpose `probe`)."""
    require(key, "read", project)
    q = select(Run, Project.name).join(Project, Project.id == Run.project_id).order_by(Run.id.desc()).limit(limit)
    q = visible(q, session, key, project, Run.project_id)
    return [run_out(r, p) for r, p in session.execute(q)]


@router.get("/runs/{run_id}")
def read_run(run_id: RowId, key: CurrentKey, session: ReadSession) -> dict:
    """A run: its windows, π and loss weights, the boundaries it used, its step, losses and evaluations."""
    return run_out(*_run(session, run_id, key))


@router.get("/runs/{run_id}/metrics")
def run_metrics(run_id: RowId, key: CurrentKey, session: ReadSession,
                after_step: Annotated[int, Query(ge=0, le=2**62)] = 0,
                limit: Annotated[int, Query(ge=1, le=10000)] = 1000) -> dict:
    """The loss curve, in pages: pass the last step seen as `after_step` for the next page."""
    _run(session, run_id, key)
    rows = session.scalars(select(RunMetric).where(RunMetric.run_id == run_id, RunMetric.step > after_step)
                           .order_by(RunMetric.step).limit(limit)).all()
    return {"run_id": run_id, "step": [m.step for m in rows], "loss": [m.loss for m in rows],
            "val_loss": [m.val_loss for m in rows], "lr": [m.lr for m in rows],
            "next_after_step": rows[-1].step if len(rows) == limit else None}


@router.get("/runs/{run_id}/checkpoint", response_class=FileResponse)
def run_checkpoint(run_id: RowId, key: CurrentKey, session: ReadSession, settings: SettingsDep):
    """The policy weights (safetensors, config and normalisers in its metadata), with their SHA-256."""
    r, _ = _run(session, run_id, key)
    if r.checkpoint_sha256 is None:
        raise HTTPException(409, r.no_checkpoint())
    path = BlobStore(settings).path_for(r.checkpoint_sha256)
    if not path.exists():  # the worker that trained it wrote it to a data folder of its own
        raise HTTPException(500, not_in_data_folder(f"run {run_id}'s checkpoint", "server", settings))
    digest = base64.b64encode(bytes.fromhex(r.checkpoint_sha256)).decode()
    return FileResponse(path, media_type="application/octet-stream", filename=f"run-{run_id}.safetensors",
                        headers={"Content-Digest": f"sha-256=:{digest}:", "X-Checkpoint-SHA256": r.checkpoint_sha256})


@router.delete("/runs/{run_id}", status_code=204)
def delete_run(run_id: RowId, key: CurrentKey, db: DbDep, settings: SettingsDep) -> None:
    """Delete a run (admin): its row, loss curve, evaluations, checkpoint and training folder.
    Refused (409) while it trains or a queued or running job uses it (an evaluation, a t_tm probe).
    A t_tm read off it keeps its value; its provenance then names a run that is gone."""
    with db.read() as s:
        _, project = _run(s, run_id, key)
    require(key, "admin", project)
    with db.write() as s:
        run = s.get(Run, run_id)
        if run is None:
            raise HTTPException(404, f"no run with id {run_id}")
        active = s.scalars(select(Job).where(Job.project_id == run.project_id,
                                             Job.status.in_(("queued", "running"))).order_by(Job.id)).all()
        # its own training job (a retry re-queues it), or a job that reads its checkpoint
        using = [j.id for j in active if j.id == run.job_id or (j.params or {}).get("run_id") == run_id]
        if using:  # (a run left "running" by a job that failed for good has none: it may go)
            raise HTTPException(409, f"run {run_id} is in use by job(s) {', '.join(map(str, using))} queued or "
                                     "running: cancel them first (POST /jobs/{id}/cancel, or e4p cancel ID), "
                                     "then delete it")
        sha = run.checkpoint_sha256
        s.delete(run)  # its metrics go with it (ON DELETE CASCADE)
    if sha is not None:
        release_blob(db, settings, sha)
    shutil.rmtree(run_folder(settings, run_id), ignore_errors=True)


def _latest_evaluations(evaluation: dict) -> tuple[dict, dict]:
    """The newest evaluation of all, and of each kind ("offline", "simulator"), by job id: a
    run scored in the simulator after offline keeps its action error beside its success."""
    latest: dict = {}
    by_kind: dict = {}
    for _, figures in sorted(evaluation.items(), key=lambda kv: int(kv[0])):
        by_kind[figures.get("kind", "offline")] = latest = figures
    return latest, by_kind


@router.get("/projects/{project}/runs/compare")
def compare_runs(project: str, key: CurrentKey, session: ReadSession,
                 ids: Annotated[str, Query(description="comma-separated run ids", max_length=2000)]) -> dict:
    """Runs side by side: admission, windows, π, final losses and evaluation figures."""
    require(key, "read", project)
    proj = get_project(session, project)
    try:
        run_ids = list(dict.fromkeys(int(x) for x in ids.split(",") if x.strip()))  # each once, in order
    except ValueError:
        raise HTTPException(422, "ids must be comma-separated integers, e.g. ids=3,4,7") from None
    if not run_ids or len(run_ids) > 100 or any(not 0 < i < 2**63 for i in run_ids):
        raise HTTPException(422, "ids must name 1 to 100 runs")
    rows, scopes = [], {}
    for i in run_ids:
        r = session.get(Run, i)
        if r is None or r.project_id != proj.id:
            raise HTTPException(404, f"run {i} does not exist in project {project!r}")
        last = session.scalars(select(RunMetric).where(RunMetric.run_id == i).order_by(RunMetric.step.desc())
                               .limit(1)).first()
        val = session.scalars(select(RunMetric).where(RunMetric.run_id == i, RunMetric.val_loss.is_not(None))
                              .order_by(RunMetric.step.desc()).limit(1)).first()
        latest, by_kind = _latest_evaluations(r.evaluation or {})
        offline, sim = by_kind.get("offline", {}), by_kind.get("simulator", {})
        rows.append({"run_id": i, "status": r.status, "admission": r.admission, "windows": r.windows, "pi": r.pi,
                     "loss_weights": r.loss_weights, "boundary_ids": r.boundary_ids, "step": r.step,
                     "final_loss": last.loss if last else None, "final_val_loss": val.val_loss if val else None,
                     "action_mse": offline.get("action_mse"), "first_action_l2": offline.get("first_action_l2"),
                     "success_rate": sim.get("success_rate"), "evaluation": latest,
                     "evaluations": by_kind})
        if offline:
            scopes[i] = _offline_scope(r, offline)
    return {"project": project,
            "columns": ["run_id", "admission", "windows", "pi", "final_val_loss", "action_mse", "success_rate"],
            "runs": rows, "warnings": _scored_apart(rows) + _errors_apart(scopes)}


def _scored_apart(rows: list[dict]) -> list[str]:
    """What makes the runs' success rates no comparison: each run's is its newest simulator
    evaluation, and runs scored on different tasks or conditions (one on the precise insert, one
    on the coarse slot) stood side by side as if one had done better."""
    scored = {r["run_id"]: (sim.get("task"), sim.get("conditions")) for r in rows
              if (sim := r["evaluations"].get("simulator"))}
    if len(set(scored.values())) < 2:
        return []
    said = ", ".join(f"run {i} on {task!r} ({conditions} conditions)" for i, (task, conditions) in scored.items())
    return [f"the success rates were scored on different simulator tasks or conditions ({said}): they do not "
            "compare; evaluate the runs on one (e4p evaluate PROJECT RUN --simulator TASK)"]


def _offline_scope(run: Run, offline: dict) -> dict:
    """The pt episodes a run's newest offline evaluation scored, as `_errors_apart` tells them apart:
    held-out episodes are the ones its split drew (its pt datasets, val_fraction and seed), named
    datasets are every episode of them, and those it trained on are its own."""
    ids = sorted(offline.get("dataset_ids") or [])
    if offline.get("held_out"):
        vf, seed = run.config.get("val_fraction"), run.config.get("seed")
        return {"episodes": ("held out", tuple(ids), vf, seed), "steps": offline.get("steps"), "trained_on": [],
                "said": f"the episodes it held out of pt datasets {ids} (val_fraction {vf}, seed {seed})"}
    # from the run's own datasets, not the result's `trained_on`, which evaluations before it lack
    return {"episodes": ("named", tuple(ids)), "steps": offline.get("steps"), "trained_on": run.trained_on(ids),
            "said": f"pt datasets {ids}"}


def _errors_apart(scopes: dict[int, dict]) -> list[str]:
    """What makes the runs' action errors no comparison: each run's is its newest offline evaluation,
    and one scored on its held-out episodes stood beside one scored on other datasets, or on the
    episodes it trained on, as if it had done better."""
    out = []
    if len({s["episodes"] for s in scopes.values()}) > 1:
        said = ", ".join(f"run {i} on {s['said']}" for i, s in scopes.items())
        out.append(f"the action errors were scored on different pt episodes ({said}): they do not compare; "
                   "evaluate the runs on the same pt datasets (e4p evaluate PROJECT RUN --datasets IDS)")
    steps = {i: s["steps"] for i, s in scopes.items() if s["steps"] is not None}
    if len(set(steps.values())) > 1:
        said = ", ".join(f"run {i} with {n}" for i, n in steps.items())
        out.append(f"the action errors were sampled with different Euler steps ({said}): they do not compare; "
                   "evaluate the runs with the same -p steps=N")
    for i, s in scopes.items():
        if s["trained_on"]:
            out.append(f"run {i}'s action error was scored on pt datasets it trained on ({s['trained_on']}): it "
                       "measures the fit to its own episodes, not the precision on new ones")
    return out
