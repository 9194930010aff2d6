"""The job poll, `GET /api/v1/jobs/{id}`, answered in front of FastAPI.

Every station polls its jobs about once a second, so this one call is most of
the service's traffic. FastAPI's route matching and dependency solving cost
more than the poll itself (an indexed read): answering it here, before the
router, serves ~2× the polls per core. Only the plain success is answered
here, by the same query (`poll_job`) and the same key cache as the route; any
other case (no key or one not yet cached, a key that may not read the job, no
such job, a malformed id, the database away) is passed on to the route, which
gives the documented answer.
"""

from __future__ import annotations

import re
from types import SimpleNamespace

from fastapi import HTTPException
from sqlalchemy.exc import OperationalError

from .deps import MAX_ROW_ID, bearer_token, require
from .responses import JSONResponse
from .routers.jobs import poll_job

PATH = re.compile(r"/api/v1/jobs/([1-9][0-9]{0,18})")


# what the metrics middleware reads from scope["route"] to label a request
ROUTE = SimpleNamespace(path="/api/v1/jobs/{job_id}")


class JobPollFastPath:
    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["method"] == "GET" and not scope["query_string"]:
            m = PATH.fullmatch(scope["path"])
            if m is not None and (response := self._answer(scope, int(m[1]))) is not None:
                scope["route"] = ROUTE
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)

    def _answer(self, scope, job_id: int) -> JSONResponse | None:
        if job_id > MAX_ROW_ID:
            return None
        state = scope["app"].state
        token = bearer_token(dict(scope["headers"]).get(b"authorization", b"").decode("latin-1"))
        principal = state.key_cache.get(token) if token else None
        if principal is None:
            return None
        try:  # the route's own checks, so the two cannot drift
            require(principal, "read")  # before the read: a key without the scope costs no query
            out = poll_job(state.db, job_id)
            if out is None:
                return None
            require(principal, "read", out["project"])
        except (HTTPException, OperationalError):  # the database away: the route answers that too (503)
            return None
        return JSONResponse(out)
