"""The key space of the memory: a low-rank linear map of keys and queries, and its closed form.

T(x) = x + (x A) B^T with A, B (n, q). ACQUIRE stores T(k_i), USE compares T(q) with them. The
closed form removes the directions along which the features of one pose move when only the
conditions (room, person, light) change: with U_r the top r eigenvectors of the within-pose
scatter, A = -U_r and B = U_r give T = I - U_r U_r^T. The number r is chosen on games under
training conditions, leaving each training condition out of the directions (``select_rank``).
The benchmark's row of it (``eval.selection.choose_nuisance``) takes the directions from one set of
training conditions and r from another (:func:`shown_features`, :func:`without_directions`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax.numpy as jnp
import numpy as np
from jax import Array

from eval import trials


def transform(params: dict, x: Array) -> Array:
    """T(x) = x + (x A) B^T when ``params`` has "A" and "B" (n, q); x unchanged otherwise."""
    if "A" not in params:
        return x
    return x + (x @ params["A"]) @ params["B"].T


def within_pose_directions(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal directions of how features of one pose move when only the conditions change.

    Args:
      features: (B, L, K, n) a pool's features (K poses, each seen under B x L conditions).

    Returns:
      (U (n, R) orthonormal columns, variances (R,)), most variance first; R <= B L K.
    """
    f = np.asarray(features, np.float64)
    b, l, k, n = f.shape
    resid = (f - f.mean(axis=(0, 1), keepdims=True)).transpose(2, 0, 1, 3).reshape(k * b * l, n)
    _, sv, vt = np.linalg.svd(resid, full_matrices=False)
    return vt.T.astype(np.float32), (sv**2 / max(k * (b * l - 1), 1)).astype(np.float32)


def nuisance_params(u: np.ndarray, r: int, q: int, seed: int = 0, noise: float = 1e-3) -> dict:
    """A, B (n, q) with T = I - U_r U_r^T (the first r columns); in the other q - r columns A is
    ``noise`` small (a start for learning; 0 gives exactly I - U_r U_r^T)."""
    n = u.shape[0]
    q = max(q, r, 1)
    rng = np.random.default_rng(seed)
    basis = np.zeros((n, q), np.float32)
    m = min(q, u.shape[1])
    basis[:, :m] = u[:, :m]
    if m < q:
        basis[:, m:] = rng.normal(size=(n, q - m)).astype(np.float32) / math.sqrt(n)
    a = np.zeros((n, q), np.float32)
    a[:, :r] = -basis[:, :r]
    a[:, r:] = noise * rng.normal(size=(n, q - r)).astype(np.float32) / math.sqrt(n)
    return {"A": jnp.asarray(a), "B": jnp.asarray(basis)}


def select_rank(per_game: Callable, features: np.ndarray, sel: trials.Games, ranks) -> tuple[dict, str]:
    """Mean NMAE of games under training conditions for each number r of removed directions.

    With several training conditions the directions are estimated without the condition a game is
    played in (leave one condition out), so the choice is not fitted to its own games; with one
    condition they come from the same condition (said in the returned text). Games of test
    conditions are refused (InputError): the rank is a choice."""
    trials.refuse_test(sel, "key_space.select_rank")
    b = features.shape[0]
    q = max(ranks)
    conds = np.asarray(sel.condition)
    folds = range(b) if b > 1 else [None]
    per_r = {r: np.zeros(len(conds)) for r in ranks}
    for c in folds:
        u, _ = within_pose_directions(features if c is None else np.delete(features, c, axis=0))
        mask = np.ones(len(conds), bool) if c is None else conds == c
        for r in ranks:
            if r > u.shape[1]:
                continue
            scores = np.asarray(per_game(nuisance_params(u, r, q, noise=0.0), sel)).mean(0)  # (G,)
            per_r[r][mask] = scores[mask]
    scores = {r: float(v.mean()) for r, v in per_r.items() if np.all(v > 0)}
    how = "leaving each training condition out" if b > 1 else "on the one training condition (in sample)"
    return scores, how


def shown_features(pool: trials.FeaturePool) -> np.ndarray:
    """(B, L', K', n) features of the poses of the pool's "shown" section, the poses rendered at
    every one of its levels (a sectioned pool holds others at some levels only)."""
    sec = pool.section("shown")
    return np.asarray(pool.features)[:, [pool.levels.index(lv) for lv in sec.levels]][:, :, sec.indices]


def without_directions(pool: trials.FeaturePool, u: np.ndarray) -> trials.FeaturePool:
    """The pool with every feature's component along the orthonormal columns of ``u`` (n, r)
    removed: x - (x U) U^T, that is T = I - U U^T applied to keys and queries alike, in the
    features' dtype. ``u`` with no column gives the pool itself."""
    from eval.nuisance import remove

    if np.shape(u)[1] == 0:
        return pool
    return dataclasses.replace(pool, features=remove(pool.features, u))  # a live session's arithmetic too
