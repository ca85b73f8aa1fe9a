"""Vectorised imitation trials: many independent games over a bank of features, under one ``jit``.

Rendering and feature extraction are the slow part, so they run once, in batches, into a
``FeaturePool``: K robot poses G(v) (v from the prior), each copied by the simulated examiner and
seen through the robot's eye under B base conditions and, for each, L levels of change (`same`,
`mild`, `strong`). A game is a draw from the pool: one base condition (the room and person of
that game), P poses to teach (ACQUIRE, at level `same`), T other poses to test (USE, at every
level). Every game's ACQUIRE and USE then run together: ``vmap`` over games, ``jit`` once per
method. The number of taught pairs is traced data: a game that teaches k of its P pairs gives the
method all P with the first k marked valid, so a learning curve over any list of counts compiles
each method once. One game is :func:`oneshot.game.play`; this module runs many.

Methods compared on the same pairs (each a pure function of the taught keys, values and queries):
the memory under any ``MemoryConfig`` (the paper's raw dot product with d = n^(1/3), √n, cosine,
centred keys, ...), nearest neighbour (argmax), the mean taught latent, a small MLP trained
gradually with Optax on the same pairs (the "gradual" learner the paper contrasts), and the oracle
G(E(p*)) — the best the generator allows.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import weakref
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from eval.metrics import pose_metrics
from eval.mlp import MLP, mlp_method  # noqa: F401 (re-exported)
from eval.scoring import SCORE_BUCKET, arm_points, pose_points_shape, pose_scores, score  # noqa: F401 (re-exported)
from eval.pools import ROLES, FeaturePool, Games, Section, _rendered, condition_span, draw_games, refuse_test  # noqa: F401 (re-exported)
from oneshot import memory as M
from oneshot.compilation import compile_threads, compile_together
from oneshot.errors import InputError
from oneshot.game import Method, game_arrays, play, recall


# ---------------------------------------------------------------------------------------------
# methods: (keys (P, n), values (P, m), queries (..., n), valid (P,) or None) -> latents (..., m)


@dataclasses.dataclass(frozen=True)
class MemoryMethod:
    """The attention memory as a method: ACQUIRE the valid pairs, then USE on the queries (..., T, n),
    each leading index a session whose T queries a memory that centres queries observes first
    (:func:`oneshot.game.recall`). Hashable, so ``jit`` compiles it once."""

    config: M.MemoryConfig

    def __call__(self, keys: Array, values: Array, queries: Array, valid: Array | None = None,
                 log_scale: Array | None = None) -> Array:
        return recall(M.of_pairs(self.config, keys, values, valid), queries, log_scale=log_scale)


def memory_method(config: M.MemoryConfig) -> MemoryMethod:
    return MemoryMethod(config)


def _all_valid(keys: Array, valid: Array | None) -> Array:
    return jnp.ones(keys.shape[0], bool) if valid is None else valid


def nearest_neighbour(keys: Array, values: Array, queries: Array, valid: Array | None = None) -> Array:
    """The value of the most similar valid key by the paper's dot product (argmax, not softmax)."""
    scores = jnp.where(_all_valid(keys, valid), queries @ keys.T, -jnp.inf)
    return values[jnp.argmax(scores, axis=-1)]


def mean_latent(keys: Array, values: Array, queries: Array, valid: Array | None = None) -> Array:
    """The mean of the valid taught latents, for every query."""
    w = _all_valid(keys, valid).astype(values.dtype)
    mean = (w @ values) / jnp.sum(w)
    return jnp.broadcast_to(mean, queries.shape[:-1] + values.shape[-1:])


def paper_config(key_dim: int = 384, value_dim: int = 2) -> M.MemoryConfig:
    """The published rule: raw dot product of CLS keys, d = n^(1/3)."""
    return M.MemoryConfig(capacity=1, key_dim=key_dim, value_dim=value_dim, scale="cbrt")


def baseline_methods(key_dim: int = 384, value_dim: int = 2) -> dict[str, Method]:
    base = paper_config(key_dim, value_dim)
    return {
        "nearest": nearest_neighbour,
        "sqrt_n": memory_method(dataclasses.replace(base, scale="sqrt")),
        "cosine": memory_method(dataclasses.replace(base, similarity="cosine", temperature=0.05)),
        "mlp": mlp_method(),
        "mean": mean_latent,
    }


