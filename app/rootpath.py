"""Serving e4p under a reverse proxy's path (E4P_ROOT_PATH)."""

from __future__ import annotations

from fastapi.responses import RedirectResponse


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
