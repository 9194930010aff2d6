"""Projects: one per task being learnt, holding its datasets, jobs and boundaries."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from ..deps import CurrentKey, DbDep, ReadSession, get_project, require
from ..models import Project
from ..schemas import ProjectCreate, ProjectOut

router = APIRouter(prefix="/projects", tags=["projects"])


@router.post("", status_code=201, response_model=ProjectOut)
def create_project(body: ProjectCreate, key: CurrentKey, db: DbDep) -> Project:
    """Create a project (admin)."""
    require(key, "admin")
    try:
        with db.write() as s:
            p = Project(**body.model_dump())
            s.add(p)
            s.flush()
    except IntegrityError:
        raise HTTPException(409, f"a project named {body.name!r} already exists") from None
    return p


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
