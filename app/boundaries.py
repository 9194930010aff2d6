"""Reading the project's current boundaries and the windows they imply (API and worker alike)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from .models import Boundary, Dataset, Job, Project, iso

KINDS = ("t_pm", "t_tm")


def current(session: Session, project: Project) -> dict[str, Boundary | None]:
    """The newest boundary of each kind (a stale one is still current until replaced)."""
    out: dict[str, Boundary | None] = {}
    for kind in KINDS:
        out[kind] = session.scalars(select(Boundary).where(Boundary.project_id == project.id, Boundary.kind == kind)
                                    .order_by(Boundary.id.desc()).limit(1)).first()
    return out


def boundary_out(b: Boundary | None) -> dict | None:
    if b is None:
        return None
    return {"id": b.id, "value": b.value, "ci_low": b.ci_low, "ci_high": b.ci_high, "sigma": b.sigma,
            "job_id": b.job_id, "curve_id": b.curve_id, "run_id": b.run_id, "dataset_ids": b.dataset_ids,
            "settings": b.settings, "warnings": b.warnings, "stale": b.stale,
            "computed_at": iso(b.computed_at)}


def windows(bounds: dict[str, Boundary | None]) -> dict[str, list[float] | None]:
    """ε4P's windows: pt everywhere, pm at high noise, tm at low noise; None without a boundary."""
    t_pm, t_tm = bounds.get("t_pm"), bounds.get("t_tm")
    return {"pt": [0.0, 1.0], "pm": [t_pm.value, 1.0] if t_pm else None, "tm": [0.0, t_tm.value] if t_tm else None}


def pending_diagnosis(session: Session, project: Project, kind: str):
    """The newest diagnosis of `kind` ('t_pm' or 't_tm') queued or running, as (id, status), or None.
    The newest: one running since before a change to the data would read the old data."""
    return session.execute(select(Job.id, Job.status).where(
        Job.project_id == project.id, Job.kind == f"diagnose_{kind[2:]}", Job.status.in_(("queued", "running")))
        .order_by(Job.id.desc())).first()


# the sources each boundary is read from (an upload of one marks it stale): a tm upload leaves t_tm be, its
# probe is trained on pt alone
READ_FROM = {"t_pm": ("pt", "pm"), "t_tm": ("pt",)}


def _ids(ids: list[int]) -> str:
    return f"dataset{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))} {'were' if len(ids) > 1 else 'was'}"


def what_changed(session: Session, project: Project, b: Boundary) -> str:
    """What changed since `b` was read, as "pm datasets 4, 5 were uploaded and σ changed from 0.05 to
    0.1": the datasets uploaded after its diagnosis started reading them, those it read that are gone."""
    job = session.get(Job, b.job_id) if b.job_id is not None else None
    since = (job.started_at if job is not None and job.started_at else None) or b.computed_at
    used = {s: set(ids) for s, ids in (b.dataset_ids or {}).items()}
    now: dict[str, set[int]] = {s: set() for s in READ_FROM[b.kind]}
    new: dict[str, list[int]] = {}
    for source, ds_id, created in session.execute(select(Dataset.source, Dataset.id, Dataset.created_at).where(
            Dataset.project_id == project.id, Dataset.source.in_(READ_FROM[b.kind])).order_by(Dataset.id)):
        now[source].add(ds_id)
        if ds_id not in used.get(source, ()) and created >= since:
            new.setdefault(source, []).append(ds_id)
    gone = {s: sorted(used.get(s, set()) - now[s]) for s in READ_FROM[b.kind]}
    said = [f"{s} {_ids(ids)} {what}" for what, by in (("uploaded", new), ("deleted", gone))
            for s, ids in by.items() if ids]
    if b.kind == "t_pm" and b.sigma is not None and b.sigma != project.sigma:
        said.append(f"σ changed from {b.sigma:g} to {project.sigma:g}")
    if not said:
        return "the project's data or σ changed"
    return said[0] if len(said) == 1 else ", ".join(said[:-1]) + " and " + said[-1]


def stale_reason(session: Session, project: Project, b: Boundary, then: str | None = None) -> str | None:
    """Why `b` is stale and which diagnosis reads it again (`then`: what to do once that has run);
    None while it is not. A bare "stale" left a station to work out what had changed and what to run."""
    if not b.stale:
        return None
    diag = f"diagnose_{b.kind[2:]}"
    job = pending_diagnosis(session, project, b.kind)
    after = (f"{diag} job {job.id}, {job.status}, reads it again" + (f": {then}" if then else "") if job is not None
             else f"queue {diag} to read it again")
    return f"computed before {what_changed(session, project, b)}; {after}"


def stale_reasons(session: Session, project: Project, bounds: dict[str, Boundary], then: str) -> dict[str, str]:
    """Why each of these boundaries is stale, and which diagnosis reads it again; `then` is what to do
    once that has run. A run's windows are fixed when it is queued, and a snippet's when it is pasted:
    either, right after an upload, trains with the old boundary even where the diagnosis replacing it
    runs first."""
    return {kind: f"{kind} = {b.value:g} (boundary {b.id}) is stale, {why}" for kind, b in bounds.items()
            if (why := stale_reason(session, project, b, then)) is not None}
