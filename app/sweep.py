"""The API's periodic housekeeping: expired tus uploads and old Idempotency-Key answers."""

from __future__ import annotations

import asyncio
import json
import logging

from sqlalchemy.exc import OperationalError

from . import idempotency
from .db import Database
from .errors import first_line
from .routers import uploads
from .settings import Settings

log = logging.getLogger("e4p.api")


async def sweep_every(db: Database, settings: Settings) -> None:
    """Remove expired tus uploads now and then (at start, then a quarter of the expiry
    period apart, at most an hour): a station that gives up never asks for its upload again.
    Idempotency-Key answers older than a day go in the same sweep."""
    period = min(3600.0, max(1.0, settings.upload_expiry_hours * 3600 / 4))
    while True:
        try:
            if n := await asyncio.to_thread(uploads.expire_uploads, db, settings):
                log.info(json.dumps({"event": "uploads_expired", "count": n,
                                     "after_hours": settings.upload_expiry_hours}))
            await asyncio.to_thread(idempotency.forget_old, db)
        except OperationalError as e:  # the database away for a moment: try again next time
            log.warning(json.dumps({"event": "upload_expiry_error", "error": first_line(e)}))
        except Exception:
            log.exception(json.dumps({"event": "upload_expiry_error"}))
        await asyncio.sleep(period)
