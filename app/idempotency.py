"""Idempotency-Key: a retried POST gets the first answer back instead of acting twice."""

from __future__ import annotations

import hashlib
import json
from datetime import timedelta
from typing import Annotated, Callable

from fastapi import Header
from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .db import Database
from .models import IdempotencyRecord
from .responses import JSONResponse

# How long a key's first answer is kept for its retries: a client retries within minutes (e4p.client
# backs off to 10 s between tries). Kept forever, every POST's answer (an upload's, with the dataset's
# statistics) grew the table without end.
KEEP_HOURS = 24

IdempotencyKey = Annotated[str | None, Header(max_length=200, description=(
    "any unique string; a retry of this POST with the same key within a day gets the first answer back"))]


def fingerprint(*parts) -> str:
    """What makes two POSTs to one route the same request (their bodies, as parsed), hashed."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _stored(route: str, request: str | None) -> str:
    return route if request is None else f"{route} #{request}"


def replay(db: Database, key_id: int, key: str | None, route: str,
           gone: Callable[[Session, dict], bool] | None = None, request: str | None = None) -> JSONResponse | None:
    """The first answer to this key's POST, or None to act on it. `request` (a `fingerprint` of
    the body) tells a retry from another request sent with the same key: that one is a 422, as
    the IETF's Idempotency-Key draft asks. A station that sent one fixed key with every POST got
    its first job back for each later one, and nothing else was queued.

    `gone(session, body)` says whether what that answer described has been deleted since: then
    the record is dropped and the POST acts anew. A station that keys an upload by its file's
    digest, uploading it again after the dataset was deleted, was told the deleted dataset still
    existed, and nothing was stored."""
    if not key:
        return None
    with db.read() as s:
        rec = s.get(IdempotencyRecord, (key_id, key))
        same = rec is not None and rec.route == _stored(route, request)
        stale = same and gone is not None and gone(s, rec.body)
    if rec is None:
        return None
    first_route = rec.route.partition(" #")[0]
    if first_route != route:
        return JSONResponse({"detail": f"Idempotency-Key {key!r} was already used for {first_route}; "
                                       "use a new key for a different request"}, status_code=422)
    if not same:
        return JSONResponse({"detail": f"Idempotency-Key {key!r} was already used for another {route} (a "
                                       "different body); send a new key with each request, and the same "
                                       "one only with a retry of it"}, status_code=422)
    if stale:
        with db.write() as s:
            s.execute(delete(IdempotencyRecord).where(IdempotencyRecord.key_id == key_id,
                                                      IdempotencyRecord.key == key))
        return None
    return JSONResponse(rec.body, status_code=rec.status_code, headers={"Idempotent-Replayed": "true"})


def remember(db: Database, key_id: int, key: str | None, route: str, status: int, body: dict,
             request: str | None = None) -> None:
    if not key:
        return
    try:
        with db.write() as s:
            s.add(IdempotencyRecord(key_id=key_id, key=key, route=_stored(route, request), status_code=status,
                                    body=body))
    except IntegrityError:
        pass  # a concurrent retry stored the same answer first


def forget_old(db: Database) -> int:
    """The periodic sweep: drop the answers kept longer than KEEP_HOURS. Returns how many."""
    with db.write() as s:
        cutoff = db.now() - timedelta(hours=KEEP_HOURS)
        return s.execute(delete(IdempotencyRecord).where(IdempotencyRecord.created_at < cutoff)).rowcount