def candidate_configs(key_dim: int = 384, value_dim: int = 2) -> dict[str, M.MemoryConfig]:
    """The option sets the project's default is chosen from (on training games only)."""
    base = paper_config(key_dim, value_dim)
    out = {}
    for t in (0.01, 0.02, 0.05, 0.1):
        out[f"cosine_t{t:g}"] = dataclasses.replace(base, similarity="cosine", temperature=t)
        out[f"centred_cosine_t{t:g}"] = dataclasses.replace(
            base, similarity="cosine", temperature=t, center_keys=True)
    for d in (1.0, 3.0):
        out[f"centred_dot_d{d:g}"] = dataclasses.replace(base, scale=d, center_keys=True)
    for m in ADAPTIVE_MOMENTA:
        for t in (0.05, 0.1):
            out[f"adaptive_cosine_m{m:g}_t{t:g}"] = dataclasses.replace(
                base, similarity="cosine", temperature=t, center_keys=True, center_queries=True, query_momentum=m)
    return out


ADAPTIVE_MOMENTA = (0.5, 0.8)
"""Momenta of the running query mean of the candidates that adapt to the session (``adaptive_*``:
keys centred on their mean, each query on the running mean of the session's queries, which starts
at the keys' mean; a game's session is one level's T test images, so after them the prior keeps
m^T of the weight: 2% at m = 0.5 and 26% at m = 0.8 for T = 6). Set in the eleventh round from a
sweep of 0.5, 0.7, 0.8 and 0.9 on the demo's selection conditions only (README, "Adapting to the
session")."""


# ---------------------------------------------------------------------------------------------
# many games


def compiled_form(method: Method) -> tuple[Method, dict | None]:
    """(the method that is compiled, its numbers as data: keyword arguments of the method): memory
    option sets that differ only in d (dot) or t (cosine) share one program, the log of that
    number passed as ``log_scale`` (the memory stores log d as the same float, ``memory.init``, so
    the answers are the same numbers); MLPs that differ only in their learning rate and number of
    steps share one, with ``log_scale`` the log of the learning rate and ``steps`` the count."""
    if isinstance(method, MLP):
        return dataclasses.replace(method, lr=1.0, steps=0), {
            "log_scale": jnp.asarray(math.log(method.lr)), "steps": jnp.int32(method.steps)}  # float64 under x64
    if not isinstance(method, MemoryMethod):
        return method, None
    cfg = method.config
    log_scale = jnp.asarray(math.log(cfg.initial_scale), cfg.dtype)
    return MemoryMethod(dataclasses.replace(cfg, scale=1.0, temperature=1.0)), {"log_scale": log_scale}


@functools.partial(jax.jit, static_argnames=("method", "taught"))
def answers(games: Games, method: Method, count: Array, taught: bool = True,
            numbers: dict | None = None, extra_tests: tuple[Array, ...] = ()) -> tuple[Array, Array, tuple]:
    """Every game, vmapped: the answered latents of the novel (G, L, T, m), when ``taught`` the
    taught poses seen again (G, L, P, m; only the first ``count`` were taught), and of each of
    ``extra_tests`` ((G, T') more test poses of the same games: (G, L, T', m) each), after teaching
    the first ``count`` pairs; a method that fits (the MLP) fits once for all the test poses.
    Compiled once per method, game batch shape, ``taught`` and extra test sets; the count and a
    method's ``numbers`` (keyword arguments, see :func:`compiled_form`) are data."""
    pool = games.pool
    numbers = numbers or {}

    def one(cond, teach, test, *more):
        novel = _play_sets(pool.features, pool.latents, teach, (test,) + more, method, count, cond, numbers)
        again = play(pool.features, pool.latents, teach, teach, functools.partial(method, **numbers), count,
                     cond) if taught else jnp.zeros(())
        return novel[0], again, novel[1:]

    return jax.vmap(one)(games.condition, games.teach, games.test, *extra_tests)


