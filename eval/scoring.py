"""Scoring answered games: per-pose metrics in blocks of one size, per-game means summed in float64.

A batch of games answers latents (G, L, T, m) for true poses (G, T, J). G (the VAE decoder) and the
kinematics are the costly part of scoring and take seconds to compile, so they run in blocks of one
size (:data:`SCORE_BUCKET` poses, the last block padded): one compiled program, whatever the number of
games, levels and test poses; the copies that lay the answers out in rows are a small program of
their own. The true
poses' arm points do not depend on the answer: they are computed once (per pool, or per game and
test pose), not once per level.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from eval.metrics import pose_metrics
from robots.icub.kinematics import pose_points

SCORE_BUCKET = 4096
"""Poses are scored in blocks of this many (the last one padded), so that one compiled scoring
program (G, the VAE decoder and the kinematics: seconds to compile) serves every game batch, level
count and number of test poses. A block of 4,096 poses scores in milliseconds; blocks of sizes that
grew with the batch (1,024 times a power of two) compiled three programs in ``oneshot demo``."""


@functools.partial(jax.jit, static_argnames=("generator",))
def pose_scores(latents: Array, target: Array, generator: Callable[[Array], Array],
                target_points: Array | None = None) -> dict:
    """Per-pose metrics (``eval.metrics.pose_metrics``) of answered latents (N, m) against true
    poses (N, J), whose arm points (N, 2, 4, 3) may be given (``target_points``)."""
    return pose_metrics(generator(latents), target, target_points)


@jax.jit
def _arm_points(poses: Array) -> Array:
    return pose_points(poses)


pose_points_shape = (2, 4, 3)
"""The arm points of one pose: (right, left) x the arm's 4 points x (x, y, z)."""


def arm_points(poses: Array) -> Array:
    """``robots.icub.kinematics.pose_points`` of poses (N, J) -> (N, 2, 4, 3), in blocks of
    :data:`SCORE_BUCKET` so that one compiled program serves every N."""
    poses = np.asarray(poses)  # laid out on the host: no small programs of their own
    n = poses.shape[0]
    padded = np.pad(poses, ((0, _bucket(n) - n), (0, 0)))
    return np.concatenate([np.asarray(_arm_points(b)) for b in _blocks(padded)])[:n]


def _bucket(n: int) -> int:
    """Rows after padding n to whole blocks (at least one)."""
    return SCORE_BUCKET * max(1, math.ceil(n / SCORE_BUCKET))


def _blocks(x: np.ndarray) -> list[np.ndarray]:
    """x (k * SCORE_BUCKET, ...), a host array, as its k blocks."""
    return [x[i:i + SCORE_BUCKET] for i in range(0, x.shape[0], SCORE_BUCKET)]


def _padded(x: Array, n: int) -> Array:
    """x (N, ...) padded with zeros to n rows."""
    return jnp.pad(x, ((0, n - x.shape[0]),) + ((0, 0),) * (x.ndim - 1))


def score(latents: Array, target: Array, generator: Callable[[Array], Array],
          mask: Array | None = None, target_points: Array | None = None, blocks: bool = True,
          per_pose: tuple[str, ...] = ()) -> dict:
    """Answered latents (G, L, T, m) and true poses (G, T, J) -> per-game metrics, games last: the
    mean over the T test poses, or over those with ``mask`` (T,) True. A scalar metric of
    ``eval.metrics.pose_metrics`` gives (L, G); "joint_err" (one value per pose number) gives
    (L, J, G), so that every metric keeps the games on its last axis (batches of games are joined,
    padded games dropped and intervals taken along it). The true poses' arm points (G, T, 2, 4, 3)
    may be given (``target_points``, e.g. gathered from :func:`arm_points` of the pool's poses);
    otherwise they are computed once per game and test pose, not once per level. The answers are
    scored by
    :func:`pose_scores` in blocks of :data:`SCORE_BUCKET` poses, or as they are when not
    ``blocks`` (a loop of calls of one shape: one program, no padding); the means are summed in
    float64 and given in the poses' dtype. Each scalar metric named in ``per_pose`` is also given
    per test pose, as "<metric>_poses" (L, T, G), before the mean (for intervals that resample the
    test poses too, ``eval.stats.crossed_bootstrap``)."""
    g, n_levels, t, _ = latents.shape
    n = g * n_levels * t
    target = jnp.asarray(target)
    points = arm_points(target.reshape(g * t, -1)).reshape((g, t) + pose_points_shape) \
        if target_points is None else jnp.asarray(target_points)
    w = np.ones(t) if mask is None else np.asarray(mask, np.float64)

    def each_pose(x):
        x = np.asarray(x)[:n]
        return np.moveaxis(x.reshape(g, n_levels, t), 0, -1)  # (L, T, G)

    def per_game(x):
        x = np.asarray(x)[:n]
        y = x.astype(np.float64).reshape((g, n_levels, t) + x.shape[1:])
        mean = np.tensordot(y, w, axes=([2], [0])) if y.ndim == 3 else np.einsum("gltj,t->glj", y, w)
        return np.moveaxis(mean / w.sum(), 0, -1).astype(x.dtype)  # in the dtype of the games

    flat, goal, goal_points = _per_pose(latents, target, points, _bucket(n) if blocks else n)
    if not blocks:
        rows = pose_scores(flat, goal, generator, goal_points)
    else:
        flat, goal, goal_points = (np.asarray(a) for a in (flat, goal, goal_points))  # blocks cut on the host
        parts = [pose_scores(*b, generator, p) for *b, p in zip(_blocks(flat), _blocks(goal), _blocks(goal_points))]
        rows = {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}
    out = {k: per_game(v) for k, v in rows.items()}
    out.update({f"{k}_poses": each_pose(rows[k]) for k in per_pose})
    return out


@functools.partial(jax.jit, static_argnames=("size",))
def _per_pose(latents: Array, target: Array, points: Array, size: int) -> tuple[Array, Array, Array]:
    """Answers (G, L, T, m), true poses (G, T, J) and their arm points (G, T, 2, 4, 3) -> one row
    per answered pose (the true pose repeated at every level), padded with zeros to ``size`` rows:
    the inputs of :func:`pose_scores`. One small program per shape (a copy), so that the costly
    one is compiled once per block size."""
    g, n_levels, t, m = latents.shape

    def rows(x):
        x = jnp.broadcast_to(x[:, None], (g, n_levels) + x.shape[1:])
        return _padded(x.reshape((g * n_levels * t,) + x.shape[3:]), size)

    return _padded(latents.reshape(-1, m), size), rows(target), rows(points)
