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

from typing import Callable

import numpy as np

from eval import trials
from eval.key_space import without_directions
from eval.selection import choose_nuisance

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
    import dataclasses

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


def adapted_rows(g, fitted: dict[int, tuple], default, counts, generator, evaluate: Callable) -> dict:
    """{row: {metric: (C, L, G)}} of one head's games ``g``: ``default_adapted`` (the adapter of
    every training condition, at every count) and ``default_adapted_n{N}`` (the adapter of the first
    N, at the largest count: the learning curve over training people)."""
    largest = max(fitted)
    rows = {}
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
