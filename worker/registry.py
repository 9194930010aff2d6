"""Job kinds by name: how to check a kind's params (in the API, cheaply) and
where its handler lives (imported only by the worker, which pays for torch).

Plugins add kinds by calling `register` from a module named in E4P_PLUGINS.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable

from sqlalchemy.orm import Session


class ParamError(ValueError):
    """Bad job params: the API answers 422 with this message (409 when `conflict`)."""

    def __init__(self, message: str, *, conflict: bool = False):
        super().__init__(message)
        self.conflict = conflict


Validator = Callable[[Session, Any, dict], dict]  # (session, project, params) -> cleaned params


@dataclass(frozen=True)
class JobKind:
    name: str
    handler: str  # "module:function", imported lazily by the worker
    validate: Validator
    needs_project: bool = True

    def load(self) -> Callable:
        mod, fn = self.handler.split(":")
        return getattr(importlib.import_module(mod), fn)


KINDS: dict[str, JobKind] = {}


def register(kind: JobKind) -> JobKind:
    KINDS[kind.name] = kind
    return kind


def load_plugins(spec: str) -> None:
    for name in filter(None, (s.strip() for s in spec.split(","))):
        importlib.import_module(name)


def get_kind(name: str) -> JobKind:
    if name not in KINDS:
        raise ParamError(f"unknown job kind {name!r}; known kinds: {sorted(KINDS)}")
    return KINDS[name]


# the built-in kinds register themselves
from . import kinds  # noqa: E402,F401
