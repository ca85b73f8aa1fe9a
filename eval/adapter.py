"""A key adapter learned on many people: the nuisance directions of a head's features estimated on a
large set of training people x rooms, removed from keys and queries alike.

The benchmark's ``default_nuisance`` row removes the top within-pose directions of 4 validation
conditions (how one pose's features move when only the person, room or light change). Four people
are few to learn what a new wardrobe or a stranger does. Here the same linear map, T = I - U_r U_r^T,
is fitted once, offline, on ``adapter_conditions`` base conditions of the training palette (a set
of its own, ``eval.benchmark.ROLE_SEEDS``): their shown poses at every level. Its rank r is chosen
by code on the validation conditions (the benchmark's selection rule, fewer directions simpler).
ACQUIRE and USE stay one step each; nothing is fitted per game.

The learning curve: the adapter fitted on the first N of the training conditions, N in
:data:`ADAPTER_PEOPLE` up to ``adapter_conditions``, r chosen anew for each N, each played on the
same held-out games at the largest pair count.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from eval import trials
from eval.key_space import transform, without_directions
from eval.selection import choose_nuisance, selection_games

ADAPTER_PEOPLE = (4, 8, 16, 32, 64, 128, 256, 512)
"""The learning curve's numbers of training people x rooms (those up to ``adapter_conditions``, and
``adapter_conditions`` itself)."""

ADAPTER_RANKS = (0, 2, 4, 8, 16, 32, 64)
"""Ranks r the adapter's is chosen from (0: no direction removed, the default itself). More than the
validation row's 16, since many people show more independent directions of change."""


def people_counts(n: int) -> list[int]:
    """The learning curve's numbers of training conditions for ``n`` in all."""
    return sorted({k for k in ADAPTER_PEOPLE if k < n} | {n})


def first_conditions(pool: trials.FeaturePool, n: int) -> trials.FeaturePool:
    """The pool of its first ``n`` base conditions."""
    return dataclasses.replace(pool, features=np.asarray(pool.features)[:n])


def fit_adapters(adapter_pools: dict, rank_pools: dict, spec, generator, config,
                 evaluate: Callable | None = None) -> dict[str, dict[int, tuple]]:
    """{head: {N: (U (n, r), Choice over r)}}: per head of both ``adapter_pools`` (training people x
    rooms) and ``rank_pools`` (validation conditions), the adapter fitted on the first N training
    conditions for each N of :func:`people_counts`, its rank chosen on ``rank_pools`` playing the
    default ``config`` (``eval.selection.choose_nuisance``; a test pool raises InputError)."""
    out = {}
    for head, pool in adapter_pools.items():
        if head not in rank_pools:
            continue
        n = int(np.shape(pool.features)[0])
        out[head] = {k: choose_nuisance({head: first_conditions(pool, k)}, {head: rank_pools[head]}, spec, generator,
                                        config, ranks=ADAPTER_RANKS, evaluate=evaluate)[head]
                     for k in people_counts(n)}
    return out


def learn_adapters(adapter_pools: dict, rank_pools: dict, fitted: dict, spec, generator, config) -> dict:
    """{head: ({"A", "B"}, record)}: :func:`learn_adapter` of each head of ``fitted``, started from
    its closed form on every training condition."""
    return {h: learn_adapter(adapter_pools[h], rank_pools[h], f[max(f)][0], spec, generator, config)
            for h, f in fitted.items()}


def adapted_rows(g, fitted: dict[int, tuple], default, counts, generator, evaluate: Callable,
                 learned: dict | None = None) -> dict:
    """{row: {metric: (C, L, G)}} of one head's games ``g``: ``default_adapted`` (the adapter of
    every training condition, at every count), ``default_adapted_n{N}`` (the adapter of the first
    N, at the largest count: the learning curve over training people) and, with ``learned`` (its
    {"A", "B"}), ``default_learned_adapter`` (the adapter trained through the memory, every count)."""
    largest = max(fitted)
    rows = {}
    if learned is not None:
        rows.update(evaluate(g.on(transformed(g.pool, learned)), {"default_learned_adapter": default}, list(counts),
                             generator, taught=False, per_pose=("nmae8",))["novel"])
    for k, (u, _) in sorted(fitted.items()):
        name, at = ("default_adapted", list(counts)) if k == largest else (f"default_adapted_n{k}", [counts[-1]])
        rows.update(evaluate(g.on(without_directions(g.pool, u)), {name: default}, at, generator, taught=False,
                             per_pose=("nmae8",))["novel"])
    return rows


def is_curve_row(name: str) -> bool:
    """Whether a method is one point of the adapter's learning curve (printed in its own table)."""
    return name.startswith("default_adapted_n")


