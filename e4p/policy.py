"""The built-in flow-matching action-chunk policy, and adapters that let the
reliance probe run on other policies (a `torch.export` file, any callable).

The policy works in pt's normalised action space (its `normalizer`); contexts
are normalised inside, so callers pass raw contexts and normalised actions to
`velocity`, and `sample` returns raw actions.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from .data import Normalizer
from .flow import euler_sample
from .nn import SinusoidalTime, mlp


@dataclass
class PolicyConfig:
    horizon: int
    action_dim: int
    context_dim: int
    hidden: int = 256
    depth: int = 3
    time_dim: int = 64
    context_emb: int = 128

    def __post_init__(self) -> None:
        for name in ("horizon", "action_dim", "hidden", "depth", "time_dim", "context_emb"):
            if getattr(self, name) < 1:
                raise ValueError(f"PolicyConfig.{name} must be positive")
        if self.context_dim < 0:
            raise ValueError("PolicyConfig.context_dim must be non-negative")


class FlowPolicy(nn.Module):
    """Context encoder + time embedding + an MLP denoiser over the flattened chunk."""

    def __init__(self, config: PolicyConfig, normalizer: Normalizer | None = None,
                 context_normalizer: Normalizer | None = None):
        super().__init__()
        self.config = config
        c = config
        self.time = SinusoidalTime(c.time_dim)
        self.context_encoder = mlp([max(c.context_dim, 1), c.context_emb, c.context_emb], last_act=True)
        self.denoiser = mlp([c.horizon * c.action_dim + c.context_emb + c.time_dim] + [c.hidden] * c.depth
                            + [c.horizon * c.action_dim])
        self.normalizer = normalizer or Normalizer.identity(c.action_dim)
        self.context_normalizer = context_normalizer or Normalizer.identity(c.context_dim)
        shift, scale = self.context_normalizer._shift_scale()
        self.register_buffer("ctx_shift", torch.tensor(shift, dtype=torch.float32))
        self.register_buffer("ctx_scale", torch.tensor(scale, dtype=torch.float32))

    def velocity(self, x_t: torch.Tensor, context: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """v̂(x_t, c, t): x_t [B,H,d] normalised, context [B,k] raw, t [B]. Inputs on another device
        than the policy's go to its device, and the answer comes back on x_t's: diagnose_tm's batches
        are on the CPU, and a policy trained on a GPU (as train_policy leaves it) refused them."""
        home, dev = x_t.device, self.ctx_shift.device
        if home != dev:
            x_t, context, t = x_t.to(dev), context.to(dev), t.to(dev)
        b = x_t.shape[0]
        ctx = (context - self.ctx_shift) / self.ctx_scale if self.config.context_dim else torch.zeros(b, 1, device=dev)
        h = torch.cat([x_t.flatten(1), self.context_encoder(ctx), self.time(t)], dim=-1)  # B = 0 too
        v = self.denoiser(h).reshape(x_t.shape)
        return v if home == dev else v.to(home)

    forward = velocity

    @torch.no_grad()
    def sample(self, context: np.ndarray | torch.Tensor, *, steps: int = 10, seed: int | None = None) -> np.ndarray:
        """Raw action chunks [B,H,d] for raw contexts [B,k] (one chunk [H,d] for one context [k]),
        by Euler integration. The context is what the policy was trained on: a served run's is
        its project's context_keys in order, then the task index when the data has one."""
        ctx = torch.as_tensor(context).to(self.ctx_shift.device, torch.float32)
        one = ctx.ndim == 1
        ctx = ctx[None] if one else ctx
        k = self.config.context_dim
        if ctx.ndim != 2 or ctx.shape[1] not in ({k} if k else {0, 1}):  # no context: [B, 0], or a dummy [B, 1]
            raise ValueError(f"context has shape {list(ctx.shape[1:])} per "
                             f"example; this policy takes {k} values (its context_keys in order, then the "
                             "task index where its data has one), as [B, k] or one [k]")
        if not torch.isfinite(ctx).all():  # a sensor's NaN became a chunk of NaN commands for the robot
            bad = torch.nonzero(~torch.isfinite(ctx).all(1))[0].item()
            raise ValueError(f"context {'' if one else f'{bad} '}holds NaN or infinite values: no actions for it")
        gen = torch.Generator(device=ctx.device).manual_seed(seed) if seed is not None else None
        x = euler_sample(self.velocity, ctx, (len(ctx), self.config.horizon, self.config.action_dim),
                         steps=steps, generator=gen)
        chunks = self.normalizer.denormalize(x.cpu().numpy())
        return chunks[0] if one else chunks

    # ---- persistence: safetensors weights, config and normalisers in its metadata
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        meta = {"config": json.dumps(asdict(self.config)), "normalizer": json.dumps(self.normalizer.to_dict()),
                "context_normalizer": json.dumps(self.context_normalizer.to_dict()), "format": "e4p.FlowPolicy/1"}
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        tmp = path.with_name(path.name + ".tmp")
        save_file(state, str(tmp), metadata=meta)
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> "FlowPolicy":
        from safetensors import SafetensorError, safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata()
        except SafetensorError as e:  # said "Error while deserializing header: header too small" alone
            raise ValueError(f"{path} is not a whole safetensors file ({e}): an e4p policy is the file "
                             "`e4p runs checkpoint` downloads (checked against its SHA-256) or FlowPolicy.save "
                             "writes") from None
        if not meta or meta.get("format") != "e4p.FlowPolicy/1":
            raise ValueError(f"{path} is not an e4p policy checkpoint")
        policy = cls(PolicyConfig(**json.loads(meta["config"])), Normalizer.from_dict(json.loads(meta["normalizer"])),
                     Normalizer.from_dict(json.loads(meta["context_normalizer"])))
        policy.load_state_dict(load_file(str(path), device=str(device)))
        return policy.to(device).eval()


