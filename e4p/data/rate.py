"""The frame rate a dataset was recorded at.

An action chunk is H frames, so its span in seconds is H / fps: at 60 fps a
50-frame chunk is half the motion it is at 30. Sources recorded at different
rates (a UMI gripper's 60 fps beside 30 fps teleop) would be told apart by
their speed alone, and a policy trained on both would learn two speeds for one
task, so a project's datasets must share one rate (checked at upload).

The rate comes from LeRobot's `meta/info.json` where there is one, otherwise
from a `timestamp` column or array: each episode's mean step, then their median.
Timestamps that disagree between episodes (wall-clock times stored as float32,
say) give no rate rather than a wrong one.
"""

from __future__ import annotations

import numpy as np

from .chunks import run_bounds

# episodes whose own rates differ from the median by more than this make the timestamps untrustworthy
EPISODE_SPREAD = 0.1
# two rates closer than this are the same rate (29.97 and 30 fps)
SAME_RATE = 0.05


class FrameRate:
    """Each episode's first and last timestamp and frame count, a batch at a time."""

    def __init__(self) -> None:
        self.first: dict[int, float] = {}
        self.last: dict[int, float] = {}
        self.count: dict[int, int] = {}

    def update(self, episode: np.ndarray, timestamp: np.ndarray) -> None:
        if len(episode) == 0:
            return
        bounds = run_bounds(episode)
        for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
            e = int(episode[lo])
            self.first.setdefault(e, float(timestamp[lo]))
            self.last[e] = float(timestamp[hi - 1])
            self.count[e] = self.count.get(e, 0) + hi - lo

    def fps(self) -> tuple[float | None, str | None]:
        """(frames per second, None), or (None, why the timestamps give none)."""
        steps = np.asarray([(self.last[e] - self.first[e]) / (n - 1) for e, n in self.count.items() if n > 1])
        if len(steps) == 0:
            return None, None
        if not np.isfinite(steps).all() or (steps <= 0).any():
            return None, "timestamps do not increase within every episode: the frame rate is not known"
        rates = 1.0 / steps
        mid = float(np.median(rates))
        if (np.abs(rates / mid - 1) > EPISODE_SPREAD).any():
            return None, (f"episodes' timestamps give rates from {rates.min():.3g} to {rates.max():.3g} fps: "
                          "the frame rate is not known")
        return round(mid, 3), None


def info_fps(info: dict) -> float | None:
    """LeRobot's `fps` from meta/info.json, when it is a positive number."""
    fps = info.get("fps")
    if isinstance(fps, (int, float)) and not isinstance(fps, bool) and np.isfinite(fps) and fps > 0:
        return float(fps)
    return None


def same_rate(a: float, b: float) -> bool:
    return abs(a - b) <= SAME_RATE * max(a, b)
