"""Statistics the diagnostics share: weighted AUC, cluster bootstrap, crossings."""

from __future__ import annotations

import numpy as np


def episode_pair_counts(scores: np.ndarray, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mann-Whitney counts between every pair of groups (episodes).

    Returns (ids, sizes, A) with A[e, f] = Σ_{i∈e, j∈f} ([s_i > s_j] + ½[s_i = s_j]).
    Any AUC that weights or labels whole episodes is then exact and cheap:
    AUC = Σ_{e pos, f neg} c_e c_f A[e, f] / (Σ_{e pos} c_e n_e · Σ_{f neg} c_f n_f)
    (see `auc_from_pairs`), which is what a cluster bootstrap and an
    episode-level permutation test need, thousands of times over.
    """
    scores, groups = np.asarray(scores), np.asarray(groups)
    ids, inv, sizes = np.unique(groups, return_inverse=True, return_counts=True)
    order = np.argsort(scores, kind="stable")
    s_sorted, g_sorted = scores[order], inv[order]
    ties = len(np.unique(s_sorted)) < len(s_sorted)
    A = np.zeros((len(ids), len(ids)))
    for f in range(len(ids)):
        members = s_sorted[g_sorted == f]  # already sorted
        below = np.searchsorted(members, s_sorted, side="left").astype(np.float64)
        if ties:
            below = 0.5 * (below + np.searchsorted(members, s_sorted, side="right"))
        A[:, f] = np.bincount(g_sorted, weights=below, minlength=len(ids))
    return ids, sizes, A


def auc_from_pairs(A: np.ndarray, sizes: np.ndarray, positive: np.ndarray, weights: np.ndarray | None = None,
                   comparable: np.ndarray | None = None) -> np.ndarray:
    """AUC for episode labels `positive` ([E] or [B, E] bool) and episode weights ([E] or [B, E]).

    `comparable` ([E, E] bool) limits the pairs to those it marks: under cross-fitting an episode's
    scores come from the classifier that did not see it, so only episodes scored by the same
    classifier compare, and the AUC is Σ_k wins_k / Σ_k pairs_k over the folds k."""
    pos = np.atleast_2d(np.asarray(positive, bool)).astype(np.float64)
    c = np.ones_like(pos) if weights is None else np.atleast_2d(np.asarray(weights, np.float64))
    cp, cn = c * pos, c * (1 - pos)
    # (c A) · c as a matrix product: a three-operand einsum loops in C without BLAS, seconds per call
    # at the 2 000 episodes cross-fitting holds out
    if comparable is None:
        num = ((cp @ A) * cn).sum(1)
        den = (cp @ sizes) * (cn @ sizes)
    else:
        num = ((cp @ (A * comparable)) * cn).sum(1)
        den = (((cp * sizes) @ comparable.astype(np.float64)) * (cn * sizes)).sum(1)
    out = np.where(den > 0, num / np.where(den > 0, den, 1), 0.5)
    return out if (np.ndim(positive) == 2 or (weights is not None and np.ndim(weights) == 2)) else out[0]


def cluster_bootstrap_counts(strata: np.ndarray, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """[n_boot, E] multiplicities of E groups resampled with replacement within each stratum."""
    strata = np.asarray(strata)
    out = np.zeros((n_boot, len(strata)))
    for s in np.unique(strata):
        idx = np.flatnonzero(strata == s)
        out[:, idx] = rng.multinomial(len(idx), np.full(len(idx), 1 / len(idx)), size=n_boot)
    return out


def permutation_p_values(observed: np.ndarray, null: np.ndarray) -> tuple[np.ndarray, float]:
    """One-sided permutation p-values of `observed` [points] against `null` [permutations, points]
    (large is extreme), at each point and for the most extreme point of all.

    Each point's p-value is (1 + #{b: null[b] ≥ observed}) / (1 + B). Reading the smallest of many
    such p-values as one is reading the best of many tests: at 24 flow times some p < 0.05 turns up
    by chance far more often than 5 % of the time. The second value is adjusted for every point
    looked at, by the max-T method (Westfall & Young, 1993): each point is standardised by its
    spread over the permutations and the observation, and the p-value is how often a permutation's
    largest standardised value is as large as the observation's. It holds for any correlation between
    the points (neighbouring flow times are close to copies), and, unlike the min-P method, which
    compares ranks alone, an observation beyond every permutation at one point gets the smallest
    p-value there is, 1 / (1 + B). Min-P cannot go below the share of permutations that top some one
    of the points: pm N(0, 1.2²) against pt N(0, 1) (bench/diagnose.py --p-values), whose AUC at t = 0
    lay beyond all 200 permutations, read min-P 0.035-0.055, max-T 1/201.
    """
    z = np.vstack([observed[None, :], null]).astype(np.float64)  # row 0 the observation: all exchangeable
    p = (1 + (null >= observed[None, :] - 1e-12).sum(0)) / len(z)
    # standardised over all B + 1 rows, a function of the set of rows, so exchangeability is kept
    spread = z.std(0)
    t = np.where(spread > 0, (z - z.mean(0)) / np.where(spread > 0, spread, 1), 0.0).max(1)
    return p, float((t >= t[0] - 1e-9).mean())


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


# why t_tm cannot be read off a context that never changes, and what to do (here, torch-free, for
# the service to say it too)
NO_CONTEXT_TO_SWAP = ("so no policy can rely on it and d_ctx is 0 at every flow time. The reliance probe needs context "
                      "that tells one episode from another: give the project context_keys that vary across episodes "
                      "(e.g. observation.state)")
# what an undertrained probe's curves call for
TRAIN_LONGER = "Train it longer (diagnose_tm's train_steps, or probe a pt-only run trained longer)"


def last_nonnegative(t: np.ndarray, diff: np.ndarray) -> tuple[float, str | None]:
    """max{t : diff(t) ≥ 0}, linearly interpolated between the grid points around
    the last crossing; 1.0 when diff ≥ 0 everywhere, 0.0 when it never is."""
    ok = np.flatnonzero(diff >= 0)
    if len(ok) == 0:
        return 0.0, "the curves never cross: context reliance dominates at every flow time (t_tm = 0)"
    if len(ok) == len(t):
        return 1.0, ("the curves never cross: action reliance dominates at every flow time (t_tm = 1). A trained "
                     "probe's readout at t = 1 is E[a | c], blind to the noised action: unless the context tells "
                     f"nothing of the action, this one has not learned to cancel the noise. {TRAIN_LONGER}")
    k = int(ok[-1])
    value = 1.0 if k == len(t) - 1 else _crossing(t, diff, k)
    return value, _crossed_back(t, diff, value)


def _crossing(t: np.ndarray, diff: np.ndarray, k: int) -> float:
    """Where diff reaches 0 between grid points k and k + 1, linearly interpolated."""
    d0, d1 = diff[k], diff[k + 1]
    return float(t[k] + d0 / (d0 - d1) * (t[k + 1] - t[k]))


def _crossed_back(t: np.ndarray, diff: np.ndarray, t_tm: float) -> str | None:
    """A warning where the curves cross more than once. A trained policy crosses once, from
    action- to context-dominant (the paper's figure): at t = 1 its readout is E[a | c], blind to
    the noise. d_act back above d_ctx at high noise is a probe that has not learned to cancel
    the noise, and the paper's rule, the last t with d_act ≥ d_ctx, then reads t_tm there."""
    below = np.flatnonzero(diff < 0)
    if below[0] == 0:  # context-dominant from the start: no first crossing to compare with
        return None
    first = _crossing(t, diff, int(below[0]) - 1)
    if t_tm - first <= 2 * float(np.median(np.diff(t))):  # noise flickering around one crossing
        return None
    return (f"the curves cross more than once: d_act falls below d_ctx at t = {first:.3f} and is above it again "
            f"up to t = {t_tm:.3f}, where t_tm is read (the last t with d_act ≥ d_ctx). A trained probe crosses "
            "once; reliance on the noised action that returns at high noise marks one not yet trained to "
            f"cancel the noise. {TRAIN_LONGER}")


def warning_lines(warnings: list[str]) -> str:
    """A result's warnings as indented lines for its repr: what a notebook shows must not hide them."""
    return "".join(f"\n  warning: {w}" for w in warnings)


def isotonic_nonincreasing(y: np.ndarray, w: np.ndarray | None = None, *, floor: float | None = None) -> np.ndarray:
    """Least-squares non-increasing fit (pool adjacent violators); with `floor`, the fit among the
    non-increasing curves that never go below it, which is the unbounded fit clipped to it (for a
    bound the same at every point, clipping the pooled solution is the bounded least-squares one)."""
    y = np.asarray(y, np.float64)
    w = np.ones_like(y) if w is None else np.asarray(w, np.float64)
    vals, wts, sizes = [], [], []
    for yi, wi in zip(y, w):
        vals.append(yi), wts.append(wi), sizes.append(1)
        while len(vals) > 1 and vals[-2] < vals[-1]:
            v2, w2, n2 = vals.pop(), wts.pop(), sizes.pop()
            v1, w1, n1 = vals.pop(), wts.pop(), sizes.pop()
            vals.append((v1 * w1 + v2 * w2) / (w1 + w2)), wts.append(w1 + w2), sizes.append(n1 + n2)
    fit = np.repeat(vals, sizes)
    return fit if floor is None else np.maximum(fit, floor)


def t_tm_from_curves(t, d_act, d_ctx) -> tuple[float, str | None]:
    """t_tm from reliance curves measured elsewhere, by the same rule as `diagnose_tm`
    (here, not in e4p.reliance, so the API can use it without importing torch)."""
    t, d_act, d_ctx = (np.asarray(x, np.float64) for x in (t, d_act, d_ctx))
    if not (t.ndim == d_act.ndim == d_ctx.ndim == 1 and len(t) == len(d_act) == len(d_ctx) >= 2):
        raise ValueError("t, d_act and d_ctx must be 1-D lists of the same length (at least 2)")
    if not (np.isfinite(t).all() and np.isfinite(d_act).all() and np.isfinite(d_ctx).all()):
        raise ValueError("curves must be finite numbers")
    if (d_act < 0).any() or (d_ctx < 0).any():
        raise ValueError("d_act and d_ctx are mean squared distances, each divided by a positive one: "
                         "none is negative")
    if (np.diff(t) <= 0).any() or t[0] < 0 or t[-1] > 1:
        raise ValueError("t must increase strictly within [0, 1]")
    return last_nonnegative(t, d_act - d_ctx)


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95 % by default)."""
    if n <= 0:
        raise ValueError("n must be positive")
    if not 0 <= successes <= n:
        raise ValueError("successes must lie in [0, n]")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # at 0 of n (n of n) the bound is exactly 0 (1): centre and half are equal there, but their
    # rounded difference reads as a success rate of 7e-18 in a result
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return float(low), float(high)
