"""Request and response bodies of the public HTTP contract."""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_serializer, field_validator, model_validator

from e4p.data import Keys

from .models import iso

NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,99}$"
Source = Literal["pt", "pm", "tm"]


class Out(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    @field_serializer("*", when_used="json", check_fields=False)
    def _times(self, v: Any):
        # timestamps are stored as naive UTC; say so on the wire
        return iso(v) if isinstance(v, datetime) else v


class ProjectCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="letters, digits, '_', '.', '-'; starts with a letter or digit",
                      json_schema_extra={"pattern": NAME_PATTERN})
    action_key: str = Field("action", min_length=1, max_length=200)
    context_keys: list[str] = Field(default_factory=lambda: ["observation.state"], max_length=32)
    action_horizon: int = Field(50, ge=1, le=1000)
    sigma: float = Field(0.05, gt=0, lt=0.5)
    n_flow_times: int = Field(24, ge=2, le=256)
    auto_diagnose: bool = True

    @field_validator("name", mode="before")
    @classmethod
    def _name(cls, v):
        # said in words: pydantic's own message quoted the regular expression at a new user
        if isinstance(v, str) and not re.fullmatch(NAME_PATTERN, v):
            raise ValueError(f"a project name is 1 to 100 letters, digits, '_', '.' or '-', starting with a letter "
                             f"or digit (it is part of the API's paths); got {v!r}")
        return v

    @model_validator(mode="after")
    def _keys(self) -> ProjectCreate:
        Keys(self.action_key, tuple(self.context_keys))  # its ValueError is a 422 naming the problem
        return self


class ProjectUpdate(BaseModel):
    """What a project's settings may become; the name stays (keys and stations use it)."""

    model_config = ConfigDict(extra="forbid")
    action_key: str | None = Field(None, min_length=1, max_length=200)
    context_keys: list[str] | None = Field(None, max_length=32)
    action_horizon: int | None = Field(None, ge=1, le=1000)
    sigma: float | None = Field(None, gt=0, lt=0.5)
    n_flow_times: int | None = Field(None, ge=2, le=256)
    auto_diagnose: bool | None = None


class ProjectOut(Out):
    id: int
    name: str
    action_key: str
    context_keys: list[str]
    action_horizon: int
    sigma: float
    n_flow_times: int
    auto_diagnose: bool
    created_at: datetime


class DatasetTask(BaseModel):
    task_index: int
    task: str | None = None  # LeRobot's name for it (meta/tasks.jsonl or tasks.parquet), where the data names it
    episodes: int


class DatasetOut(Out):
    id: int
    project: str
    source: str
    name: str
    sha256: str
    size_bytes: int
    format: str
    n_episodes: int
    n_frames: int
    features: dict
    stats: dict
    task_index: int | None = None  # given at upload to a file without a task_index column
    fps: float | None = None  # frames per second (meta/info.json or the timestamps); None where not known
    # the tasks its demos show, as the policy's context numbers them (after any renumbering at upload);
    # [] without task_index (and for a dataset described before tasks were listed: `describe` it again).
    # At most 1000 of them: stats.n_tasks says how many it shows
    tasks: list[DatasetTask] = []
    created_by: int | None = None  # the id of the key that uploaded it
    created_at: datetime


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: str = Field(min_length=1, max_length=40)
    params: dict = Field(default_factory=dict)
    priority: int = Field(0, ge=-1000, le=1000)
    max_attempts: int | None = Field(None, ge=1, le=20)

    @field_validator("params")
    @classmethod
    def _finite(cls, v: dict) -> dict:
        # Python's json (httpx's, requests') writes NaN and Infinity; a job stored with one ran on
        # it (loss_weights' ∞ passed `>= 0`) and its poll could not be answered
        def walk(x, where: str) -> None:
            if isinstance(x, float) and not math.isfinite(x):
                raise ValueError(f"{where} is {x}: every number in a job's params must be finite")
            for k, y in (x.items() if isinstance(x, dict) else enumerate(x) if isinstance(x, list) else ()):
                walk(y, f"{where}.{k}" if isinstance(x, dict) else f"{where}[{k}]")

        walk(v, "params")
        return v


class JobOut(Out):
    id: int
    project: str | None = None
    kind: str
    status: str
    params: dict
    progress: float
    message: str
    attempts: int
    max_attempts: int
    worker_id: str | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    result: dict | None
    error: str | None
    cancel_requested: bool


class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)
    scopes: list[Literal["read", "upload", "admin"]] = Field(min_length=1)
    projects: list[str] | None = None


class KeyOut(Out):
    id: int
    name: str
    prefix: str
    scopes: list[str]
    projects: list[str] | None
    created_at: datetime
    revoked_at: datetime | None
