"""A cap on the bodies of every request that is not an upload, enforced before FastAPI reads them.

FastAPI reads and parses a JSON body before it solves the route's dependencies, the API key
among them: without a cap, anyone who can reach the port could make the server hold a body as
large as they care to send (300 MB took the process from 0.37 to 1.25 GB before its 401). Every
JSON body the API takes is small (the largest, reliance curves, is three lists of at most 1024
numbers); the dataset uploads, one-shot and tus, stream to disk under E4P_MAX_UPLOAD_BYTES.
"""

from __future__ import annotations

import json
import re

from fastapi import HTTPException

# the routes whose bodies are datasets: streamed to disk by their handlers, under their own limit
UPLOAD_PATHS = re.compile(r"/api/v1/(projects/[^/]+/datasets|uploads(/[^/]*)?)")

JSON_BODY_LIMIT = 1 << 20  # bytes; a thousand times the largest body any route takes


class JsonBodyLimit:
    def __init__(self, app, limit: int = JSON_BODY_LIMIT):
        self.app, self.limit = app, limit
        self.detail = (f"the request body is over {limit} bytes, more than any call but a dataset upload takes; "
                       "a dataset goes to POST /api/v1/projects/{project}/datasets or to /api/v1/uploads")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or UPLOAD_PATHS.fullmatch(scope["path"]):
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await self._refuse(send)  # before a byte of it is read
        seen = 0

        async def limited():  # a chunked body, or one longer than it said: counted as it comes
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise HTTPException(413, self.detail)  # FastAPI passes it on as the answer
            return message

        await self.app(scope, limited, send)

    async def _refuse(self, send) -> None:
        body = json.dumps({"detail": self.detail}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})
