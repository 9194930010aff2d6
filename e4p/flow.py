"""The flow-matching path used everywhere in e4p (t = 0 clean, t = 1 noise).

    x_t = t·ε + (1−t)·a,    u = ε − a,    â(x_t, c, t) = x_t − t·v̂(x_t, c, t)
"""

from __future__ import annotations

from typing import Callable

import torch

from .checks import count

Velocity = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

# openpi / LeRobot pi0 draw training times from Beta(1.5, 1) squeezed into [0.001, 1]
BETA_SHIFT, BETA_SCALE, BETA_ALPHA = 0.001, 0.999, 1.5


def _bcast(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.reshape(t.shape + (1,) * (like.dim() - t.dim()))


def interpolate(actions: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """x_t for actions [B, ...] at times t [B]."""
    tb = _bcast(t, actions)
    return tb * noise + (1 - tb) * actions


def target_velocity(actions: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    return noise - actions


def action_readout(x_t: torch.Tensor, v: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """â: the clean action the velocity points at."""
    return x_t - _bcast(t, x_t) * v


@torch.no_grad()
def euler_sample(velocity: Velocity, context: torch.Tensor, shape: tuple[int, ...], *, steps: int = 10,
                 generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> torch.Tensor:
    """Integrate dx/dt = v from t = 1 (noise) down to t = 0 with `steps` Euler steps."""
    # steps=0 divided by zero; a negative count returned the starting noise as the actions
    count("steps", steps, 1, "Euler steps")
    x = noise if noise is not None else torch.randn(shape, generator=generator, device=context.device)
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((shape[0],), 1.0 - k * dt, device=context.device)
        x = x - dt * velocity(x, context, t)
    return x


def sample_uniform(n: int, lo: float = 0.0, hi: float = 1.0, *, generator=None) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator)


def beta_cdf_inv(u: torch.Tensor) -> torch.Tensor:
    """Inverse CDF of openpi's time law: t = 0.999·X + 0.001, X ~ Beta(1.5, 1), whose CDF is x^1.5."""
    return BETA_SHIFT + BETA_SCALE * u.clamp(0, 1) ** (1 / BETA_ALPHA)


def beta_cdf(t: torch.Tensor) -> torch.Tensor:
    x = ((t - BETA_SHIFT) / BETA_SCALE).clamp(0, 1)
    return x**BETA_ALPHA


def sample_beta(n: int, *, generator=None) -> torch.Tensor:
    return beta_cdf_inv(torch.rand(n, generator=generator))
