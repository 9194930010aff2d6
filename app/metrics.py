"""Prometheus metrics: requests, latencies, upload bytes, and queue depth read at scrape time."""

from __future__ import annotations

import json
import logging
import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily

API_PREFIX = "/api/v1"
REGISTRY = CollectorRegistry()
REQUESTS = Counter("e4p_http_requests_total", "HTTP requests", ["method", "route", "status"], registry=REGISTRY)
LATENCY = Histogram("e4p_http_request_seconds", "HTTP request latency", ["method", "route"], registry=REGISTRY,
                    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30))
UPLOAD_BYTES = Counter("e4p_upload_bytes_total", "Bytes received in dataset uploads", registry=REGISTRY)


class QueueCollector:
    """Jobs by status and the workers alive, counted when Prometheus scrapes (two cheap queries)."""

    def __init__(self, db, lease_seconds: float):
        self.db, self.lease_seconds = db, lease_seconds

    def collect(self):
        from sqlalchemy import func, select

        from .models import JOB_STATUSES, Job
        from .workers import count_alive

        g = GaugeMetricFamily("e4p_jobs", "Jobs by status", labels=["status"])
        with self.db.read() as s:
            counts = dict(s.execute(select(Job.status, func.count()).group_by(Job.status)).all())
            alive = count_alive(s, self.db, self.lease_seconds)
        for st in JOB_STATUSES:
            g.add_metric([st], counts.get(st, 0))
        yield g
        # 0 while jobs are queued is the alert: nothing will run them
        yield GaugeMetricFamily("e4p_workers_alive", "Worker processes seen within a lease", value=alive)


access_log = logging.getLogger("e4p.http")


SLOW_READ_SECONDS = 1.0


class RequestRecorder:
    """Counts and times a request; writes the access log as `access_log` says ("changes": all but
    successful GET/HEAD requests faster than a second)."""

    def __init__(self, access_log: str = "changes"):
        self.log_all, self.log_none = access_log == "all", access_log == "off"
        # each series found once: prometheus_client's labels() checks and joins the labels on every call
        # (6 % of a fast poll's CPU under cProfile); there are as many as routes × methods × statuses
        self._series: dict = {}

    def record(self, method: str, path: str, route: str, status: int, elapsed: float) -> None:
        if (series := self._series.get((method, route, status))) is None:
            series = self._series[method, route, status] = (REQUESTS.labels(method, route, str(status)),
                                                            LATENCY.labels(method, route))
        series[0].inc()
        series[1].observe(elapsed)
        quiet_read = method in ("GET", "HEAD") and status < 400 and elapsed < SLOW_READ_SECONDS
        if not self.log_none and (self.log_all or not quiet_read) and access_log.isEnabledFor(logging.INFO):
            access_log.info(json.dumps({"event": "request", "method": method, "path": path, "route": route,
                                        "status": status, "ms": round(elapsed * 1000, 2)}))


class MetricsMiddleware:
    """Pure ASGI (no BaseHTTPMiddleware): it must not buffer streamed upload bodies.

    Records every request the app's layers answer (app/fastpoll.py records the polls it answers
    before them).
    """

    def __init__(self, app, access_log: str = "changes"):
        self.app = app
        self.recorder = RequestRecorder(access_log)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}

        async def _send(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, _send)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            # FastAPI may report an included router's route without its prefix
            if scope["path"].startswith(API_PREFIX) and not route.startswith(API_PREFIX) and route != "unmatched":
                route = API_PREFIX + route
            self.recorder.record(scope["method"], scope["path"], route, status["code"], time.perf_counter() - start)
