"""ORM models (SQLAlchemy 2, typed). One schema for SQLite and Postgres via Alembic."""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column


def utcnow() -> datetime:
    # naive UTC throughout: SQLite has no time zones and compares timestamps as text
    return datetime.now(timezone.utc).replace(tzinfo=None)


def iso(v: datetime | None) -> str | None:
    """A stored (naive UTC) timestamp as the API shows it: ISO 8601 with 'Z'."""
    return v.isoformat() + "Z" if v is not None else None


class Base(DeclarativeBase):
    pass


# The ids the API shows (keys, projects, datasets, jobs, curves, boundaries, runs) are never given
# again once deleted, as PostgreSQL's sequences never give them: without AUTOINCREMENT SQLite gave the
# newest row's id, deleted, to the next row, so a station's dataset 10, a lab's run 4, a boundary's
# provenance, named another row after a deletion.
NEVER_REUSED = {"sqlite_autoincrement": True}

SOURCES = ("pt", "pm", "tm")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")


class ApiKey(Base):
    __tablename__ = "api_keys"
    __table_args__ = NEVER_REUSED
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    prefix: Mapped[str] = mapped_column(String(16))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    scopes: Mapped[list] = mapped_column(JSON)
    projects: Mapped[list | None] = mapped_column(JSON, nullable=True)  # None: every project
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class Project(Base):
    __tablename__ = "projects"
    __table_args__ = NEVER_REUSED
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    action_key: Mapped[str] = mapped_column(String(200), default="action")
    context_keys: Mapped[list] = mapped_column(JSON)
    action_horizon: Mapped[int] = mapped_column(Integer, default=50)
    sigma: Mapped[float] = mapped_column(Float, default=0.05)
    n_flow_times: Mapped[int] = mapped_column(Integer, default=24)
    auto_diagnose: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Dataset(Base):
    __tablename__ = "datasets"
    __table_args__ = (UniqueConstraint("project_id", "source", "sha256", name="uq_dataset_content"), NEVER_REUSED)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    source: Mapped[str] = mapped_column(String(2))
    name: Mapped[str] = mapped_column(String(300))
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    format: Mapped[str] = mapped_column(String(40))
    n_episodes: Mapped[int] = mapped_column(Integer)
    n_frames: Mapped[int] = mapped_column(BigInteger)
    features: Mapped[dict] = mapped_column(JSON)
    stats: Mapped[dict] = mapped_column(JSON)
    # the task given at upload to a file without a task_index column (None: the file's own, or none)
    task_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class EpisodePrint(Base):
    """One episode of a dataset by its print (`e4p.data.prints`): what finds its frames when they are
    uploaded again in other bytes (another packaging, a collection holding an earlier session)."""

    __tablename__ = "episode_prints"
    # the lookup an upload makes: its prints among the project's
    __table_args__ = (Index("ix_episode_prints_project_digest", "project_id", "digest"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"), index=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    episode: Mapped[int] = mapped_column(BigInteger)  # its episode_index in the dataset's file
    digest: Mapped[str] = mapped_column(String(32))


class Upload(Base):
    """A tus resumable upload; its bytes live in uploads/<id>.part until finished."""

    __tablename__ = "uploads"
    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"))
    source: Mapped[str] = mapped_column(String(2))
    name: Mapped[str] = mapped_column(String(300))
    filename: Mapped[str] = mapped_column(String(300))
    task_index: Mapped[int | None] = mapped_column(Integer, nullable=True)
    length: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(10), default="open")  # open | finished | failed
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id", ondelete="SET NULL"), nullable=True)
    error: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    created_by: Mapped[int | None] = mapped_column(ForeignKey("api_keys.id", ondelete="SET NULL"), nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (Index("ix_jobs_claim", "status", "priority", "id"), NEVER_REUSED)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int | None] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True,
                                                   nullable=True)
    kind: Mapped[str] = mapped_column(String(40))
    status: Mapped[str] = mapped_column(String(10), default="queued")
    params: Mapped[dict] = mapped_column(JSON, default=dict)
    priority: Mapped[int] = mapped_column(Integer, default=0)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    worker_id: Mapped[str | None] = mapped_column(String(100), nullable=True)
    lease_expires_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str] = mapped_column(Text, default="")
    result: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)


class Worker(Base):
    """A worker process's presence: written when it starts and every heartbeat while it lives (idle or
    running a job), removed when it stops cleanly. One not seen for a lease is gone (killed, machine lost)."""

    __tablename__ = "workers"
    id: Mapped[str] = mapped_column(String(100), primary_key=True)  # the worker id jobs record
    host: Mapped[str] = mapped_column(String(255))
    pid: Mapped[int] = mapped_column(Integer)
    kinds: Mapped[list] = mapped_column(JSON)  # the job kinds it claims
    job_id: Mapped[int | None] = mapped_column(Integer, nullable=True)  # the job it runs now
    started_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    seen_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow, index=True)


