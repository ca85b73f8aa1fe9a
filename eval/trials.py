"""Vectorised imitation trials: many independent games over a bank of features, under one ``jit``.

Rendering and feature extraction are the slow part, so they run once, in batches, into a
``FeaturePool``: K robot poses G(v) (v from the prior), each copied by the simulated examiner and
seen through the robot's eye under B base conditions and, for each, L levels of change (`same`,
`mild`, `strong`). A game is a draw from the pool: one base condition (the room and person of
that game), P poses to teach (ACQUIRE, at level `same`), T other poses to test (USE, at every
level). Every game's ACQUIRE and USE then run together: ``vmap`` over games, ``jit`` once per
number of taught pairs.

Methods compared on the same pairs (each a pure function of the taught keys, values and queries):
the memory under any ``MemoryConfig`` (the paper's raw dot product with d = n^(1/3), √n, cosine,
centred keys, ...), nearest neighbour (argmax), the mean taught latent, a small MLP trained
gradually with Optax on the same pairs (the "gradual" learner the paper contrasts), and the oracle
G(E(p*)) — the best the generator allows.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from eval.metrics import pose_metrics
from oneshot import memory as M
from oneshot.errors import InputError

LEVELS = ("same", "mild", "strong")
Method = Callable[[Array, Array, Array], Array]
"""(keys (k, n), values (k, m), queries (..., n)) -> latents (..., m)."""


@dataclasses.dataclass
class FeaturePool:
    """Features of K poses under B base conditions x L levels, and the poses' latents."""

    features: np.ndarray  # (B, L, K, n) float32
    latents: np.ndarray  # (K, m) v: the robot showed G(v)
    poses: np.ndarray  # (K, 10) degrees, G(v)
    levels: tuple[str, ...] = LEVELS

    def __post_init__(self):
        f = np.asarray(self.features)
        if f.ndim != 4:
            raise InputError(f"feature pool: features must be (B, L, K, n), got shape {f.shape}")
        b, l, k, n = f.shape
        if len(self.levels) != l:
            raise InputError(f"feature pool: {l} levels in features but {len(self.levels)} names")
        if np.shape(self.latents)[0] != k or np.shape(self.poses) != (k, 10):
            raise InputError(f"feature pool: latents {np.shape(self.latents)} / poses "
                             f"{np.shape(self.poses)} do not match K = {k} poses")
        if not np.all(np.isfinite(f)):
            raise InputError("feature pool: features contain NaN or inf")


@dataclasses.dataclass(frozen=True)
class Games:
    """Which pool entries each game uses."""

    condition: np.ndarray  # (G,) base condition index
    teach: np.ndarray  # (G, P) pool pose indices taught, in teaching order
    test: np.ndarray  # (G, T) pool pose indices tested, never taught in that game


def draw_games(pool: FeaturePool, n_games: int, n_teach: int, n_test: int, seed: int = 0) -> Games:
    """Draw games from a pool: disjoint teach and test poses per game."""
    b, _, k, _ = pool.features.shape
    if n_teach + n_test > k:
        raise InputError(f"a game needs {n_teach} + {n_test} poses but the pool has {k}")
    if n_games <= 0 or n_teach <= 0 or n_test <= 0:
        raise InputError("games, taught pairs and test poses must all be > 0")
    rng = np.random.default_rng(seed)
    perm = np.argsort(rng.random((n_games, k)), axis=1)
    return Games(condition=rng.integers(0, b, n_games), teach=perm[:, :n_teach],
                 test=perm[:, n_teach:n_teach + n_test])


def memory_answer(config: M.MemoryConfig, keys: Array, values: Array, queries: Array,
                  log_scale: Array | None = None) -> Array:
    """ACQUIRE the k pairs (keys (k, n), values (k, m)), then USE on the queries (..., n); with
    query centring the queries are observed first. ``log_scale`` overrides the config's d (or t)."""
    mem = M.of_pairs(config, keys, values)
    if config.center_queries:
        mem = M.observe(mem, queries.reshape(-1, queries.shape[-1]))
    return M.use(mem, queries, log_scale=log_scale)


def memory_method(config: M.MemoryConfig) -> Method:
    """The attention memory as a method: ACQUIRE the k pairs, then USE on the queries."""

    def method(keys: Array, values: Array, queries: Array) -> Array:
        return memory_answer(config, keys, values, queries)

    return method


