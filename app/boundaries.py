"""Reading the project's current boundaries and the windows they imply (API and worker alike)."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from .models import Boundary, Job, Project, iso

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


def stale_reasons(session: Session, project: Project, bounds: dict[str, Boundary], then: str) -> dict[str, str]:
    """Why each of these boundaries is stale (computed before the project's data or σ changed), and
    which diagnosis reads it again; `then` is what to do once that has run. A run's windows are fixed
    when it is queued, and a snippet's when it is pasted: either, right after an upload, trains with
    the old boundary even where the diagnosis replacing it runs first."""
    out = {}
    for kind, b in bounds.items():
        if not b.stale:
            continue
        diag = f"diagnose_{kind[2:]}"
        job = pending_diagnosis(session, project, kind)
        after = (f"{diag} job {job.id}, {job.status}, reads it again: {then}" if job is not None
                 else f"queue {diag} to read it again")
        out[kind] = (f"{kind} = {b.value:g} (boundary {b.id}) is stale, computed before the project's data or σ "
                     f"changed; {after}")
    return out
