"""The simulated tasks: a point peg in a 2-D workspace [-1, 1]², inserted into a
slot in a wall, vectorised over a batch of environments (numpy).

The wall is the band y ∈ [-depth, 0]; the slot is |x - socket_x| < clearance.
A peg whose position is ever inside the wall band outside the slot has touched
a wall and the episode fails; it succeeds once it is below the wall
(y ≤ -depth). The action is the absolute position target for the next step
(as a joint-position policy outputs); the robot moves toward it at most
`max_step` per step, with Gaussian actuation noise.

Three tasks share this embodiment and action space:
- `insert`: precise (clearance 0.008, 0.4 % of the workspace width, like the
  ATX header's 0.2 mm); the socket is at the marker seen in the context.
- `coarse`: the same motion with a wide slot (clearance 0.1), the paper's
  Sorting analogue: precision is not what limits success.
- `plug`: precise, the task-mismatched source: the socket lies *opposite* the
  marker (x = -marker) and the approach height differs, so the mapping from
  context to motion is different while the fine motion (stop, align, descend
  straight) is the same. Its task index (1) is in the context.

The context (`CONTEXT_NAMES`) is the peg's position, the marker as a camera
sees it (smooth nonlinear features a policy must learn to decode, as it must
decode a hole's pose from pixels) and four per-episode distractors (clutter,
lighting: features that do not matter, but from a few episodes a policy
cannot tell). The readers append the dataset's task index. The camera and the
distractors are what make the benchmark data-limited: with the marker in the
context as a plain number, a small MLP extrapolates from a handful of
episodes and more data changes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the marker as a camera sees it: smooth but nonlinear features, which a policy must
# learn to decode from demonstrations (as it must decode a hole's pose from pixels)
CAMERA_FREQ = np.array([1.7, 3.9, 6.3])
CAMERA_PHASE = np.array([0.3, 1.1, 2.0])
N_DISTRACTORS = 4  # per-episode scene features that do not matter (clutter, lighting)
CONTEXT_NAMES = (["peg.x", "peg.y"] + [f"camera.{f}{i}" for i in range(len(CAMERA_FREQ)) for f in ("sin", "cos")]
                 + [f"distractor.{i}" for i in range(N_DISTRACTORS)])


def camera(marker: np.ndarray) -> np.ndarray:
    a = np.asarray(marker, np.float64)[:, None] * CAMERA_FREQ + CAMERA_PHASE
    return np.stack([np.sin(a), np.cos(a)], -1).reshape(len(a), -1)


@dataclass(frozen=True)
class Conditions:
    """Where episodes start: the marker's x and the peg's start pose, uniform in these ranges."""

    marker: tuple[float, float] = (-0.5, 0.5)
    start_x: tuple[float, float] = (-0.8, 0.8)
    start_y: tuple[float, float] = (0.4, 0.8)
    distractors: float = 1.0  # half-width of the distractors' range around 0

    def sample(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        marker = rng.uniform(*self.marker, n)
        start = np.stack([rng.uniform(*self.start_x, n), rng.uniform(*self.start_y, n)], -1)
        return marker, start, rng.uniform(-self.distractors, self.distractors, (n, N_DISTRACTORS))

    def scaled(self, f: float) -> "Conditions":
        """The ranges shrunk (f < 1) or widened around their centres."""
        def s(r):
            c, h = (r[0] + r[1]) / 2, (r[1] - r[0]) / 2
            return (c - f * h, c + f * h)
        return Conditions(s(self.marker), s(self.start_x), s(self.start_y), self.distractors)


FULL = Conditions()
# where a teleop station collects: marker in ±0.3, start x in ±0.48 (the distractors vary as widely as
# anywhere: the scene is not under the collector's control)
NARROW = FULL.scaled(0.6)


@dataclass(frozen=True)
class Task:
    name: str
    task_index: int
    clearance: float
    depth: float = 0.05
    mirror: bool = False  # socket at -marker (the plug)
    approach_y: float = 0.04  # height of the pre-insertion point above the wall
    max_step: float = 0.03  # how far the peg moves per step, at most
    descend_step: float = 0.015
    actuation_noise: float = 0.0005  # per-step std of the executed motion
    max_steps: int = 80

    def socket_x(self, marker: np.ndarray) -> np.ndarray:
        return -marker if self.mirror else marker


TASKS = {
    "insert": Task("insert", 0, clearance=0.008),
    "coarse": Task("coarse", 0, clearance=0.1),
    "plug": Task("plug", 1, clearance=0.008, mirror=True, approach_y=0.08),
}


def get_task(name: str) -> Task:
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown simulator task {name!r}; choose one of {sorted(TASKS)}") from None


class Envs:
    """A batch of episodes of one task, stepped together."""

    def __init__(self, task: Task, marker: np.ndarray, start: np.ndarray, distractors: np.ndarray,
                 rng: np.random.Generator):
        self.task, self.rng = task, rng
        self.distractors = np.asarray(distractors, np.float64)
        self.marker = np.asarray(marker, np.float64)
        self.socket = task.socket_x(self.marker)
        self.pos = np.array(start, np.float64)
        n = len(self.marker)
        self.done = np.zeros(n, bool)
        self.success = np.zeros(n, bool)
        self.contact = np.zeros(n, bool)
        self.steps = np.zeros(n, np.int64)

    @property
    def n(self) -> int:
        return len(self.marker)

    def observe(self) -> np.ndarray:
        return np.concatenate([self.pos, camera(self.marker), self.distractors], -1).astype(np.float32)

    def step(self, target: np.ndarray) -> None:
        """Move every live episode toward its target; finished ones stay where they are."""
        t = self.task
        live = ~self.done
        delta = np.asarray(target, np.float64) - self.pos
        norm = np.linalg.norm(delta, axis=-1, keepdims=True)
        delta = delta * np.minimum(1.0, t.max_step / np.maximum(norm, 1e-12))
        delta = delta + self.rng.normal(0, t.actuation_noise, delta.shape)
        new = self.pos + delta
        hit = self._through_wall(self.pos, new)
        self.pos = np.where(live[:, None], new, self.pos)
        self.steps += live
        self.contact |= live & hit
        self.success |= live & ~hit & (new[:, 1] <= -t.depth)
        self.done |= live & (hit | (new[:, 1] <= -t.depth) | (self.steps >= t.max_steps))

    def _through_wall(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Whether the segment a → b touches the wall: the part of it inside the band
        -depth ≤ y ≤ 0 has an end outside the slot (x is linear along it, so its ends
        are its extremes). Checking only the crossing of y = 0 and the end point let a
        peg leave the band's bottom through the wall (from inside the slot at y = -0.03 to
        2.5 clearances aside at y = -0.05) and count as inserted."""
        t = self.task
        y0, dy = a[:, 1], b[:, 1] - a[:, 1]
        flat = np.abs(dy) < 1e-15
        step = np.where(flat, 1.0, dy)
        s_top, s_bottom = -y0 / step, (-t.depth - y0) / step
        s_lo = np.where(flat, 0.0, np.clip(np.minimum(s_top, s_bottom), 0, 1))
        s_hi = np.where(flat, 1.0, np.clip(np.maximum(s_top, s_bottom), 0, 1))
        meets = np.where(flat, (y0 <= 0) & (y0 >= -t.depth),
                         (np.maximum(s_top, s_bottom) >= 0) & (np.minimum(s_top, s_bottom) <= 1))
        x0, dx = a[:, 0], b[:, 0] - a[:, 0]
        off = [np.abs(x0 + s * dx - self.socket) >= t.clearance for s in (s_lo, s_hi)]
        return meets & (off[0] | off[1])
