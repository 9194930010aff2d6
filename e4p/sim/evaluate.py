"""Closed-loop evaluation of a policy on a simulated task: receding-horizon
execution of sampled action chunks, success rate with a Wilson interval."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np

from ..stats import wilson_interval
from .tasks import CONTEXT_NAMES, FULL, Conditions, Envs, Task

# raw contexts [B, k] -> raw action chunks [B, H, d]
ChunkPolicy = Callable[[np.ndarray], np.ndarray]


@dataclass
class Evaluation:
    task: str
    episodes: int
    successes: int
    success_rate: float
    ci_low: float
    ci_high: float
    contact_rate: float  # episodes that touched a wall
    timeout_rate: float  # episodes that ran out of steps without touching one
    mean_steps: float
    execute: int
    seed: int

    def to_dict(self) -> dict:
        return asdict(self)


def policy_sampler(policy, *, steps: int = 10, seed: int = 0) -> ChunkPolicy:
    """A `ChunkPolicy` from an e4p `FlowPolicy` (a fresh noise seed per call)."""
    calls = iter(range(1 << 30))

    def act(context: np.ndarray) -> np.ndarray:
        return policy.sample(context, steps=steps, seed=seed * 100_003 + next(calls))

    return act


def policy_mismatch(action_dim: int, context_dim: int) -> str | None:
    """Why a policy mapping `context_dim` context values to `action_dim`-D actions cannot act on
    these tasks (None where it can): checked when an evaluation is queued and again when it runs."""
    k = len(CONTEXT_NAMES)
    if action_dim == 2 and context_dim in (k, k + 1):
        return None
    return (f"maps {context_dim} context values to {action_dim}-D actions; the simulator needs a policy trained "
            f"on simulator data ({k} context values, or {k + 1} with the task index, and 2-D actions)")


def evaluate(act: ChunkPolicy, task: Task, *, episodes: int = 200, execute: int = 8, seed: int = 0,
             conditions: Conditions = FULL, context_dim: int | None = None) -> Evaluation:
    """Run `episodes` episodes at once: every live episode asks for a chunk, runs its first
    `execute` actions, and asks again. `context_dim` one more than the observation appends the task index to the
    observation, as the dataset readers do for data with a task_index column."""
    if episodes < 1 or execute < 1:
        raise ValueError("episodes and execute must be positive")
    rng = np.random.default_rng(seed)
    marker, start, distractors = conditions.sample(episodes, rng)
    envs = Envs(task, marker, start, distractors, rng)
    while not envs.done.all():
        obs = envs.observe()
        if context_dim is not None and context_dim == obs.shape[1] + 1:
            obs = np.concatenate([obs, np.full((len(obs), 1), task.task_index, np.float32)], -1)
        elif context_dim is not None and context_dim != obs.shape[1]:
            raise ValueError(f"the policy reads {context_dim} context values; the simulator gives "
                             f"{obs.shape[1]} (+1 with the task index)")
        live = np.flatnonzero(~envs.done)
        chunk = np.asarray(act(obs[live]))
        if chunk.ndim != 3 or chunk.shape[2] != 2:
            raise ValueError(f"the policy must return chunks [B, H, 2], got shape {chunk.shape}")
        targets = envs.pos.copy()
        for h in range(min(execute, chunk.shape[1])):
            targets[live] = chunk[:, h]
            envs.step(targets)  # finished episodes ignore their target
    n_ok = int(envs.success.sum())
    lo, hi = wilson_interval(n_ok, episodes)
    return Evaluation(task.name, episodes, n_ok, n_ok / episodes, lo, hi, float(envs.contact.mean()),
                      float((~envs.success & ~envs.contact).mean()), float(envs.steps.mean()), execute, seed)