def _play_sets(features: Array, latents: Array, teach: Array, tests: tuple[Array, ...], method: Method,
               count: Array, cond: Array, numbers: dict) -> tuple[Array, ...]:
    """One game's answers (L, T_i, m) to each set of test poses ``tests`` after one teaching
    (:func:`oneshot.game.play` for each set; the MLP fitted once)."""
    if not isinstance(method, MLP) or len(tests) == 1:
        return tuple(play(features, latents, teach, t, functools.partial(method, **numbers), count, cond)
                     for t in tests)
    keys, values, _ = game_arrays(features, latents, teach, tests[0], cond)
    fitted = method.fit(keys, values, jnp.arange(teach.shape[-1]) < count, **numbers)
    return tuple(method.answer(fitted, game_arrays(features, latents, teach, t, cond)[2]) for t in tests)


def evaluate(games: Games, methods: Mapping[str, Method], counts: Sequence[int],
             generator: Callable[[Array], Array], oracle: Callable[[Array], Array] | None = None,
             batch_games: int | None = None, taught: bool = True, placement=None,
             per_pose: tuple[str, ...] = (), extra_tests: Mapping[str, np.ndarray] | None = None) -> dict:
    """Run every game with every method at every number of taught pairs.

    Args:
      games: the games and their pool.
      methods: name -> method.
      counts: numbers of taught pairs (the first k of each game's teaching order; k <= P).
      generator: G, latent (..., m) -> pose (..., J) degrees.
      oracle: pose (..., J) -> pose (..., J), e.g. G(E(p)); reported as the method "oracle".
      batch_games: games per jitted call, the last call padded to it (all at once when None, padded
        to :func:`padded_batch`).
      taught: also test the taught poses again at every level (the one-shot and forgetting
        checks; k more queries per level and game).
      placement: where the arrays live (one device when None; ``eval.sharded`` splits the games
        over a mesh).
      per_pose: scalar metrics also given per novel test pose, "<metric>_poses" (len(counts), L,
        T, G): the T test poses of each game in ``games.test`` order.
      extra_tests: {name: (G, T') pose indices}: more test poses of the same games, answered after
        the same teaching (the MLP fits once for all of them), each reported as "novel" is.

    Returns:
      {"novel": {method: {metric: (len(counts), L, G) per-game means over test poses}},
       "taught": same layout, for the taught poses seen again at each level (when ``taught``),
       and each name of ``extra_tests``: the same layout as "novel"}.
    """
    p = int(np.shape(games.teach)[1])
    if any(not 1 <= int(k) <= p for k in counts):
        raise InputError(f"pair counts must be 1..{p} (the games teach {p} pairs), got {list(counts)}")
    extra_tests = dict(extra_tests or {})
    if {"novel", "taught"} & set(extra_tests):
        raise InputError(f"extra test sets may not be called 'novel' or 'taught': {list(extra_tests)}")
    where = placement or _OneDevice()
    placed, points, plan = {}, None, {}
    out = {"novel": {}, "taught": {}, **{name: {} for name in extra_tests}}
    for name, method in methods.items():
        span = inner_product_only(method)
        if span not in placed:  # a method that sees only inner products plays on the conditions' spans
            src = _span(games.pool) if span else games.pool
            features, latents, poses = where.arrays(src)
            placed[span] = dataclasses.replace(src, features=features, latents=latents, poses=poses)
            if points is None:  # a span keeps the poses: their arm points are made once
                points = arm_points(poses)
        plan[name] = placed[span]
    run = functools.partial(_evaluate_count, games, points=points, generator=generator, taught=taught, where=where,
                            batch_games=batch_games, per_pose=per_pose, extra_tests=extra_tests)
    _compile_ahead(methods, plan, run, int(counts[0]), taught)
    for name, method in methods.items():
        per_count = [run(plan[name], method=method, k=int(k)) for k in counts]
        for part in out:
            if per_count[0][part]:
                out[part][name] = {m: np.stack([c[part][m] for c in per_count]) for m in per_count[0][part]}
    if oracle is not None:
        out["novel"]["oracle"] = _oracle(games, oracle, len(counts))
    return out


def _compile_ahead(methods: Mapping[str, Method], plan: Mapping[str, FeaturePool], run: Callable, k: int,
                   taught: bool) -> None:
    """Where :func:`oneshot.compilation.compile_threads` is above 1, lower the distinct programs of
    ``methods`` (those that share one, once) on their pools ``plan`` and compile them side by side, so
    that ``run`` (:func:`_evaluate_count` bound to the games) finds them compiled."""
    if (threads := compile_threads()) < 2:
        return
    distinct = {(_args(m, 1, taught, int(np.shape(plan[n].features)[-1]))[0], id(plan[n])): (n, m)
                for n, m in methods.items()}
    compile_together([run(plan[n], method=m, k=k, lower_only=True) for n, m in distinct.values()], threads)


