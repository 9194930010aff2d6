"""Admission windows: the part of the flow-time axis each source may train on.

    T_pt = [0, 1],   T_pm = [t_pm, 1],   T_tm = [0, t_tm]

Training draws s ~ π, an example of s, then t ~ U(T_s) (or the base Beta law
truncated to T_s). The windows are the only change: π, architecture and loss
are untouched, which is what lets the sampler (e4p.admission.TimeSampler) slot
into any flow-matching trainer's `sample_time` hook.

This module is numbers only, without torch: the service checks a train job's
windows and weights with it when the job is queued, and the API process never
loads torch (its first train job took 2.5 s to queue importing it, holding the
database's write lock, and left the process 412 MB where it had been 176).
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Real
from typing import Mapping, Sequence

import numpy as np

SOURCES = ("pt", "pm", "tm")
TIME_LAWS = ("uniform", "beta")  # TimeSampler's `law`: the paper's, and openpi's and LeRobot's


@dataclass(frozen=True)
class AdmissionWindows:
    windows: Mapping[str, tuple[float, float]]

    def __post_init__(self) -> None:
        clean = {}
        for s, w in self.windows.items():
            try:
                lo, hi = (float(x) for x in w)
            except (TypeError, ValueError):
                raise ValueError(f"window for {s!r} must be a pair [lo, hi], got {w!r}") from None
            if not (0.0 <= lo <= 1.0 and 0.0 <= hi <= 1.0):
                raise ValueError(f"window for {s!r} is [{lo}, {hi}]; both ends must lie inside [0, 1]")
            if not hi > lo:
                raise ValueError(f"window for {s!r} is [{lo}, {hi}], which is empty; a source needs hi > lo "
                                 "(drop the source instead of giving it no flow time)")
            clean[s] = (lo, hi)
        object.__setattr__(self, "windows", clean)

    @classmethod
    def native(cls, sources: Sequence[str] = SOURCES) -> "AdmissionWindows":
        return cls({s: (0.0, 1.0) for s in sources})

    @classmethod
    def e4p(cls, t_pm: float | None = None, t_tm: float | None = None, sources: Sequence[str] = SOURCES
            ) -> "AdmissionWindows":
        """pm at high noise [t_pm, 1], tm at low noise [0, t_tm], pt everywhere."""
        return cls._from_boundaries("ε4P", sources, t_pm, t_tm, pm=lambda t: (t, 1.0), tm=lambda t: (0.0, t))

    @classmethod
    def opposite(cls, t_pm: float | None = None, t_tm: float | None = None, sources: Sequence[str] = SOURCES
                 ) -> "AdmissionWindows":
        """The ablation: pm at low noise [0, t_pm], tm at high noise [t_tm, 1]."""
        return cls._from_boundaries("opposite", sources, t_pm, t_tm, pm=lambda t: (0.0, t), tm=lambda t: (t, 1.0))

    @classmethod
    def _from_boundaries(cls, name: str, sources: Sequence[str], t_pm, t_tm, **span) -> "AdmissionWindows":
        w = {"pt": (0.0, 1.0)}
        for source, t in (("pm", t_pm), ("tm", t_tm)):
            if source not in sources:
                continue
            if t is None:
                raise ValueError(f"{name} admission of {source} needs t_{source}")
            # named as given: its window's ends, "[1.2, 1.0]", were what the error quoted
            if not isinstance(t, Real) or not 0 <= t <= 1:
                raise ValueError(f"t_{source} = {t!r} is not a flow time: a boundary lies in [0, 1]")
            w[source] = lo, hi = span[source](t)
            # a boundary at an end of the axis is a finding (t_pm = 1: pm is told from pt at every
            # flow time), not a mistake: say which, and what to do, rather than "the window is empty"
            if not hi > lo:
                raise ValueError(f"t_{source} = {t:g} admits {source} nowhere under {name} admission (its window "
                                 f"[{lo:g}, {hi:g}] is empty): train without {source}, e.g. sources "
                                 f"{[s for s in sources if s != source]}")
        return cls(w)

    def __getitem__(self, source: str) -> tuple[float, float]:
        return self.windows[source]

    def to_dict(self) -> dict[str, list[float]]:
        return {s: [lo, hi] for s, (lo, hi) in self.windows.items()}


def source_weights(sizes: Mapping[str, int], weights: Mapping[str, float] | None = None) -> dict[str, float]:
    """π: proportional to dataset size unless given; normalised to sum to 1."""
    raw = dict(weights) if weights is not None else {s: float(n) for s, n in sizes.items()}
    unknown = set(raw) - set(sizes)
    if unknown:
        raise ValueError(f"source weights name sources without data: {sorted(unknown)}")
    # a source left out would get π = 0, where a loss weight left out means 1: say which
    missing = [s for s in sizes if s not in raw]
    if missing:
        raise ValueError(f"source weights must give every source trained on its weight; {missing} missing "
                         "(give 0 to leave a source out)")
    raw = {s: float(raw[s]) for s in sizes}
    if any(v < 0 or not np.isfinite(v) for v in raw.values()) or sum(raw.values()) <= 0:
        raise ValueError(f"source weights must be non-negative and not all zero, got {raw}")
    total = sum(raw.values())
    return {s: v / total for s, v in raw.items()}
