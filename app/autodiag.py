"""auto_diagnose: boundaries follow the data a station uploads.

A new pm dataset (or a new pt one, when pm exists) marks t_pm stale and queues
`diagnose_pm`; a new pt dataset marks t_tm stale and queues `diagnose_tm`. A new
tm dataset changes neither (t_tm is read from a policy trained on pt alone), and
queues `diagnose_tm` only while the project has no t_tm to admit it with (and
none is being diagnosed).
Deleting a dataset marks the current boundaries computed from it stale and
queues their diagnosis again (with the data that is left, if there is enough).
At most one queued diagnosis per kind per project: a job already waiting will
read every dataset present when it starts, so a second one would only repeat
it (and a queued one that finds the boundary already read from the same data,
because the job before it started after the upload, ends at once).
"""

from __future__ import annotations

from functools import partial
from typing import Callable

from sqlalchemy import select

from worker.registry import ParamError, get_kind

from .boundaries import READ_FROM, current, pending_diagnosis
from .models import Dataset, Job, Project
from .workers import live_kinds, untaken


# what the callers pass for the job kinds the live workers take (app.workers.live_kinds, bound to their
# session): read only where a diagnosis is queued, not on every upload
Live = Callable[[], list[list[str]]]


def same_diagnosis(a: dict, b: dict) -> bool:
    """Whether two diagnoses' params read the same (asked for by name or by auto_diagnose alike)."""
    return {k: v for k, v in a.items() if k != "auto"} == {k: v for k, v in b.items() if k != "auto"}


def _enqueue(session, project: Project, kind: str, live: Live | None) -> None:
    try:
        params = get_kind(kind).validate(session, project, {"auto": True})
    except ParamError:
        return  # e.g. pm uploaded before any pt: nothing to diagnose yet
    # one waiting that reads what this one would covers it (it reads the datasets when it starts);
    # one asked for by name on some datasets only, or with another σ, does not, and kept it from
    # being queued: the upload, or the new σ, was never diagnosed
    waiting = session.scalars(select(Job.params).where(Job.project_id == project.id, Job.kind == kind,
                                                       Job.status == "queued"))
    if any(same_diagnosis(w, params) for w in waiting):
        return
    # `live`: reads the kinds the live workers take, only for a job that is queued; one none takes says so
    why = untaken(live(), kind) if live is not None else None
    session.add(Job(project_id=project.id, kind=kind, params=params,
                    message="queued by auto_diagnose" + (f": {why}" if why else "")))


def on_dataset_created(session, project: Project, ds: Dataset, live: Live | None = None) -> None:
    bounds = current(session, project)
    read_by = [kind for kind, sources in READ_FROM.items() if ds.source in sources]
    for kind in read_by:
        if bounds[kind] is not None:
            bounds[kind].stale = True  # computed without this dataset
    if not project.auto_diagnose:
        return
    if "t_pm" in read_by:
        _enqueue(session, project, "diagnose_pm", live)
    if "t_tm" in read_by or (ds.source == "tm" and bounds["t_tm"] is None
                             and pending_diagnosis(session, project, "t_tm") is None):
        _enqueue(session, project, "diagnose_tm", live)  # a tm upload: t_tm is what admits it


def on_upload(db, lease_seconds: float):
    """`on_dataset_created` as ingest calls it, in the upload's transaction, told which job kinds the
    live workers take: a diagnosis none of them takes says so, where it said "queued by auto_diagnose"
    for good (GPU hosts started with --kinds train,evaluate, and no worker left to diagnose)."""
    def on_created(session, project: Project, ds: Dataset) -> None:
        on_dataset_created(session, project, ds, partial(live_kinds, session, db, lease_seconds))
    return on_created


def on_sigma_changed(session, project: Project, live: Live | None = None) -> None:
    """The project's σ changed (already set on `project`): t_pm read with another σ is stale, and
    is diagnosed again with auto_diagnose. A queued auto-diagnosis takes the new σ."""
    b = current(session, project)["t_pm"]
    if b is not None and b.sigma != project.sigma:
        b.stale = True
    for job in session.scalars(select(Job).where(Job.project_id == project.id, Job.kind == "diagnose_pm",
                                                 Job.status == "queued")):
        if job.params.get("auto"):
            job.params = {**job.params, "sigma": project.sigma}
    if project.auto_diagnose and b is not None and b.stale:
        _enqueue(session, project, "diagnose_pm", live)


def on_dataset_deleted(session, project: Project, dataset_id: int, live: Live | None = None) -> None:
    """Call after the dataset's row is deleted, in the same transaction."""
    for kind, b in current(session, project).items():
        if b is not None and any(dataset_id in ids for ids in (b.dataset_ids or {}).values()):
            b.stale = True
            if project.auto_diagnose:
                _enqueue(session, project, "diagnose_pm" if kind == "t_pm" else "diagnose_tm", live)