def inner_product_only(method: Method) -> bool:
    """Whether ``method`` sees the features only through inner products of one game's keys and
    queries, so that it answers the same on :func:`eval.pools.condition_span` of the pool: every
    memory option set, nearest neighbour and the mean do; the MLP (it standardises each feature)
    does not."""
    return isinstance(method, MemoryMethod) or method in (nearest_neighbour, mean_latent)


_SPANS: dict[int, tuple[weakref.ref, FeaturePool | None]] = {}
"""id(pool) -> (a weak reference to the pool, its span or None when the span is the pool itself)."""


def _span(pool: FeaturePool) -> FeaturePool:
    """:func:`eval.pools.condition_span` of ``pool``, kept while the pool lives (selection,
    validation and the test heads evaluate the same pool object several times). The memo holds the
    pool weakly: its entry goes when the pool does, so it keeps no pool alive."""
    key = id(pool)
    hit = _SPANS.get(key)
    if hit is not None and hit[0]() is pool:
        return pool if hit[1] is None else hit[1]
    span = condition_span(pool)
    _SPANS[key] = (weakref.ref(pool), None if span is pool else span)
    weakref.finalize(pool, _SPANS.pop, key, None)
    return span


def _evaluate_count(games: Games, pool: FeaturePool, points: Array, method: Method, k: int, generator,
                    taught: bool, where, batch_games: int | None, per_pose: tuple[str, ...] = (),
                    extra_tests: Mapping[str, np.ndarray] | None = None, lower_only: bool = False) -> dict:
    """{"novel"/"taught"/each extra test set: {metric: (L, G)}} of every game at k taught pairs, in
    batches; ``points`` are the arm points of the pool's poses (:func:`arm_points`). With ``lower_only``,
    the first batch's :func:`answers` lowered, not run (the program every batch and count calls)."""
    n_games = len(games)
    whole = padded_batch(n_games)
    batch = where.batch(min(batch_games or whole, whole))
    mask = np.arange(np.shape(games.teach)[1]) < k
    compiled, count, _, numbers = _args(method, k, taught, int(np.shape(pool.features)[-1]))
    # the true poses and their points are gathered on the host (eager gathers compile programs)
    poses, points = np.asarray(pool.poses), np.asarray(points)
    extra = dict(extra_tests or {})
    chunks = {"novel": [], "taught": [], **{name: [] for name in extra}}
    for s in range(0, n_games, batch):
        e = min(s + batch, n_games)
        cond, teach, test = (pad_rows(a[s:e], batch) for a in (games.condition, games.teach, games.test))
        more = [pad_rows(np.asarray(t)[s:e], batch) for t in extra.values()]
        args = (Games(pool, *(where.games(a, batch) for a in (cond, teach, test))), compiled, count, taught, numbers,
                tuple(where.games(t, batch) for t in more))
        if lower_only:
            return answers.lower(*args)
        v_novel, v_taught, v_more = answers(*args)
        for name, v, t in zip(["novel", *extra], [v_novel, *v_more], [test, *more]):
            chunks[name].append(where.results(score(v, poses[t], generator, target_points=points[t],
                                                    per_pose=per_pose), e - s))
        if taught:
            chunks["taught"].append(where.results(score(v_taught, poses[teach], generator, mask,
                                                        target_points=points[teach]), e - s))
    return {part: ({m: np.concatenate([c[m] for c in cs], -1) for m in cs[0]} if cs else {})
            for part, cs in chunks.items()}


def _oracle(games: Games, oracle: Callable[[Array], Array], n_counts: int) -> dict:
    # op by op: its small programs compile in less time than one jitted copy of G and the kinematics
    test_poses = jnp.asarray(np.asarray(games.pool.poses)[np.asarray(games.test)])  # (G, T, J)
    m = jax.tree.map(lambda x: np.moveaxis(np.asarray(x).mean(1), 0, -1),  # (G,) or (J, G)
                     pose_metrics(oracle(test_poses), test_poses))
    return {k: np.broadcast_to(v, (n_counts, len(games.pool.levels)) + v.shape) for k, v in m.items()}