def export_velocity(policy: FlowPolicy, path: str | Path, batch: int = 4) -> Path:
    """Save `policy.velocity` as a `torch.export` program (dynamic batch size)."""
    c = policy.config

    class _V(nn.Module):
        def __init__(self, p):
            super().__init__()
            self.p = p

        def forward(self, x, ctx, t):
            return self.p.velocity(x, ctx, t)

    ex = (torch.zeros(batch, c.horizon, c.action_dim), torch.zeros(batch, c.context_dim), torch.zeros(batch))
    b = torch.export.Dim("batch", min=1)
    prog = torch.export.export(_V(policy).eval(), ex, dynamic_shapes=({0: b}, {0: b}, {0: b}))
    torch.export.save(prog, str(path))
    return Path(path)


def load_exported_velocity(path: str | Path) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """A velocity callable from a `torch.export` program with signature (x_t, context, t) -> v.

    A program exported without a dynamic batch dimension (torch.export's default) takes batches
    of exactly its example's size: the probe's batches are cut to that size, the last one padded
    with copies of its final row, and the outputs put back together. Inputs go in the dtypes the
    program was exported with (a bf16 policy's), and come back as x_t's."""
    program = torch.export.load(str(path))
    names = set(program.graph_signature.user_inputs)
    specs = [n.meta["val"] for n in program.graph.nodes if n.op == "placeholder" and n.name in names]
    if len(specs) != 3:
        raise ValueError(f"{path} takes {len(specs)} inputs; a probe velocity takes three: (x_t [B,H,d], "
                         "context [B,k], t [B])")
    static = [[d if isinstance(d, int) else None for d in s.shape] for s in specs]  # None: a dynamic dim
    batch = static[0][0] if static[0] and all(s and s[0] == static[0][0] for s in static) else None
    module = program.module()

    def check(args):
        for name, a, want in zip(("x_t", "context", "t"), args, static):
            if len(a.shape) != len(want) or any(w is not None and w != g for w, g in zip(want[1:], a.shape[1:])):
                shape = ", ".join(["B"] + ["B" if d is None else str(d) for d in want[1:]])
                raise ValueError(f"{path} takes {name} of shape [{shape}], got {list(a.shape)}: probe it with "
                                 "chunks of its horizon, action and context sizes")

    def velocity(x, ctx, t):
        args = [a.to(s.dtype) for a, s in zip((x, ctx, t), specs)]
        check(args)
        if batch is None or len(x) == batch:
            return module(*args).to(x.dtype)
        if len(x) == 0:
            return torch.empty_like(x)
        out = []
        for start in range(0, len(x), batch):
            part = [a[start:start + batch] for a in args]
            n = len(part[0])
            if n < batch:  # the last slice, padded to the program's batch with its final row
                part = [torch.cat([a, a[-1:].expand(batch - n, *a.shape[1:])]) for a in part]
            out.append(module(*part)[:n])
        return torch.cat(out).to(x.dtype)

    return velocity


def callable_velocity(fn: Callable, *, numpy: bool = False) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """Wrap any Python callable as a probe velocity; with `numpy=True` it is
    called with numpy arrays and may return one (e.g. a JAX or numpy policy)."""

    def velocity(x, ctx, t):
        if numpy:
            out = fn(x.cpu().numpy(), ctx.cpu().numpy(), t.cpu().numpy())
            return torch.as_tensor(np.asarray(out), dtype=x.dtype, device=x.device).reshape(x.shape)
        return torch.as_tensor(fn(x, ctx, t), dtype=x.dtype, device=x.device).reshape(x.shape)

    return velocity
