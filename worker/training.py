"""A training run described as plain data (a spec), run in this process or under torchrun.

The spec names dataset files, not database rows, so the same function runs
inside a worker and inside each `torchrun` rank (worker/ddp_train.py).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from e4p.admission import AdmissionWindows
from e4p.data import Keys, read_chunks
from e4p.train import TrainConfig, TrainResult, train_policy


def split_validation(chunks, fraction: float, seed: int):
    """Hold out whole pt episodes for the validation loss (none when there are too few)."""
    episodes = np.unique(chunks.episode)
    n_val = int(round(fraction * len(episodes)))
    if fraction <= 0 or len(episodes) < 2 or n_val < 1:
        return chunks, None
    n_val = min(n_val, len(episodes) - 1)
    val_eps = np.random.default_rng(seed).permutation(episodes)[:n_val]
    is_val = np.isin(chunks.episode, val_eps)
    return chunks.subset(np.flatnonzero(~is_val)), chunks.subset(np.flatnonzero(is_val))


def execute(spec: dict, *, callback=None, should_stop=None) -> TrainResult:
    keys = Keys(spec["action_key"], tuple(spec["context_keys"]))
    sources = {s: read_chunks(paths, keys, spec["horizon"], task_index=spec["task_index"][s],
                              workdir=spec.get("workdir"))
               for s, paths in spec["paths"].items()}
    sources["pt"], val = split_validation(sources["pt"], spec["val_fraction"], spec["seed"])
    cfg = TrainConfig(steps=spec["steps"], batch_size=spec["batch_size"], lr=spec["lr"], seed=spec["seed"],
                      time_law=spec["time_law"], checkpoint_every=spec["checkpoint_every"],
                      log_every=spec["log_every"], val_every=spec["log_every"] * 4)
    return train_policy(sources, AdmissionWindows(spec["windows"]), config=cfg,
                        source_weights=spec.get("source_weights"), loss_weights=spec.get("loss_weights"), val=val,
                        checkpoint=spec["checkpoint"], callback=callback, should_stop=should_stop)


def summary(res: TrainResult) -> dict:
    return {"windows": res.windows, "pi": res.pi, "loss_weights": res.loss_weights, "step": res.step,
            "stopped": res.stopped, "t_histograms": res.t_histograms, "t_ranges": res.t_ranges,
            "final_loss": res.losses[-1][1] if res.losses else None,
            "final_val_loss": res.val_losses[-1][1] if res.val_losses else None}


def checkpoint_step(path: str | Path) -> int:
    """The step a resumable checkpoint was saved at (0 when there is none)."""
    p = Path(path)
    if not p.exists():
        return 0
    return int(torch.load(p, map_location="cpu", weights_only=False)["step"])


def write_json(path: str | Path, obj) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(obj))
    os.replace(tmp, path)
