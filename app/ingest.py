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
        raise DatasetError(f"this dataset has {say(*got)} but project {project.name!r}'s datasets have {say(*have)}; "
                           "every source of a project must share one layout (add or drop task_index, or check "
                           "the project's context_keys)", file=label)


def blob_lock(sha256: str) -> str:
    return f"blob:{sha256}"


def ingest(db: Database, settings: Settings, project: Project, source: str, name: str, temp: Path, sha256: str,
           size: int, key_id: int | None, *, on_created=None, label: str | None = None) -> Ingested:
    """Validate `temp` and record it as a dataset of `project`; the same bytes for
    the same project and source return the existing dataset. Raises DatasetError
    (nothing kept) when the file is not a valid dataset. `temp` is consumed."""
    store = BlobStore(settings)
    try:
        existing = find_existing(db, project.id, source, sha256)
        if existing is not None:
            return Ingested(existing, False)
        flushed = store.flush_soon(temp)
        desc, _ = scan(temp, Keys(project.action_key, tuple(project.context_keys)), horizon=project.action_horizon,
                       workdir=settings.tmp_dir, max_unpacked_bytes=max(settings.max_upload_bytes, 1) * 4,
                       label=label or name)
        check_layout(db, project, desc, label or name)
        flushed.result()  # the file is on disk before its row can say so
        row = Dataset(project_id=project.id, source=source, name=name, sha256=sha256, size_bytes=size,
                      format=desc.format, n_episodes=desc.n_episodes, n_frames=desc.n_frames,
                      features=desc.features, stats=desc.to_dict(), created_by=key_id)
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
            return Ingested(existing, False)
        return Ingested(row, True)
    finally:
        temp.unlink(missing_ok=True)


def dataset_out(ds: Dataset, project_name: str) -> dict:
    from .schemas import DatasetOut

    return DatasetOut.model_validate({**{c: getattr(ds, c) for c in DatasetOut.model_fields if c != "project"},
                                      "project": project_name}).model_dump(mode="json")


__all__ = ["DatasetError", "Ingested", "blob_lock", "dataset_out", "find_existing", "ingest"]
