"""Influence of the taught pairs on a game's held-out loss, and the query Jacobian.

Per-pair log-weights b enter the attention as softmax(s/d + b); removing pair i is b_i -> -inf,
so to first order the pair with the largest dL/db_i is the one whose removal lowers the loss L
most. ``influence`` gives dL/db_i, dL/dk_i and dL/dv_i of one game and the loss with each pair
really removed; ``influence_check`` tests the prediction over many games; ``query_jacobian`` is
d pose / d query of the answered pose (how far the answer moves when the query's features move).
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from eval import trials
from eval.stats import cluster_bootstrap
from oneshot import losses
from oneshot import memory as M
from oneshot.game import game_arrays, recall


def influence(config: M.MemoryConfig, generator: Callable, error: Callable, keys: Array, values: Array,
              queries: Array, targets: Array) -> dict:
    """Which stored pairs help and which hurt one game's held-out loss.

    Args:
      config: the memory config (capacity is set to the number of pairs).
      keys (P, n), values (P, m): the taught pairs; queries (..., n), targets (..., 10).

    Returns:
      {"loss": (), "bias": (P,) dL/db_i (> 0: weighting pair i down, or removing it, lowers L),
       "keys": (P, n) dL/dk_i, "values": (P, m) dL/dv_i,
       "removed": (P,) the loss with pair i really removed}.
    """
    p = keys.shape[0]

    def loss(bias, k, v):
        mem = M.of_pairs(config, k, v)
        return losses.imitation_loss(mem, generator, error, queries, targets, slot_bias=bias)

    value, (g_b, g_k, g_v) = jax.value_and_grad(loss, argnums=(0, 1, 2))(jnp.zeros(p, keys.dtype), keys, values)

    def without(i):
        j = jnp.arange(p - 1)
        idx = jnp.where(j < i, j, j + 1)
        mem = M.of_pairs(config, keys[idx], values[idx])
        return losses.imitation_loss(mem, generator, error, queries, targets)

    removed = jax.vmap(without)(jnp.arange(p)) if p > 1 else jnp.full((1,), jnp.nan)
    return {"loss": value, "bias": g_b, "keys": g_k, "values": g_v, "removed": removed}


def query_jacobian(config: M.MemoryConfig, generator: Callable, keys: Array, values: Array, query: Array) -> Array:
    """(10, n) d pose / d query of the answered pose G(A(q, K, V)) at one query (n,)."""
    mem = M.of_pairs(config, keys, values)
    return jax.jacrev(lambda q: generator(recall(mem, q)))(query)


def influence_check(config: M.MemoryConfig, generator: Callable, error: Callable, data: trials.Games,
                    chunk: int = 8) -> dict:
    """Over many games: does removing the pair with the most harmful gradient lower the held-out
    loss more often than removing a random pair?

    Games run ``chunk`` at a time (vmapped under one ``jit``), which bounds the memory the
    removals take (P memories of P - 1 pairs per game).

    Returns per-game arrays: "loss" (G,), "bias" (G, P), "removed" (G, P), "delta" (G, P) (the
    change of L when pair i is removed), and the summary.
    """

    pool = data.pool

    def one(cond, teach, test):
        keys, values, queries = game_arrays(pool.features, pool.latents, teach, test, cond)
        r = influence(config, generator, error, keys, values, queries, pool.poses[test][None])
        return {k: r[k] for k in ("loss", "bias", "removed")}

    fn = jax.jit(jax.vmap(one))
    g = int(data.condition.shape[0])
    parts = []
    for s in range(0, g, chunk):
        idx = np.minimum(np.arange(s, s + chunk), g - 1)  # the last chunk repeats a game (same shape)
        res = fn(data.condition[idx], data.teach[idx], data.test[idx])
        parts.append(jax.tree.map(lambda x: np.asarray(x)[: min(chunk, g - s)], res))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    base = out["loss"][:, None]
    delta = out["removed"] - base  # (G, P) change of L when pair i is removed
    worst = np.argmax(out["bias"], axis=1)
    d_worst = delta[np.arange(len(worst)), worst]
    return out | {"delta": delta, "summary": _influence_summary(delta, d_worst, out["bias"], np.asarray(data.condition))}


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(G,) Spearman correlation of each row of a with the same row of b (continuous values)."""
    ra = np.argsort(np.argsort(a, axis=1), axis=1).astype(float)
    rb = np.argsort(np.argsort(b, axis=1), axis=1).astype(float)
    ra -= ra.mean(1, keepdims=True)
    rb -= rb.mean(1, keepdims=True)
    den = np.sqrt((ra**2).sum(1) * (rb**2).sum(1))
    return np.where(den > 0, (ra * rb).sum(1) / np.where(den > 0, den, 1.0), np.nan)


def _influence_summary(delta: np.ndarray, d_worst: np.ndarray, bias: np.ndarray, clusters: np.ndarray) -> dict:
    """Fractions and mean changes of L over the games, each with its 95% two-stage cluster-bootstrap
    interval over the games' base conditions (``clusters``, (G,)): "<name>" the estimate, "<name>_ci"
    [lo, hi]."""
    # first order, removing pair i changes L by about -dL/db_i (times a factor of order one)
    rho = _rank_correlation(-bias, delta)
    per_game = {
        "p_lower_removing_most_harmful": (d_worst < 0).astype(float),
        "p_lower_removing_random": (delta < 0).mean(axis=1),
        "mean_delta_most_harmful": d_worst,
        "mean_delta_random": delta.mean(axis=1),
        "mean_delta_best_single_removal": delta.min(axis=1),
        "spearman_predicted_vs_actual": np.nan_to_num(rho, nan=0.0),
    }
    ci = cluster_bootstrap(np.stack(list(per_game.values())), clusters)
    out = {"games": int(len(delta)), "conditions": int(ci.n_clusters)}
    for i, name in enumerate(per_game):
        out[name] = float(ci.mean[i])
        out[f"{name}_ci"] = [float(ci.lo[i]), float(ci.hi[i])]
    return out


def query_jacobian_sizes(mcfg, generator, held: trials.Games, games: int) -> dict:
    """Size of d pose / d query at the held-out queries of a few games (level `same`)."""
    norms, tops, rel = [], [], []
    fn = jax.jit(functools.partial(query_jacobian, mcfg, generator))
    for g in range(games):
        keys, vals, queries = game_arrays(held.pool.features[held.condition[g]], held.pool.latents,
                                          held.teach[g], held.test[g][:4])
        for q in queries[0]:
            jac = np.asarray(fn(keys, vals, q))
            sv = np.linalg.svd(jac, compute_uv=False)
            norms.append(np.linalg.norm(jac))
            tops.append(sv[:3])
            # degrees the pose moves for a feature change of 1% of the query's norm, along the worst direction
            rel.append(sv[0] * 0.01 * float(np.linalg.norm(q)))
    return {"frobenius_deg_per_unit": float(np.mean(norms)), "top_singular_values": np.mean(tops, 0),
            "deg_per_1pct_query_change_worst_direction": float(np.mean(rel)), "queries": len(norms)}
