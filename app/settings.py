"""All configuration: one pydantic-settings class read from `E4P_` variables."""

from __future__ import annotations

import importlib.util
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="E4P_", extra="ignore")

    data_dir: Path = Path("./var")
    database_url: str | None = None  # default: SQLite in the data folder
    admin_key: str | None = None  # bootstrap admin key instead of a generated one
    max_upload_bytes: int = Field(20 * 2**30, gt=0)
    lease_seconds: float = Field(30.0, gt=0)
    heartbeat_seconds: float = Field(2.0, gt=0)
    poll_seconds: float = Field(0.5, gt=0)  # 0 or less: an idle worker claiming in a busy loop
    max_attempts: int = Field(3, ge=1)
    worker_nice: int = Field(10, ge=0, le=19)  # worker processes run at this niceness, below the API
    # CPU threads of each job process (torch, OpenMP, BLAS); 0: the CPUs this process may use
    # shared among the job processes, at least 1 (worker.runner.job_threads)
    job_threads: int = Field(0, ge=0)
    plugins: str = ""  # comma-separated modules that register extra job kinds
    log_level: Literal["CRITICAL", "ERROR", "WARNING", "INFO", "DEBUG"] = "INFO"
    # which requests get a JSON access-log line: "all"; "changes" (the default: everything
    # but fast successful reads, since a station polling every second would otherwise
    # write a line a second each; /metrics counts every request either way); "off"
    access_log: Literal["all", "changes", "off"] = "changes"
    # an open tus upload that receives no bytes for this long is removed with its part file (the
    # tus expiration extension): an abandoned multi-GB upload would otherwise hold its disk forever
    upload_expiry_hours: float = Field(168.0, gt=0)
    # the path a reverse proxy serves e4p under (https://lab.example/e4p/ → "/e4p"): the URLs the
    # server hands out (a tus upload's Location, the API docs' schema) carry it
    root_path: str = ""

    @field_validator("log_level", mode="before")
    @classmethod
    def _level_name(cls, v):
        v = v.strip().upper() if isinstance(v, str) else v
        return "WARNING" if v == "WARN" else v  # logging's own alias

    @model_validator(mode="after")
    def _heartbeats_within_a_lease(self) -> "Settings":
        # a lease that runs out between two heartbeats takes every job from a healthy worker
        if self.heartbeat_seconds >= self.lease_seconds:
            raise ValueError(f"E4P_HEARTBEAT_SECONDS ({self.heartbeat_seconds:g}) must be below E4P_LEASE_SECONDS "
                             f"({self.lease_seconds:g}): a job's lease would run out between heartbeats and the "
                             "job be taken from the worker running it")
        return self

    @field_validator("plugins")
    @classmethod
    def _importable(cls, v: str) -> str:
        # a misspelt module, or one off PYTHONPATH, was a traceback from the API's startup after serve
        # had printed the dashboard's address, and a worker restarting its job processes for good.
        # Found, not imported: a plugin may import what the API process must not load (torch)
        for name in filter(None, (m.strip() for m in v.split(","))):
            try:
                found = importlib.util.find_spec(name) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                raise ValueError(f"no module {name!r} to import: a plugin is a module on PYTHONPATH or installed, "
                                 "named as `import` names it (my_lab.e4p_kinds)")
        return v

    @field_validator("root_path")
    @classmethod
    def _a_path(cls, v: str) -> str:
        v = v.strip().rstrip("/")
        if v and (not v.startswith("/") or "//" in v or not v.isascii() or any(c in v for c in "?#% ")):
            raise ValueError(f"{v!r} is not a path: give the path the proxy serves e4p under, as /e4p "
                             "(no scheme or host, no query)")
        return v

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, v: Path) -> Path:
        return v.expanduser().resolve()

    @field_validator("database_url")
    @classmethod
    def _normalise_url(cls, v: str | None) -> str | None:
        # accept the URLs people paste: postgres:// and postgresql:// mean psycopg 3 here
        if v and v.startswith("postgres://"):
            v = "postgresql://" + v[len("postgres://"):]
        if v and v.startswith("postgresql://"):
            v = "postgresql+psycopg://" + v[len("postgresql://"):]
        return v or None

    @property
    def db_url(self) -> str:
        return self.database_url or f"sqlite:///{self.data_dir / 'e4p.sqlite3'}"

    @property
    def tmp_dir(self) -> Path:
        return self.data_dir / "tmp"

    @property
    def scratch_dir(self) -> Path:
        """The job processes' scratch (an archive unpacked to be read), a folder each; kept apart
        from tmp/, which the API empties when it starts, even while a worker's job reads from it."""
        return self.data_dir / "scratch"

    @property
    def uploads_dir(self) -> Path:
        return self.data_dir / "uploads"

    @property
    def blobs_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def runs_dir(self) -> Path:
        return self.data_dir / "runs"

    def ensure_dirs(self) -> None:
        for d in (self.data_dir, self.tmp_dir, self.uploads_dir, self.blobs_dir, self.runs_dir):
            d.mkdir(parents=True, exist_ok=True)


def settings_problems(e: ValidationError) -> list[str]:
    """One line per bad setting, named by its environment variable (pydantic's own text names
    the field and quotes the model)."""
    lines = []
    for err in e.errors():
        msg = err["msg"].removeprefix("Value error, ")
        if err["loc"]:
            name = "E4P_" + str(err["loc"][0]).upper()
            lines.append(f"{name}={err.get('input')!s}: {msg}")
        else:
            lines.append(msg)
    return lines


@lru_cache
def get_settings() -> Settings:
    return Settings()
