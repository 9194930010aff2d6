"""What handlers share: loading datasets as e4p chunks, storing diagnoses idempotently."""

from __future__ import annotations

from sqlalchemy import delete

from app.boundaries import current
from app.models import Boundary, Curve, Dataset, Project
from app.storage import BlobStore, not_in_data_folder
from e4p.data import Chunks, Keys, read_chunks

from ..kinds import source_dataset_ids
from ..runner import JobFailed


def project_keys(project: Project) -> Keys:
    return Keys(project.action_key, tuple(project.context_keys))


def load_project(ctx) -> Project:
    with ctx.db.read() as s:
        p = s.get(Project, ctx.project_id)
    if p is None:
        raise JobFailed("the job's project no longer exists")
    return p


def load_dataset(ctx, dataset_id: int) -> tuple[Dataset, Project]:
    with ctx.db.read() as s:
        ds = s.get(Dataset, dataset_id)
        if ds is None:
            raise JobFailed(f"dataset {dataset_id} no longer exists")
        return ds, s.get(Project, ds.project_id)


def stored(ctx, sha256: str, what: str):
    """The path of a blob this job reads, or a JobFailed that says why it is not there."""
    path = BlobStore(ctx.settings).path_for(sha256)
    if not path.exists():
        raise JobFailed(not_in_data_folder(what, "worker", ctx.settings))
    return path


def blob_path(ctx, ds: Dataset):
    return stored(ctx, ds.sha256, f"dataset {ds.id}'s file")


def resolve_ids(ctx, project: Project, source: str, ids: list[int] | None) -> list[int]:
    """The given ids, or every dataset of `source` in the project now."""
    with ctx.db.read() as s:
        if ids is None:
            ids = source_dataset_ids(s, project, source)
        missing = [i for i in ids if s.get(Dataset, i) is None]
    if missing:
        raise _deleted(missing)
    if not ids:
        raise JobFailed(f"project {project.name!r} has no {source} dataset")
    return ids


def _deleted(ids: list[int]) -> JobFailed:
    return JobFailed(f"dataset(s) {ids} were deleted after the job was queued: queue it again (its datasets "
                     "are chosen when it is queued)")


def dataset_files(ctx, ids: list[int]) -> tuple[list[str], list[int | None]]:
    """The datasets' blob paths, and the task each was given at upload (see e4p.data.open_batches)."""
    with ctx.db.read() as s:
        rows = [s.get(Dataset, i) for i in ids]
    # a train or evaluate job names its datasets when queued: one deleted since failed on None's
    # sha256 (an AttributeError, retried to the last attempt)
    if missing := [i for i, d in zip(ids, rows) if d is None]:
        raise _deleted(missing)
    return [str(blob_path(ctx, d)) for d in rows], [d.task_index for d in rows]


def load_chunks(ctx, project: Project, ids: list[int]) -> Chunks:
    paths, tasks = dataset_files(ctx, ids)
    return read_chunks(paths, project_keys(project), project.action_horizon, task_index=tasks,
                       workdir=ctx.scratch)


def progress_hook(ctx, lo: float, hi: float):
    """An e4p progress callback mapped into [lo, hi] of the job, which also honours cancel."""

    def report(fraction: float, message: str) -> None:
        ctx.check()
        ctx.progress(lo + (hi - lo) * fraction, message)

    return report


def store_diagnosis(ctx, project: Project, curve_kind: str, curve: dict, boundary: dict) -> tuple[int, int]:
    """Replace this job's curve and boundary (a re-run after a crash never duplicates them).

    The boundary is stale from the start where it read all of a source's datasets and that
    source's datasets changed while it ran: an upload marks the boundary it finds stale, but
    this newer one, read without it, then became the current one. So is a t_pm read with another
    σ than the project's now (changed while the job waited or ran, or given in its params)."""
    with ctx.db.write() as s:
        s.execute(delete(Boundary).where(Boundary.job_id == ctx.job_id))
        s.execute(delete(Curve).where(Curve.job_id == ctx.job_id))
        c = Curve(project_id=project.id, kind=curve_kind, job_id=ctx.job_id, data=curve)
        s.add(c)
        s.flush()
        changed = any(source_dataset_ids(s, project, src) != sorted(ids) for src, ids in boundary["dataset_ids"].items()
                      if ctx.params.get(f"{src}_dataset_ids") is None)
        if boundary.get("sigma") is not None:
            changed = changed or boundary["sigma"] != s.get(Project, project.id).sigma
        b = Boundary(project_id=project.id, job_id=ctx.job_id, curve_id=c.id, stale=changed, **boundary)
        s.add(b)
        s.flush()
        return c.id, b.id


def already_read(ctx, project: Project, kind: str, dataset_ids: dict, settings: dict) -> tuple[Boundary, dict] | None:
    """The current boundary and its curve, where an auto-diagnosis would only repeat it: not
    stale, read from these datasets with these settings. Uploads in a row queue a second
    diagnosis while the first runs, and the first, started after the last upload, read it too
    (a probe policy's training, for t_tm). A diagnosis asked for by name always runs."""
    if not ctx.params.get("auto"):
        return None
    with ctx.db.read() as s:
        b = current(s, project)[kind]
        if (b is None or b.stale or b.dataset_ids != dataset_ids
                or any((b.settings or {}).get(k) != v for k, v in settings.items())):
            return None
        c = s.get(Curve, b.curve_id) if b.curve_id is not None else None
        return (b, c.data) if c is not None else None
