"""Build the FastAPI app: settings, database, middleware, routers, dashboard."""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from e4p import __version__
from worker.registry import load_plugins

from .bodylimit import JsonBodyLimit
from .db import Database
from .errors import add_error_handlers
from .fastpoll import JobPollFastPath, answer_polls_first
from .keycache import KeyCache
from .metrics import REGISTRY, MetricsMiddleware, QueueCollector
from .responses import JSONResponse
from .rootpath import ServedUnder, UnderItsPath
from .routers import datasets, jobs, keys, ops, projects, results, runs, uploads
from .settings import Settings, get_settings
from .sweep import sweep_every

STATIC = Path(__file__).parent / "static"

DASHBOARD_HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; "
                               "form-action 'self'; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"}


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    settings.ensure_dirs()
    load_plugins(settings.plugins)
    db = Database(settings.db_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        sweep = asyncio.create_task(sweep_every(db, settings))
        yield
        sweep.cancel()
        db.dispose()

    # FastAPI's /docs would load Swagger UI from a CDN, blank on a lab network without internet
    app = FastAPIOffline(title="e4p", version=__version__, lifespan=lifespan, default_response_class=JSONResponse,
                         description="ε4P as a service: upload pt/pm/tm datasets, diagnose flow-time admission "
                                     "boundaries, train admission-controlled policies.")
    app.state.settings, app.state.db, app.state.key_cache = settings, db, KeyCache()
    answer_polls_first(app, JobPollFastPath(app.state, settings.root_path, settings.access_log))
    collector = QueueCollector(db, settings.lease_seconds)
    app.state.collector = collector
    for old in list(getattr(REGISTRY, "_e4p_collectors", [])):
        REGISTRY.unregister(old)
    REGISTRY.register(collector)
    REGISTRY._e4p_collectors = [collector]
    if settings.root_path:
        app.add_middleware(UnderItsPath, prefix=settings.root_path)  # innermost: routes see the path
    app.add_middleware(uploads.TusResumableOnEveryAnswer)
    app.add_middleware(MetricsMiddleware, access_log=settings.access_log)
    app.add_middleware(JsonBodyLimit)  # a body too large is refused before anything reads it
    if settings.root_path:
        app.add_middleware(ServedUnder, prefix=settings.root_path)  # outermost: the path all others see

    add_error_handlers(app, settings)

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
