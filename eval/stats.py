"""Intervals for per-game results whose games share base conditions: the two-stage cluster bootstrap.

Games drawn under the same base condition (one person in one room) are not independent: they share
whatever that condition does to the features. The independent units are the conditions, so an
interval that treats every game as independent (``eval.metrics.mean_ci``) is too narrow whenever
conditions differ: for C conditions of n games each, in the random-effects model
y_cg = mu + b_c + e_cg (b_c ~ N(0, sb^2), e_cg ~ N(0, se^2)), the mean has sampling variance
(sb^2 + se^2 / n) / C, while the naive interval assumes (sb^2 + se^2) / (C n).

The estimand here is the mean over conditions of each condition's mean over its games (equal weight
per condition, "the mean over people x rooms"; with equal games per condition it is also the mean
over games). ``cluster_bootstrap`` resamples in two stages, each with replacement: C conditions out
of the C, then, within each drawn condition, as many games as it has out of its own games; the
statistic of a resample is the mean of the resampled conditions' means. Its percentile interval
holds ``level`` of the resampled statistics.

What to expect of it, in the model above (derived in ``tests/test_stats.py`` and checked there):

* the bootstrap variance is on average ((C-1)/C (sb^2 + se^2/n) + (n-1)/n se^2/n) / C: the first
  stage gives the sampling variance times (C-1)/C, the second adds the within-condition part once
  more, so the interval is a little conservative where se^2/n is not small against sb^2 (at sb = 0
  it is sqrt(2) times too wide; ``within=False``, the first stage only, is not);
* with few conditions the percentile interval under-covers: where the spread between conditions
  dominates, a 95% interval covers the truth with probability about P(|t_(C-1)| <= 1.96
  sqrt((C-1)/C)): 0.60 for C = 2, 0.85 for C = 5, 0.90 for C = 10, 0.93 for C = 20. With 2
  conditions the interval is wide and still too narrow: it says how far apart the 2 conditions
  are, not where a third would fall.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Mapping, Sequence

import numpy as np

from oneshot.errors import InputError


@dataclasses.dataclass(frozen=True)
class ClusterInterval:
    """A cluster-bootstrap estimate of per-game values (..., G) grouped into C clusters.

    Attributes:
      mean: (...,) the point estimate, the mean of the cluster means.
      lo, hi: (...,) the percentile interval of the bootstrap statistics at ``level``.
      between_sd: (...,) the sample standard deviation (ddof 1) of the cluster means: the spread
        between conditions.
      cluster_means: (..., C) each cluster's mean over its games, clusters in ``cluster_ids`` order.
      cluster_ids: (C,) the cluster ids, sorted.
      n_clusters: C.
      n_games: G.
      level: the interval's nominal coverage.
      n_boot: bootstrap resamples drawn.
    """

    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    between_sd: np.ndarray
    cluster_means: np.ndarray
    cluster_ids: np.ndarray
    n_clusters: int
    n_games: int
    level: float
    n_boot: int


def _check(values: np.ndarray, clusters: np.ndarray, n_boot: int, level: float) -> None:
    if values.ndim < 1 or values.shape[-1] == 0:
        raise InputError(f"values: expected shape (..., G) with G >= 1 games, got {values.shape}")
    if clusters.ndim != 1 or clusters.shape[0] != values.shape[-1]:
        raise InputError(f"clusters: expected shape ({values.shape[-1]},) (one id per game, values' "
                         f"last axis), got {clusters.shape}")
    if not np.issubdtype(clusters.dtype, np.integer):
        raise InputError(f"clusters: expected integer condition ids, got dtype {clusters.dtype}")
    if not np.all(np.isfinite(values)):
        raise InputError("values: expected finite numbers, got NaN or inf")
    if int(n_boot) != n_boot or n_boot < 1:
        raise InputError(f"n_boot: expected an integer >= 1, got {n_boot}")
    if not 0.0 < level < 1.0:
        raise InputError(f"level: expected a coverage in (0, 1), got {level}")


def bootstrap_weights(clusters: np.ndarray, n_boot: int, seed: int = 0, within: bool = True) -> np.ndarray:
    """(n_boot, G) weights of the games in each two-stage resample (each row sums to 1).

    Stage 1 draws C of the C clusters with replacement; a cluster drawn m times then, in stage 2,
    contributes m independent resamples of its n_c games (``within``), together a multinomial of
    m n_c draws over its games; each draw weighs 1 / (n_c C), so every drawn cluster weighs 1 / C.
    Without ``within`` a drawn cluster keeps its own games (each weighs m / (n_c C)).

    Args:
      clusters: (G,) integer cluster id of each game.
      n_boot: resamples.
      seed: seeds NumPy's default generator; the same seed and clusters give the same weights.
      within: resample the games within each drawn cluster too (the second stage).

    Returns:
      (n_boot, G) float64 weights W, read-only: a resample's statistic of values v (..., G) is
      v @ W.T. The same arguments give the same weights, so they are kept for the next call (a
      benchmark's summary asks for one set of clusters a few thousand times; each draw costs ~14 ms
      at 2,000 resamples of 128 games).
    """
    ids = np.ascontiguousarray(clusters)
    return _weights(ids.tobytes(), ids.dtype.str, ids.shape, int(n_boot), int(seed), bool(within))


@functools.lru_cache(maxsize=16)
def _weights(ids: bytes, dtype: str, shape: tuple, n_boot: int, seed: int, within: bool) -> np.ndarray:
    clusters = np.frombuffer(ids, dtype).reshape(shape)
    _, inverse, sizes = np.unique(clusters, return_inverse=True, return_counts=True)
    c = len(sizes)
    rng = np.random.default_rng(seed)
    times = _times_drawn(rng.integers(0, c, (n_boot, c)), c)
    w = np.zeros((n_boot, len(clusters)))
    for k, n_k in enumerate(sizes):
        members = np.flatnonzero(inverse == k)
        if within:
            picks = rng.multinomial(times[:, k] * n_k, np.full(n_k, 1.0 / n_k))  # (n_boot, n_k)
        else:
            picks = np.repeat(times[:, k:k + 1], n_k, axis=1)
        w[:, members] = picks / (n_k * c)
    w.flags.writeable = False
    return w


def _times_drawn(drawn: np.ndarray, c: int) -> np.ndarray:
    """(n_boot, c) how many times each of c units was drawn in each row of ``drawn`` (n_boot, k)."""
    n_boot = drawn.shape[0]
    return np.bincount((drawn + c * np.arange(n_boot)[:, None]).ravel(), minlength=n_boot * c).reshape(n_boot, c)


def cluster_bootstrap(values, clusters, n_boot: int = 2000, level: float = 0.95, seed: int = 0,
                      within: bool = True) -> ClusterInterval:
    """The mean over clusters of per-game values and its two-stage cluster-bootstrap interval.

    Args:
      values: (..., G) one number per game (any leading axes, e.g. counts x levels), finite.
      clusters: (G,) integer id of each game's cluster: its base condition (person x room), the
        independent unit. At least 2 distinct ids.
      n_boot: bootstrap resamples (the same resamples for every leading index).
      level: nominal coverage of the percentile interval.
      seed: seeds the resampling (same inputs and seed, same result).
      within: also resample games within each drawn cluster (two stages, the default); False
        resamples whole clusters only (see the module docstring for the difference).

    Returns:
      A ``ClusterInterval``: mean, lo, hi and between_sd (...,), cluster_means (..., C), the ids,
      n_clusters, n_games, level, n_boot.

    Raises:
      InputError: mismatched shapes, non-integer ids, fewer than 2 clusters, non-finite values,
        n_boot < 1 or level outside (0, 1).
    """
    v = np.asarray(values, np.float64)
    ids = np.asarray(clusters)
    _check(v, ids, n_boot, level)
    unique, inverse, sizes = np.unique(ids, return_inverse=True, return_counts=True)
    if len(unique) < 2:
        raise InputError(f"clusters: an interval needs at least 2 distinct clusters, got {len(unique)} "
                         f"({unique.tolist()})")
    member = (inverse[:, None] == np.arange(len(unique))).astype(np.float64) / sizes  # (G, C)
    means = v @ member  # (..., C)
    stats = v @ bootstrap_weights(ids, int(n_boot), seed, within).T  # (..., n_boot)
    lo, hi = np.quantile(stats, [(1.0 - level) / 2.0, (1.0 + level) / 2.0], axis=-1)
    return ClusterInterval(mean=means.mean(-1), lo=lo, hi=hi, between_sd=means.std(-1, ddof=1),
                           cluster_means=means, cluster_ids=unique, n_clusters=len(unique),
                           n_games=int(v.shape[-1]), level=float(level), n_boot=int(n_boot))


def crossed_bootstrap(values, poses, clusters, n_boot: int = 2000, level: float = 0.95,
                      seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The percentile interval of the mean when the test poses are a second random factor, shared
    by the conditions: conditions and games are resampled as in :func:`cluster_bootstrap`, and the
    distinct test poses are resampled too, independently, with replacement (a crossed, "pigeonhole"
    bootstrap). A resample's statistic is the weighted mean of every (game, test pose) value, the
    weight the game's times its pose's.

    Every game of the benchmark tests some of one small set of poses (12 of each kind in the full
    preset), the same under every condition; an interval over conditions alone says how the mean
    would move with other people and rooms on the same poses, not with other poses. This one
    covers both. With equal games per condition and equal test poses per game its centre is the
    mean of :func:`cluster_bootstrap`.

    Args:
      values: (..., T, G) one number per test pose of each game (any leading axes), finite.
      poses: (G, T) the id of each game's test poses (pool indices).
      clusters: (G,) each game's base condition; at least 2 distinct.
      n_boot, level, seed: as for :func:`cluster_bootstrap` (its game resamples for the same seed).

    Returns:
      (lo, hi), each (...,).

    Raises:
      InputError: mismatched shapes, fewer than 2 clusters or 2 distinct poses, non-finite values.
    """
    v = np.asarray(values, np.float64)
    ids, pose = np.asarray(clusters), np.asarray(poses)
    if v.ndim < 2 or pose.shape != v.shape[-1:] + v.shape[-2:-1]:
        raise InputError(f"crossed bootstrap: values (..., T, G) and poses (G, T) disagree: {v.shape} "
                         f"and {pose.shape}")
    _check(v, ids, n_boot, level)
    unique, which = np.unique(pose, return_inverse=True)
    if len(np.unique(ids)) < 2 or len(unique) < 2:
        raise InputError(f"crossed bootstrap: needs >= 2 conditions and >= 2 distinct poses, got "
                         f"{len(np.unique(ids))} and {len(unique)}")
    w_games = bootstrap_weights(ids, int(n_boot), seed)  # (R, G)
    drawn = np.random.default_rng([seed, 1]).integers(0, len(unique), (int(n_boot), len(unique)))
    w_poses = _times_drawn(drawn, len(unique)).astype(np.float64)  # (R, U)
    w = w_games[:, :, None] * w_poses[:, which.reshape(pose.shape)]  # (R, G, T)
    total = w.sum(axis=(1, 2))
    stats = np.einsum("...tg,rgt->...r", v, w) / np.where(total > 0, total, np.nan)
    lo, hi = np.nanquantile(stats, [(1.0 - level) / 2.0, (1.0 + level) / 2.0], axis=-1)
    return lo, hi


