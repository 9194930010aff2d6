"""The service's JSON response: a non-finite float goes out as null (app/finite.py)."""

from __future__ import annotations

from typing import Any

from fastapi.responses import JSONResponse as _Stock

from .finite import finite


class JSONResponse(_Stock):
    def render(self, content: Any) -> bytes:
        try:  # the common case costs one encode, as before
            return super().render(content)
        except ValueError:
            return super().render(finite(content))
