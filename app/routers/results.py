"""Diagnosis results: boundaries (current and history), curves, admission windows."""

from __future__ import annotations

import math
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import PlainTextResponse
from pydantic import BaseModel, ConfigDict, Field, model_validator
from sqlalchemy import select

from e4p.stats import t_tm_from_curves

from ..boundaries import boundary_out, current, pending_diagnosis, stale_reason, stale_reasons, windows
from ..deps import CurrentKey, DbDep, ReadSession, get_project, require
from ..idempotency import IdempotencyKey, fingerprint, remember, replay
from ..models import Boundary, Curve, iso
from ..responses import JSONResponse

router = APIRouter(prefix="/projects/{project}", tags=["boundaries"])


@router.get("/boundaries")
def read_boundaries(project: str, key: CurrentKey, session: ReadSession) -> dict:
    """The current t_pm and t_tm (null until diagnosed), with intervals and provenance; a stale one
    (`stale`: computed before the project's data or σ changed) says what changed and which diagnosis
    reads it again (`stale_reason`)."""
    require(key, "read", project)
    proj = get_project(session, project)
    return {k: v and {**boundary_out(v), "stale_reason": stale_reason(session, proj, v)}
            for k, v in current(session, proj).items()}


@router.get("/boundaries/history")
def boundary_history(project: str, key: CurrentKey, session: ReadSession,
                     kind: Annotated[Literal["t_pm", "t_tm"] | None, Query()] = None) -> list[dict]:
    """Every boundary version, newest first, with the datasets and settings it came from."""
    require(key, "read", project)
    q = select(Boundary).where(Boundary.project_id == get_project(session, project).id).order_by(Boundary.id.desc())
    if kind:
        q = q.where(Boundary.kind == kind)
    return [{"kind": b.kind, **boundary_out(b)} for b in session.scalars(q)]


def _curve_out(c: Curve) -> dict:
    return {"id": c.id, "kind": c.kind, "job_id": c.job_id, "created_at": iso(c.created_at), **c.data}


@router.get("/curves")
def read_curves(project: str, key: CurrentKey, session: ReadSession, kind: Annotated[Literal["auc", "reliance"], Query()],
                job_id: Annotated[int | None, Query(ge=1, le=2**63 - 1)] = None) -> dict:
    """The latest curve of a kind (or the one a job produced), with its bands."""
    require(key, "read", project)
    q = select(Curve).where(Curve.project_id == get_project(session, project).id, Curve.kind == kind)
    if job_id is not None:
        q = q.where(Curve.job_id == job_id)
    c = session.scalars(q.order_by(Curve.id.desc()).limit(1)).first()
    if c is None:
        raise HTTPException(404, f"no {kind} curve yet for project {project!r}"
                                 + (f" from job {job_id}" if job_id else "; queue a diagnosis job first"))
    return _curve_out(c)


