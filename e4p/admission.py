"""The flow-time sampler that admits each source on its window (e4p.windows).

The windows themselves, and π, are in e4p.windows (no torch there); they are
imported here too, so `from e4p.admission import AdmissionWindows, TimeSampler`
holds everything a trainer needs.
"""

from __future__ import annotations

from typing import Sequence

import torch

from .flow import beta_cdf, beta_cdf_inv
from .windows import SOURCES, TIME_LAWS, AdmissionWindows, source_weights

__all__ = ["SOURCES", "TIME_LAWS", "AdmissionWindows", "TimeSampler", "source_weights"]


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
