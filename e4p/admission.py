"""Admission windows: the part of the flow-time axis each source may train on.

    T_pt = [0, 1],   T_pm = [t_pm, 1],   T_tm = [0, t_tm]

Training draws s ~ π, an example of s, then t ~ U(T_s) (or the base Beta law
truncated to T_s). The windows are the only change: π, architecture and loss
are untouched, which is what lets the sampler slot into any flow-matching
trainer's `sample_time` hook.
"""

from __future__ import annotations

from dataclasses import dataclass
from numbers import Real
from typing import Mapping, Sequence

import numpy as np
import torch

from .flow import beta_cdf, beta_cdf_inv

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
            w[source] = lo, hi = span[source](t)
            # a boundary at an end of the axis is a finding (t_pm = 1: pm is told from pt at every
            # flow time), not a mistake: say which, and what to do, rather than "the window is empty"
            if isinstance(t, Real) and 0 <= t <= 1 and not hi > lo:
                raise ValueError(f"t_{source} = {t:g} admits {source} nowhere under {name} admission (its window "
                                 f"[{lo:g}, {hi:g}] is empty): train without {source}, e.g. sources "
                                 f"{[s for s in sources if s != source]}")
        return cls(w)

    def __getitem__(self, source: str) -> tuple[float, float]:
        return self.windows[source]

    def to_dict(self) -> dict[str, list[float]]:
        return {s: [lo, hi] for s, (lo, hi) in self.windows.items()}


class TimeSampler:
    """Vectorised per-source flow-time sampler.

    `law="uniform"`: t ~ U(T_s), the paper's rule. `law="beta"`: openpi's
    Beta(1.5, 1)·0.999 + 0.001 truncated to T_s, by inverting its CDF on the
    window's CDF range (exact, no rejection).
    """

    def __init__(self, windows: AdmissionWindows, sources: Sequence[str], law: str = "uniform"):
        if law not in TIME_LAWS:
            raise ValueError("law must be 'uniform' or 'beta'")
        missing = [s for s in sources if s not in windows.windows]
        if missing:
            raise ValueError(f"no admission window for source(s) {missing}")
        self.sources = list(sources)
        self.law = law
        self.lo = torch.tensor([windows[s][0] for s in sources])
        self.hi = torch.tensor([windows[s][1] for s in sources])
        if law == "beta":
            self.u_lo, self.u_hi = beta_cdf(self.lo), beta_cdf(self.hi)
            empty = self.u_hi <= self.u_lo
            if empty.any():
                bad = [self.sources[i] for i in torch.flatnonzero(empty).tolist()]
                raise ValueError(f"the Beta time law puts no mass on the window of {bad}")

    def __repr__(self) -> str:
        # the source order is what a trainer's source_index must follow: say it
        return ("TimeSampler(" + ", ".join(f"{i}: {s} [{lo:g}, {hi:g}]" for i, (s, lo, hi) in
                                           enumerate(zip(self.sources, self.lo.tolist(), self.hi.tolist())))
                + f", law={self.law!r})")

    def sample(self, source_index, generator: torch.Generator | None = None) -> torch.Tensor:
        """One flow time per element of `source_index` (positions in `sources`: a tensor on any
        device, an array or a list), returned on the index's device.

        The draw is made on the generator's device (the CPU without one) and moved: a trainer's
        batch is on its GPU by the time it reaches the loss, while the windows are a handful of
        numbers, and the same generator gives the same times wherever the batch lives.
        """
        index = torch.as_tensor(source_index)
        device = index.device
        if index.is_floating_point():
            if not torch.equal(index, index.round()):
                raise ValueError("source_index must hold whole numbers: positions in the sampler's "
                                 f"sources {self.sources}")
        elif index.dtype == torch.bool or index.is_complex():
            raise ValueError(f"source_index must be integer positions in {self.sources}, not {index.dtype}")
        where = generator.device if generator is not None else torch.device("cpu")
        index = index.to(where, torch.long)
        # an index out of range on a GPU is a device-side assert that ends the process's CUDA context
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(self.sources)):
            bad = sorted({int(i) for i in index.flatten().tolist() if not 0 <= i < len(self.sources)})
            raise ValueError(f"source_index holds {bad[:5]}; the sampler's sources are "
                             + ", ".join(f"{i}: {s}" for i, s in enumerate(self.sources)))
        lo, hi = self.lo.to(where), self.hi.to(where)
        u = torch.rand(index.shape, generator=generator, device=where)
        if self.law == "uniform":
            t = lo[index] + (hi - lo)[index] * u
        else:
            u_lo, u_hi = self.u_lo.to(where), self.u_hi.to(where)
            u = u_lo[index] + (u_hi - u_lo)[index] * u
            t = beta_cdf_inv(u).clamp(lo[index], hi[index])
        return t.to(device)

    def sample_time(self, source_index: torch.Tensor, generator: torch.Generator | None = None):
        """A stand-in for a policy's `sample_time(bsize, device)` that draws one batch's times
        from its sources' windows: LeRobot's pi0 and pi0.5 (0.4) take no time in
        `policy.forward(batch)` and draw it there, so `policy.model.sample_time =
        sampler.sample_time(batch["source_index"])` before the forward admits that batch."""

        def sample_time(bsize: int, device) -> torch.Tensor:
            if bsize != len(source_index):
                raise ValueError(f"the policy draws times for {bsize} examples but the batch's source_index "
                                 f"has {len(source_index)}: set sample_time again for each batch")
            return self.sample(source_index, generator).to(device)

        return sample_time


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
