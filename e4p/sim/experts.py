"""Scripted demonstrators, one per source, and the recording that makes pm imprecise.

The expert is the same for every source: fly straight to the pre-insertion
point above the socket, then descend vertically. What differs is what the
data-collection device records:

- `pt` (teleoperation on the robot): the commanded targets, exactly.
- `pm` (a UMI-like handheld device, see `PmKnobs`): the same motion recorded
  with a per-episode calibration offset, high-frequency jitter and a small
  latency, each a multiple of the task's clearance. The marker is seen
  exactly; it is the device's own pose that is off, so a recorded insertion
  lands `offset` away from the marker.
- `tm`: the precise expert on the `plug` task.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ..data import Frames
from .tasks import Conditions, Envs, Task


@dataclass(frozen=True)
class PmKnobs:
    """pm's imprecision, in multiples of the task's clearance.

    offset: std of the per-episode calibration offset (both axes), applied to
        the recorded peg position and actions alike.
    jitter: std of independent per-frame noise on the recorded actions.
    latency: the recorded actions lag the observations by the time the peg
        takes to travel `latency` clearances at full speed (fractional frames,
        linearly interpolated).
    """

    offset: float = 2.0
    jitter: float = 1.0
    latency: float = 1.0

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"PmKnobs.{k} must be a non-negative number, got {v!r}")


def expert_targets(task: Task, envs: Envs) -> np.ndarray:
    """The scripted policy's next position target for every environment."""
    p = envs.pos
    pre = np.stack([envs.socket, np.full(envs.n, task.approach_y)], -1)
    aligned = (np.abs(p[:, 0] - envs.socket) < 0.2 * task.clearance) & (p[:, 1] < task.approach_y + 0.2 * task.clearance)
    d = pre - p
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    approach = p + d * np.minimum(1.0, task.max_step / np.maximum(norm, 1e-12))
    descend = np.stack([envs.socket, p[:, 1] - task.descend_step], -1)
    return np.where(aligned[:, None], descend, approach)


def rollout_expert(task: Task, marker, start, distractors, rng: np.random.Generator):
    """Run the expert on a batch; returns per-episode (observations, targets, success)."""
    envs = Envs(task, marker, start, distractors, rng)
    obs, act, live = [], [], []
    while not envs.done.all():
        alive = ~envs.done
        o, a = envs.observe(), expert_targets(task, envs)
        obs.append(o), act.append(a), live.append(alive)
        envs.step(a)
    obs, act, live = np.stack(obs, 1), np.stack(act, 1), np.stack(live, 1)
    return [(obs[i, live[i]], act[i, live[i]]) for i in range(envs.n)], envs.success.copy()


def _lagged(actions: np.ndarray, lag: float) -> np.ndarray:
    """actions(t - lag) by linear interpolation; the first action before the start."""
    t = np.arange(len(actions)) - lag
    return np.stack([np.interp(t, np.arange(len(actions)), actions[:, j]) for j in range(actions.shape[1])], -1)


def demonstrations(task: Task, source: str, n_episodes: int, conditions: Conditions, seed: int,
                   pm: PmKnobs | None = None) -> Frames:
    """`n_episodes` successful demonstrations of `task` as recorded by `source`'s device.

    Episodes the expert fails (rare: actuation noise at the slot) are dropped
    and replaced, as a collector discards failed takes.
    """
    if source not in ("pt", "pm", "tm"):
        raise ValueError(f"source must be pt, pm or tm, got {source!r}")
    if n_episodes < 1:
        raise ValueError("n_episodes must be at least 1")
    rng = np.random.default_rng(seed)
    knobs = pm or PmKnobs()
    episodes: list[tuple[np.ndarray, np.ndarray]] = []
    while len(episodes) < n_episodes:
        need = n_episodes - len(episodes)
        marker, start, distract = conditions.sample(need + 4, rng)
        eps, ok = rollout_expert(task, marker, start, distract, rng)
        episodes += [e for e, s in zip(eps, ok) if s][:need]
    acts, ctxs = [], []
    c = task.clearance
    for obs, act in episodes:
        obs, act = obs.copy(), act.copy()
        if source == "pm":
            offset = rng.normal(0, knobs.offset * c, 2)
            act = _lagged(act, knobs.latency * c / task.max_step) + offset
            act = act + rng.normal(0, knobs.jitter * c, act.shape)
            obs[:, :2] += offset
        acts.append(act), ctxs.append(obs)
    lengths = [len(a) for a in acts]
    return Frames(np.concatenate(acts).astype(np.float32), np.concatenate(ctxs).astype(np.float32),
                  np.repeat(np.arange(n_episodes), lengths).astype(np.int64),
                  np.concatenate([np.arange(n) for n in lengths]).astype(np.int64))
