"""The job poll, `GET /api/v1/jobs/{id}`, answered in front of the whole app.

Every station polls its jobs about once a second, so this one call is most of
the service's traffic. The layers in front of a route cost more than the poll
itself (an indexed read): Starlette's error middleware, FastAPI's OpenTelemetry
check (it reads the environment on every request), the JSON body cap, the
metrics, the tus header, then FastAPI's route matching and dependency solving.
Answered here, before all of them, a poll costs about half the CPU it took
behind the metrics and the body cap (docs/benchmarks.md). It records itself in
the metrics and the access log as the middleware would; what it leaves out is
FastAPI's native OpenTelemetry instrumentation, for the polls it answers.

Only the plain success is answered here, by the same query (`poll_job`), the
same key cache and the same checks as the route; any other case (no key or one
not yet cached, a key that may not read the job, no such job, a malformed id, a
request with a body, the database away, any error) is passed on to the app,
whose route gives the documented answer.
"""

from __future__ import annotations

import re
import time

from fastapi import FastAPI

from .deps import MAX_ROW_ID, bearer_token, require
from .metrics import RequestRecorder
from .responses import render_json
from .routers.jobs import poll_job

PATH = r"/api/v1/jobs/([1-9][0-9]{0,18})"
ROUTE = "/api/v1/jobs/{job_id}"  # the route's label in the metrics
# a GET's body is never read, but one declared is the JSON body cap's to judge (bodylimit.py)
BODY_HEADERS = (b"content-length", b"transfer-encoding")


class JobPollFastPath:
    def __init__(self, state, root_path: str = "", access_log: str = "changes"):
        self.state = state  # the app's: its database and key cache
        # behind a proxy that passes its path on (rootpath.ServedUnder), the poll's path comes under it
        self.path = re.compile(f"(?:{re.escape(root_path)})?{PATH}" if root_path else PATH)
        self.recorder = RequestRecorder(access_log)

    async def answered(self, scope, send) -> bool:
        """Answer `scope` if it is a plain poll with a cached key (True); False leaves it to the app."""
        if scope["type"] != "http" or scope["method"] != "GET" or scope["query_string"]:
            return False
        m = self.path.fullmatch(scope["path"])
        if m is None:
            return False
        start = time.perf_counter()
        body = self._answer(scope["headers"], int(m[1]))
        if body is None:
            return False
        # the headers Starlette's JSONResponse gives, in its order
        await send({"type": "http.response.start", "status": 200,
                    "headers": [(b"content-length", str(len(body)).encode()), (b"content-type", b"application/json")]})
        await send({"type": "http.response.body", "body": body})
        self.recorder.record("GET", scope["path"], ROUTE, 200, time.perf_counter() - start)
        return True

    def _answer(self, headers, job_id: int) -> bytes | None:
        if job_id > MAX_ROW_ID:
            return None
        authorization = None
        for name, value in headers:
            if name == b"authorization" and authorization is None:  # the first, as the route reads it
                authorization = value
            elif name in BODY_HEADERS:
                return None
        token = bearer_token(authorization.decode("latin-1")) if authorization is not None else None
        principal = self.state.key_cache.get(token) if token else None
        if principal is None:
            return None
        try:  # the route's own checks, so the two cannot drift
            require(principal, "read")  # before the read: a key without the scope costs no query
            out = poll_job(self.state.db, job_id)
            if out is None:
                return None
            require(principal, "read", out["project"])
            return render_json(out)
        # a refusal, the database away (a 503), or anything else: the route meets it again and answers
        # it as every error is answered, where here, in front of the error middleware, it would be a bare 500
        except Exception:
            return None


class AnsweringPollsFirst(FastAPI):
    """The app, with its `fast_poll` given the first look at every request."""

    fast_poll: JobPollFastPath

    async def __call__(self, scope, receive, send):
        if not await self.fast_poll.answered(scope, send):
            await super().__call__(scope, receive, send)


def answer_polls_first(app: FastAPI, fast_poll: JobPollFastPath) -> None:
    """Put `fast_poll` in front of `app`, FastAPI's own layers included.

    A middleware, however added, comes after FastAPI's `__call__` (its OpenTelemetry check) and
    Starlette's error middleware; a wrapper around the app would not be the app the CLI, the tests
    and uvicorn are given. fastapi_offline builds the app by a function, not a class one could
    derive from, so the app is given this subclass of FastAPI, which adds only `__call__`."""
    app.__class__ = AnsweringPollsFirst
    app.fast_poll = fast_poll
