"""API keys (admin): create (shown once), list, revoke."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from sqlalchemy import select

from ..auth import create_key, revoke_key
from ..deps import RowId, CurrentKey, DbDep, ReadSession, require
from ..idempotency import IdempotencyKey, fingerprint, remember, replay
from ..models import ApiKey
from ..schemas import KeyCreate, KeyOut

router = APIRouter(prefix="/keys", tags=["keys"])


@router.post("", status_code=201)
def new_key(body: KeyCreate, key: CurrentKey, db: DbDep, idempotency_key: IdempotencyKey = None) -> dict:
    """Create a key; the response is the only time its secret is shown."""
    require(key, "admin")
    if not key.manages(body.projects):  # else a project's lead could make itself a key on every project
        raise HTTPException(403, f"this key ({key.name!r}) is limited to projects {list(key.projects)}: the keys "
                                 "it makes must be limited to them too (give projects, some of those)")
    asked = fingerprint(body.model_dump())
    if (replayed := replay(db, key.key_id, idempotency_key, "POST /keys", request=asked)) is not None:
        return replayed
    with db.write() as s:
        try:
            secret, row = create_key(s, body.name, list(body.scopes), body.projects)
        except ValueError as e:  # a project that does not exist
            raise HTTPException(422, str(e)) from None
        out = KeyOut.model_validate(row).model_dump(mode="json")
    # a retry must not make a second key, and its answer cannot be kept: it holds the secret,
    # stored nowhere in plain text. The retry learns which key the first try made instead.
    remember(db, key.key_id, idempotency_key, "POST /keys", 409, {"detail": (
        f"this request already created key {row.id} ({body.name!r}), whose secret was shown only in the "
        f"answer to it; if that answer was lost, revoke key {row.id} and create another")}, request=asked)
    return {**out, "key": secret}


@router.get("", response_model=list[KeyOut])
def list_keys(key: CurrentKey, session: ReadSession) -> list[ApiKey]:
    """The keys this admin key manages (never their secrets)."""
    require(key, "admin")
    return [k for k in session.scalars(select(ApiKey).order_by(ApiKey.id)) if key.manages(k.projects)]


@router.post("/{key_id}/revoke", response_model=KeyOut)
def revoke(key_id: RowId, request: Request, key: CurrentKey, db: DbDep) -> ApiKey:
    """Revoke a key: it is refused (401) from then on, within the servers' 5 s key cache."""
    require(key, "admin")
    with db.write() as s:
        row = s.get(ApiKey, key_id)
        if row is None:
            raise HTTPException(404, f"no key with id {key_id}")
        if not key.manages(row.projects):  # the server's own admin key, or another project's
            raise HTTPException(403, f"this key ({key.name!r}) is limited to projects {list(key.projects)}: it may "
                                     f"revoke only keys limited to them, and key {key_id} is not")
        revoke_key(s, key_id)
        row = s.get(ApiKey, key_id)
    request.app.state.key_cache.clear()
    return row


whoami_router = APIRouter(tags=["keys"])


@whoami_router.get("/whoami")
def whoami(key: CurrentKey) -> dict:
    """The calling key's name, scopes and projects (the dashboard hides what it may not do)."""
    return {"id": key.key_id, "name": key.name, "scopes": sorted(key.scopes),
            "projects": list(key.projects) if key.projects is not None else None}
