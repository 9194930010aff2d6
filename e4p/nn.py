"""Small building blocks shared by the classifier and the policy."""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import nn

Progress = Callable[[float, str], None]


class ProgressBar:
    """A `Progress` drawn as a tqdm bar (in a terminal, or a notebook's widget): what `progress=True` gives
    the diagnoses and `train_policy`, which otherwise run for minutes without a word."""

    def __init__(self, desc: str):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=1000, desc=desc, bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}{postfix}")

    def __call__(self, fraction: float, message: str) -> None:
        if self.bar.disable:  # closed
            return
        self.bar.n = min(1000, round(1000 * fraction))
        self.bar.set_postfix_str(message, refresh=False)
        self.bar.refresh()
        if fraction >= 1:
            self.bar.close()


def as_progress(progress: Progress | bool | None, desc: str) -> Progress:
    """A `progress` argument as a callable: the one given, a bar for True, else one that does nothing."""
    if progress is True:
        return ProgressBar(desc)
    return progress or (lambda f, m: None)


class Diverged(ValueError):
    """A loss became NaN or infinite: from there on the weights are too, so training stops.
    A ValueError: the input cannot be trained on as it is (the worker fails it without retrying)."""


def default_device(device: str | torch.device | None = None) -> torch.device:
    if device is not None:
        return torch.device(device)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


class SinusoidalTime(nn.Module):
    """Fixed sinusoidal features of t ∈ [0, 1] (transformer-style frequencies)."""

    def __init__(self, dim: int, max_period: float = 100.0):
        super().__init__()
        half = dim // 2
        freqs = torch.exp(-math.log(max_period) * torch.arange(half) / max(half - 1, 1))
        self.register_buffer("freqs", freqs * 2 * math.pi, persistent=False)
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        arg = t.float()[:, None] * self.freqs[None, :]
        out = torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1)
        return out if out.shape[-1] == self.dim else torch.cat([out, t.float()[:, None]], dim=-1)


def mlp(sizes: list[int], act: type[nn.Module] = nn.SiLU, last_act: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_act:
            layers.append(act())
    return nn.Sequential(*layers)
