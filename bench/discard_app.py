"""A bare ASGI app that reads a request body and throws it away: the benches' floor.

Served by the same uvicorn (same event loop and HTTP parser as `e4p serve`), it
measures what receiving the bytes alone costs on this machine, before any
writing, hashing or validation, so the upload bench can show how much of `cp`'s
speed is left for the rest; a GET (no body) gets its fixed answer at once, which
is the poll bench's floor for any app on this uvicorn.
"""

from __future__ import annotations


async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    size, more = 0, True
    while more:
        message = await receive()
        size += len(message.get("body", b""))
        more = message.get("more_body", False)
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-type", b"application/json")]})
    await send({"type": "http.response.body", "body": b'{"n_bytes": %d}' % size})
