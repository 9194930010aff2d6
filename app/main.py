"""Build the FastAPI app: settings, database, middleware, routers, dashboard."""

from __future__ import annotations

import asyncio
import json
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from sqlalchemy.exc import OperationalError

from e4p import __version__
from e4p.data.errors import disk_full
from worker.registry import load_plugins

from .bodylimit import JsonBodyLimit
from . import idempotency
from .db import Database
from .fastpoll import JobPollFastPath
from .keycache import KeyCache
from .metrics import REGISTRY, MetricsMiddleware, QueueCollector
from .responses import JSONResponse
from .routers import datasets, jobs, keys, ops, projects, results, runs, uploads
from .routers.common import media_type
from .settings import Settings, get_settings

log = logging.getLogger("e4p.api")
STATIC = Path(__file__).parent / "static"


def _first_line(e: OperationalError) -> str:
    """The driver's own message, without SQLAlchemy's SQL echo and background link."""
    return str(e.orig or e).splitlines()[0]


async def _sweep_every(db: Database, settings: Settings) -> None:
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
            log.warning(json.dumps({"event": "upload_expiry_error", "error": _first_line(e)}))
        except Exception:
            log.exception(json.dumps({"event": "upload_expiry_error"}))
        await asyncio.sleep(period)


DASHBOARD_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; "
                               "form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"}


class ServedUnder:
    """e4p behind a reverse proxy that serves it under a path (E4P_ROOT_PATH, e.g. /e4p), whether the
    proxy strips the path off (nginx `proxy_pass http://e4p:8000/;`) or passes it on. Outermost,
    it takes the path off, so that the middlewares see the API's own paths either way;
    `UnderItsPath`, innermost, puts it back with ASGI's root_path, from which the routes and static
    files are found and the URLs the server hands out are made. Without them a tus upload's
    Location pointed past the proxy: the client sent its chunks, and its key, to whatever the host
    serves at /api/v1, and the dashboard's links and its API calls went there too."""

    def __init__(self, app, prefix: str):
        self.app, self.prefix = app, prefix

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        path, prefix = scope["path"], self.prefix
        if path == prefix and scope["type"] == "http":  # the dashboard's relative links need its slash
            query = scope.get("query_string", b"").decode("latin-1")
            await RedirectResponse(prefix + "/" + (f"?{query}" if query else ""), status_code=308)(scope, receive, send)
            return
        if path.startswith(prefix + "/"):
            raw = scope.get("raw_path") or b""  # still percent-encoded; the prefix is plain ASCII
            scope = {**scope, "path": path[len(prefix):],
                     "raw_path": raw[len(prefix):] if raw.startswith(prefix.encode() + b"/") else raw}
        await self.app(scope, receive, send)


class UnderItsPath:
    """The proxy's path put back in front of the API's own path, as ASGI has it (see ServedUnder)."""

    def __init__(self, app, prefix: str):
        self.app, self.prefix = app, prefix

    async def __call__(self, scope, receive, send):
        if scope["type"] in ("http", "websocket"):
            scope = {**scope, "root_path": self.prefix, "path": self.prefix + scope["path"],
                     "raw_path": self.prefix.encode() + (scope.get("raw_path") or scope["path"].encode())}
        await self.app(scope, receive, send)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.ensure_dirs()
    load_plugins(settings.plugins)
    db = Database(settings.db_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        sweep = asyncio.create_task(_sweep_every(db, settings))
        yield
        sweep.cancel()
        db.dispose()

    # FastAPI's /docs would load Swagger UI from a CDN, blank on a lab network without internet
    app = FastAPIOffline(title="e4p", version=__version__, lifespan=lifespan, default_response_class=JSONResponse,
                         description="ε4P as a service: upload pt/pm/tm datasets, diagnose flow-time admission "
                                     "boundaries, train admission-controlled policies.")
    app.state.settings, app.state.db, app.state.key_cache = settings, db, KeyCache()
    collector = QueueCollector(db, settings.lease_seconds)
    app.state.collector = collector
    for old in list(getattr(REGISTRY, "_e4p_collectors", [])):
        REGISTRY.unregister(old)
    REGISTRY.register(collector)
    REGISTRY._e4p_collectors = [collector]
    if settings.root_path:
        app.add_middleware(UnderItsPath, prefix=settings.root_path)  # innermost: routes see the path
    app.add_middleware(JobPollFastPath)  # inside the metrics: fast-path polls are counted too
    app.add_middleware(uploads.TusResumableOnEveryAnswer)
    app.add_middleware(MetricsMiddleware, access_log=settings.access_log)
    app.add_middleware(JsonBodyLimit)  # a body too large is refused before anything reads it
    if settings.root_path:
        app.add_middleware(ServedUnder, prefix=settings.root_path)  # outermost: the path all others see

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
                              "error": _first_line(exc)}))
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

    for r in (projects.router, datasets.router, uploads.router, jobs.router, results.router, runs.router,
              keys.router, keys.whoami_router, ops.router):
        app.include_router(r, prefix="/api/v1")
    app.include_router(ops.router)  # /healthz and /metrics at the root too, where probes look

    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.api_route("/", methods=["GET", "HEAD"], include_in_schema=False)
    def dashboard() -> FileResponse:
        # the page holds an admin's key (sessionStorage): nothing but its own files may run in it,
        # nothing may frame it, and no other site learns its address
        return FileResponse(STATIC / "index.html", headers=DASHBOARD_HEADERS)

    return app