def curve_summary(novel: dict, largest: int, levels) -> dict:
    """{N: {level: {"mean", "lo", "hi"}}} of one head's summarised rows at the largest pair count:
    the learning curve over training people (the last point is ``default_adapted``)."""
    out = {}
    for name, r in novel.items():
        if is_curve_row(name) or name == "default_adapted":
            k = largest if name == "default_adapted" else int(name[len("default_adapted_n"):])
            out[k] = {lv: {q: r["nmae8"][lv][q][-1] for q in ("mean", "lo", "hi")} for lv in levels}
    return dict(sorted(out.items()))


LEARN_GRID = tuple((lr, pen) for lr in (2e-3, 8e-3) for pen in (1e-3, 1e-2))
"""Adam's step and the pull towards the closed form tried for the adapter trained through the memory
(chosen on validation conditions; a smaller step and a stronger pull are simpler)."""

LEARN_STEPS, LEARN_BATCH, LEARN_TEACH, LEARN_EXTRA = 150, 8, 8, 8
"""The trained adapter's Adam steps, games per step, poses taught per training game (of the adapter
pool's shown poses; the others are tested at every level), and the columns it may learn beyond the
closed form's r (they start at zero, so training starts from the closed form exactly)."""


def rendered_levels(pool: trials.FeaturePool) -> trials.FeaturePool:
    """The pool at the levels where its shown poses are rendered (a game then has no NaN query)."""
    keep = [pool.levels.index(lv) for lv in pool.section("shown").levels]
    levels = tuple(pool.levels[i] for i in keep)
    sections = tuple(dataclasses.replace(s, levels=tuple(lv for lv in s.levels if lv in levels)) for s in pool.sections)
    return dataclasses.replace(pool, features=np.asarray(pool.features)[:, keep], levels=levels, sections=sections)


def learn_adapter(adapter_pool: trials.FeaturePool, rank_pool: trials.FeaturePool, u: np.ndarray, spec, generator,
                  config, grid=LEARN_GRID, steps: int = LEARN_STEPS, batch: int = LEARN_BATCH) -> tuple[dict, dict]:
    """The key adapter trained through the memory: T(x) = x + (x A) B^T, started from the closed
    form I - U Uᵀ (``u``: the chosen directions), trained with Adam on games of the adapter pool
    (each teaching :data:`LEARN_TEACH` of its shown poses at ``same``, at most two thirds, and
    testing the rest at every level; the joint error of G's answer, the default ``config``'s
    memory), with a pull towards the start; Adam's step and the pull chosen on ``rank_pool``'s games
    (validation conditions) by the selection rule. Returns ({"A", "B"} (n, q) float32, the choice's
    record); a test pool raises."""
    import jax
    import jax.numpy as jnp
    import optax

    from eval.differentiable import answer_fn, batch_loss, error_fn, fit, game_loss, per_game_nmae
    from eval.key_space import nuisance_params
    from eval.tuning import choose_setting

    for pool in (adapter_pool, rank_pool):
        trials.refuse_test(pool, "learn_adapter")
    train = rendered_levels(adapter_pool)
    shown = train.section("shown").indices
    teach = min(LEARN_TEACH, len(shown) - max(1, len(shown) // 3))  # a third (at least one) tested
    rng = np.random.default_rng([spec.seed, 41])
    total = steps * batch
    order = np.argsort(rng.random((total, len(shown))), axis=1)
    draws = trials.Games(train, rng.integers(0, np.shape(train.features)[0], total),
                         np.asarray(shown)[order[:, :teach]], np.asarray(shown)[order[:, teach:]])
    sel = selection_games(rendered_levels(rank_pool), spec)  # on validation conditions
    answer = answer_fn(dataclasses.replace(config, key_dim=int(np.shape(train.features)[-1])))
    one = batch_loss(game_loss(answer, generator, error_fn("joint")))
    r = int(np.shape(u)[1])
    start = nuisance_params(u, r, r + LEARN_EXTRA, noise=0.0)

    fitted = {}  # setting -> params: the chosen setting's fit is the search's, not fitted again

    def fit_one(setting):
        if setting not in fitted:
            lr, pen = setting

            def pull(p):
                return pen * sum(jnp.sum((p[k] - start[k]) ** 2) for k in ("A", "B"))

            fitted[setting] = fit(one, {k: v[None] for k, v in start.items()}, draws, steps, batch,
                                  optax.adam(lr), pull)["params"]
        return fitted[setting]

    named = {f"lr{a:g}_pen{b:g}": (a, b) for a, b in grid}
    chosen, record = choose_setting(fit_one, jax.jit(per_game_nmae(answer, generator)), sel, named,
                                    lambda v: (v[0], -v[1]), "learn_adapter")
    return {k: np.asarray(v[0], np.float32) for k, v in fit_one(chosen).items()}, record


def transformed(pool: trials.FeaturePool, params: dict) -> trials.FeaturePool:
    """The pool with T(x) = x + (x A) B^T applied to every feature (keys and queries alike)."""
    f = np.asarray(pool.features)
    return dataclasses.replace(pool, features=np.asarray(transform(params, f), f.dtype))
