"""What handlers share: loading a project's datasets as e4p chunks."""

from __future__ import annotations

from app.models import Dataset, Project
from app.storage import BlobStore
from e4p.data import Keys

from ..runner import JobFailed


def project_keys(project: Project) -> Keys:
    return Keys(project.action_key, tuple(project.context_keys))


def load_dataset(ctx, dataset_id: int) -> tuple[Dataset, Project]:
    with ctx.db.read() as s:
        ds = s.get(Dataset, dataset_id)
        if ds is None:
            raise JobFailed(f"dataset {dataset_id} no longer exists")
        return ds, s.get(Project, ds.project_id)


def blob_path(ctx, ds: Dataset):
    return BlobStore(ctx.settings).path_for(ds.sha256)
