"""A received file becomes a dataset: validate with e4p's readers, then store.

Shared by the one-shot upload and the tus upload, so both go through exactly
the same validation. Runs in a worker thread (it reads the whole file once,
while the file is flushed to disk beside it).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from e4p.data import DatasetError, Keys, scan

from .db import Database
from .models import Dataset, Project
from .settings import Settings
from .storage import BlobStore


@dataclass
class Ingested:
    dataset: Dataset
    created: bool


def find_existing(db: Database, project_id: int, source: str, sha256: str) -> Dataset | None:
    with db.read() as s:
        return s.scalars(select(Dataset).where(Dataset.project_id == project_id, Dataset.source == source,
                                               Dataset.sha256 == sha256)).first()


def check_layout(db: Database, project: Project, desc, label: str) -> None:
    """Every dataset of a project must share one action and context layout: the
    sources are trained and diagnosed together, chunk against chunk."""
    with db.read() as s:
        other = s.scalars(select(Dataset).where(Dataset.project_id == project.id).order_by(Dataset.id).limit(1)).first()
    if other is None:
        return
    have = (other.stats.get("action_dim"), other.stats.get("context_dim"), other.stats.get("has_task_index"))
    got = (desc.action_dim, desc.context_dim, desc.has_task_index)
    if have != got:
        def say(a, c, t):
            return f"{a} action values and {c} context values per frame ({'with' if t else 'without'} task_index)"
        fix = ("upload it with task_index=N, the task its demos show (the query parameter, tus metadata "
               "'task_index', or e4p upload --task-index)" if have[2] and not got[2] else
               "add or drop task_index, or check the project's context_keys")
        raise DatasetError(f"this dataset has {say(*got)} but project {project.name!r}'s datasets have {say(*have)}; "
                           f"every source of a project must share one layout: {fix}", file=label)


def default_task(db: Database, project: Project, source: str) -> int | None:
    """The task of a pt or pm file without a task_index column: the one task the
    project's pt datasets show, if they show exactly one. pm is the target task by
    definition, shown by another device (a UMI zarr has no task column): giving it any
    other index would let the source classifier tell pm from pt by the index alone."""
    if source == "tm":
        return None
    with db.read() as s:
        stats = s.scalars(select(Dataset.stats).where(Dataset.project_id == project.id, Dataset.source == "pt")).all()
    if not stats or not all(st.get("has_task_index") for st in stats):
        return None
    tasks = {v for st in stats for v in (st["context_stats"]["min"][-1], st["context_stats"]["max"][-1])}
    return int(tasks.pop()) if len(tasks) == 1 else None


def blob_lock(sha256: str) -> str:
    return f"blob:{sha256}"


def _same_task(ds: Dataset, task_index: int | None) -> Dataset:
    if task_index is not None and ds.task_index != task_index:
        given = (f"task_index {ds.task_index}" if ds.task_index is not None else
                 "its file's own task_index column" if ds.stats.get("has_task_index") else "no task_index")
        raise DatasetError(f"these bytes are already {ds.source} dataset {ds.id} of this project, with {given}; "
                           f"to give them task_index {task_index} instead, delete dataset {ds.id} first",
                           file=ds.name, column="task_index")
    return ds


def ingest(db: Database, settings: Settings, project: Project, source: str, name: str, temp: Path, sha256: str,
           size: int, key_id: int | None, *, on_created=None, label: str | None = None,
           task_index: int | None = None) -> Ingested:
    """Validate `temp` and record it as a dataset of `project`; the same bytes for
    the same project and source return the existing dataset. `task_index` is the
    task of a file without a task_index column (by default pt's, for pt and pm:
    `default_task`). Raises DatasetError (nothing kept) when the file is not a
    valid dataset. `temp` is consumed."""
    store = BlobStore(settings)
    label = label or name
    try:
        existing = find_existing(db, project.id, source, sha256)
        if existing is not None:
            return Ingested(_same_task(existing, task_index), False)
        flushed = store.flush_soon(temp)
        desc, _ = scan(temp, Keys(project.action_key, tuple(project.context_keys)), horizon=project.action_horizon,
                       workdir=settings.tmp_dir, max_unpacked_bytes=max(settings.max_upload_bytes, 1) * 4,
                       label=label, task_index=default_task(db, project, source) if task_index is None else task_index)
        if task_index is not None and desc.task_index is None:
            raise DatasetError("the file has its own task_index column; upload it without a task_index",
                               file=label, column="task_index")
        check_layout(db, project, desc, label)
        flushed.result()  # the file is on disk before its row can say so
        row = Dataset(project_id=project.id, source=source, name=name, sha256=sha256, size_bytes=size,
                      format=desc.format, n_episodes=desc.n_episodes, n_frames=desc.n_frames,
                      features=desc.features, stats=desc.to_dict(), task_index=desc.task_index, created_by=key_id)
        try:
            with db.write() as s:
                # the blob's lock, also taken by a delete of the last dataset holding these bytes:
                # either that delete counts this row, or the blob is already gone and placed again here
                db.lock(s, blob_lock(sha256))
                store.place(temp, sha256)
                s.add(row)
                s.flush()
                if on_created is not None:
                    on_created(s, project, row)
        except IntegrityError:
            # a concurrent retry of the same bytes won the race: answer with its row
            existing = find_existing(db, project.id, source, sha256)
            if existing is None:
                raise
            return Ingested(_same_task(existing, task_index), False)
        return Ingested(row, True)
    finally:
        temp.unlink(missing_ok=True)


def dataset_out(ds: Dataset, project_name: str) -> dict:
    from .schemas import DatasetOut

    return DatasetOut.model_validate({**{c: getattr(ds, c) for c in DatasetOut.model_fields if c != "project"},
                                      "project": project_name}).model_dump(mode="json")


__all__ = ["DatasetError", "Ingested", "blob_lock", "dataset_out", "default_task", "find_existing", "ingest"]
