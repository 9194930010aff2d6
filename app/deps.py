"""Dependencies, as Annotated aliases so a handler's signature says what it needs."""

from __future__ import annotations

from typing import Annotated, AsyncIterator

from fastapi import Depends, Header, HTTPException, Path, Request
from sqlalchemy import select
from sqlalchemy.orm import Session

from .auth import Principal, lookup
from .db import Database
from .models import Project
from .settings import Settings


# async, as every dependency that does no blocking work should be: FastAPI runs a
# plain `def` dependency in the threadpool, two thread hand-offs per use per request
async def get_db(request: Request) -> Database:
    return request.app.state.db


async def get_settings_dep(request: Request) -> Settings:
    return request.app.state.settings


# ids are 64-bit in both databases; larger path ids are a 422, not an overflow
MAX_ROW_ID = 2**63 - 1  # ids are SQL BIGINTs
RowId = Annotated[int, Path(ge=1, le=MAX_ROW_ID)]
DbDep = Annotated[Database, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


async def read_session(db: DbDep) -> AsyncIterator[Session]:
    # async on purpose: set-up and tear-down run on the event loop, not in the
    # threadpool, so a request never needs a second pool thread to give its
    # connection back (64 pollers otherwise starved the pool and stalled for 30 s)
    with db.read() as s:
        yield s


ReadSession = Annotated[Session, Depends(read_session)]


def bearer_token(authorization: str | None) -> str | None:
    """The key in an `Authorization: Bearer <key>` header, or None."""
    if not authorization or not authorization.lower().startswith("bearer "):
        return None
    return authorization[7:].strip()


async def current_principal(request: Request, db: DbDep,
                            authorization: Annotated[str | None, Header()] = None) -> Principal:
    # async: a cache hit (every poll after the first) costs no threadpool hop; a miss is one
    # indexed lookup by hash, short enough to run on the loop
    key = bearer_token(authorization)
    if key is None:
        raise HTTPException(401, "missing API key: send 'Authorization: Bearer <key>'",
                            headers={"WWW-Authenticate": "Bearer"})
    cache = request.app.state.key_cache
    principal = cache.get(key)
    if principal is None:
        with db.read() as s:
            principal = lookup(s, key)
        if principal is None:
            raise HTTPException(401, "invalid or revoked API key", headers={"WWW-Authenticate": "Bearer"})
        cache.put(key, principal)
    return principal


CurrentKey = Annotated[Principal, Depends(current_principal)]


def require(principal: Principal, scope: str, project: str | None = None) -> None:
    if not principal.has(scope):
        raise HTTPException(403, f"this key ({principal.name!r}) lacks the {scope!r} scope needed for this call")
    if project is not None and not principal.sees(project):
        # its own projects named: a misspelt project name reads as a wrong key otherwise
        raise HTTPException(403, f"this key ({principal.name!r}) is not allowed on project {project!r}; it may use "
                                 f"{', '.join(map(repr, principal.projects)) or 'none (their projects were deleted)'}")


def require_every_project(principal: Principal, doing: str) -> None:
    """An admin key on every project, for what spans them (`doing` says what): one limited to
    projects is their lead's."""
    require(principal, "admin")
    if principal.projects is not None:
        raise HTTPException(403, f"this key ({principal.name!r}) is limited to projects {list(principal.projects)}; "
                                 f"{doing} needs an admin key on every project")


def get_project(session: Session, name: str, *, for_update: bool = False) -> Project:
    q = select(Project).where(Project.name == name)
    project = session.scalars(q.with_for_update() if for_update else q).first()
    if project is None:
        raise HTTPException(404, f"no project named {name!r}; create it with POST /api/v1/projects")
    return project


def visible(q, session: Session, key: Principal, project: str | None, project_id_column):
    """Limit a listing query to one project (when named) or to the projects the key may see."""
    if project is not None:
        return q.where(project_id_column == get_project(session, project).id)
    if key.projects is not None:
        return q.where(Project.name.in_(key.projects))
    return q
