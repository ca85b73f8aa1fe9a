"""One compiled program for every pair count: a game that teaches k of its P pairs (the first k
marked valid) answers as the game of those k pairs alone, for every method, and a learning curve
over many counts compiles each method once.

Bounds. In float64 every method is compared to ``EPS64 * S * (P + n + h) * max|answer|``: each of
the S sequential steps (1 for the memory and the closed-form baselines, the Adam steps for the MLP)
sums at most P + n + h terms in another order, and the difference is carried forward at most
linearly (the first-order propagation of a rounding difference). In float32 the memory is compared to
the attention bound of ``tests/tolerance.py`` over all P slots (the padded slots add exact zeros, but
the reductions run over P terms).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import trials
from oneshot import memory as M
from oneshot.game import play
from tolerance import attention_bound

L, K, N, M_DIM, P = 3, 30, 16, 2, 20
EPS64 = float(np.finfo(np.float64).eps)

MEMORY_OPTIONS = {
    "dot cbrt": {},
    "dot d=3": {"scale": 3.0},
    "cosine t=0.1": {"similarity": "cosine", "temperature": 0.1},
    "centred cosine": {"similarity": "cosine", "temperature": 0.1, "center_keys": True},
    "centred dot": {"scale": 3.0, "center_keys": True},
    "centred queries": {"similarity": "cosine", "temperature": 0.1, "center_queries": True, "query_momentum": 0.9},
    "top-k, chunked": {"scale": 3.0, "top_k": 4, "chunk": 8},
}


def methods(dtype: str) -> dict:
    out = {name: trials.MemoryMethod(M.MemoryConfig(1, N, M_DIM, dtype=dtype, **o)) for name, o in MEMORY_OPTIONS.items()}
    return out | {"nearest": trials.nearest_neighbour, "mean": trials.mean_latent, "mlp": trials.MLP(steps=100)}


def game(dtype):
    rng = np.random.default_rng(3)
    f = (1.0 + rng.normal(size=(L, K, N))).astype(dtype)
    latents = rng.normal(size=(K, M_DIM)).astype(dtype)
    return f, latents, np.arange(P), np.arange(P, K)


padded = jax.jit(play, static_argnames=("method",))
alone = jax.jit(play, static_argnames=("method",))


@pytest.mark.parametrize("name", list(methods("float64")))
def test_padded_game_equals_the_game_of_its_valid_pairs_float64(name):
    with jax.enable_x64(True):
        method = methods("float64")[name]
        f, latents, teach, test = (jnp.asarray(x) if isinstance(x, np.ndarray) and x.dtype.kind == "f" else x
                                   for x in game(np.float64))
        steps = method.steps if isinstance(method, trials.MLP) else 1
        hidden = method.hidden if isinstance(method, trials.MLP) else 0
        for k in (1, 7, P):
            a = np.asarray(padded(f, latents, teach, test, method, jnp.int32(k)))
            b = np.asarray(alone(f, latents, teach[:k], test, method))
            bound = EPS64 * steps * (P + N + hidden) * max(np.abs(b).max(), 1.0)
            assert a.dtype == np.float64
            np.testing.assert_allclose(a, b, rtol=0, atol=bound, err_msg=f"{name}, k = {k}")


@pytest.mark.parametrize("name", [n for n in MEMORY_OPTIONS if "queries" not in n])
def test_padded_memory_game_within_the_float32_attention_bound(name):
    cfg = M.MemoryConfig(1, N, M_DIM, **MEMORY_OPTIONS[name])
    method = trials.MemoryMethod(cfg)
    f, latents, teach, test = game(np.float32)
    for k in (1, 7, P):
        a = np.asarray(padded(jnp.asarray(f), jnp.asarray(latents), teach, test, method, jnp.int32(k)))
        b = np.asarray(alone(jnp.asarray(f), jnp.asarray(latents), teach[:k], test, method))
        if k == 1:  # one valid pair: its weight is exactly 1 on both sides, the answer its value
            np.testing.assert_array_equal(a, b, err_msg=name)
            continue
        keys = f[0, teach].astype(np.float64)
        centre = keys[:k].mean(0) if cfg.center_keys else None
        bound = attention_bound(f[:, test], keys, latents[teach], cfg.initial_scale, cfg.similarity,
                                key_centre=centre)
        assert np.isfinite(bound) and bound < 1e-2, bound
        np.testing.assert_allclose(a, b, rtol=0, atol=bound, err_msg=f"{name}, k = {k}")


def _pool_and_games():
    rng = np.random.default_rng(5)
    f = (1.0 + rng.normal(size=(2, L, K, N))).astype(np.float32)
    latents = rng.normal(size=(K, M_DIM)).astype(np.float32)
    pool = trials.FeaturePool(f, latents, np.repeat(latents, 5, axis=1) * 10.0)
    return trials.draw_games(pool, 4, P, 6, seed=1)


def _generator(v):
    return jnp.repeat(v, 5, axis=-1) * 10.0


def test_a_learning_curve_over_ten_counts_compiles_each_method_once():
    games = _pool_and_games()
    ms = {"paper": trials.MemoryMethod(M.MemoryConfig(1, N, M_DIM, scale=2.0)), "mean": trials.mean_latent,
          "mlp": trials.MLP(steps=20)}
    before = trials.answers._cache_size()
    one = trials.evaluate(games, ms, [P], _generator)
    after_one = trials.answers._cache_size()
    ten = trials.evaluate(games, ms, list(range(2, P + 1, 2)), _generator)
    assert after_one - before == len(ms)  # one program per method ...
    assert trials.answers._cache_size() == after_one  # ... and none more for ten counts
    for name in ms:
        np.testing.assert_array_equal(ten["novel"][name]["nmae8"][-1], one["novel"][name]["nmae8"][0])


def test_memory_options_that_differ_only_in_d_or_t_share_one_program():
    games = _pool_and_games()
    base = M.MemoryConfig(1, N, M_DIM)
    candidates = {f"t{t}": trials.MemoryMethod(dataclasses.replace(base, similarity="cosine", temperature=t))
                  for t in (0.01, 0.02, 0.05, 0.1)}
    candidates |= {f"d{d}": trials.MemoryMethod(dataclasses.replace(base, scale=d)) for d in ("cbrt", "sqrt", 1.0, 3.0)}
    before = trials.answers._cache_size()
    out = trials.evaluate(games, candidates, [P], _generator, taught=False)
    assert trials.answers._cache_size() - before == 2  # cosine, dot
    scores = {name: float(r["nmae8"].mean()) for name, r in out["novel"].items()}
    assert len(set(scores.values())) == len(scores)  # the numbers did reach the program
    # and each equals its own program compiled with the number in the config
    for name, method in candidates.items():
        f = jnp.asarray(games.pool.features[games.condition[0]])
        a = play(f, jnp.asarray(games.pool.latents), games.teach[0], games.test[0], method)
        shared, numbers = trials.compiled_form(method)
        b = play(f, jnp.asarray(games.pool.latents), games.teach[0], games.test[0],
                 lambda *x: shared(*x, **numbers))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)


def test_mlps_that_differ_only_in_learning_rate_and_steps_share_one_program():
    """The validation grid's MLPs of one width are one program (the learning rate and the number
    of Adam steps are data), and each answers as the MLP compiled with its own numbers: in float64
    within the bound of the module docstring (S Adam steps), and the numbers reach the program."""
    grid = {f"s{s}_lr{lr:g}": trials.MLP(hidden=16, steps=s, lr=lr) for s in (10, 30) for lr in (1e-3, 1e-2)}
    before = trials.answers._cache_size()
    out = trials.evaluate(_pool_and_games(), grid, [P], _generator, taught=False)
    assert trials.answers._cache_size() - before == 1  # one width: one program
    scores = {name: float(r["nmae8"].mean()) for name, r in out["novel"].items()}
    assert len(set(scores.values())) == len(scores)
    with jax.enable_x64(True):
        f, latents, teach, test = game("float64")
        for name, method in grid.items():
            own = np.asarray(alone(f, latents, teach, test, method))
            shared, numbers = trials.compiled_form(method)
            as_data = np.asarray(jax.jit(lambda f, v, nb: play(f, v, teach, test, lambda *x: shared(*x, **nb)))(
                f, latents, numbers))
            bound = EPS64 * method.steps * (P + N + method.hidden) * np.abs(own).max()
            np.testing.assert_allclose(as_data, own, rtol=0, atol=bound, err_msg=name)


def test_programs_compiled_side_by_side_answer_the_same_and_compile_once(monkeypatch):
    """``evaluate`` compiles its methods' programs in threads (``ONESHOT_COMPILE_THREADS``) before
    running them: the same answers to the bit, and no program compiled twice (the calls find them)."""
    from oneshot.compilation import CompileCounter, compile_threads
    from oneshot.errors import InputError

    games = _pool_and_games()
    ms = {name: m for name, m in methods("float32").items() if name in ("dot d=3", "centred cosine", "centred queries",
                                                                       "nearest", "mlp")}
    runs = {}
    for threads in ("1", "3"):
        monkeypatch.setenv("ONESHOT_COMPILE_THREADS", threads)
        assert compile_threads() == int(threads)
        jax.clear_caches()
        with CompileCounter() as c:
            runs[threads] = (trials.evaluate(games, ms, [4, P], _generator), c.requested)
    (one, n_one), (three, n_three) = runs.values()
    assert n_three == n_one >= len(ms)
    for part in ("novel", "taught"):
        for name in ms:
            for metric, v in one[part][name].items():
                np.testing.assert_array_equal(three[part][name][metric], v, err_msg=f"{part} {name} {metric}")
    for bad in ("0", "two", "-1"):
        monkeypatch.setenv("ONESHOT_COMPILE_THREADS", bad)
        with pytest.raises(InputError, match=f"ONESHOT_COMPILE_THREADS='{bad}': expected a positive integer"):
            compile_threads()
