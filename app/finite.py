"""JSON without NaN or Infinity, which JSON does not have.

A number a client sent as Python's json writes it, or a diverged training's loss,
reached a JSON column and then every answer that carried it: Starlette's
JSONResponse raises on one (a 500 on every later read of the row) and PostgreSQL's
json type refuses one (the row is never written). Both now write null, as
pydantic's own serialisation already does.
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """`value` with every non-finite float in it replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def dumps(value: Any) -> str:
    """json.dumps for the database's JSON columns: non-finite floats as null."""
    try:  # the common case costs one encode
        return json.dumps(value, allow_nan=False)
    except ValueError:
        return json.dumps(finite(value), allow_nan=False)
