"""Jobs: queue work for the worker, poll it, cancel it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query
from sqlalchemy import bindparam, select

from worker.queue import end_runs
from worker.registry import KINDS, ParamError, get_kind

from ..autodiag import same_diagnosis
from ..db import Database, db_now
from ..deps import (CurrentKey, DbDep, ReadSession, RowId, SettingsDep, get_project, require,
                    require_every_project, visible)
from ..idempotency import IdempotencyKey, fingerprint, remember, replay
from ..models import JOB_STATUSES, Job, Project, Worker, iso
from ..responses import JSONResponse
from ..schemas import JobCreate, JobOut
from ..workers import alive_since, live_kinds, untaken

router = APIRouter(tags=["jobs"])


_FIELDS = [c for c in JobOut.model_fields if c != "project"]
_TIMES = ("created_at", "started_at", "finished_at")


def job_out(job: Job, project: str | None) -> dict:
    """The job as the contract shows it (JobOut's fields), built directly from the ORM row
    (the poll builds the same from its Core row, in `poll_job`)."""
    out = {c: getattr(job, c) for c in _FIELDS}
    out.update({c: iso(out[c]) for c in _TIMES}, project=project)
    return out


def enqueue(session, project: Project, kind: str, params: dict, *, priority: int = 0,
            max_attempts: int = 3) -> Job:
    # a source a train job leaves out (its boundary admits it nowhere), and a stale boundary its
    # windows are read from, are said where the job is listed
    notes = "; ".join([f"{why}: left out" for why in (params.get("left_out") or {}).values()]
                      + list((params.get("stale") or {}).values()))
    job = Job(project_id=project.id, kind=kind, params=params, priority=priority, max_attempts=max_attempts,
              message=f"queued ({notes})" if notes else "queued")
    session.add(job)
    session.flush()
    return job


# a diagnosis asked for while the same one waits to start is that one: it reads the project's data
# when it starts, so a second would only repeat it (an upload's auto-diagnosis, then `e4p diagnose`)
COALESCED = ("diagnose_pm", "diagnose_tm")


def _waiting_twin(session, project: Project, body, params: dict) -> Job | None:
    """A queued job of the project that would run as `params` would: its kind, params (asked for
    by name or by auto_diagnose alike), priority and, where given, attempts. Locked, skipping one a
    worker is claiming: that one has started, so it may have read the data before this request."""
    q = (select(Job).where(Job.project_id == project.id, Job.kind == body.kind, Job.status == "queued",
                           Job.cancel_requested.is_(False), Job.priority == body.priority)
         .order_by(Job.id).with_for_update(skip_locked=True))
    for job in session.scalars(q):
        if same_diagnosis(job.params, params) and body.max_attempts in (None, job.max_attempts):
            return job
    return None


@router.post("/projects/{project}/jobs", status_code=202)
def create_job(project: str, body: JobCreate, key: CurrentKey, db: DbDep, settings: SettingsDep,
               idempotency_key: IdempotencyKey = None):
    """Queue a job (admin). Params are checked now; a bad one is a 422 and nothing is queued. A
    diagnosis the same as one queued and not yet started is a 200 with that job."""
    require(key, "admin", project)
    route, asked = f"POST /projects/{project}/jobs", fingerprint(body.model_dump())
    if (replayed := replay(db, key.key_id, idempotency_key, route, request=asked)) is not None:
        return replayed
    with db.write() as s:
        proj = get_project(s, project)
        try:
            kind = get_kind(body.kind)
            params = kind.validate(s, proj, dict(body.params))
        except ParamError as e:
            raise HTTPException(409 if e.conflict else 422, str(e)) from None
        twin = _waiting_twin(s, proj, body, params) if body.kind in COALESCED else None
        if twin is not None:
            if not params.get("auto"):  # asked for by name: it runs even where it would repeat the boundary
                twin.params = {**twin.params, "auto": False}
            out, status = job_out(twin, project), 200
        else:
            job = enqueue(s, proj, body.kind, params, priority=body.priority,
                          max_attempts=body.max_attempts or settings.max_attempts)
            # a kind the API knows but no live worker claims waits for good, and said only "queued"
            if why := untaken(live_kinds(s, db, settings.lease_seconds), body.kind):
                job.message = f"queued: {why}"
            out, status = job_out(job, project), 202
    remember(db, key.key_id, idempotency_key, route, status, out, request=asked)
    return JSONResponse(out, status_code=status)


def _job_and_project(session, job_id: int) -> tuple[Job, str | None]:
    job = session.get(Job, job_id)
    if job is None:
        raise HTTPException(404, f"no job with id {job_id}")
    proj = session.get(Project, job.project_id) if job.project_id else None
    return job, proj.name if proj else None


# A station's poll: one indexed query for the job and its project's name, compiled once and run
# past SQLAlchemy's execution (Database.prepared_read); the two Session.get calls it replaced
# were 60 % of the request's CPU, and SQLAlchemy's execution of this query 126 of 187 µs.
_POLL = (select(*(getattr(Job, c) for c in _FIELDS), Project.name.label("project"))
         .outerjoin(Project, Project.id == Job.project_id).where(Job.id == bindparam("id")))


def poll_job(db: Database, job_id: int) -> dict | None:
    """The job as JobOut shows it (its project by name), or None."""
    row = db.prepared_read(_POLL).first(id=job_id)
    if row is None:
        return None
    row.update({c: iso(row[c]) for c in _TIMES})
    return row


@router.get("/jobs/{job_id}", response_model=JobOut)
async def read_job(job_id: RowId, key: CurrentKey, db: DbDep) -> JSONResponse:
    """A job's status, progress and message, attempts, times, and its result or error: what a station polls."""
    # async with the read inline: a poll never waits for a threadpool thread.
    # app/fastpoll.py answers most polls before they get here; this is the route of record.
    out = poll_job(db, job_id)
    if out is None:
        raise HTTPException(404, f"no job with id {job_id}")
    require(key, "read", out["project"])
    return JSONResponse(out)


@router.get("/jobs")
def list_jobs(key: CurrentKey, session: ReadSession, project: Annotated[str | None, Query()] = None,
              status: Annotated[str | None, Query()] = None, kind: Annotated[str | None, Query()] = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100,
              before_id: Annotated[int | None, Query(ge=1, le=2**63 - 1)] = None) -> list[dict]:
    """Jobs newest first, filtered; a key limited to projects sees only theirs."""
    require(key, "read", project)
    q = select(Job, Project.name).outerjoin(Project, Project.id == Job.project_id).order_by(Job.id.desc()).limit(limit)
    q = visible(q, session, key, project, Job.project_id)
    if status is not None:
        if status not in JOB_STATUSES:
            raise HTTPException(422, f"status must be one of {list(JOB_STATUSES)}")
        q = q.where(Job.status == status)
    if kind is not None:
        if kind not in KINDS:  # a misspelt filter found nothing, which read as "no such jobs"
            raise HTTPException(422, f"kind must be one of {sorted(KINDS)}")
        q = q.where(Job.kind == kind)
    if before_id is not None:
        q = q.where(Job.id < before_id)
    return [job_out(j, p) for j, p in session.execute(q)]


@router.get("/workers")
def list_workers(key: CurrentKey, session: ReadSession, db: DbDep, settings: SettingsDep) -> list[dict]:
    """The worker processes seen in the last day, most recently seen first (admin): host, pid, the
    kinds each claims, the job it runs, and whether it is alive (seen within a lease)."""
    # the workers, and the jobs they hold, are every project's
    require_every_project(key, "listing the workers (GET /healthz says how many are alive)")
    alive = alive_since(db, settings.lease_seconds)
    rows = session.execute(select(Worker, alive.label("alive")).order_by(Worker.seen_at.desc())).all()
    return [{"id": w.id, "host": w.host, "pid": w.pid, "kinds": w.kinds, "job_id": w.job_id,
             "started_at": iso(w.started_at), "seen_at": iso(w.seen_at), "alive": bool(a)} for w, a in rows]


@router.post("/jobs/{job_id}/cancel")
def cancel_job(job_id: RowId, key: CurrentKey, db: DbDep) -> dict:
    """A queued job never starts; a running one is asked to stop and does within seconds."""
    with db.write() as s:
        job, project = _job_and_project(s, job_id)
        require(key, "admin", project)
        if job.status in ("succeeded", "failed", "cancelled"):
            raise HTTPException(409, f"job {job_id} already {job.status}; there is nothing to cancel")
        job.cancel_requested = True
        if job.status == "queued":
            job.status, job.finished_at, job.message = "cancelled", db_now(s), "cancelled before it started"
            end_runs(s, [job.id], "cancelled")  # the run an earlier, failed attempt of it began
        else:
            job.message = "cancel requested"
        out = job_out(job, project)
    return out