MIN_GAME_BATCH = 4
"""Games played all at once are padded to a power of two, at least this many. Batches of other
sizes share a compiled program, and the demo's validation games (2 conditions x 2 MLP games, the
costliest method) are not padded (at least 8 doubled their Adam steps)."""


def padded_batch(n_games: int) -> int:
    """Games per call when ``evaluate`` is given no ``batch_games``: the power of two at or above
    ``n_games``, at least :data:`MIN_GAME_BATCH` (so that selection, validation and test games of
    other sizes share compiled programs). A batch the caller names is played as named, the last
    one padded to it (or to this, when fewer games are played)."""
    return max(MIN_GAME_BATCH, 2 ** math.ceil(math.log2(max(n_games, 1))))


def pad_rows(rows: np.ndarray, size: int) -> np.ndarray:
    """Games' rows (n, ...) up to ``size`` by repeating the last game (its results are dropped)."""
    rows = np.asarray(rows)
    return rows if len(rows) == size else np.concatenate([rows, np.repeat(rows[-1:], size - len(rows), axis=0)])


class _OneDevice:
    """The default placement of ``evaluate``: every array on the default device, each batch of
    games padded (with copies of the last game) to the batch size; padded games are dropped."""

    def arrays(self, pool: FeaturePool) -> tuple[Array, Array, Array]:
        return jnp.asarray(pool.features), jnp.asarray(pool.latents), jnp.asarray(pool.poses)

    def batch(self, size: int) -> int:
        return size

    def games(self, rows: np.ndarray, batch: int) -> Array:
        return jnp.asarray(pad_rows(rows, batch))

    def results(self, metrics: dict, n: int) -> dict:
        return jax.tree.map(lambda x: np.asarray(x)[..., :n], metrics)


def _args(method: Method, k: int, taught: bool, n: int | None = None) -> tuple:
    """The arguments of :func:`answers` after the games, for ``method`` at k taught pairs on features
    of size ``n`` (a memory's d or t comes from its own key size before, see :func:`compiled_form`)."""
    compiled, numbers = compiled_form(method)
    if isinstance(compiled, MemoryMethod) and n is not None and compiled.config.key_dim != n:
        compiled = MemoryMethod(dataclasses.replace(compiled.config, key_dim=n))
    return compiled, jnp.int32(k), taught, numbers


def evaluate_one_by_one(games: Games, method: Method, k: int, generator: Callable[[Array], Array]) -> dict:
    """The same games in a Python loop, one jitted game at a time (the reference and baseline)."""
    pool = jax.tree.map(jnp.asarray, games.pool)
    poses, points = np.asarray(pool.poses), np.asarray(arm_points(pool.poses))
    args = _args(method, k, False)
    rows = []
    for g in range(len(games)):
        one = Games(pool, *(jnp.asarray(a[g:g + 1]) for a in (games.condition, games.teach, games.test)))
        v, _, _ = answers(one, *args)
        test = games.test[g:g + 1]
        rows.append(score(v, poses[test], generator, target_points=points[test], blocks=False))
    return {m: np.concatenate([r[m] for r in rows], -1) for m in rows[0]}


def play_stepwise(games: Games, config: M.MemoryConfig, k: int, generator: Callable[[Array], Array]) -> dict:
    """The same games as the live system plays them: a Python loop over games, each pair stored by
    the jitted ACQUIRE step and each test image answered by the jitted USE step."""
    from oneshot.game import make_steps

    steps = make_steps(generator, with_weights=False)
    cfg = dataclasses.replace(config, capacity=k)
    pool = games.pool
    rows = []
    for g in range(len(games)):
        keys, values, queries = game_arrays(pool.features[games.condition[g]], pool.latents,
                                            games.teach[g, :k], games.test[g])
        mem = M.init(cfg)
        for key, value in zip(keys, values):
            mem = steps.acquire(mem, jnp.asarray(key), jnp.asarray(value))
        answers_ = np.stack([[np.asarray(steps.use(mem, jnp.asarray(q)).pose) for q in level]
                             for level in queries])
        m = pose_metrics(jnp.asarray(answers_), jnp.asarray(pool.poses[games.test[g]])[None])
        rows.append({name: np.asarray(v).mean(1) for name, v in m.items()})  # mean over tests
    return {name: np.stack([r[name] for r in rows], -1) for name in rows[0]}
