"""Admission-controlled flow-matching training over several sources.

One step: draw each batch element's source s ~ π, an example of s, a flow time
t from s's admission window, build x_t and regress the velocity ε − a. The
only ε4P-specific line is the time sampler; native co-training is the same
loop with every window [0, 1].

Data-parallel under `torchrun`: each rank draws its own batch share with a
generator seeded by (seed, rank) and DDP averages gradients, so the global
batch, and so the loss curve, match a single process.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import torch
import torch.distributed as dist

from .admission import TIME_LAWS, AdmissionWindows, TimeSampler, source_weights as normalise_weights
from .batches import DeviceChunks
from .checks import count, within
from .data import Chunks, Normalizer
from .flow import interpolate, target_velocity
from .nn import Diverged, Progress, as_progress, default_device
from .policy import FlowPolicy, PolicyConfig


@dataclass
class TrainConfig:
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    ema_decay: float = 0.995
    seed: int = 0
    time_law: str = "uniform"  # or "beta": openpi's law truncated to each window
    val_every: int = 200
    checkpoint_every: int = 500
    log_every: int = 50
    hist_bins: int = 20

    def __post_init__(self) -> None:
        # checkpoint_every=0 or log_every=0 was a ZeroDivisionError at the first step; lr=0 trained nothing
        for name in ("steps", "batch_size", "val_every", "checkpoint_every", "log_every", "hist_bins"):
            count(name, getattr(self, name))
        count("warmup", self.warmup, 0)
        within("lr", self.lr, 0, math.inf, open_lo=True, open_hi=True)
        within("weight_decay", self.weight_decay, 0, math.inf, open_hi=True)
        within("ema_decay", self.ema_decay, 0, 1, open_hi=True)
        if self.time_law not in TIME_LAWS:
            raise ValueError(f"time_law must be 'uniform' or 'beta', got {self.time_law!r}")


@dataclass
class TrainResult:
    policy: FlowPolicy  # EMA weights
    windows: dict
    pi: dict
    loss_weights: dict
    losses: list  # [(step, loss)]
    val_losses: list  # [(step, val loss)]
    t_histograms: dict  # source -> counts over `hist_bins` equal bins of [0, 1]
    t_ranges: dict  # source -> [min, max] of every t drawn for it
    step: int
    stopped: bool = False
    config: dict = field(default_factory=dict)

    def __repr__(self) -> str:
        # the generated repr prints the whole module and every logged loss
        last = f", last loss {self.losses[-1][1]:.4g}" if self.losses else ""
        windows = ", ".join(f"{s} [{lo:g}, {hi:g}]" for s, (lo, hi) in self.windows.items())
        pi = ", ".join(f"{s} {p:.3g}" for s, p in self.pi.items())
        return (f"TrainResult(step {self.step}{' (stopped early)' if self.stopped else ''}{last}, windows {windows}, "
                f"pi {pi})")


def _rank_world() -> tuple[int, int]:
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def local_gpu(rank: int = 0) -> torch.device:
    """A data-parallel rank's own GPU (LOCAL_RANK, else `rank`), made current, as NCCL needs before
    its process group starts: "cuda" alone put every rank on cuda:0, where NCCL refuses two ranks
    ("Duplicate GPU detected") and the other GPUs sat idle."""
    dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)) % torch.cuda.device_count())
    torch.cuda.set_device(dev)
    return dev


def _rank_device(device, rank: int) -> torch.device:
    """This process's device: under torchrun on GPUs, its rank's own."""
    dev = default_device(device)
    if dev.type == "cuda" and dev.index is None and _rank_world()[1] > 1:
        dev = local_gpu(rank)
    return dev


def _mean_over_ranks(x: torch.Tensor) -> torch.Tensor:
    _, world = _rank_world()
    if world > 1:
        x = x.clone()
        dist.all_reduce(x)
        x /= world
    return x


def train_policy(sources: Mapping[str, Chunks], windows: AdmissionWindows, *, config: TrainConfig = TrainConfig(),
                 policy_config: PolicyConfig | None = None, source_weights: Mapping[str, float] | None = None,
                 loss_weights: Mapping[str, float] | None = None, val: Chunks | None = None,
                 checkpoint: str | Path | None = None, callback: Callable[[dict], None] | None = None,
                 should_stop: Callable[[], bool] | None = None, device=None,
                 progress: Progress | bool | None = None) -> TrainResult:
    """Train the built-in policy on `sources` (name → chunks, 'pt' required).

    Every source is normalised with pt's statistics. `checkpoint`, when given,
    is written every `checkpoint_every` steps and at the end; if it exists at
    start, training resumes from it (same loss curve, same sampler state).
    `callback` gets {step, loss, lr, val_loss?} every `log_every` steps;
    `should_stop()` is polled every step and stops after saving a checkpoint. `progress`: a
    callable `(fraction, message)` called with each logged step, or True for a progress bar.
    """
    if "pt" not in sources:
        raise ValueError("training needs the pt source")
    names = [s for s in sources if len(sources[s])]
    empty = [s for s in sources if not len(sources[s])]
    if empty:
        raise ValueError(f"source(s) {empty} have no chunks")
    shapes = {s: sources[s].shape[1:] for s in names}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"sources disagree on chunk shape (horizon, action dim): {shapes}")
    ctx_dims = {s: sources[s].context_dim for s in names}
    if len(set(ctx_dims.values())) != 1:
        raise ValueError(f"sources disagree on context width: {ctx_dims}")
    sampler = TimeSampler(windows, names, config.time_law)
    pi = normalise_weights({s: len(sources[s]) for s in names}, source_weights)
    # named as source_weights are: a source without data, or a negative weight (gradient ascent on
    # that source's loss, to divergence), was taken as given
    unknown = sorted(set(loss_weights or {}) - set(names))
    if unknown:
        raise ValueError(f"loss weights name sources without data: {unknown}")
    lw = {s: within(f"loss weight of {s!r}", (loss_weights or {}).get(s, 1.0), 0, math.inf, open_hi=True)
          for s in names}
    rank, world = _rank_world()
    dev = _rank_device(device, rank)

    pt = sources["pt"]
    norm = Normalizer.fit(pt.frames, weights=pt.step_counts())
    ctx_norm = Normalizer.fit(pt.context) if pt.context_dim else Normalizer.identity(0)
    H, d = shapes["pt"]
    pc = policy_config or PolicyConfig(horizon=H, action_dim=d, context_dim=ctx_dims["pt"])
    torch.manual_seed(config.seed)
    policy = FlowPolicy(pc, norm, ctx_norm).to(dev)
    ema = FlowPolicy(pc, norm, ctx_norm).to(dev)
    ema.load_state_dict(policy.state_dict())
    ema.requires_grad_(False)

    # all sources in one set, read from their normalised frames; an example of source s is
    # offset[s] + U{0..size[s]-1}
    joined = Chunks.concat([sources[s] for s in names])
    A = DeviceChunks(joined, norm.normalize(joined.frames), dev)
    C = torch.from_numpy(joined.context).to(dev)
    sizes = torch.tensor([len(sources[s]) for s in names])
    offsets = torch.cumsum(sizes, 0) - sizes
    pi_t = torch.tensor([pi[s] for s in names])
    lw_t = torch.tensor([lw[s] for s in names], device=dev)

    model = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    def lr_at(step: int) -> float:
        warm = min(1.0, (step + 1) / max(config.warmup, 1))
        return warm * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(step, config.steps) / config.steps)))

    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_at)
    gen = torch.Generator().manual_seed(config.seed * 1000 + rank)
    hist = torch.zeros(len(names), config.hist_bins, dtype=torch.long)
    t_lo, t_hi = torch.full((len(names),), float("inf")), torch.full((len(names),), float("-inf"))
    losses: list = []
    val_losses: list = []
    step = 0
    ckpt = Path(checkpoint) if checkpoint else None
    if ckpt is not None and ckpt.exists():
        state = torch.load(ckpt, map_location=dev, weights_only=False)
        policy.load_state_dict(state["model"])
        ema.load_state_dict(state["ema"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        gen.set_state(state["generators"][rank] if rank < len(state["generators"]) else state["generators"][0])
        hist, t_lo, t_hi = state["hist"], state["t_lo"], state["t_hi"]
        losses, val_losses, step = state["losses"], state["val_losses"], state["step"]

    val_batch = _fixed_val_batch(val, norm, config.seed, dev) if val is not None and len(val) else None
    per_rank = max(1, config.batch_size // world)

    def save() -> None:
        if ckpt is None:
            return
        gens = [gen.get_state()]
        if world > 1:
            gathered = [None] * world
            dist.all_gather_object(gathered, gen.get_state())
            gens = gathered
        if rank == 0:
            tmp = ckpt.with_name(ckpt.name + ".tmp")
            torch.save({"model": policy.state_dict(), "ema": ema.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(), "generators": gens, "hist": hist, "t_lo": t_lo,
                        "t_hi": t_hi, "losses": losses, "val_losses": val_losses, "step": step,
                        "config": asdict(config)}, tmp)
            os.replace(tmp, ckpt)

    stopped = False
    policy.train()
    report = as_progress(progress if rank == 0 else None, "train_policy")  # one bar, not one a rank
    while step < config.steps:
        if should_stop is not None:
            stop = bool(should_stop())
            if world > 1:  # every rank must leave the loop at the same step, or all_reduce deadlocks
                flag = torch.tensor([float(stop)])
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                stop = flag.item() > 0
            if stop:
                stopped = True
                # said, so a bar or a job's message does not read as the last logged step's
                report(step / config.steps, f"stopped at step {step}/{config.steps}")
                break
        src = torch.multinomial(pi_t, per_rank, replacement=True, generator=gen)
        idx = offsets[src] + (torch.rand(per_rank, generator=gen) * sizes[src]).long()
        t = sampler.sample(src, gen)
        hist += torch.bincount(src * config.hist_bins + (t * config.hist_bins).long().clamp_max(config.hist_bins - 1),
                               minlength=len(names) * config.hist_bins).reshape(len(names), -1)
        t_lo.scatter_reduce_(0, src, t, "amin")
        t_hi.scatter_reduce_(0, src, t, "amax")
        a, c, m = A[idx], C[idx], A.mask(idx)
        noise = torch.randn(a.shape, generator=gen).to(dev)
        t = t.to(dev)
        v = model(interpolate(a, noise, t), c, t)
        per_sample = (((v - target_velocity(a, noise)) ** 2).mean(-1) * m).sum(1) / m.sum(1).clamp_min(1)
        loss = (per_sample * lw_t[src.to(dev)]).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        # the EMA bias-corrected as Adam's moments are: an average of the trained weights alone.
        # Started from the initial weights and lerped by 1 - decay, it kept decay^step of them,
        # so a 300-step run's policy was a fifth random init (validation 2.02 against 1.85)
        weight = (1 - config.ema_decay) / (1 - config.ema_decay ** step)
        with torch.no_grad():
            for pe, pp in zip(ema.parameters(), policy.parameters()):
                pe.lerp_(pp, weight)
        if step % config.log_every == 0 or step == config.steps:
            # .item() is a device sync point: only on log steps
            lv = float(_mean_over_ranks(loss.detach()).item())
            if not math.isfinite(lv):  # every rank sees the same mean, so all stop here together
                raise Diverged(f"the training loss is {lv} at step {step} of {config.steps}: the run diverged "
                               f"and its weights cannot recover; train again with a lower learning rate (lr "
                               f"{config.lr:g}), or check each source's action scale against pt's (datasets' "
                               "action statistics)")
            losses.append((step, lv))
            event = {"step": step, "steps": config.steps, "loss": lv, "lr": sched.get_last_lr()[0]}
            if val_batch is not None and (step % config.val_every == 0 or step == config.steps):
                vl = _val_loss(ema, val_batch)
                val_losses.append((step, vl))
                event["val_loss"] = vl
            if callback is not None and rank == 0:
                callback(event)
            report(step / config.steps, f"step {step}/{config.steps}, loss {lv:.4g}"
                   + (f", val {event['val_loss']:.4g}" if "val_loss" in event else ""))
        if step % config.checkpoint_every == 0:
            save()
    save()
    ema.eval()
    counts, lo, hi = hist.clone(), t_lo.clone(), t_hi.clone()
    if world > 1:
        dist.all_reduce(counts)
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    return TrainResult(policy=ema, windows=windows.to_dict(), pi=pi, loss_weights=lw, losses=losses,
                       val_losses=val_losses, t_histograms={s: counts[i].tolist() for i, s in enumerate(names)},
                       t_ranges={s: [float(lo[i]), float(hi[i])] for i, s in enumerate(names)},
                       step=step, stopped=stopped, config=asdict(config))


def _fixed_val_batch(val: Chunks, norm: Normalizer, seed: int, dev, n: int = 2048):
    g = torch.Generator().manual_seed(seed + 7919)
    idx = torch.randperm(len(val), generator=g)[:n].numpy()
    part = val.subset(idx)
    a = torch.from_numpy(norm.normalize(part.actions)).to(dev)
    noise = torch.randn(a.shape, generator=g).to(dev)
    t = torch.rand(len(a), generator=g).to(dev)
    return a, torch.from_numpy(part.context).to(dev), torch.from_numpy(part.mask).to(dev), noise, t


@torch.no_grad()
def _val_loss(policy: FlowPolicy, batch) -> float:
    a, c, m, noise, t = batch
    v = policy.velocity(interpolate(a, noise, t), c, t)
    per = (((v - target_velocity(a, noise)) ** 2).mean(-1) * m).sum(1) / m.sum(1).clamp_min(1)
    return float(per.mean().item())


@torch.no_grad()
def action_error(policy: FlowPolicy, chunks: Chunks, *, steps: int = 10, seed: int = 0, n: int = 1024) -> dict:
    """Offline evaluation: error of sampled chunks against held-out demonstrations (raw units)."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(chunks), min(n, len(chunks)), replace=False)
    part = chunks.subset(idx)
    pred = policy.sample(part.context, steps=steps, seed=seed)
    actions, m = part.actions, part.mask
    err = ((pred - actions) ** 2).mean(-1)
    mse = float((err * m).sum() / m.sum())
    first = float(np.sqrt(((pred[:, 0] - actions[:, 0]) ** 2).sum(-1)).mean())
    return {"action_mse": mse, "first_action_l2": first, "n_chunks": int(len(idx))}