def nearest_neighbour(keys: Array, values: Array, queries: Array) -> Array:
    """The value of the most similar key by the paper's dot product (argmax instead of softmax)."""
    return values[jnp.argmax(queries @ keys.T, axis=-1)]


def mean_latent(keys: Array, values: Array, queries: Array) -> Array:
    return jnp.broadcast_to(values.mean(0), queries.shape[:-1] + values.shape[-1:])


def mlp_method(hidden: int = 64, steps: int = 300, lr: float = 3e-3, seed: int = 0) -> Method:
    """A small MLP (standardised features -> hidden -> latent) trained with Adam on the taught
    pairs: the gradual learner. Full-batch steps in ``lax.scan``."""
    opt = optax.adam(lr)

    def method(keys: Array, values: Array, queries: Array) -> Array:
        mu, sd = keys.mean(0), keys.std(0) + 1e-3
        x = (keys - mu) / sd
        n, m = keys.shape[-1], values.shape[-1]
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        params = {"w1": jax.random.normal(k1, (n, hidden)) / jnp.sqrt(n), "b1": jnp.zeros(hidden),
                  "w2": jax.random.normal(k2, (hidden, m)) / jnp.sqrt(hidden), "b2": jnp.zeros(m)}

        def f(p, x):
            return jnp.tanh(x @ p["w1"] + p["b1"]) @ p["w2"] + p["b2"]

        def loss(p):
            return jnp.mean((f(p, x) - values) ** 2)

        def step(carry, _):
            p, s = carry
            g = jax.grad(loss)(p)
            u, s = opt.update(g, s, p)
            return (optax.apply_updates(p, u), s), None

        (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=steps)
        return f(params, (queries - mu) / sd)

    return method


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
    return out


def _gather(pool_features: Array, cond: Array, idx: Array, level: int | None) -> Array:
    f = pool_features[cond]  # (L, K, n)
    return f[:, idx] if level is None else f[level, idx]


def evaluate(pool: FeaturePool, games: Games, methods: Mapping[str, Method], counts: Sequence[int],
             generator: Callable[[Array], Array], oracle: Callable[[Array], Array] | None = None,
             batch_games: int | None = None, taught: bool = True, placement=None) -> dict:
    """Run every game with every method at every number of taught pairs.

    Args:
      pool, games: the feature pool and the games drawn from it.
      methods: name -> method.
      counts: numbers of taught pairs (the first k of each game's teaching order).
      generator: G, latent (..., m) -> pose (..., 10) degrees.
      oracle: pose (..., 10) -> pose (..., 10), e.g. G(E(p)); reported as the method "oracle".
      batch_games: games per jitted call (all at once when None).
      taught: also test the taught poses again at every level (the one-shot and forgetting
        checks; k more queries per level and game).
      placement: where the arrays live (one device when None; ``eval.sharded`` splits the games
        over a mesh).

    Returns:
      {"novel": {method: {metric: (len(counts), L, G) per-game means over test poses}},
       "taught": same layout, for the taught poses seen again at each level (when ``taught``)}.
    """
    where = placement or _OneDevice()
    feats, latents, poses = where.arrays(pool)
    n_games = len(games.condition)
    batch = where.batch(batch_games or n_games)
    score = _metrics_fn(generator)
    out = {"novel": {}, "taught": {}}
    for name, method in methods.items():
        per_count = {"novel": [], "taught": []}
        for k in counts:
            fn = _answers_fn(method, int(k), taught)
            chunks = {"novel": [], "taught": []}
            for s in range(0, n_games, batch):
                e = min(s + batch, n_games)
                cond, teach, test = (where.games(a[s:e], batch)
                                     for a in (games.condition, games.teach, games.test))
                v_novel, v_taught = fn(feats, latents, cond, teach, test)
                chunks["novel"].append(where.results(score(v_novel, poses[test]), e - s))
                if taught:
                    chunks["taught"].append(
                        where.results(score(v_taught, poses[teach[:, :int(k)]]), e - s))
            for part in chunks:
                if chunks[part]:
                    per_count[part].append({m: np.concatenate([c[m] for c in chunks[part]], -1)
                                            for m in chunks[part][0]})
        for part in per_count:
            if per_count[part]:
                out[part][name] = {m: np.stack([c[m] for c in per_count[part]])
                                   for m in per_count[part][0]}
    if oracle is not None:
        test_poses = jnp.asarray(pool.poses)[jnp.asarray(games.test)]  # (G, T, 10)
        m = jax.tree.map(np.asarray, pose_metrics(oracle(test_poses), test_poses))
        shape = (len(counts), len(pool.levels), n_games)
        out["novel"]["oracle"] = {k: np.broadcast_to(v.mean(-1), shape) for k, v in m.items()}
    return out