def summarise(result: Mapping[str, np.ndarray], clusters, levels: Sequence[str], counts: Sequence[int],
              n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> dict:
    """A JSON-ready clustered summary of one method's ``eval.trials.evaluate`` result.

    Args:
      result: {metric: (len(counts), L, ..., G)} per-game values (``evaluate(...)["novel"][method]``;
        "joint_err" has a joint axis before the games).
      clusters: (G,) each game's base condition (``Games.condition``).
      levels: the L level names.
      counts: the taught-pair counts of the first axis.
      n_boot, level, seed: as for ``cluster_bootstrap`` (the same resamples for every metric).

    Returns:
      {metric: {level name: {"mean", "lo", "hi", "between_sd": lists over counts (of lists over
      joints for "joint_err"), "n_clusters", "n_games": int}}}. With a single cluster there is no
      interval: "lo", "hi" and "between_sd" are None and "mean" is that cluster's mean.
    """
    ids = np.asarray(clusters)
    n_clusters = len(np.unique(ids)) if ids.ndim == 1 else 0
    out = {}
    for metric, v in result.items():
        v = np.asarray(v, np.float64)
        if v.ndim < 3 or v.shape[:2] != (len(counts), len(levels)):
            raise InputError(f"result[{metric!r}]: expected shape ({len(counts)} counts, {len(levels)} levels, "
                             f"..., G), got {v.shape}")
        if n_clusters == 1:
            _check(v, ids, n_boot, level)
            mean, lo = v.mean(-1), None
        else:
            ci = cluster_bootstrap(v, ids, n_boot, level, seed)
            mean, lo, hi, sd = ci.mean, ci.lo, ci.hi, ci.between_sd
        out[metric] = {lvl: {"mean": mean[:, li].tolist(),
                             "lo": None if lo is None else lo[:, li].tolist(),
                             "hi": None if lo is None else hi[:, li].tolist(),
                             "between_sd": None if lo is None else sd[:, li].tolist(),
                             "n_clusters": n_clusters, "n_games": int(v.shape[-1])}
                       for li, lvl in enumerate(levels)}
    return out


def level_table(per_game, levels: Sequence[str], clusters, seed: int = 0) -> dict:
    """(L, G) per-game values -> {level: {mean, lo, hi, ci95}} and "all" (the mean over the levels
    per game): the mean over clusters and its 95% two-stage cluster-bootstrap interval
    (:func:`cluster_bootstrap`); ``ci95`` is its half-width, for error bars."""
    per_game = np.asarray(per_game)
    rows = np.concatenate([per_game, per_game.mean(0, keepdims=True)])
    ci = cluster_bootstrap(rows, clusters, seed=seed)
    out = {}
    for i, lvl in enumerate(list(levels) + ["all"]):
        lo, hi = float(ci.lo[i]), float(ci.hi[i])
        out[lvl] = {"mean": float(ci.mean[i]), "lo": lo, "hi": hi, "ci95": (hi - lo) / 2}
    return out
