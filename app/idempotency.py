"""Idempotency-Key: a retried POST gets the first answer back instead of acting twice."""

from __future__ import annotations

from typing import Annotated

from fastapi import Header
from fastapi.responses import JSONResponse
from sqlalchemy.exc import IntegrityError

from .db import Database
from .models import IdempotencyRecord

IdempotencyKey = Annotated[str | None, Header(max_length=200, description=(
    "any unique string; a retry of this POST with the same key gets the first answer back"))]


def replay(db: Database, key_id: int, key: str | None, route: str) -> JSONResponse | None:
    if not key:
        return None
    with db.read() as s:
        rec = s.get(IdempotencyRecord, (key_id, key))
    if rec is None:
        return None
    if rec.route != route:
        return JSONResponse({"detail": f"Idempotency-Key {key!r} was already used for {rec.route}; "
                                       "use a new key for a different request"}, status_code=422)
    return JSONResponse(rec.body, status_code=rec.status_code, headers={"Idempotent-Replayed": "true"})


def remember(db: Database, key_id: int, key: str | None, route: str, status: int, body: dict) -> None:
    if not key:
        return
    try:
        with db.write() as s:
            s.add(IdempotencyRecord(key_id=key_id, key=key, route=route, status_code=status, body=body))
    except IntegrityError:
        pass  # a concurrent retry stored the same answer first
