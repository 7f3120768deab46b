"""lerobot 0.4.4's dataset statistics, batched over episodes: the per-episode stats of
``compute_episode_stats`` (``get_feature_stats(x, axis=0, keepdims=x.ndim == 1)``:
min, max, mean, std, count and the quantiles q01..q99 of ``RunningQuantileStats``, a
5,000-bin histogram between min and max, linear within a bin) and the dataset stats
of ``aggregate_stats``.

lerobot computes them a column at a time with a histogram each; here every column of
every episode in a batch ``(E, T, c)`` at once, with the same floating-point operations
(the tests hold them bit for bit against lerobot's): the reductions run along the same
axis with the same layout, the bin edges are ``np.linspace``'s values, each computed
where it is needed, and the histogram is never built. With ``s`` a sorted column and
``e`` the edges, ``cumsum[j] = #(s < e[j+1])`` (the last bin is closed), so the bin that
holds the ``c = q T``-th value is ``#(e[1:B] <= s[ceil(c) - 1])``, found by bisection
over the edges.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # lerobot's DEFAULT_QUANTILES
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
STAT_KEYS = ("min", "max", "mean", "std", "count", *QUANTILE_KEYS)  # lerobot's order
BINS = 5000  # RunningQuantileStats' num_quantile_bins


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """lerobot's ``get_feature_stats(x, axis=0, keepdims=x.ndim == 1)`` of one episode's
    column(s) ``x (T,)`` or ``(T, c)``: each stat ``(1,)`` or ``(c,)``, count ``(1,)``."""
    one = episode_stats(x.reshape(1, x.shape[0], -1))
    return {k: v[0] for k, v in one.items()}


def episode_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per-episode stats of ``x (E, T, c)`` (E episodes of T frames; ``c = 1`` for a
    scalar feature): each stat ``(E, c)``, count ``(E, 1)``; what ``feature_stats``
    gives for each ``x[e]``, stacked."""
    n_ep, n, _ = x.shape
    if n < 1:
        raise ValueError(f"x must have at least one frame per episode, got shape {x.shape}")
    count = np.full((n_ep, 1), n, dtype=np.int64)
    mean = np.mean(x, axis=1)
    if n < 2:  # lerobot's small-sample branch: quantiles are the mean
        out = {"min": np.min(x, axis=1), "max": np.max(x, axis=1), "mean": mean,
               "std": np.std(x, axis=1), "count": count}
        return {**out, **{q: mean.copy() for q in QUANTILE_KEYS}}
    lo, hi = np.min(x, axis=1), np.max(x, axis=1)
    # the running update then adds (mean - mean) * 1 = 0: the same values
    std = np.sqrt(np.maximum(0, np.mean(x**2, axis=1) - mean**2))
    out = {"min": lo, "max": hi, "mean": mean, "std": std, "count": count}
    target = np.array([q * n for q in QUANTILES])  # (Q,), Python floats as lerobot's
    k = np.array([math.ceil(c) for c in target]) - 1
    # sorted and compared along a contiguous axis: (E, c, T); exact, so any layout does
    s = np.sort(x.transpose(0, 2, 1), axis=-1)
    edge = _Edges(lo - 1e-10, hi + 1e-10)  # (E, c) each
    v = s[..., k]  # (E, c, Q): the target-th values
    # idx = #(e[1:B] <= v): the first j in [1, B] with j == B or e[j] > v, less one
    left = np.ones(v.shape, dtype=np.int64)
    right = np.full(v.shape, BINS, dtype=np.int64)
    while True:
        open_ = left < right
        if not open_.any():
            break
        mid = (left + right) // 2
        above = edge(mid) > v
        right = np.where(open_ & above, mid, right)
        left = np.where(open_ & ~above, mid + 1, left)
    idx = left - 1
    e_lo, e_hi = edge(idx), edge(np.minimum(idx + 1, BINS))
    before = _count_below(s, e_lo).astype(np.float64)  # cumsum[idx - 1]
    upto = np.where(idx <= BINS - 2, _count_below(s, e_hi), n)
    in_bin = upto - before
    frac = (target - before) / np.where(in_bin == 0, 1.0, in_bin)
    val = e_lo.astype(np.float64) + frac * (e_hi - e_lo).astype(np.float64)
    qs = np.where((idx == 0) | (in_bin == 0), e_lo, val)  # (E, c, Q)
    for j, key in enumerate(QUANTILE_KEYS):
        out[key] = np.ascontiguousarray(qs[..., j])
    return out


class _Edges:
    """``np.linspace(start[i], stop[i], BINS + 1)[j]`` for any ``j (E, c, Q)``, bit for
    bit, with ``start``, ``stop (E, c)``: numpy's ``j * step + start`` (its
    ``(j / BINS) * delta + start`` where the step underflows to 0), the last edge
    ``stop``."""

    def __init__(self, start: np.ndarray, stop: np.ndarray) -> None:
        self.dt = np.result_type(start, stop, 1.0)
        self.start, self.stop = start[..., None], stop[..., None]
        self.delta = np.subtract(stop, start, dtype=self.dt)[..., None]
        self.step = self.delta / BINS
        self.zero = self.step == 0

    def __call__(self, j: np.ndarray) -> np.ndarray:
        y = j.astype(self.dt)
        out = y * self.step
        if self.zero.any():  # gh-5437's denormal handling, per column
            out = np.where(self.zero, (y / BINS) * self.delta, out)
        out = out + self.start
        return np.where(j == BINS, self.stop, out)


def _count_below(s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``#(s[e, i] < v[e, i, q])`` for sorted ``s (E, c, T)`` and ``v (E, c, Q)``
    (``np.searchsorted(s[e, i], v[e, i], side="left")``) -> ``(E, c, Q)``."""
    out = np.empty(v.shape, dtype=np.int64)
    step = max(1, (1 << 22) // max(1, s[0].size * v.shape[-1]))  # bounded temporaries
    for a in range(0, s.shape[0], step):
        out[a:a + step] = np.count_nonzero(s[a:a + step, :, None] < v[a:a + step, ..., None],
                                           axis=-1)
    return out


def aggregate_stats(stats: Mapping[str, Mapping[str, np.ndarray]]
                    ) -> dict[str, dict[str, np.ndarray]]:
    """lerobot's ``aggregate_stats`` of K stats sets, given stacked: ``stats[key][name]``
    is ``(K, c)`` (``count (K, 1)``), row ``i`` the ``i``-th set's value; the weighted
    mean, the pooled variance, min of mins, max of maxes and count-weighted quantiles
    (``aggregate_feature_stats``' operations, in its order)."""
    out = {}
    for key, s in stats.items():
        means, counts = s["mean"], s["count"]
        variances = s["std"] ** 2
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, axis=-1)
        total_mean = (means * counts).sum(axis=0) / total
        delta = means - total_mean
        agg = {"min": np.min(s["min"], axis=0), "max": np.max(s["max"], axis=0),
               "mean": total_mean,
               "std": np.sqrt(((variances + delta**2) * counts).sum(axis=0) / total),
               "count": total}
        for q in (k for k in s if k.startswith("q") and k[1:].isdigit()):
            agg[q] = (s[q] * counts).sum(axis=0) / total
        out[key] = agg
    return out


def stack_stats(sets: Sequence[Mapping[str, Mapping[str, np.ndarray]]]
                ) -> dict[str, dict[str, np.ndarray]]:
    """Stats sets with the same keys (``(n_i, c)`` arrays) -> one, rows concatenated."""
    return {k: {s: np.concatenate([d[k][s] for d in sets]) for s in sets[0][k]}
            for k in sets[0]}
