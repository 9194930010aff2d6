"""Normalisation statistics, computed from pt and applied to every source.

The flow path, the diagnostics and training all live in pt's normalised action
space: a pm chunk whose actions are noisier than pt's must stay noisier after
normalisation, so every source is normalised with the *pt* statistics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-6


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension statistics; `mode` picks mean/std or openpi's q01/q99 scaling."""

    mean: np.ndarray
    std: np.ndarray
    q01: np.ndarray
    q99: np.ndarray
    mode: str = "meanstd"
    count: int = field(default=0, compare=False)

    def __post_init__(self) -> None:
        if self.mode not in ("meanstd", "quantile"):
            raise ValueError(f"unknown normalisation mode {self.mode!r}: use 'meanstd' or 'quantile'")

    @classmethod
    def fit(cls, values: np.ndarray, mode: str = "meanstd", *, weights: np.ndarray | None = None,
            quantile_rows: int = 1_000_000, seed: int = 0) -> "Normalizer":
        """Statistics over all leading axes of `values` ([..., d]).

        With `weights` (whole numbers, one per row) row i counts weights[i] times: the
        statistics of `np.repeat(values, weights, 0)` without writing it out. A source's
        chunk steps are its frames, each read by up to H chunks (`Chunks.step_counts`).
        Mean and std use every row; the q01/q99 quantiles (a sort) use at most
        `quantile_rows` rows drawn at random, which pins them to ~1e-4 in
        probability at a fraction of the cost on large datasets.
        """
        flat = np.asarray(values).reshape(-1, np.shape(values)[-1])
        w = None if weights is None else np.asarray(weights, np.int64).reshape(-1)
        if w is not None and (len(w) != len(flat) or (len(w) and w.min() < 0)):
            raise ValueError(f"weights must be {len(flat)} counts of at least 0, one per row")
        count = len(flat) if w is None else int(w.sum())
        if count == 0:
            raise ValueError("cannot fit normalisation statistics on no data")
        if count > quantile_rows:
            pick = np.random.default_rng(seed).choice(count, quantile_rows, replace=False)
            sample = flat[pick if w is None else np.searchsorted(np.cumsum(w), pick, side="right")]
        else:
            sample = flat if w is None else np.repeat(flat, w, 0)
        q01, q99 = np.quantile(sample.astype(np.float64), [0.01, 0.99], axis=0)
        if w is None:
            mean, std = flat.mean(0, dtype=np.float64), flat.std(0, dtype=np.float64)
        else:
            mean, std = _weighted_mean_std(flat, w, count)
        return cls(mean, std, q01, q99, mode, count)

    @classmethod
    def identity(cls, dim: int) -> "Normalizer":
        z, o = np.zeros(dim), np.ones(dim)
        return cls(z, o, -o, o)

    def _shift_scale(self) -> tuple[np.ndarray, np.ndarray]:
        if self.mode == "meanstd":
            shift, spread = self.mean, self.std
        else:  # openpi maps [q01, q99] to [-1, 1]
            shift, spread = (self.q99 + self.q01) / 2, (self.q99 - self.q01) / 2
        # A dimension constant in pt (its task_index, a gripper it never moves) has no scale
        # to give. Dividing by ~0 turned another source's different value (tm's task 1) into
        # ~1e6, and training on it diverged; such a dimension is only shifted.
        return shift, np.where(spread > _EPS, spread, 1.0)

    def normalize(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """(x − shift) / scale as float32, into `out` when given (float32, x's shape)."""
        shift, scale = self._shift_scale()
        return _blockwise(x, out, lambda b: (b - shift) / scale)

    def denormalize(self, x: np.ndarray) -> np.ndarray:
        shift, scale = self._shift_scale()
        return _blockwise(x, None, lambda b: b * scale + shift)

    def to_dict(self) -> dict:
        return {"mode": self.mode, "count": self.count,
                **{k: getattr(self, k).tolist() for k in ("mean", "std", "q01", "q99")}}

    @classmethod
    def from_dict(cls, d: dict) -> "Normalizer":
        return cls(*(np.asarray(d[k], np.float64) for k in ("mean", "std", "q01", "q99")),
                   mode=d.get("mode", "meanstd"), count=d.get("count", 0))


# Rows of [..., d] transformed at a time. The statistics are float64, so a whole array at once
# made two float64 temporaries of it: normalising a source's chunks (H times its frames) took
# five times their float32 size at the peak.
_BLOCK_ROWS = 1 << 16


def _blockwise(x: np.ndarray, out: np.ndarray | None, fn) -> np.ndarray:
    """fn (in float64, as the statistics are) over x's rows, written to float32 `out`."""
    x = np.asarray(x)
    if x.ndim == 0:
        raise ValueError("expected an array of [..., d] values, got a scalar")
    if out is None:
        out = np.empty(x.shape, np.float32)
    elif out.shape != x.shape or out.dtype != np.float32 or not out.flags.c_contiguous:
        # (contiguous, so that the row view below writes into it rather than into a copy)
        raise ValueError(f"out must be C-contiguous float32 of shape {x.shape}, got {out.dtype} {out.shape}")
    rows, dst = x.reshape(-1, x.shape[-1]), out.reshape(-1, x.shape[-1])
    for lo in range(0, len(rows), _BLOCK_ROWS):
        dst[lo:lo + _BLOCK_ROWS] = fn(rows[lo:lo + _BLOCK_ROWS])
    return out


def _weighted_mean_std(x: np.ndarray, w: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-column float64 mean and std of x's rows, row i counted w[i] times; two passes, in blocks."""
    total = np.zeros(x.shape[1])
    for lo in range(0, len(x), _BLOCK_ROWS):
        total += w[lo:lo + _BLOCK_ROWS] @ x[lo:lo + _BLOCK_ROWS].astype(np.float64)
    mean = total / count
    m2 = np.zeros(x.shape[1])
    for lo in range(0, len(x), _BLOCK_ROWS):
        c = x[lo:lo + _BLOCK_ROWS] - mean
        m2 += w[lo:lo + _BLOCK_ROWS] @ (c * c)
    return mean, np.sqrt(m2 / count)


# Rows folded side by side before a column reduction: numpy reduces a C-ordered
# [n, d] array along axis 0 slowly when d is small (a 14-wide min runs ~15× slower
# than the same data viewed as [n/64, 64·14]); folding is a free view, and the 64
# partial results are then reduced once more. Min, max and the float64 sums are
# the same numbers (up to the sums' summation order).
_FOLD = 64


def _folded(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x [n, d] as a [n // _FOLD, _FOLD·d] view and the [n % _FOLD, d] rows left over."""
    n, d = x.shape
    m = n - n % _FOLD
    return x[:m].reshape(-1, _FOLD * d), x[m:]


def column_min_max(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column min and max of a non-empty [n, d] array."""
    x = np.ascontiguousarray(x)
    n, d = x.shape
    if d == 0:
        return np.zeros(0, x.dtype), np.zeros(0, x.dtype)
    wide, rest = _folded(x)
    if len(wide) == 0:
        return rest.min(0), rest.max(0)
    return (np.concatenate([wide.min(0).reshape(_FOLD, d), rest]).min(0),
            np.concatenate([wide.max(0).reshape(_FOLD, d), rest]).max(0))


def column_mean_m2(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-column float64 mean and sum of squared deviations from it of a non-empty [n, d] array.

    Two passes (the mean, then the centred squares) rather than Σx² − n·mean²,
    which loses the variance to cancellation when |mean| ≫ std (joint angles
    far from zero).
    """
    x = np.ascontiguousarray(x)
    n, d = x.shape
    if d == 0:
        return np.zeros(0), np.zeros(0)
    wide, rest = _folded(x)
    total = rest.sum(0, dtype=np.float64)
    if len(wide):
        total += wide.sum(0, dtype=np.float64).reshape(_FOLD, d).sum(0)
    mean = total / n
    m2 = np.zeros(d)
    for part, k in ((wide, _FOLD), (rest, 1)):
        if len(part):
            c = part - np.tile(mean, k)  # float32 − float64: a float64 copy
            m2 += np.einsum("ij,ij->j", c, c).reshape(k, d).sum(0)
    return mean, m2


class RunningStats:
    """Streaming count/mean/variance/min/max per dimension (Chan et al. merge),
    so a dataset larger than memory can be described row group by row group."""

    def __init__(self, dim: int):
        self.n = 0
        self.mean = np.zeros(dim)
        self.m2 = np.zeros(dim)
        self.min = np.full(dim, np.inf)
        self.max = np.full(dim, -np.inf)

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x)
        if len(x) == 0:
            return
        n_b = len(x)
        mean_b, m2_b = column_mean_m2(x)
        delta, n = mean_b - self.mean, self.n + n_b
        self.mean = self.mean + delta * n_b / n
        self.m2 = self.m2 + m2_b + delta**2 * self.n * n_b / n
        self.n = n
        lo, hi = column_min_max(x)
        self.min = np.minimum(self.min, lo)
        self.max = np.maximum(self.max, hi)

    def summary(self) -> dict:
        std = np.sqrt(self.m2 / max(self.n, 1))
        return {"count": self.n, "mean": self.mean.tolist(), "std": std.tolist(),
                "min": self.min.tolist(), "max": self.max.tolist()}
