"""`describe`: re-read a stored dataset and recompute its description and statistics."""

from __future__ import annotations

from app.episodes import held_elsewhere, record_prints
from app.models import Dataset
from e4p.data import scan

from .common import blob_path, load_dataset, project_keys


def run(ctx) -> dict:
    ds, project = load_dataset(ctx, ctx.params["dataset_id"])
    ctx.progress(0.1, f"reading dataset {ds.id} ({ds.size_bytes} bytes)")
    desc, _ = scan(blob_path(ctx, ds), project_keys(project), horizon=project.action_horizon,
                   workdir=ctx.scratch, task_index=ds.task_index)
    ctx.check()
    d = desc.to_dict()
    held = {}
    # idempotent: a re-run after a crash overwrites the same fields with the same values
    with ctx.db.write() as s:
        row = s.get(Dataset, ds.id)
        if row is not None:
            row.n_episodes, row.n_frames, row.features, row.stats = desc.n_episodes, desc.n_frames, desc.features, d
            record_prints(s, row, desc.episode_prints)  # a dataset stored before the prints were gets its own
            # which, stored before the prints were, may hold recordings another dataset holds too
            held = held_elsewhere(s, row.project_id, desc.episode_prints, but=row.id)
    also = [{"dataset_id": i, "episodes": len(pairs)} for i, pairs in sorted(held.items())]
    message = f"{desc.n_episodes} episodes, {desc.n_frames} frames"
    if also:
        message += "".join(f"; {a['episodes']} of them also in dataset {a['dataset_id']}" for a in also)
        message += " (stored before uploads were checked for them: delete one of the two copies)"
    ctx.progress(1.0, message)
    return {"dataset_id": ds.id, "description": d, "also_held_by": also}
