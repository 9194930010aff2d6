"""Projects: one per task being learnt, holding its datasets, jobs and boundaries."""

from __future__ import annotations

import shutil
from functools import partial

from fastapi import APIRouter, HTTPException, Request
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError

from e4p.data import Keys

from ..autodiag import on_sigma_changed
from ..deps import CurrentKey, DbDep, ReadSession, SettingsDep, get_project, require, require_every_project
from ..idempotency import IdempotencyKey, fingerprint, remember, replay
from ..ingest import release_blob
from ..models import ApiKey, Dataset, Job, Project, Run, Upload
from ..responses import JSONResponse
from ..schemas import ProjectCreate, ProjectOut, ProjectUpdate
from ..storage import run_folder, upload_part
from ..workers import live_kinds

router = APIRouter(prefix="/projects", tags=["projects"])


@router.post("", status_code=201, response_model=ProjectOut)
def create_project(body: ProjectCreate, key: CurrentKey, db: DbDep, idempotency_key: IdempotencyKey = None):
    """Create a project (an admin key on every project: one limited to projects could not see it)."""
    require_every_project(key, "creating a project")
    # a retry whose first answer was lost gets that 201 back, not a 409 for its own project
    asked = fingerprint(body.model_dump())
    if (replayed := replay(db, key.key_id, idempotency_key, "POST /projects", request=asked)) is not None:
        return replayed
    try:
        with db.write() as s:
            p = Project(**body.model_dump())
            s.add(p)
            s.flush()
            out = ProjectOut.model_validate(p).model_dump(mode="json")
    except IntegrityError:
        raise HTTPException(409, f"a project named {body.name!r} already exists") from None
    remember(db, key.key_id, idempotency_key, "POST /projects", 201, out, request=asked)
    return JSONResponse(out, status_code=201)


@router.get("", response_model=list[ProjectOut])
def list_projects(key: CurrentKey, session: ReadSession) -> list[Project]:
    """The projects this key may see."""
    require(key, "read")
    rows = session.scalars(select(Project).order_by(Project.id)).all()
    return [p for p in rows if key.sees(p.name)]


@router.get("/{project}", response_model=ProjectOut)
def read_project(project: str, key: CurrentKey, session: ReadSession) -> Project:
    """A project's settings: its action and context columns, the chunk horizon, σ, the flow-time grid."""
    require(key, "read", project)
    return get_project(session, project)


# what the project's datasets were validated and described with: each episode holds a chunk of
# action_horizon frames, the action and context columns are these
LAYOUT = ("action_key", "context_keys", "action_horizon")


@router.patch("/{project}", response_model=ProjectOut)
def update_project(project: str, body: ProjectUpdate, key: CurrentKey, db: DbDep, settings: SettingsDep):
    """Change a project's settings (admin). σ and the flow-time grid apply to the diagnoses to come
    (a new σ marks t_pm stale, and re-diagnoses it with auto_diagnose); the action and context
    columns and the horizon only while the project has no dataset, which was validated with them."""
    require(key, "admin", project)
    changes = {k: v for k, v in body.model_dump(exclude_unset=True).items() if v is not None}
    with db.write() as s:
        proj = get_project(s, project)
        layout = [k for k in LAYOUT if k in changes and changes[k] != getattr(proj, k)]
        n = s.scalar(select(func.count()).select_from(Dataset).where(Dataset.project_id == proj.id)) if layout else 0
        if n:
            raise HTTPException(409, f"project {project!r} has {n} dataset(s), validated with its {', '.join(layout)}: "
                                     "a new value would not hold for them. Delete them first, or create another "
                                     "project")
        try:
            Keys(changes.get("action_key", proj.action_key), tuple(changes.get("context_keys", proj.context_keys)))
        except ValueError as e:
            raise HTTPException(422, str(e)) from None
        sigma_changed = changes.get("sigma", proj.sigma) != proj.sigma
        for k, v in changes.items():
            setattr(proj, k, v)
        if sigma_changed:
            on_sigma_changed(s, proj, partial(live_kinds, s, db, settings.lease_seconds))
        s.flush()
        out = ProjectOut.model_validate(proj).model_dump(mode="json")
    return JSONResponse(out)  # as dumped: through response_model again its times would gain "+00:00"


@router.delete("/{project}", status_code=204)
def delete_project(project: str, request: Request, key: CurrentKey, db: DbDep, settings: SettingsDep) -> None:
    """Delete a project with everything in it (admin): datasets, open uploads, jobs, curves,
    boundaries, runs and their checkpoints. Refused (409) while a job of it is queued or running.
    Bytes another project's dataset also holds stay. Keys limited to the project lose it: a
    project created later under the same name is not theirs."""
    require(key, "admin", project)
    with db.write() as s:
        # FOR UPDATE on PostgreSQL: an upload being recorded (FOR SHARE, see ingest) lands before
        # this reads the project's blobs, or sees the project gone
        proj = get_project(s, project, for_update=True)
        active = s.scalars(select(Job.id).where(Job.project_id == proj.id, Job.status.in_(("queued", "running")))
                           .order_by(Job.id)).all()
        if active:
            raise HTTPException(409, f"project {project!r} has jobs queued or running ({', '.join(map(str, active))}): "
                                     "cancel them first (POST /jobs/{id}/cancel, or e4p cancel ID), then delete it")
        blobs = set(s.scalars(select(Dataset.sha256).where(Dataset.project_id == proj.id)))
        blobs |= set(s.scalars(select(Run.checkpoint_sha256).where(Run.project_id == proj.id,
                                                                   Run.checkpoint_sha256.is_not(None))))
        runs = list(s.scalars(select(Run.id).where(Run.project_id == proj.id)))
        uploads = list(s.scalars(select(Upload.id).where(Upload.project_id == proj.id)))
        s.delete(proj)  # the database cascades to every row of the project
        for k in s.scalars(select(ApiKey)):  # (a JSON null is not SQL NULL: filtered here)
            if k.projects is not None and project in k.projects:
                k.projects = [p for p in k.projects if p != project]
    request.app.state.key_cache.clear()  # a cached key would keep the name for a few seconds
    for sha in sorted(blobs):  # those no other project's dataset holds
        release_blob(db, settings, sha)
    for upload_id in uploads:
        upload_part(settings, upload_id).unlink(missing_ok=True)
    for run_id in runs:  # training state: resumable checkpoints, logs
        shutil.rmtree(run_folder(settings, run_id), ignore_errors=True)
