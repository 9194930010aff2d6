"""Projects: one per task being learnt, holding its datasets, jobs and boundaries."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from ..deps import CurrentKey, DbDep, ReadSession, get_project, require
from ..idempotency import IdempotencyKey, remember, replay
from ..models import Project
from ..schemas import ProjectCreate, ProjectOut

router = APIRouter(prefix="/projects", tags=["projects"])


@router.post("", status_code=201, response_model=ProjectOut)
def create_project(body: ProjectCreate, key: CurrentKey, db: DbDep, idempotency_key: IdempotencyKey = None):
    """Create a project (admin)."""
    require(key, "admin")
    # a retry whose first answer was lost gets that 201 back, not a 409 for its own project
    if (replayed := replay(db, key.key_id, idempotency_key, "POST /projects")) is not None:
        return replayed
    try:
        with db.write() as s:
            p = Project(**body.model_dump())
            s.add(p)
            s.flush()
            out = ProjectOut.model_validate(p).model_dump(mode="json")
    except IntegrityError:
        raise HTTPException(409, f"a project named {body.name!r} already exists") from None
    remember(db, key.key_id, idempotency_key, "POST /projects", 201, out)
    return JSONResponse(out, status_code=201)


@router.get("", response_model=list[ProjectOut])
def list_projects(key: CurrentKey, session: ReadSession) -> list[Project]:
    """The projects this key may see."""
    require(key, "read")
    rows = session.scalars(select(Project).order_by(Project.id)).all()
    return [p for p in rows if key.sees(p.name)]


@router.get("/{project}", response_model=ProjectOut)
def read_project(project: str, key: CurrentKey, session: ReadSession) -> Project:
    require(key, "read", project)
    return get_project(session, project)
