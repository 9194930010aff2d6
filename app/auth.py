"""API keys: random, shown once, stored as SHA-256 hashes, with scopes and project limits.

Scopes: `read` (every GET in its projects), `upload` (datasets and uploads in
its projects), `admin` (keys, projects, jobs; implies the others). An admin key
limited to projects is their lead's: it manages only keys limited to (some of)
them, and what spans the server (another project, the workers) is not its own.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from .db import db_now
from .models import ApiKey, Project

SCOPES = ("read", "upload", "admin")


def hash_key(key: str) -> str:
    # keys carry 256 random bits, so a fast unsalted hash is enough to make a leaked table useless
    return hashlib.sha256(key.encode()).hexdigest()


def create_key(session: Session, name: str, scopes: list[str], projects: list[str] | None = None,
               key: str | None = None) -> tuple[str, ApiKey]:
    bad = [s for s in scopes if s not in SCOPES]
    if bad or not scopes:
        raise ValueError(f"scopes must be a non-empty subset of {list(SCOPES)}, got {scopes}")
    scopes = list(dict.fromkeys(scopes))
    if projects is not None:
        if not projects:  # a key that may see no project can do nothing: a list emptied by mistake
            raise ValueError("projects must name at least one project; leave it out for a key on every project")
        projects = list(dict.fromkeys(projects))
        # a misspelt project made a key that could do nothing, and said nothing
        have = set(session.scalars(select(Project.name)))
        if missing := [p for p in projects if p not in have]:
            raise ValueError(f"no project named {', '.join(map(repr, missing))} (the projects are "
                             f"{sorted(have)}); create it first, or name an existing one")
    key = key or "e4p_" + secrets.token_urlsafe(32)
    row = ApiKey(name=name, prefix=key[:10], key_hash=hash_key(key), scopes=list(scopes), projects=projects)
    session.add(row)
    session.flush()
    return key, row


def revoke_key(session: Session, key_id: int) -> bool:
    row = session.get(ApiKey, key_id)
    if row is None or row.revoked_at is not None:
        return False
    row.revoked_at = db_now(session)
    return True


@dataclass(frozen=True)
class Principal:
    key_id: int
    name: str
    scopes: frozenset[str]
    projects: tuple[str, ...] | None

    def has(self, scope: str) -> bool:
        return "admin" in self.scopes or scope in self.scopes

    def sees(self, project: str) -> bool:
        return self.projects is None or project in self.projects

    def manages(self, projects: list[str] | None) -> bool:
        """Whether this key may make, list or revoke a key limited to `projects` (None: every
        project): a key limited to projects hands out, and takes back, no more than they."""
        return self.projects is None or (projects is not None and set(projects) <= set(self.projects))


def lookup(session: Session, key: str) -> Principal | None:
    row = session.scalars(select(ApiKey).where(ApiKey.key_hash == hash_key(key))).first()
    if row is None or row.revoked_at is not None:
        return None
    return Principal(row.id, row.name, frozenset(row.scopes), tuple(row.projects) if row.projects is not None else None)


ENV_ADMIN = "admin (E4P_ADMIN_KEY)"


def bootstrap_admin(session: Session, settings) -> tuple[str | None, list[int]]:
    """Ensure an admin key exists. Returns a newly generated key (to print once) or None, and the
    ids of the keys a changed E4P_ADMIN_KEY revoked.

    With E4P_ADMIN_KEY set, that key is made the admin key if it is not stored yet, and replaces
    the one set before it: rotating a leaked key by the variable left the leaked one valid. One
    revoked is refused (ValueError), not brought back (it was a duplicate key, an IntegrityError).
    """
    if settings.admin_key:
        digest = hash_key(settings.admin_key)
        row = session.scalars(select(ApiKey).where(ApiKey.key_hash == digest)).first()
        if row is not None and row.revoked_at is not None:
            raise ValueError(f"E4P_ADMIN_KEY is key {row.id} ({row.name!r}), which was revoked: set E4P_ADMIN_KEY "
                             "to a new key, or unset it for a generated one")
        if row is None:
            create_key(session, ENV_ADMIN, ["admin"], key=settings.admin_key)
        before = session.scalars(select(ApiKey).where(ApiKey.name == ENV_ADMIN, ApiKey.key_hash != digest,
                                                      ApiKey.revoked_at.is_(None))).all()
        for k in before:
            k.revoked_at = db_now(session)
        return None, [k.id for k in before]
    if session.scalars(select(ApiKey).where(ApiKey.revoked_at.is_(None))).first() is not None:
        return None, []
    key, _ = create_key(session, "admin (bootstrap)", ["admin"])
    return key, []
