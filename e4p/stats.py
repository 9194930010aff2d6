"""Statistics the diagnostics share: weighted AUC, cluster bootstrap, crossings."""

from __future__ import annotations

import numpy as np


def weighted_auc(scores: np.ndarray, labels: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """AUC of `scores` for `labels` (1 = positive) under per-sample `weights`.

    `labels` and `weights` may each be [n] or [B, n] (B resamples or
    permutations at once); one sort serves all of them, so B resamples cost
    O(B·n) after an O(n log n) sort. Tied scores count one half, as in the
    Mann-Whitney statistic. Returns a scalar, or [B] when either is 2-D.
    """
    scores = np.asarray(scores)
    batched = np.ndim(labels) == 2 or (weights is not None and np.ndim(weights) == 2)
    y = np.atleast_2d(np.asarray(labels).astype(bool))
    w = np.ones((1, len(scores))) if weights is None else np.atleast_2d(np.asarray(weights, np.float64))
    order = np.argsort(scores, kind="stable")
    s, y, w = scores[order], y[:, order], w[:, order]
    wpos, wneg = w * y, w * ~y
    # group tied scores so each positive sees negatives strictly below plus half of those tied
    starts = np.flatnonzero(np.concatenate([[True], s[1:] != s[:-1]]))
    neg_in_group = np.add.reduceat(wneg, starts, axis=1)
    neg_below = np.cumsum(neg_in_group, axis=1) - neg_in_group
    group = np.repeat(np.arange(len(starts)), np.diff(np.concatenate([starts, [len(s)]])))
    credit = neg_below[:, group] + 0.5 * neg_in_group[:, group]
    num = (wpos * credit).sum(1)
    den = wpos.sum(1) * wneg.sum(1)
    out = np.where(den > 0, num / np.where(den > 0, den, 1), 0.5)
    return out if batched else out[0]


def cluster_bootstrap_weights(groups: np.ndarray, n_boot: int, rng: np.random.Generator,
                              strata: np.ndarray | None = None) -> np.ndarray:
    """[n_boot, n] sample weights of a bootstrap that resamples whole groups
    (episodes) with replacement, separately within each stratum (class)."""
    groups = np.asarray(groups)
    strata = np.zeros(len(groups), int) if strata is None else np.asarray(strata)
    out = np.zeros((n_boot, len(groups)), np.float32)
    for s in np.unique(strata):
        idx = np.flatnonzero(strata == s)
        uniq, inv = np.unique(groups[idx], return_inverse=True)
        counts = rng.multinomial(len(uniq), np.full(len(uniq), 1 / len(uniq)), size=n_boot)
        out[:, idx] = counts[:, inv]
    return out


def percentile_band(samples: np.ndarray, level: float = 0.95, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    a = (1 - level) / 2
    return np.quantile(samples, a, axis=axis), np.quantile(samples, 1 - a, axis=axis)


def first_within(t: np.ndarray, dev: np.ndarray, sigma: float) -> float | None:
    """min{t : dev(t) ≤ σ} on the piecewise-linear curve through the grid; None if never."""
    ok = np.flatnonzero(dev <= sigma)
    if len(ok) == 0:
        return None
    k = int(ok[0])
    if k == 0:
        return float(t[0])
    d0, d1 = dev[k - 1], dev[k]
    return float(t[k - 1] + (d0 - sigma) / (d0 - d1) * (t[k] - t[k - 1]))


def last_nonnegative(t: np.ndarray, diff: np.ndarray) -> tuple[float, str | None]:
    """max{t : diff(t) ≥ 0}, linearly interpolated between the grid points around
    the last crossing; 1.0 when diff ≥ 0 everywhere, 0.0 when it never is."""
    ok = np.flatnonzero(diff >= 0)
    if len(ok) == 0:
        return 0.0, "the curves never cross: context reliance dominates at every flow time (t_tm = 0)"
    k = int(ok[-1])
    if k == len(t) - 1:
        return 1.0, ("the curves never cross: action reliance dominates at every flow time (t_tm = 1)"
                     if len(ok) == len(t) else None)
    d0, d1 = diff[k], diff[k + 1]
    return float(t[k] + d0 / (d0 - d1) * (t[k + 1] - t[k])), None


def isotonic_nonincreasing(y: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Least-squares non-increasing fit (pool adjacent violators)."""
    y = np.asarray(y, np.float64)
    w = np.ones_like(y) if w is None else np.asarray(w, np.float64)
    vals, wts, sizes = [], [], []
    for yi, wi in zip(y, w):
        vals.append(yi), wts.append(wi), sizes.append(1)
        while len(vals) > 1 and vals[-2] < vals[-1]:
            v2, w2, n2 = vals.pop(), wts.pop(), sizes.pop()
            v1, w1, n1 = vals.pop(), wts.pop(), sizes.pop()
            vals.append((v1 * w1 + v2 * w2) / (w1 + w2)), wts.append(w1 + w2), sizes.append(n1 + n2)
    return np.repeat(vals, sizes)