class RelianceCurves(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["reliance"] = "reliance"
    t: list[float] = Field(min_length=2, max_length=1024)
    d_act: list[float] = Field(min_length=2, max_length=1024)
    d_ctx: list[float] = Field(min_length=2, max_length=1024)
    d_act_low: list[float] | None = None
    d_act_high: list[float] | None = None
    d_ctx_low: list[float] | None = None
    d_ctx_high: list[float] | None = None
    source: str = Field("external", max_length=200, description="where the curves were measured, e.g. 'pi05 probe'")
    # what e4p.reliance.diagnose_tm measured beside the curves, which the curves alone cannot give again:
    # its episode-bootstrap interval, and its warnings (a probe whose reliance returns at high noise)
    t_tm_ci: list[float] | None = Field(None, min_length=2, max_length=2,
                                        description="t_tm's 95% interval as measured, e.g. RelianceResult.t_tm_ci")
    warnings: list[Annotated[str, Field(max_length=2000)]] = Field([], max_length=20)

    @model_validator(mode="after")
    def _bands_follow_t(self) -> "RelianceCurves":
        # stored as sent and served to the dashboard: a NaN here was a 500 on every later read
        for name in ("d_act_low", "d_act_high", "d_ctx_low", "d_ctx_high"):
            band = getattr(self, name)
            if band is not None and (len(band) != len(self.t) or not all(math.isfinite(x) for x in band)):
                raise ValueError(f"{name} must hold one finite number per t ({len(self.t)})")
        if self.t_tm_ci is not None and not 0 <= self.t_tm_ci[0] <= self.t_tm_ci[1] <= 1:
            raise ValueError(f"t_tm_ci must be [low, high] with 0 <= low <= high <= 1, got {self.t_tm_ci}")
        return self


@router.post("/curves", status_code=201)
def post_curves(project: str, body: RelianceCurves, key: CurrentKey, db: DbDep,
                idempotency_key: IdempotencyKey = None):
    """Store reliance curves measured elsewhere and derive t_tm from them by the same rule."""
    require(key, "admin", project)
    route, asked = f"POST /projects/{project}/curves", fingerprint(body.model_dump())
    if (replayed := replay(db, key.key_id, idempotency_key, route, request=asked)) is not None:
        return replayed  # a retry adds no second t_tm version
    try:
        t_tm, warning = t_tm_from_curves(body.t, body.d_act, body.d_ctx)
    except ValueError as e:
        raise HTTPException(422, str(e)) from None
    with db.write() as s:
        proj = get_project(s, project)
        c = Curve(project_id=proj.id, kind="reliance", data=body.model_dump(exclude={"kind", "t_tm_ci", "warnings"}))
        s.add(c)
        s.flush()
        lo, hi = body.t_tm_ci or (None, None)
        b = Boundary(project_id=proj.id, kind="t_tm", value=t_tm, ci_low=lo, ci_high=hi, curve_id=c.id,
                     dataset_ids={}, settings={"source": body.source, "n_flow_times": len(body.t)},
                     warnings=([warning] if warning else []) + [w for w in body.warnings if w != warning])
        s.add(b)
        s.flush()
        out = {"curve": _curve_out(c), "t_tm": boundary_out(b)}
    remember(db, key.key_id, idempotency_key, route, 201, out, request=asked)
    return JSONResponse(out, status_code=201)


SNIPPET = {
    "lerobot": '''# LeRobot: draw each sample's flow time from its source's window
from e4p.admission import AdmissionWindows, TimeSampler
sampler = TimeSampler(AdmissionWindows({windows}), {sources}, law="beta")
# in the training step, with batch["source_index"] indexing {sources} (MultiLeRobotDataset's
# batch["dataset_index"] is one, with its repos in that order), one of:
# SmolVLA: SmolVLAPolicy.forward(batch, noise=None, time=None)
loss, _ = policy.forward(batch, time=sampler.sample(batch["source_index"]).to(device))
# pi0 / pi0.5 (LeRobot 0.4): forward(batch) takes no time; it draws one in policy.model.sample_time
policy.model.sample_time = sampler.sample_time(batch["source_index"])
loss, _ = policy.forward(batch)
''',
    "openpi": '''# openpi (PyTorch): PI0Pytorch.forward(observation, actions, noise=None, time=None)
from e4p.admission import AdmissionWindows, TimeSampler
sampler = TimeSampler(AdmissionWindows({windows}), {sources}, law="beta")
time = sampler.sample(source_index).to(actions.device)  # replaces sample_time()
losses = model(observation, actions, time=time)
''',
    # openpi's JAX models draw t inside compute_loss, under jit, where e4p's torch sampler cannot
    # run: the same law (TimeSampler's law="beta"), written in jax.numpy with the windows in it
    "openpi-jax": '''# openpi (JAX): Pi0.compute_loss draws
#     time = jax.random.beta(time_rng, 1.5, 1, batch_shape) * 0.999 + 0.001
# replace that line with the draw below, source_index [B] giving each example's position in
# SOURCES: the same law truncated to each source's window, as e4p.admission.TimeSampler(law="beta")
import jax
import jax.numpy as jnp

SOURCES = {sources}
WINDOW_LO = jnp.array({lo})
WINDOW_HI = jnp.array({hi})


def admitted_time(rng, source_index):
    cdf = lambda t: jnp.clip((t - 0.001) / 0.999, 0.0, 1.0) ** 1.5  # of Beta(1.5, 1)·0.999 + 0.001
    lo, hi = WINDOW_LO[source_index], WINDOW_HI[source_index]
    u = jax.random.uniform(rng, jnp.shape(source_index), minval=cdf(lo), maxval=cdf(hi))
    return jnp.clip(0.001 + 0.999 * u ** (1 / 1.5), lo, hi)


time = admitted_time(time_rng, source_index)
''',
}


def _provenance(session, project, source: str, window: list[float], b: Boundary) -> list[str]:
    """The comment lines above a snippet for a source admitted by a boundary: where the window comes
    from, and what the dashboard would say of it. A snippet pasted into a training config went
    without them, and so a stale t_tm, or one whose curves never crossed (tm admitted everywhere,
    native co-training), was trained with as a finding."""
    kind = f"t_{source}"
    ci = f" [{b.ci_low:.3g}, {b.ci_high:.3g}]" if b.ci_low is not None and b.ci_high is not None else ""
    lines = [f"# {source} on [{window[0]:.4g}, {window[1]:.4g}]: {kind} = {b.value:.4g}{ci}, boundary {b.id}"
             + (f" (job {b.job_id})" if b.job_id is not None else "")]
    lines += [f"# {why}" for why in stale_reasons(session, project, {kind: b},
                                                   "fetch this snippet again once that has run").values()]
    lines += [f"# warning ({kind}): {w}" for w in b.warnings or []]
    return lines


@router.get("/admission", responses={200: {"content": {"text/plain": {}}}})
def admission(project: str, key: CurrentKey, session: ReadSession,
              format: Annotated[Literal["json", "lerobot", "openpi", "openpi-jax"], Query()] = "json"):
    """The windows to train with: pt [0,1], pm [t_pm,1], tm [0,t_tm] (null without a boundary)."""
    require(key, "read", project)
    proj = get_project(session, project)
    bounds = current(session, proj)
    w = windows(bounds)
    if format == "json":
        return w
    # the snippet must run as pasted: a source without its boundary, or whose boundary admits it
    # nowhere (t_pm = 1, t_tm = 0: an empty window, which AdmissionWindows refuses), is left out
    # with a comment saying why, and the sources list (what source_index counts) goes without it
    known, notes = {}, []
    for source, window in w.items():
        b = bounds.get(f"t_{source}")
        if window is None:
            job = pending_diagnosis(session, proj, f"t_{source}")
            notes.append(f"# {source} left out: the project has no t_{source} yet ("
                         + (f"diagnose_{source} job {job.id} is {job.status}: fetch this snippet again once it has "
                            "run)" if job else f"queue diagnose_{source})"))
            continue
        if not window[1] > window[0]:  # training's own rule (worker/kinds.py)
            notes.append(f"# {source} left out: t_{source} = {b.value:g} (boundary {b.id}) admits it nowhere; "
                         f"train without its data")
            continue
        known[source] = window
        if b is not None:  # pt's window is [0, 1] by definition
            notes.extend(_provenance(session, proj, source, window, b))
    return PlainTextResponse("".join(n + "\n" for n in notes)
                             + SNIPPET[format].format(windows=known, sources=list(known),
                                                      lo=[w[0] for w in known.values()],
                                                      hi=[w[1] for w in known.values()]))
