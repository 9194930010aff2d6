"""The service's JSON response: a non-finite float goes out as null (app/finite.py)."""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse as _Stock

from .finite import finite


def render_json(content: Any) -> bytes:
    """The body JSONResponse sends for `content`."""
    # Starlette's render reads nothing of its response: the fast poll (fastpoll.py) sends its body
    # without making one
    try:  # the common case costs one encode, as before
        return _Stock.render(None, content)
    except ValueError:
        return _Stock.render(None, finite(content))


class JSONResponse(_Stock):
    def render(self, content: Any) -> bytes:
        return render_json(content)
