"""The tm boundary t_tm: where a policy's reliance on its noised action input
stops dominating its reliance on context (the interventional swap probe).

For chunk i and a partner j from a different episode, at flow time t:

    δ_act  = ‖â(x_i, c_i) − â(x_j, c_i)‖²      (swap the noised action)
    δ_ctx  = ‖â(x_i, c_i) − â(x_i, c_j)‖²      (swap the context)
    δ_both = ‖â(x_i, c_i) − â(x_j, c_j)‖²      (swap both: the normaliser)

d_act(t) = mean δ_act / mean δ_both and d_ctx(t) = mean δ_ctx / mean δ_both,
means over chunks and partner maps; t_tm = max{t : d_act(t) ≥ d_ctx(t)}.
Swapping in a real partner keeps each input marginally in-distribution, which a
synthetic perturbation would not.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np
import torch

from .batches import DeviceChunks
from .checks import count
from .data import Chunks
from .data.chunks import whole_chunks
from .flow import action_readout, interpolate
from .nn import Progress, as_progress
from .stats import (NO_CONTEXT_TO_SWAP, TRAIN_LONGER, cluster_bootstrap_counts, last_nonnegative, percentile_band,
                    warning_lines)
from .stats import t_tm_from_curves  # noqa: F401  (re-exported)

VelocityFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class RelianceResult:
    t: np.ndarray
    d_act: np.ndarray
    d_ctx: np.ndarray
    d_act_low: np.ndarray
    d_act_high: np.ndarray
    d_ctx_low: np.ndarray
    d_ctx_high: np.ndarray
    t_tm: float
    t_tm_ci: tuple[float, float]
    t_tm_per_map: list[float]
    n_chunks: int
    n_partner_maps: int
    warnings: list[str] = field(default_factory=list)

    def __repr__(self) -> str:
        lo, hi = self.t_tm_ci
        return (f"RelianceResult(t_tm={self.t_tm:.3f} [{lo:.3f}, {hi:.3f}], {len(self.t)} flow times, "
                f"{self.n_chunks} chunks, {self.n_partner_maps} partner maps)" + warning_lines(self.warnings))

    def to_dict(self) -> dict:
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in asdict(self).items()}


def partner_map(episode: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """For each chunk a partner index drawn uniformly from the chunks of *other* episodes."""
    n = len(episode)
    if len(np.unique(episode)) < 2:
        raise ValueError("the reliance probe needs chunks from at least 2 episodes to pick partners")
    order = np.argsort(episode, kind="stable")
    ep_sorted = episode[order]
    uniq, start, count = np.unique(ep_sorted, return_index=True, return_counts=True)
    pos = np.searchsorted(uniq, episode)
    # draw among the n - count(own) others, then skip over the own-episode block
    k = (rng.random(n) * (n - count[pos])).astype(np.int64)
    k = np.where(k >= start[pos], k + count[pos], k)
    return order[k]


def require_varying_context(chunks: Chunks) -> None:
    """Refuse chunks whose context is one and the same everywhere (a project reading no context
    columns, or a constant one): swapping it changes nothing, so d_ctx is 0 at every flow time and
    t_tm reads 1 whatever the policy learned, with a warning to train longer that would not help."""
    c = chunks.context
    if len(c) and (c == c[:1]).all():
        what = ("is empty (the project reads no context columns)" if c.shape[1] == 0
                else f"is the same in every frame (all {c.shape[1]} of its values)")
        raise ValueError(f"t_tm cannot be read from these chunks: their context {what}, {NO_CONTEXT_TO_SWAP}")


def curves_from_deltas(t: np.ndarray, d_act: np.ndarray, d_ctx: np.ndarray, d_both: np.ndarray, *,
                       n_bootstrap: int = 200, seed: int = 0, episodes: np.ndarray | None = None,
                       partner_episodes: np.ndarray | None = None) -> RelianceResult:
    """Reliance curves, bands and t_tm from per-sample deltas of shape [maps, chunks, T].

    Exposed so that curves measured elsewhere (a lab's own probe on its GPUs)
    are turned into t_tm by exactly the same rule.

    With `episodes` ([chunks]: each chunk's episode) and `partner_episodes` ([maps,
    chunks]: its partner's), the bands are a bootstrap over whole episodes: each
    resample draws episodes with replacement and weighs a (chunk, partner) pair by
    the product of their episodes' multiplicities, the pairs a probe of the resampled
    data would form. Chunks of one episode share its context and motion, and every
    pair's two ends are drawn from the same episodes, so resampling chunks one by one
    (without them) counted as independent what is not. On Gaussian data with an exact
    t_tm, probed by the exact denoiser (200 draws each), its 95% interval held the exact
    value in 34% of draws of 40 episodes of 10 chunks, 30% of 20 of 20, 64% of 100 of 5
    and 80% of 400 of 1; the episode-pair interval in 94%, 89%, 94% and 98%.
    """
    d_act, d_ctx, d_both = (np.asarray(x, np.float64) for x in (d_act, d_ctx, d_both))
    t = np.asarray(t, np.float64)
    if not (d_act.ndim == 3 and d_act.shape == d_ctx.shape == d_both.shape and d_act.shape[2] == len(t)):
        raise ValueError(f"d_act, d_ctx and d_both must each be [maps, chunks, {len(t)} flow times]; got "
                         f"{d_act.shape}, {d_ctx.shape} and {d_both.shape}")
    # a NaN would compare false everywhere and read as "context dominates at every t" (t_tm = 0)
    for name, x in (("d_act", d_act), ("d_ctx", d_ctx), ("d_both", d_both)):
        if not np.isfinite(x).all() or (x < 0).any():
            raise ValueError(f"{name} holds {'negative' if np.isfinite(x).all() else 'NaN or infinite'} values: "
                             "each delta is a squared distance between two readouts, finite and ≥ 0")
    rng = np.random.default_rng(seed)
    n_maps, n = d_act.shape[:2]
    if (episodes is None) != (partner_episodes is None):
        raise ValueError("give both episodes and partner_episodes (an episode bootstrap weighs each pair by both "
                         "ends' episodes), or neither")
    if episodes is not None and (np.shape(episodes) != (n,) or np.shape(partner_episodes) != (n_maps, n)):
        raise ValueError(f"episodes must be [{n}] and partner_episodes [{n_maps}, {n}] (one per chunk, and one per "
                         f"partner), got {list(np.shape(episodes))} and {list(np.shape(partner_episodes))}")

    den = d_both.mean((0, 1))
    act, ctx = d_act.mean((0, 1)) / np.maximum(den, 1e-30), d_ctx.mean((0, 1)) / np.maximum(den, 1e-30)
    t_tm, warning = last_nonnegative(t, act - ctx)
    if episodes is None:  # chunks resampled one by one, each with its partners
        chunk_counts = rng.multinomial(n, np.full(n, 1 / n), size=n_bootstrap).astype(np.float64)

        def weights(rows: slice) -> np.ndarray:
            return np.broadcast_to(chunk_counts[rows][:, None, :], (len(chunk_counts[rows]), n_maps, n))
    else:
        _, ends = np.unique(np.concatenate([np.ravel(episodes), np.ravel(partner_episodes)]), return_inverse=True)
        counts = cluster_bootstrap_counts(np.zeros(ends.max() + 1), n_bootstrap, rng)  # [B, episodes]
        own, theirs = ends[:n], ends[n:].reshape(n_maps, n)

        def weights(rows: slice) -> np.ndarray:
            c = counts[rows]
            return c[:, own][:, None, :] * c[:, theirs]

    b_act, b_ctx = np.zeros((n_bootstrap, len(t))), np.zeros((n_bootstrap, len(t)))
    formed = np.ones(n_bootstrap, bool)
    block = max(1, (1 << 22) // (n_maps * n))  # resamples weighed at a time: [block, maps, chunks] floats
    for lo in range(0, n_bootstrap, block):
        rows = slice(lo, lo + block)
        w = weights(rows)
        sa, sc, sb = (np.einsum("bmn,mnt->bt", w, x) for x in (d_act, d_ctx, d_both))
        b_act[rows], b_ctx[rows] = sa / np.maximum(sb, 1e-30), sc / np.maximum(sb, 1e-30)
        formed[rows] = w.sum((1, 2)) > 0
    # a resample of one episode drawn again and again forms no pair (partners are from other
    # episodes): it says nothing, where its zeros read as t_tm = 1 (one in 9 draws of 3 episodes)
    b_act, b_ctx = (b_act[formed], b_ctx[formed]) if formed.any() else (act[None], ctx[None])
    a_lo, a_hi = percentile_band(b_act)
    c_lo, c_hi = percentile_band(b_ctx)
    boot = [last_nonnegative(t, a - c) for a, c in zip(b_act, b_ctx)]
    t_lo, t_hi = percentile_band(np.array([v for v, _ in boot]))
    warnings = [warning] if warning else []
    # resamples whose d_act is back above d_ctx at high noise (or never falls below it): the ones
    # that lift the interval's top, where the curves of all the data cross once
    back = float(np.mean([said is not None and v > 0 for v, said in boot]))
    if not warnings and back > 0.025:
        warnings.append(f"in {back:.0%} of the episode resamples d_act is above d_ctx again at high noise, which "
                        f"puts t_tm's interval top at {t_hi:.3f}: a trained probe crosses once, and one whose "
                        f"reliance on the noised action returns at high noise has not learned to cancel the noise "
                        f"there. {TRAIN_LONGER}")
    per_map = []
    for m in range(n_maps):
        den = np.maximum(d_both[m].mean(0), 1e-30)
        per_map.append(last_nonnegative(t, (d_act[m].mean(0) - d_ctx[m].mean(0)) / den)[0])
    return RelianceResult(t=np.asarray(t), d_act=act, d_ctx=ctx, d_act_low=a_lo, d_act_high=a_hi, d_ctx_low=c_lo,
                          d_ctx_high=c_hi, t_tm=t_tm, t_tm_ci=(float(t_lo), float(t_hi)), t_tm_per_map=per_map,
                          n_chunks=n, n_partner_maps=n_maps, warnings=warnings)


def diagnose_tm(velocity: VelocityFn, chunks: Chunks, *, n_chunks: int = 256, n_partner_maps: int = 5,
                n_flow_times: int = 24, seed: int = 0, n_bootstrap: int = 200, batch_size: int = 8192,
                device=None, progress: Progress | bool | None = None) -> RelianceResult:
    """Reliance curves d_act(t), d_ctx(t) of `velocity` on `chunks`, and t_tm.

    `velocity(x_t [B,H,d], context [B,k], t [B]) -> [B,H,d]`; x_t is built from
    `chunks.actions` exactly as given, so pass them in the space the callable
    works in (the built-in policy's `normalizer`). Partners are drawn among all
    of `chunks` from other episodes. The four readouts per (chunk, partner map,
    t) go through `velocity` in batches of up to `batch_size`. `progress`: a callable
    `(fraction, message)`, or True for a progress bar.
    """
    count("n_flow_times", n_flow_times, 2)  # 0 or 1: a crossing read off a grid of no interval
    for name, value in (("n_chunks", n_chunks), ("n_partner_maps", n_partner_maps), ("n_bootstrap", n_bootstrap),
                        ("batch_size", batch_size)):
        count(name, value)
    report = as_progress(progress, "diagnose_tm")
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    if len(chunks) == 0:
        raise ValueError("no chunks to probe")
    # chunks and partners inside their episodes only: a policy trained with the padding masked (as
    # e4p's and LeRobot's are) was never taught what to output past an episode's end, and a padded
    # chunk's repeated last action is not the motion it models
    chunks = whole_chunks(chunks, "probed")
    require_varying_context(chunks)
    n_all = len(chunks)
    probe = np.sort(rng.choice(n_all, min(n_chunks, n_all), replace=False))
    partners = np.stack([partner_map(chunks.episode, rng)[probe] for _ in range(n_partner_maps)])  # [M, n]
    dev = torch.device(device) if device is not None else None
    A = DeviceChunks(chunks)  # on the CPU: each readout batch goes to `device`
    C = torch.from_numpy(chunks.context)
    grid = np.linspace(0.0, 1.0, n_flow_times)
    n = len(probe)
    deltas = np.zeros((3, n_partner_maps, n, n_flow_times))
    i_idx = torch.from_numpy(np.tile(probe, n_partner_maps))
    j_idx = torch.from_numpy(partners.reshape(-1))
    for k, tk in enumerate(grid):
        a_i, a_j = A[i_idx], A[j_idx]
        # fresh noise per (map, chunk): x_t^j is j's own noised action
        x_i = interpolate(a_i, torch.randn(a_i.shape, generator=gen), torch.full((len(a_i),), float(tk)))
        x_j = interpolate(a_j, torch.randn(a_j.shape, generator=gen), torch.full((len(a_j),), float(tk)))
        c_i, c_j = C[i_idx], C[j_idx]
        # one batched call: [(x_i,c_i), (x_j,c_i), (x_i,c_j), (x_j,c_j)]
        X = torch.cat([x_i, x_j, x_i, x_j])
        Cc = torch.cat([c_i, c_i, c_j, c_j])
        ahat = _readout(velocity, X, Cc, float(tk), batch_size, dev).reshape(4, n_partner_maps, n, -1)
        base = ahat[0]
        deltas[0, :, :, k] = ((base - ahat[1]) ** 2).sum(-1).numpy()
        deltas[1, :, :, k] = ((base - ahat[2]) ** 2).sum(-1).numpy()
        deltas[2, :, :, k] = ((base - ahat[3]) ** 2).sum(-1).numpy()
        report((k + 1) / n_flow_times * 0.9, f"reliance probe t={tk:.3f} ({k + 1}/{n_flow_times})")
    result = curves_from_deltas(grid, deltas[0], deltas[1], deltas[2], n_bootstrap=n_bootstrap, seed=seed,
                                episodes=chunks.episode[probe], partner_episodes=chunks.episode[partners])
    report(1.0, f"t_tm = {result.t_tm:.4f}")
    return result


@torch.no_grad()
def _readout(velocity: VelocityFn, x: torch.Tensor, c: torch.Tensor, t: float, batch_size: int, dev) -> torch.Tensor:
    out = []
    for xb, cb in zip(x.split(batch_size), c.split(batch_size)):
        tb = torch.full((len(xb),), t)
        if dev is not None:
            xb, cb, tb = xb.to(dev), cb.to(dev), tb.to(dev)
        v = velocity(xb, cb, tb)
        if v.shape != xb.shape:  # a [B, d] or flattened answer would broadcast or fail far from here
            raise ValueError(f"velocity returned shape {tuple(v.shape)} for x_t of shape {tuple(xb.shape)}: "
                             "it must return one velocity per action entry, [B, H, d]")
        a = action_readout(xb, v, tb).double().flatten(1).cpu()
        if not torch.isfinite(a).all():
            raise ValueError(f"velocity returned NaN or infinite values at t = {t:.3f}: the model has diverged, "
                             "or chunks.actions are not in the space it was trained in (its normaliser)")
        out.append(a)
    return torch.cat(out)

