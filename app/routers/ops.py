"""Liveness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from e4p import __version__

from ..deps import DbDep, SettingsDep
from ..metrics import REGISTRY
from ..workers import count_alive_probe

router = APIRouter(tags=["operations"])


@router.get("/healthz")
async def healthz(db: DbDep, settings: SettingsDep) -> dict:
    """The API and its database are up; `workers`: the worker processes alive (0: queued jobs wait);
    `version`: the server's e4p."""
    # async, the probe inline: a liveness check should not queue behind the threadpool
    try:
        workers = count_alive_probe(db, settings.lease_seconds)  # also the database's probe
    except Exception as e:
        raise HTTPException(503, f"database unreachable: {e}") from None
    return {"status": "ok", "workers": workers, "version": __version__}


# HEAD as well: uptime monitors (UptimeRobot's default) and `curl -I` ask with it, and a 405 reads as
# down. Outside the schema: one route with both methods gives both one operation id
router.add_api_route("/healthz", healthz, methods=["HEAD"], include_in_schema=False)


@router.get("/metrics")
def metrics() -> Response:
    """Prometheus metrics: requests and latencies by route, jobs by status, upload bytes, workers alive."""
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)