class _OneDevice:
    """The default placement of ``evaluate``: every array on the default device."""

    def arrays(self, pool: FeaturePool) -> tuple[Array, Array, Array]:
        return jnp.asarray(pool.features), jnp.asarray(pool.latents), jnp.asarray(pool.poses)

    def batch(self, size: int) -> int:
        return size

    def games(self, rows: np.ndarray, batch: int) -> Array:
        return jnp.asarray(rows)

    def results(self, metrics: dict, n: int) -> dict:
        return jax.tree.map(np.asarray, metrics)


_CACHE: dict = {}


def _answers_fn(method: Method, k: int, taught: bool = True):
    """Jitted, vmapped over games: the answered latents of the novel (G, L, T, m) and taught
    (G, L, k, m) test images after teaching the first k pairs."""
    key = ("answers", method, k, taught)
    if key not in _CACHE:
        def one(feats, latents, cond, teach, test):
            keys = feats[cond, 0][teach[:k]]
            vals = latents[teach[:k]]
            novel = method(keys, vals, feats[cond][:, test])
            again = method(keys, vals, feats[cond][:, teach[:k]]) if taught else jnp.zeros(())
            return novel, again

        _CACHE[key] = jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0, 0)))
    return _CACHE[key]


def _metrics_fn(generator: Callable):
    """Jitted: answered latents (G, L, T, m) and true poses (G, T, 10) -> per-game metrics (L, G)."""
    key = ("metrics", generator)
    if key not in _CACHE:
        def score(latents, target):
            m = pose_metrics(generator(latents), target[:, None])
            return jax.tree.map(lambda x: x.mean(-1).T, m)

        _CACHE[key] = jax.jit(score)
    return _CACHE[key]


def evaluate_one_by_one(pool: FeaturePool, games: Games, method: Method, k: int,
                        generator: Callable[[Array], Array]) -> dict:
    """The same games in a Python loop, one jitted game at a time (the reference and baseline)."""
    fn, score = _answers_fn(method, int(k), False), _metrics_fn(generator)
    feats = jnp.asarray(pool.features)
    latents, poses = jnp.asarray(pool.latents), jnp.asarray(pool.poses)
    rows = []
    for g in range(len(games.condition)):
        test = jnp.asarray(games.test[g:g + 1])
        v, _ = fn(feats, latents, jnp.asarray(games.condition[g:g + 1]),
                  jnp.asarray(games.teach[g:g + 1]), test)
        rows.append(jax.tree.map(np.asarray, score(v, poses[test])))
    return {m: np.concatenate([r[m] for r in rows], -1) for m in rows[0]}


def play_stepwise(pool: FeaturePool, games: Games, config: M.MemoryConfig, k: int,
                  generator: Callable[[Array], Array]) -> dict:
    """The same games as the live system plays them: a Python loop over games, each pair stored by
    the jitted ACQUIRE step and each test image answered by the jitted USE step."""
    from oneshot.game import make_steps

    steps = make_steps(generator, with_weights=False)
    cfg = dataclasses.replace(config, capacity=k)
    rows = []
    for g in range(len(games.condition)):
        f = pool.features[games.condition[g]]
        mem = M.init(cfg)
        for j in games.teach[g, :k]:
            mem = steps.acquire(mem, jnp.asarray(pool.latents[j]), jnp.asarray(f[0, j]))
        answers = np.stack([[np.asarray(steps.use(mem, jnp.asarray(f[l, j])).pose)
                             for j in games.test[g]] for l in range(f.shape[0])])
        m = pose_metrics(jnp.asarray(answers), jnp.asarray(pool.poses[games.test[g]])[None])
        rows.append({name: np.asarray(v).mean(-1) for name, v in m.items()})
    return {name: np.stack([r[name] for r in rows], -1) for name in rows[0]}


def select_default(results: dict, count_index: int = -1, metric: str = "nmae") -> str:
    """The method with the lowest mean ``metric`` over levels and games at one count."""
    scores = {name: float(np.mean(r[metric][count_index])) for name, r in results["novel"].items()
              if name != "oracle"}
    return min(scores, key=scores.get)
