"""The pm boundary t_pm: where a flow-time-conditioned source classifier can no
longer tell pm's noised actions from pt's.

A classifier f(x_t, t) is trained on random t to separate x_t built from pm
chunks (label 1) from x_t built from pt chunks (label 0), with episodes split
into train and held-out sets so that no episode is seen on both sides: by
default cross-fitted, one classifier per fold of episodes, so that every
episode is held out once, and optionally repeated over fresh fold draws and
classifiers, their curves averaged; a classifier that never beat chance on its
validation episodes does not count. Its held-out AUC on a grid of flow times gives
AUC(t); t_pm is the earliest t with |AUC(t) − 0.5| ≤ σ on the piecewise-linear
curve through the grid.

Uncertainty is over held-out *episodes* (chunks of one episode are not
independent) and, when repeated, over the repeats: bands are a cluster bootstrap, p-values an episode-level
permutation test in the manner of classifier two-sample tests (Lopez-Paz &
Oquab, 2017), one-sided as theirs is: only a held-out AUC above chance is
evidence that pm differs from pt.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .batches import DeviceChunks
from .checks import count, within
from .data import Chunks, Normalizer
from .data.chunks import whole_chunks
from .flow import interpolate
from .nn import Diverged, Progress, SinusoidalTime, as_progress, default_device, mlp
from .stats import (auc_from_pairs, cluster_bootstrap_counts, episode_pair_counts, first_within,
                    isotonic_nonincreasing, percentile_band, permutation_p_values, warning_lines)


@dataclass
class SeparabilityResult:
    t: np.ndarray
    auc: np.ndarray  # raw held-out AUC(t)
    auc_fit: np.ndarray  # the curve t_pm is read from (monotone fit by default)
    ci_low: np.ndarray
    ci_high: np.ndarray
    p_value: np.ndarray  # [flow times]: one-sided, of AUC above chance
    sigma: float
    fit: str
    t_pm: float
    t_pm_ci: tuple[float, float]
    n_episodes: dict
    t_pm_raw: float = float("nan")  # the rule read off the raw curve
    t_pm_monotone: float = float("nan")  # ... and off the monotone fit
    n_chunks: dict = field(default_factory=dict)  # of each source, those read: inside their episodes
    folds: int = 1  # 1: one held-out split; k > 1: cross-fitted, every episode held out once
    repeats: int = 1  # fold draws and classifier initialisations whose AUC(t) is averaged
    # [repeats, flow times]: each repeat's raw curve; `auc` is their mean, over the repeats with a classifier
    # that beat chance (`learned`)
    auc_repeats: np.ndarray | None = None
    t_pm_repeats: list[float] = field(default_factory=list)  # ... and the rule read off each of them
    # [repeats][folds]: whether each classifier beat chance on its validation episodes; AUC(t) leaves out
    # the held-out episodes of one that did not, and the mean a repeat none of whose did
    learned: list[list[bool]] = field(default_factory=list)
    # [repeats, folds, flow times]: each classifier's own held-out AUC(t), over the episodes it held out
    # (with one split, the repeat's curve); `auc` pools those of the classifiers that beat chance
    auc_folds: np.ndarray | None = None
    # [repeats][folds]: the pm episodes (their ids in the pm chunks given) each classifier held out
    held_out_pm: list[list[list[int]]] = field(default_factory=list)
    # whether the held-out AUC is above chance anywhere on the grid: the p-value of its flow time furthest
    # above chance, adjusted for all of them (max-T, `e4p.stats.permutation_p_values`)
    p_global: float = float("nan")
    warnings: list[str] = field(default_factory=list)

    def __repr__(self) -> str:
        lo, hi = self.t_pm_ci
        return (f"SeparabilityResult(t_pm={self.t_pm:.3f} [{lo:.3f}, {hi:.3f}], sigma={self.sigma}, {len(self.t)} flow "
                f"times, AUC {self.auc[0]:.3f} at t={self.t[0]:.3f} to {self.auc[-1]:.3f} at t={self.t[-1]:.3f}, "
                f"held-out episodes pt {self.n_episodes.get('pt_test')} / pm {self.n_episodes.get('pm_test')})"
                + warning_lines(self.warnings))

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


class TimeConditionedClassifier(nn.Module):
    """MLP on per-dimension statistics of the chunk x_t and an embedding of t → logit of 'pm'.

    Precision mismatch shows as shifted or excess variance: calibration offsets
    (the chunk mean and its square), imprecise positions (the mean square) and
    high-frequency jitter (the log mean square of step-to-step differences).
    These 4·d statistics, pooled over the H steps, make each first-order and
    generalise from few episodes. Feeding the raw H·d chunk as well let the MLP
    tell training *episodes* apart by their trajectories and memorise their
    labels: its held-out loss rose above chance and t_pm read 0.
    """

    def __init__(self, action_dim: int, hidden: int = 256, depth: int = 3, time_dim: int = 32):
        super().__init__()
        self.time = SinusoidalTime(time_dim)
        self.net = mlp([4 * action_dim + time_dim] + [hidden] * depth + [1])

    def forward(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        # x: [B, H, d]
        mean = x.mean(1)
        mean_sq = (x * x).mean(1)
        jitter = torch.log(((x[:, 1:] - x[:, :-1]) ** 2).mean(1) + 1e-4) if x.shape[1] > 1 else torch.zeros_like(mean)
        return self.net(torch.cat([mean, mean * mean, mean_sq, jitter, self.time(t)], dim=-1)).squeeze(-1)

    def train_on(self, X0, X1, fit0, fit1, val0, val1, *, steps: int, batch_size: int, lr: float,
                 gen: torch.Generator, report: Progress, eval_every: int = 100) -> float:
        """Train on balanced batches (each class half of every batch, whatever the
        dataset sizes) at random t; keep the weights with the best validation loss."""
        dev = X0.device
        opt = torch.optim.AdamW(self.parameters(), lr=lr, weight_decay=1e-4)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
        loss_fn = nn.BCEWithLogitsLoss()
        half = batch_size // 2
        fit0, fit1 = torch.from_numpy(fit0), torch.from_numpy(fit1)
        labels = torch.cat([torch.zeros(half), torch.ones(half)]).to(dev)
        # a fixed validation draw so successive evaluations are comparable
        va = torch.cat([X0[torch.from_numpy(val0)], X1[torch.from_numpy(val1)]])
        vy = torch.cat([torch.zeros(len(val0)), torch.ones(len(val1))]).to(dev)
        vw = torch.cat([torch.full((len(val0),), 0.5 / len(val0)), torch.full((len(val1),), 0.5 / len(val1))]).to(dev)
        vt = torch.rand(len(va), generator=gen).to(dev)
        vx = interpolate(va, torch.randn(va.shape, generator=gen).to(dev), vt)
        best, best_state = float("inf"), None
        for step in range(steps + 1):
            if step % eval_every == 0 or step == steps:
                self.eval()
                with torch.no_grad():
                    vl = (nn.functional.binary_cross_entropy_with_logits(self(vx, vt), vy, reduction="none") * vw).sum()
                if not torch.isfinite(vl):  # NaN is never < best: no weights were kept, a TypeError followed
                    raise Diverged(f"the source classifier's validation loss is {vl.item()} at step {step} of "
                                   f"{steps}: pm's actions, normalised by pt's statistics, overflow it (pm on a far "
                                   "larger scale than pt: compare the datasets' action statistics, check units "
                                   "and frame), or its training diverged (a lower lr)")
                if vl.item() < best:
                    best, best_state = vl.item(), {k: v.clone() for k, v in self.state_dict().items()}
                report(step / steps, f"classifier step {step}/{steps}, validation loss {vl.item():.4f}")
                self.train()
            if step == steps:
                break
            i = fit0[torch.randint(len(fit0), (half,), generator=gen)]
            j = fit1[torch.randint(len(fit1), (half,), generator=gen)]
            a = torch.cat([X0[i], X1[j]])
            t = torch.rand(len(a), generator=gen).to(dev)
            x = interpolate(a, torch.randn(a.shape, generator=gen).to(dev), t)
            loss = loss_fn(self(x, t), labels)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
        self.load_state_dict(best_state)
        self.eval()
        return best


def fitted(auc: np.ndarray, how: str) -> np.ndarray:
    """The AUC(t) curve t_pm is read from: raw, or its monotone fit. The Bayes-optimal AUC neither rises
    with t nor falls below chance (a classifier that ignores x_t scores 0.5), so the fit is the
    least-squares curve with both properties. Without the floor, held-out episodes the classifier ranked
    the wrong way round (AUC 0.17 at t = 0, rising to chance) were pooled into a flat curve below chance,
    farther than σ from it everywhere, and read t_pm = 1: 11 of the 200 bootstrap resamples of `e4p demo`'s
    3 held-out pm episodes, whose interval read [0.79, 1] (now [0, 0.92]) where they may not separate pm
    at all. A fit that fell from above chance + σ to below chance − σ between grid points read no
    crossing either."""
    return isotonic_nonincreasing(auc, floor=0.5) if how == "monotone" else auc


def _split_episodes(episodes: np.ndarray, frac: float, rng: np.random.Generator, name: str):
    uniq = np.unique(episodes)
    if len(uniq) < 2:
        raise ValueError(f"{name} has {len(uniq)} episode(s); a held-out split by episode needs at least 2")
    perm = rng.permutation(uniq)
    n_test = min(max(1, int(round(frac * len(uniq)))), len(uniq) - 1)
    test = np.isin(episodes, perm[:n_test])
    return np.flatnonzero(~test), np.flatnonzero(test)


def _fold_episodes(episodes: np.ndarray, folds: int, rng: np.random.Generator, name: str):
    """(training, held-out) chunk indices of each of `folds` folds of whole episodes, as even as they go."""
    uniq = np.unique(episodes)
    # every fold holds out one episode or more, and the others train on 2 or more (early stopping splits
    # them): k ≥ 3 folds of k episodes train on k − 1, but 2 folds of 3 leave one fold 1 to train on
    if len(uniq) < folds or len(uniq) - -(-len(uniq) // folds) < 2:
        need = 4 if folds == 2 else folds
        raise ValueError(f"{name} has {len(uniq)} episode(s); {folds} folds need at least {need}, so that each "
                         "fold holds one out and trains on 2 or more (fewer folds, or folds=1)")
    fold = np.empty(len(uniq), np.int64)
    fold[rng.permutation(len(uniq))] = np.arange(len(uniq)) % folds
    of = fold[np.searchsorted(uniq, episodes)]
    return [(np.flatnonzero(of != f), np.flatnonzero(of == f)) for f in range(folds)]


@dataclass(frozen=True)
class _Training:
    """How each classifier of one diagnosis trains and scores its held-out episodes."""
    steps: int
    batch_size: int
    hidden: int
    lr: float
    n_noise_draws: int
    max_eval_chunks: int
    device: torch.device


def _score_held_out(X_pt, X_pm, pt, pm, pm_ids, splits, grid, rng, gen, how: _Training, progress_of):
    """Per split, a classifier trained on its training episodes scores its held-out ones at every
    flow time of `grid`. Returns (scores [n_flow_times, n_noise_draws, n], episode of each, label) per
    split, and each classifier's best validation loss. `progress_of(f)`: split f's progress, a callable
    (lo, hi, fraction, message) over its share [lo, hi] of [0, 1]."""
    folds, n_flow_times, dev = len(splits), len(grid), how.device
    scored, best_vals = [], []
    for f, (tr_pt, te_pt, tr_pm, te_pm) in enumerate(splits):
        part = progress_of(f)

        # early stopping on a validation split of the *training* episodes: at low t the
        # classifier can memorise individual chunks, which lowers its held-out AUC
        fit_pt, val_pt = _split_episodes(pt.episode[tr_pt], 0.15, rng, "pt (training part)")
        fit_pm, val_pm = _split_episodes(pm.episode[tr_pm], 0.15, rng, "pm (training part)")
        # the validation draw is noised once and kept, so it is capped as the held-out set is: at
        # 15 % of the training chunks it was the one set a job held at H times its frames' size
        val_pt = _cap(tr_pt[val_pt], how.max_eval_chunks // 2, rng)
        val_pm = _cap(tr_pm[val_pm], how.max_eval_chunks // 2, rng)
        model = TimeConditionedClassifier(pt.action_dim, how.hidden).to(dev)
        best_vals.append(model.train_on(X_pt, X_pm, tr_pt[fit_pt], tr_pm[fit_pm], val_pt, val_pm, steps=how.steps,
                                        batch_size=how.batch_size, lr=how.lr, gen=gen,
                                        report=lambda fr, m: part(0, 0.75, fr, m)))
        # held-out evaluation: a fixed subsample (for cost; the folds share the cap), several noise
        # draws per grid point
        te_pt = _cap(te_pt, max(1, how.max_eval_chunks // (2 * folds)), rng)
        te_pm = _cap(te_pm, max(1, how.max_eval_chunks // (2 * folds)), rng)
        A = torch.cat([X_pt[torch.from_numpy(te_pt)], X_pm[torch.from_numpy(te_pm)]])
        scores = np.zeros((n_flow_times, how.n_noise_draws, len(A)), np.float32)
        with torch.no_grad():
            for k, tk in enumerate(grid):
                for r in range(how.n_noise_draws):
                    t = torch.full((len(A),), float(tk), device=dev)
                    x = interpolate(A, torch.randn(A.shape, generator=gen).to(dev), t)
                    scores[k, r] = torch.cat([model(xb, tb) for xb, tb in zip(x.split(8192), t.split(8192))]
                                             ).cpu().numpy()
                part(0.75, 1, (k + 1) / n_flow_times, f"held-out AUC at t={tk:.3f} ({k + 1}/{n_flow_times})")
        scored.append((scores, np.concatenate([pt.episode[te_pt], pm_ids[te_pm]]),
                       np.concatenate([np.zeros(len(te_pt)), np.ones(len(te_pm))])))
        del A, model
    return scored, best_vals


def _fold_progress(report: Progress, rep: int, repeats: int, f: int, folds: int):
    """Classifier f of repeat rep's progress (lo, hi, fraction, message) over its share [lo, hi] of its
    own part of the first 80 % of the diagnosis, named by its repeat and fold where there are several."""
    where = ", ".join([f"repeat {rep + 1}/{repeats}"] * (repeats > 1) + [f"fold {f + 1}/{folds}"] * (folds > 1))
    at = rep * folds + f
    return lambda lo, hi, frac, msg: report(0.8 * (at + lo + (hi - lo) * frac) / (folds * repeats),
                                            (f"{where}: " if where else "") + msg)


def _permuted_within(labels: np.ndarray, fold: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """`labels` shuffled among the episodes of each fold (with one fold, `rng.permutation(labels)`)."""
    out = labels.copy()
    for f in np.unique(fold):
        at = np.flatnonzero(fold == f)
        out[at] = rng.permutation(labels[at])
    return out


@dataclass
class _Pooled:
    """The held-out scores of every repeat's classifiers, pooled into AUC(t) with its bootstrap and
    permutations (`_pool_held_out`)."""
    auc: np.ndarray  # [flow times]: the counted repeats' mean curve
    auc_repeats: np.ndarray  # [repeats, flow times]: each repeat's own, over the folds it keeps
    boot: np.ndarray  # [resamples, flow times]: the mean curve of each resample of episodes and repeats
    p_value: np.ndarray  # [flow times]: of AUC above chance, under permutations of the episodes' labels
    p_global: float  # of the flow time furthest above chance, adjusted for them all (`permutation_p_values`)
    counted: np.ndarray  # [repeats] bool: the repeats the mean curve averages
    kept: np.ndarray  # [repeats, folds] bool: the classifiers whose held-out episodes their repeat's curve reads
    auc_folds: np.ndarray  # [repeats, folds, flow times]: each classifier's own, over the episodes it held out
    fold_pairs: np.ndarray  # [repeats, folds]: the (pm, pt) pairs of scores each of those compares
    positive: np.ndarray  # [episodes] bool: pm's
    used: np.ndarray  # [episodes] bool: those the mean curve reads, held out in a kept fold of a counted repeat


def _pool_held_out(runs, learned: np.ndarray, n_bootstrap: int, rng: np.random.Generator,
                   report: Progress) -> _Pooled:
    """`runs[rep][f]` = (scores [flow times, noise draws, n], episode of each, label) of repeat rep's
    classifier f, which beat chance on its validation episodes where `learned[rep, f]`.

    A classifier that never beat chance (early stopping kept it untrained) ranks its held-out episodes
    by its random initialisation: no signal, yet with 2 pm episodes a fold far from 0.5 either way, and
    averaged with the classifiers that learned it pulled AUC(t) toward chance. Its held-out episodes are
    left out; a repeat with no classifier that learned is read (its own curve, over all its folds) but
    left out of the mean; where none learned at all, all count (and diagnose_pm warns)."""
    repeats, folds = learned.shape
    n_flow_times, n_noise_draws = runs[0][0][0].shape[:2]
    # every resample and permutation acts on whole episodes, so one episode-pair count
    # matrix per grid point makes each of them an exact O(E²) sum instead of a re-sort
    groups = np.concatenate([g for scored in runs for _, g, _ in scored])
    y = np.concatenate([lab for scored in runs for _, _, lab in scored])
    ep_ids = np.unique(groups)
    positive = np.isin(ep_ids, np.unique(groups[y == 1]))
    # each episode's fold in each repeat (-1: not held out in that repeat's one split)
    ep_fold = np.full((repeats, len(ep_ids)), -1)
    for rep, scored in enumerate(runs):
        for f, (_, g, _) in enumerate(scored):
            ep_fold[rep, np.searchsorted(ep_ids, g)] = f
    counted = learned.any(1) if learned.any() else np.ones(repeats, bool)
    kept = learned | ~learned.any(1, keepdims=True)
    in_kept = (ep_fold >= 0) & np.take_along_axis(kept, np.maximum(ep_fold, 0), 1)
    # under cross-fitting, only episodes one classifier scored compare; resamples and permutations
    # keep each fold's episodes of each source in that fold. Repeats draw their folds apart, so over
    # several the resamples keep each source's episodes and the permutations shuffle them all; each
    # resample also draws the repeats it averages, for the classifiers' training variance
    comparable = [None if folds == 1 else (e[:, None] == e[None, :]) & keep[:, None]
                  for e, keep in zip(ep_fold, in_kept)]
    one = repeats == 1
    boot_c = cluster_bootstrap_counts(2 * ep_fold[0] + positive if one else positive, n_bootstrap, rng)
    perm_pos = np.stack([_permuted_within(positive, ep_fold[0] if one else np.zeros(len(ep_ids)), rng)
                         for _ in range(n_bootstrap)])
    weight = counted / counted.sum()  # each repeat's in the mean curve
    boot_rep = rng.multinomial(counted.sum(), weight, size=n_bootstrap) / counted.sum()
    auc_rep = np.zeros((repeats, n_flow_times))
    auc_folds, fold_pairs = np.zeros((repeats, folds, n_flow_times)), np.zeros((repeats, folds))
    held = ep_fold[:, :, None] == np.arange(folds)  # [repeats, episodes, folds]: who held each out
    # each classifier alone: the pairs of the episodes it held out
    alone = [[h[:, None] & h for h in held_rep.T] for held_rep in held]
    boot = np.zeros((repeats, n_bootstrap, n_flow_times))
    perm = np.zeros((repeats, n_bootstrap, n_flow_times))
    for k in range(n_flow_times):
        for rep, scored in enumerate(runs):
            pairs, sizes = np.zeros((len(ep_ids), len(ep_ids))), np.zeros(len(ep_ids))
            for scores, g, _ in scored:
                ids, n, A = episode_pair_counts(scores[k].reshape(-1), np.tile(g, n_noise_draws))
                at = np.searchsorted(ep_ids, ids)
                pairs[np.ix_(at, at)], sizes[at] = A, n
            auc_rep[rep, k] = auc_from_pairs(pairs, sizes, positive, comparable=comparable[rep])
            for f, mine in enumerate(alone[rep]):
                auc_folds[rep, f, k] = auc_from_pairs(pairs, sizes, positive, comparable=mine)
            if k == 0:  # the scores each episode holds are alike at every flow time
                fold_pairs[rep] = (sizes * positive) @ held[rep] * ((sizes * ~positive) @ held[rep])
            boot[rep, :, k] = auc_from_pairs(pairs, sizes, positive, boot_c, comparable[rep])
            perm[rep, :, k] = auc_from_pairs(pairs, sizes, perm_pos, comparable=comparable[rep])
        report((k + 1) / n_flow_times, f"bootstrap and permutations {k + 1}/{n_flow_times}")
    auc = np.average(auc_rep, axis=0, weights=weight)
    # one-sided: a classifier that tells pm from pt ranks held-out pm above held-out pt. A held-out AUC
    # below chance is no such evidence, only a chance fit to training episodes that the held-out ones
    # happen to oppose; a two-sided test read it as pm differing from pt (bench/diagnose.py --p-values,
    # pm drawn from pt's own law: of 20 seeds, 7 had some p < 0.05, 2 of them where AUC was below chance)
    p_value, p_global = permutation_p_values(auc, np.average(perm, axis=0, weights=weight))
    return _Pooled(auc=auc, auc_repeats=auc_rep, boot=np.einsum("br,rbk->bk", boot_rep, boot), p_value=p_value,
                   p_global=p_global,
                   counted=counted, kept=kept, auc_folds=auc_folds, fold_pairs=fold_pairs, positive=positive,
                   used=in_kept[counted].any(0))


def _disagreeing_fold(pooled: _Pooled, margin: float) -> tuple[int, int, int, float, float] | None:
    """(repeat, fold, flow time index, its AUC, the others'): the counted classifier whose held-out AUC lies
    more than `margin` below chance where the other classifiers of its repeat that count, pooled by their
    score pairs, lie more than `margin` above it, at the widest such gap; None if there is none.

    Such a classifier has learned, from its training episodes, something that tells pm from pt there and
    that its held-out pm episodes lack, or hold the other way round: what separates the sources differs
    from one pm episode to another. On the paper study's pm at s = 4 (`bench/diagnose.py --disagreement`) it is
    where the episodes lie: two of the 10 lie toward +x of pt's workspace (their actions' mean 1.3 and 2.4
    sd of pt's episodes' from pt's), the other eight between -1.8 and +0.6, and the fold that held out
    both read AUC 0.00-0.04 at t = 0.13-0.52 where the other classifiers that counted read 0.57-0.86."""
    worst, widest = None, 0.0
    for rep in np.flatnonzero(pooled.counted):
        kept = np.flatnonzero(pooled.kept[rep] & (pooled.fold_pairs[rep] > 0))
        for f in kept if len(kept) > 1 else []:
            rest = kept[kept != f]
            w = pooled.fold_pairs[rep, rest]
            others = w @ pooled.auc_folds[rep, rest] / w.sum()
            own = pooled.auc_folds[rep, f]
            gap = np.where((own < 0.5 - margin) & (others > 0.5 + margin), others - own, 0.0)
            k = int(np.argmax(gap))
            if gap[k] > widest:
                worst, widest = (int(rep), int(f), k, float(own[k]), float(others[k])), gap[k]
    return worst


def diagnose_pm(pt: Chunks, pm: Chunks, *, n_flow_times: int = 24, sigma: float = 0.05, n_bootstrap: int = 200,
                seed: int = 0, normalize: bool = True, fit: str = "monotone", test_fraction: float = 0.3,
                folds: int = 5, repeats: int = 1, n_noise_draws: int = 4, steps: int = 800, batch_size: int = 512,
                hidden: int = 128, lr: float = 1e-3, max_eval_chunks: int = 10000, leave_out_unlearned: bool = True,
                device=None, progress: Progress | bool | None = None) -> SeparabilityResult:
    """Held-out AUC(t) of a pm-vs-pt classifier and the boundary t_pm.

    `fit="monotone"` (the default) reads t_pm from the least-squares
    non-increasing fit of AUC(t): the Bayes-optimal AUC cannot rise with t, so
    pooling adjacent violators removes held-out noise without bias. Measured on
    four exact Gaussian cases × 3 seeds (`bench/diagnose.py --fit-accuracy`):
    mean |t_pm − exact| 0.0054 monotone vs 0.0055 raw, never worse in any case,
    so monotone is the default; `fit="raw"` reads the raw curve instead. Both
    values are reported (`t_pm_monotone`, `t_pm_raw`). `max_eval_chunks` caps, half
    from each source, both the held-out evaluation and the classifier's validation draw.
    `folds=k > 1` (5 by default) cross-fits: each source's episodes fall into k folds, k classifiers
    each train on all folds but one and score that one, so every episode is held out once (k times
    the training) and AUC(t) compares episodes scored by the same classifier. A source of fewer than
    k episodes makes it as many folds, one episode held out in each (`folds` in the result).
    `folds=1` holds `test_fraction` of each source's episodes out once instead. On `e4p demo`'s data
    (10 pm episodes, 3 of them held out by one split) 5 folds read t_pm 0.78–0.87 for 5 of 6 data
    seeds where one split read 0.03 for 2 of them; the price is an interval that resamples the
    held-out episodes but not the classifiers' training, narrower than one split's and, on
    independent chunks, narrower than it should be (`bench/diagnose.py --few-episodes`).
    `repeats=r > 1` runs the whole held-out procedure r times, each with its own draw of the folds (or
    the split) and its own classifier initialisations, and reads t_pm off the mean of the r AUC(t)
    curves (`auc_repeats`; the first is the one-repeat run's own): the seed alone moved one draw's
    t_pm from 0 to 0.66 on the paper study's 10 pm episodes (`bench/diagnose.py --imprecision`). The
    interval then resamples the r repeats as well as the episodes, so it holds the classifiers'
    training variance of the average; `t_pm_repeats` holds each repeat's own reading, and a spread of
    them of REPEAT_SPREAD or more is a warning. r times the cost.
    A classifier whose best validation loss never beat chance (CHANCE_LOSS; `learned` in the result)
    does not count: AUC(t) leaves out the episodes it held out, and the mean any repeat none of whose
    classifiers did (`_pool_held_out`); where none did at all, all count and a warning says so.
    `leave_out_unlearned=False` counts every classifier, as diagnose_pm did before 2026-12-21, for
    comparison (`bench/diagnose.py --left-out`); `learned` still says which beat chance.
    Each classifier's own held-out curve is kept (`auc_folds`, with the pm episodes it held out in
    `held_out_pm`); one that counts yet lies DISAGREEMENT σ below chance where the others lie as far
    above is a warning: pm's episodes then differ from pt in different ways (`_disagreeing_fold`).
    `progress`: a callable `(fraction, message)`, or True for a progress bar.
    """
    if fit not in ("monotone", "raw"):
        raise ValueError("fit must be 'monotone' or 'raw'")
    if pt.shape[1:] != pm.shape[1:]:
        raise ValueError(f"pt chunks are {pt.shape[1:]} but pm chunks are {pm.shape[1:]}; "
                         "both need the same horizon and action dimension")
    # only chunks inside their episodes: one past its end repeats the final action, and a source of
    # shorter episodes (a handheld device's quicker demos) holds more of them, so the classifier told
    # the sources apart by episode length, not precision (pm of pt's very action law, in episodes of
    # 20 frames against 100, read t_pm = 0.76 where the exact answer is 0)
    pt, pm = whole_chunks(pt, "pt"), whole_chunks(pm, "pm")
    if not 0 < sigma < 0.5:
        raise ValueError("sigma must be in (0, 0.5)")
    # n_flow_times=0 or 1 read t_pm = 1 off a grid of no interval; steps=0 failed in torch's scheduler
    count("n_flow_times", n_flow_times, 2)
    for name, value in (("steps", steps), ("n_bootstrap", n_bootstrap), ("n_noise_draws", n_noise_draws),
                        ("batch_size", batch_size), ("hidden", hidden)):
        count(name, value)
    count("max_eval_chunks", max_eval_chunks, 2)
    count("folds", folds)
    count("repeats", repeats)
    if folds > 1:  # never more folds than the scarcer source has episodes: each then holds one out
        folds = min(folds, len(np.unique(pt.episode)), len(np.unique(pm.episode)))
    within("test_fraction", test_fraction, 0, 1, open_lo=True, open_hi=True)
    within("lr", lr, 0, math.inf, open_lo=True, open_hi=True)
    report = as_progress(progress, "diagnose_pm")
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    dev = default_device(device)

    f_pt, f_pm = pt.frames, pm.frames
    if normalize:
        norm = Normalizer.fit(pt.frames, weights=pt.step_counts())
        f_pt, f_pm = norm.normalize(f_pt), norm.normalize(f_pm)
    X_pt, X_pm = DeviceChunks(pt, f_pt, dev), DeviceChunks(pm, f_pm, dev)
    how = _Training(steps=steps, batch_size=batch_size, hidden=hidden, lr=lr, n_noise_draws=n_noise_draws,
                    max_eval_chunks=max_eval_chunks, device=dev)
    grid = np.linspace(0.0, 1.0, n_flow_times)
    # pm's ids moved past pt's: a lab's own ids may be negative, and pm's -200..-1 shifted by pt's
    # max + 1 alone landed on pt's held-out episodes, which then counted as pm (AUC 0.87 read 0.79)
    pm_ids = pm.episode - pm.episode.min() + pt.episode.max() + 1
    runs, all_splits, best_vals = [], [], []  # per repeat, per fold: what _score_held_out returns
    for rep in range(repeats):
        if folds == 1:
            splits = [(*_split_episodes(pt.episode, test_fraction, rng, "pt"),
                       *_split_episodes(pm.episode, test_fraction, rng, "pm"))]
        else:
            splits = [(*a, *b) for a, b in zip(_fold_episodes(pt.episode, folds, rng, "pt"),
                                                _fold_episodes(pm.episode, folds, rng, "pm"))]
        all_splits += splits
        scored, vals = _score_held_out(X_pt, X_pm, pt, pm, pm_ids, splits, grid, rng, gen, how,
                                       lambda f, rep=rep: _fold_progress(report, rep, repeats, f, folds))
        runs.append(scored)
        best_vals += vals

    learned = np.asarray(best_vals).reshape(repeats, folds) < CHANCE_LOSS
    reads = learned if leave_out_unlearned else np.ones_like(learned)  # the classifiers AUC(t) reads
    pooled = _pool_held_out(runs, reads, n_bootstrap, rng, lambda fr, m: report(0.8 + 0.19 * fr, m))
    auc, counted, p_value = pooled.auc, pooled.counted, pooled.p_value
    ci_low, ci_high = percentile_band(pooled.boot)

    def read_t_pm(raw_curve: np.ndarray, how: str) -> float | None:
        """The paper's rule on the raw curve or its monotone fit; None if never within σ."""
        return first_within(grid, np.abs(fitted(raw_curve, how) - 0.5), sigma)

    def t_pm_of(raw_curve: np.ndarray) -> float:
        """`read_t_pm` with `fit`, never within σ read as t_pm = 1."""
        v = read_t_pm(raw_curve, fit)
        return 1.0 if v is None else v

    curve = fitted(auc, fit)
    # never within σ on the grid reads as t_pm = 1: pm admitted nowhere
    by_fit = {how: read_t_pm(auc, how) for how in ("raw", "monotone")}
    warnings: list[str] = []
    if not learned.any():
        # early stopping kept (nearly) the untrained classifier: "chance everywhere" is then a
        # statement about the classifier, not about the data, and t_pm = 0 would admit pm everywhere
        warnings.append(f"the classifier never beat chance on held-out training episodes (validation loss "
                        f"{np.mean(best_vals):.3f} ≥ ln 2): with this little data a low t_pm is not evidence "
                        "that pm matches pt")
    if by_fit[fit] is None:
        warnings.append(f"AUC never comes within {sigma} of chance on the grid: pm is separable at every "
                        "flow time, so t_pm = 1 admits it nowhere")
    if (units := scale_mismatch(pt, pm)) is not None:
        warnings.append(units)
    by_fit = {how: 1.0 if v is None else v for how, v in by_fit.items()}
    t_pm = by_fit[fit]
    lo, hi = percentile_band(np.asarray([t_pm_of(b) for b in pooled.boot]))
    n_test = {"pt": int((~pooled.positive).sum()), "pm": int(pooled.positive.sum())}
    # the episodes AUC(t) reads, where classifiers that never beat chance left theirs out
    n_read = {"pt": int((~pooled.positive & pooled.used).sum()), "pm": int((pooled.positive & pooled.used).sum())}
    held_out = (f"{n_read['pm']} {'held-out ' if folds == 1 else ''}pm episode{'s' if n_read['pm'] != 1 else ''} "
                f"against {n_read['pt']} pt one{'s' if n_read['pt'] != 1 else ''}"
                + ("" if folds == 1 else f", each held out once in {folds} folds")
                + ("" if repeats == 1 else f", over {repeats} repeats")
                + (f" (those of the {reads.sum()} classifier{'s' if reads.sum() != 1 else ''} of "
                   f"{reads.size} that beat chance)"
                   if reads.any() and not reads.all() else ""))
    # one classifier in five left out is common at a few episodes a fold (its validation part is 2 or
    # 3 episodes, whose loss is noisy) and costs a fifth of the held-out evidence; half is worth a word
    if reads.any() and (~reads).mean() >= 0.5:
        of = (f"the {reads.size} classifiers ({repeats} repeats × {folds} {'folds' if folds > 1 else 'split'})"
              if repeats > 1 else f"the {folds} folds' classifiers")
        warnings.append(f"{(~reads).sum()} of {of} never beat chance on their validation episodes (loss ≥ ln 2): "
                        f"AUC(t) reads only the {n_read['pm']} pm and {n_read['pt']} pt episodes the other "
                        f"{reads.sum()} held out"
                        + (f", and its mean leaves out the {(~counted).sum()} repeat(s) none of whose did"
                           if not counted.all() else ""))
    # the classifier learned (else the warning above), yet its held-out AUC is above chance at no flow time
    # by the permutation test, where n_bootstrap permutations can resolve the level: 3 held-out pm
    # episodes in `e4p demo` read t_pm = 0.86 [0.79, 1] with no word, their smallest p-value 0.055.
    # "At no flow time" is one test of all of them, so it reads p_global, the p-value adjusted for the
    # grid: pm drawn from pt's own law showed some one-sided p < 0.05 in half the seeds, 2 in 20 once
    # adjusted (bench/diagnose.py --p-values)
    if learned.any() and t_pm > grid[0] and pooled.p_global > SIGNIFICANCE and 1 / (1 + n_bootstrap) <= SIGNIFICANCE:
        warnings.append(f"the held-out AUC is not significantly above chance at any flow time (smallest permutation "
                        f"p-value {p_value.min():.2g}, {pooled.p_global:.2g} adjusted for the {len(grid)} flow "
                        f"times read, over {held_out}): they do not show pm to differ from pt, so t_pm = {t_pm:.2f} "
                        "may be noise; more episodes of both tell")
    if hi - lo >= WIDE_INTERVAL:
        warnings.append(f"t_pm's 95% interval [{lo:.2f}, {hi:.2f}] spans {hi - lo:.0%} of the flow-time axis: "
                        f"{held_out}{',' if folds > 1 else ''} do not place it; more episodes of both narrow it"
                        + (", as does holding out every episode once (folds=5)" if folds == 1 else ""))
    # only where the held-out AUC is above chance at all: without a signal the folds' curves scatter
    # either side of chance (the paper study's control, pm on pt's own conditions), and the warning
    # above says so; and only beyond DISAGREEMENT σ either side, where a fold holds 1 or 2 pm episodes
    # (one of 4 pm episodes read 0.44 at t = 1 where the others read 0.56, pure noise at any t_pm)
    if (folds > 1 and pooled.p_global < SIGNIFICANCE
            and (odd := _disagreeing_fold(pooled, DISAGREEMENT * sigma)) is not None):
        rep, f, k, own, others = odd
        where = f"repeat {rep + 1}'s fold {f + 1}" if repeats > 1 else f"fold {f + 1}"
        warnings.append(f"the classifiers disagree: {where}'s ranks its held-out pm episodes below pt at t = "
                        f"{grid[k]:.2f} (AUC {own:.2f}) where the other classifiers that count read {others:.2f}. What "
                        "tells these pm from pt differs from one pm episode to another (where in the workspace "
                        "they are, say, more than how precise), so a fold that holds out episodes unlike the "
                        f"others' is scored the wrong way round, and t_pm = {t_pm:.2f} pools it; `auc_folds` has "
                        "each classifier's curve, and more pm episodes tell")
    t_pm_repeats = [t_pm_of(a) for a in pooled.auc_repeats]  # with one repeat, [t_pm]: its curve is `auc`
    read = [v for v, c in zip(t_pm_repeats, counted) if c]  # the repeats the mean curve averages
    if max(read) - min(read) >= REPEAT_SPREAD:
        # a statement about one repeat, not about the mean: at the benchmark's s = 4 single repeats
        # read 0-0.77 and four repeats' mean 0.23-0.28 over four seeds
        warnings.append(f"the {len(read)} repeats' own curves read t_pm from {min(read):.2f} to "
                        f"{max(read):.2f}: one repeat alone would not place the boundary, and t_pm = "
                        f"{t_pm:.2f} is read off their mean curve; if that moves with the seed too, more repeats "
                        "or more episodes of both steady it")
    report(1.0, f"t_pm = {t_pm:.4f} [{lo:.4f}, {hi:.4f}]")
    return SeparabilityResult(
        t=grid, auc=auc, auc_fit=curve, ci_low=ci_low, ci_high=ci_high, p_value=p_value, sigma=sigma, fit=fit,
        t_pm=float(t_pm), t_pm_ci=(float(lo), float(hi)),
        # under cross-fitting, "_train" is the fewest one fold's classifier trained on
        n_episodes={"pt_train": min(len(np.unique(pt.episode[s[0]])) for s in all_splits), "pt_test": n_test["pt"],
                    "pm_train": min(len(np.unique(pm.episode[s[2]])) for s in all_splits), "pm_test": n_test["pm"]},
        folds=folds, repeats=repeats, auc_repeats=pooled.auc_repeats, t_pm_repeats=[float(v) for v in t_pm_repeats],
        learned=learned.tolist(), auc_folds=pooled.auc_folds, p_global=pooled.p_global,
        held_out_pm=[[np.unique(pm.episode[s[3]]).tolist() for s in all_splits[rep * folds:(rep + 1) * folds]]
                     for rep in range(repeats)],
        warnings=warnings, t_pm_raw=by_fit["raw"], t_pm_monotone=by_fit["monotone"],
        n_chunks={"pt": len(pt), "pm": len(pm)})


# a classifier whose best validation loss is not this far below ln 2 (the loss of scoring 0.5 everywhere)
# never beat chance
CHANCE_LOSS = math.log(2) - 0.002

# a t_pm interval this wide (of the [0, 1] axis) says the held-out episodes cannot place t_pm
WIDE_INTERVAL = 0.5

# the permutation test's level: a held-out AUC whose p-value is above it at every flow time does not
# show pm to differ from pt at all
SIGNIFICANCE = 0.05

# a classifier whose held-out AUC lies this many σ below chance where the others', pooled, lie as far above
# it is scored the wrong way round from them (see `_disagreeing_fold`)
DISAGREEMENT = 2.0

# each repeat's own t_pm this far apart (of the [0, 1] axis) is training noise as large as the gaps
# between the boundaries the paper's tasks read (0.3 to 0.9): one repeat's t_pm would not be trusted
REPEAT_SPREAD = 0.25

# a pm dimension whose spread is this many times pt's (either way), or whose mean lies this many
# pt standard deviations from pt's, is not imprecision but another unit or frame
SCALE_MISMATCH = 10.0


def scale_mismatch(pt: Chunks, pm: Chunks) -> str | None:
    """What to check when pm's raw actions sit on another scale than pt's, or None.

    Imprecision adds spread of the order of a task's tolerances; a pm ten times as spread
    as pt's whole workspace, or ten workspaces away, is in other units (millimetres beside
    metres) or another frame (an end-effector pose beside joint angles). Such pm is
    separable up to pure noise: t_pm near 1 then says nothing of its precision. Read off
    the chunks' first actions, which are each frame once.
    """
    a, b = pt.first_actions().astype(np.float64), pm.first_actions().astype(np.float64)
    sd_pt, sd_pm = a.std(0), b.std(0)
    floor = 1e-6 * max(1.0, float(np.abs(a).max(initial=0)))  # a dimension constant in pt has no scale
    ratio = np.maximum(sd_pm, floor) / np.maximum(sd_pt, floor)
    shift = np.abs(b.mean(0) - a.mean(0)) / np.maximum(sd_pt, floor)
    off = np.flatnonzero((ratio > SCALE_MISMATCH) | (ratio < 1 / SCALE_MISMATCH) | (shift > SCALE_MISMATCH))
    if not len(off):
        return None
    said = ", ".join(f"{i} (spread ×{ratio[i]:.3g}, mean {shift[i]:.3g} pt standard deviations away)" for i in off[:4])
    more = f" and {len(off) - 4} more" if len(off) > 4 else ""
    return (f"pm's raw action dimension(s) {said}{more} are on another scale than pt's: check that both sources "
            "record the action in the same units and frame (millimetres beside metres, an end-effector pose "
            "beside joint angles) before reading t_pm as pm's imprecision")


def _cap(index: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    if len(index) <= n:
        return index
    return np.sort(rng.choice(index, n, replace=False))