class IdempotencyRecord(Base):
    """The first answer to a POST carrying an Idempotency-Key, replayed on retries."""

    __tablename__ = "idempotency"
    key_id: Mapped[int] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), primary_key=True)
    key: Mapped[str] = mapped_column(String(200), primary_key=True)
    route: Mapped[str] = mapped_column(String(300))
    status_code: Mapped[int] = mapped_column(Integer)
    body: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Curve(Base):
    """A diagnostic curve (AUC(t) for pm, reliance for tm) with its bands, one per producing job."""

    __tablename__ = "curves"
    __table_args__ = (UniqueConstraint("job_id", "kind", name="uq_curve_job"), NEVER_REUSED)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(10))  # auc | reliance
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True)
    data: Mapped[dict] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Boundary(Base):
    """One version of t_pm or t_tm, with the exact inputs it came from. Never updated
    but for `stale`; the current boundary is the newest of its kind."""

    __tablename__ = "boundaries"
    __table_args__ = (UniqueConstraint("job_id", "kind", name="uq_boundary_job"), NEVER_REUSED)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(4))  # t_pm | t_tm
    value: Mapped[float] = mapped_column(Float)
    ci_low: Mapped[float | None] = mapped_column(Float, nullable=True)
    ci_high: Mapped[float | None] = mapped_column(Float, nullable=True)
    sigma: Mapped[float | None] = mapped_column(Float, nullable=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), nullable=True)
    curve_id: Mapped[int | None] = mapped_column(ForeignKey("curves.id", ondelete="SET NULL"), nullable=True)
    run_id: Mapped[int | None] = mapped_column(Integer, nullable=True)  # the probed policy, for t_tm
    dataset_ids: Mapped[list] = mapped_column(JSON)
    settings: Mapped[dict] = mapped_column(JSON)
    warnings: Mapped[list] = mapped_column(JSON, default=list)
    stale: Mapped[bool] = mapped_column(Boolean, default=False)
    computed_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)


class Run(Base):
    """A training run: the windows it used, π, where they came from, curves, checkpoint, evaluations."""

    __tablename__ = "runs"
    __table_args__ = NEVER_REUSED
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("jobs.id", ondelete="SET NULL"), unique=True,
                                               nullable=True)
    purpose: Mapped[str] = mapped_column(String(20), default="train")  # train | probe (pt-only, for t_tm)
    status: Mapped[str] = mapped_column(String(10), default="running")  # running | succeeded | stopped | failed
    admission: Mapped[str] = mapped_column(String(20))
    windows: Mapped[dict] = mapped_column(JSON)
    pi: Mapped[dict] = mapped_column(JSON, default=dict)
    loss_weights: Mapped[dict] = mapped_column(JSON, default=dict)
    boundary_ids: Mapped[dict] = mapped_column(JSON, default=dict)
    dataset_ids: Mapped[dict] = mapped_column(JSON)
    config: Mapped[dict] = mapped_column(JSON)
    step: Mapped[int] = mapped_column(Integer, default=0)
    t_histograms: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    t_ranges: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    checkpoint_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    checkpoint_size: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    evaluation: Mapped[dict] = mapped_column(JSON, default=dict)  # evaluate job id -> figures
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(DateTime, nullable=True)

    def no_checkpoint(self) -> str:
        """Why there are no weights to use: one still training has none yet, one that failed never will."""
        if self.status == "failed":
            return f"run {self.id} failed before it had a checkpoint (job {self.job_id}'s error says why)"
        return f"run {self.id} has no checkpoint yet (status {self.status})"

    def trained_on(self, dataset_ids) -> list[int]:
        """Which of these pt datasets the run trained on: an action error scored on them is its fit
        to its own episodes (said by `evaluate` and warned of by `runs compare`)."""
        return sorted(set(dataset_ids) & set((self.dataset_ids or {}).get("pt") or []))


class RunMetric(Base):
    __tablename__ = "run_metrics"
    __table_args__ = (UniqueConstraint("run_id", "step", name="uq_metric_step"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    step: Mapped[int] = mapped_column(Integer)
    loss: Mapped[float] = mapped_column(Float)
    val_loss: Mapped[float | None] = mapped_column(Float, nullable=True)
    lr: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[datetime] = mapped_column(DateTime, default=utcnow)
