"""The API's answers to what a route raised and did not answer itself: every error a JSON
`{"detail": ...}` a person can act on, never a traceback."""

from __future__ import annotations

import json
import logging

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from sqlalchemy.exc import OperationalError

from e4p.data.errors import disk_full

from .responses import JSONResponse
from .routers.common import media_type
from .settings import Settings

log = logging.getLogger("e4p.api")


def first_line(e: OperationalError) -> str:
    """The driver's own message, without SQLAlchemy's SQL echo and background link."""
    return str(e.orig or e).splitlines()[0]


def add_error_handlers(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(Exception)
    async def _unhandled(request: Request, exc: Exception):
        log.exception(json.dumps({"event": "unhandled", "path": request.url.path}))
        return JSONResponse({"detail": "internal error; the server logged it and is still serving"}, status_code=500)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        # curl -d '{"name": "atx"}' without -H 'Content-Type: application/json' sends the JSON as form
        # data, which FastAPI leaves a string: "Input should be a valid dictionary" told no one why
        media = media_type(request.headers.get("content-type"))
        if media != "application/json" and any(e.get("type") == "model_attributes_type" and tuple(e["loc"]) == ("body",)
                                               for e in exc.errors()):
            return JSONResponse({"detail": f"this endpoint takes a JSON body, and this one came as "
                                           f"{media or 'no Content-Type'}: send it with Content-Type: application/json "
                                           "(curl -H 'Content-Type: application/json' -d '{...}')"}, status_code=415)
        # FastAPI's own answer, through the response that writes a NaN the client sent (and the
        # error echoes back) as null: the stock one raised on it, a 500 for a 422
        return JSONResponse({"detail": jsonable_encoder(exc.errors())}, status_code=422)

    @app.exception_handler(OperationalError)
    async def _database_away(request: Request, exc: OperationalError):
        # PostgreSQL restarting or failing over, SQLite locked past its busy timeout: the request may
        # simply be sent again, which a 500 did not say (and each one logged a traceback)
        log.error(json.dumps({"event": "database_unavailable", "path": request.url.path,
                              "error": first_line(exc)}))
        return JSONResponse({"detail": "the server's database is unavailable for the moment; nothing was changed, "
                                       "try again shortly"}, status_code=503, headers={"Retry-After": "5"})

    # its own handler, not the catch-all above: that one answers and then re-raises to uvicorn,
    # which drops the connection under a client still sending, so the client saw "connection
    # reset" rather than the answer
    @app.exception_handler(OSError)
    async def _os_error(request: Request, exc: OSError):
        if not disk_full(exc):
            return await _unhandled(request, exc)
        # an upload (or its unpacking) that filled the disk: its files are removed already
        log.error(json.dumps({"event": "disk_full", "path": request.url.path, "data_dir": str(settings.data_dir),
                              "error": str(exc)}))
        return JSONResponse({"detail": f"the server's disk is full ({exc.strerror}): nothing of this request was "
                                       "kept; free space in the server's data folder, then send it again"},
                            status_code=507)
