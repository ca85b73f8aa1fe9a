"""ACQUIRE and USE steps with a toy generator, against NumPy references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from oneshot import game
from oneshot import memory as M
from tolerance import attention_bound

W = np.random.default_rng(42).normal(size=(2, 10)).astype(np.float32)
B = np.linspace(-0.5, 0.5, 10).astype(np.float32)


def toy_generator(latent):
    """G: (..., 2) latent -> (..., 10) pose in degrees, a fixed linear map then tanh."""
    return 90.0 * jnp.tanh(latent @ W + B)


def toy_generator_np(latent):
    return 90.0 * np.tanh(np.asarray(latent, np.float64) @ W + B)


EPS32 = float(np.finfo(np.float32).eps)


def g_rounding(eps: float, z_max: float = 1.0) -> float:
    """Bound of the rounding of the toy G in a float type of epsilon ``eps``, both sides, for latents
    with |z| <= z_max: the pre-activation z W + b is a sum of 3 terms (at most 3 eps of its sum of
    |terms|), tanh and the factor 90 add one rounding each."""
    return 2 * 90.0 * eps * (3 * (z_max * np.abs(W).sum(0).max() + np.abs(B).max()) + 2)


GAIN = 90.0 * np.abs(W).sum(0).max()
"""|d pose / d latent| of the toy G in the max norm (tanh' <= 1)."""


def np_answer(q, keys, values, d):
    logits = np.asarray(q, np.float64) @ np.asarray(keys, np.float64).T / d
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return w @ values, w


def scene(rng, poses=30, views=2, n=384):
    """Images of poses as DINO-like features: common part (norm ~33) + smooth pose part + noise."""
    common = rng.normal(size=n)
    common *= 33 / np.linalg.norm(common)
    latents = rng.uniform(-1, 1, size=(poses, 2)).astype(np.float32)
    basis = rng.normal(size=(n, 16))
    freq, phase = rng.normal(size=(16, 2)) * 1.5, rng.uniform(0, 2 * np.pi, 16)
    pose = np.cos(latents @ freq.T + phase) @ basis.T
    pose -= pose.mean(0)
    pose *= 18 / np.linalg.norm(pose, axis=1).mean()
    noise = rng.normal(size=(views, poses, n)) * 8 / np.sqrt(n)
    return (common + pose + noise).astype(np.float32), latents


def test_empty_then_one_pair_one_shot():
    steps = game.make_steps(toy_generator)
    mem = M.init(16, 384, 2, prior=(0.1, -0.2))
    feats, latents = scene(np.random.default_rng(0), poses=3)
    out = steps.use(mem, feats[0, 0])
    assert bool(out.empty)
    np.testing.assert_allclose(out.latent, [0.1, -0.2], rtol=EPS32 / 2)  # the prior, rounded to float32 once
    np.testing.assert_allclose(out.pose, toy_generator_np([0.1, -0.2]), rtol=0, atol=g_rounding(EPS32) + GAIN * EPS32)
    assert np.all(out.weights == 0) and np.all(np.isfinite(out.pose))

    mem = steps.acquire(mem, feats[0, 0], latents[0])
    out = steps.use(mem, feats[1, 2])             # any image: one pair answers with its latent
    assert not bool(out.empty)
    np.testing.assert_array_equal(out.latent, latents[0])
    np.testing.assert_allclose(out.pose, toy_generator_np(latents[0]), rtol=0, atol=g_rounding(EPS32))
    np.testing.assert_array_equal(out.weights, np.eye(16)[0])


def test_jitted_steps_match_numpy_and_compile_once_as_the_memory_fills():
    traces = []

    def counted_generator(latent):
        traces.append(latent.shape)
        return toy_generator(latent)

    steps = game.make_steps(counted_generator)
    feats, latents = scene(np.random.default_rng(1), poses=12)
    mem = M.init(16, 384, 2)
    for i in range(12):
        old = mem
        mem = steps.acquire(mem, feats[0, i], latents[i])
        assert old.keys.is_deleted()              # donated: updated in place
        out = steps.use(mem, feats[1])
        assert out.memory is mem and not mem.keys.is_deleted()
        keys, d = feats[0, : i + 1], 384 ** (1 / 3)
        ref, w = np_answer(feats[1], keys, latents[: i + 1], d)
        bound = attention_bound(feats[1], keys, latents[: i + 1], d)
        np.testing.assert_allclose(out.latent, ref, rtol=0, atol=bound)
        np.testing.assert_allclose(out.pose, toy_generator_np(ref), rtol=0, atol=GAIN * bound + g_rounding(EPS32))
        # a weight is an answer whose values are 0 and 1
        np.testing.assert_allclose(np.asarray(out.weights)[:, : i + 1], w, rtol=0,
                                   atol=attention_bound(feats[1], keys, np.ones((i + 1, 1)), d))
    assert traces == [(12, 2)]


def test_more_pairs_make_the_whole_map_better():
    feats, latents = scene(np.random.default_rng(2), poses=30)
    steps = game.make_steps(toy_generator, with_weights=False)
    target = toy_generator_np(latents)
    mem = M.init(32, 384, 2)
    errors = {}
    for taught in range(31):
        if taught in (0, 1, 10, 20, 30):
            pose = np.asarray(steps.use(mem, feats[1]).pose)   # other images of all 30 poses
            errors[taught] = float(np.sqrt(np.mean((pose - target) ** 2)))
        if taught < 30:
            mem = steps.acquire(mem, feats[0, taught], latents[taught])
    assert errors[1] > errors[10] > errors[20] > errors[30]
    assert errors[30] < 0.3 * errors[0] and errors[30] < 0.25 * errors[1]


def test_use_step_with_query_centring_advances_the_memory():
    rng = np.random.default_rng(3)
    feats, latents = scene(rng, poses=6)
    mem = jax.jit(M.acquire_many)(M.init(8, 384, 2, center_queries=True, query_momentum=0.5), feats[0], latents)
    steps = game.make_steps(toy_generator)
    out = steps.use(mem, feats[1, :4])
    assert float(mem.query_decay) == 1.0
    np.testing.assert_allclose(out.memory.query_decay, 0.5**4, rtol=1e-6)
    qbar = sum(0.5 * 0.5 ** (3 - i) * feats[1, i] for i in range(4))
    # a weighted sum of 4 queries, each weight and product rounded: at most 6 eps of its |terms|
    terms = sum(np.abs(0.5 * 0.5 ** (3 - i) * feats[1, i]) for i in range(4))
    np.testing.assert_allclose(out.memory.query_mean, qbar, rtol=0, atol=2 * 6 * EPS32 * terms.max())
    centre = qbar + 0.5**4 * feats[0].mean(0)
    d = 384 ** (1 / 3)
    ref, _ = np_answer(feats[1, :4] - centre, feats[0], latents, d)
    # the centre's own rounding is inside the bound of a logit whose query terms are |q| + |c|
    bound = attention_bound(np.abs(feats[1, :4]) + np.abs(centre), feats[0], latents, d)
    np.testing.assert_allclose(out.latent, ref, rtol=0, atol=bound)


def test_vmap_over_games_equals_separate_games():
    """In float64, where the batched products' other summation order is worth a few eps64: the
    vmapped games equal the games one at a time, and NumPy's answer, to float64 rounding."""
    rng = np.random.default_rng(4)
    games, n = 8, 32
    keys = rng.normal(size=(games, 3, n)) * 4
    vals = rng.uniform(-1, 1, size=(games, 3, 2))
    queries = rng.normal(size=(games, 5, n)) * 4

    @jax.jit
    def play(k, v, q):
        mem = M.init(4, n, 2, dtype="float64")
        for i in range(3):
            mem = game.acquire_step(mem, k[i], v[i])
        return game.use_step(mem, q, toy_generator)

    eps = np.finfo(np.float64).eps
    with jax.enable_x64(True):
        batched = jax.jit(jax.vmap(play))(keys, vals, queries)
        for g in range(games):
            one = play(keys[g], vals[g], queries[g])
            assert one.pose.dtype == np.float64
            bound = attention_bound(queries[g], keys[g], vals[g], n ** (1 / 3), dtype=np.float64)
            # G (a sum of 2 products and a bias, tanh, x 90) rounds a few times more on each side
            pose_bound = GAIN * bound + g_rounding(eps)
            np.testing.assert_allclose(batched.latent[g], one.latent, rtol=0, atol=bound)
            np.testing.assert_allclose(batched.pose[g], one.pose, rtol=0, atol=pose_bound)
            ref, _ = np_answer(queries[g], keys[g], vals[g], n ** (1 / 3))
            np.testing.assert_allclose(one.latent, ref, rtol=0, atol=bound)


def test_each_level_is_its_own_session_for_a_memory_that_centres_queries():
    """A game's levels are sessions: a memory that centres queries observes one level's T test
    queries, from the memory as taught, then answers them (the centre c = qbar + m^T mu_K of those
    T queries alone, against NumPy in float64); a level with no image of its poses (NaN features)
    leaves the other levels' answers as they are, where one centre over every level made all of
    them NaN."""
    rng = np.random.default_rng(5)
    levels, poses, n, taught, mom = 3, 10, 16, 6, 0.5
    feats = rng.normal(size=(levels, poses, n)) * 3
    feats[2, taught:] = np.nan  # the last level has no image of the test poses
    latents = rng.uniform(-1, 1, size=(poses, 2))
    teach, test = np.arange(taught), np.arange(taught, poses)
    cfg = M.MemoryConfig(capacity=taught, key_dim=n, value_dim=2, center_queries=True, query_momentum=mom,
                         dtype="float64")
    with jax.enable_x64(True):
        out = np.asarray(game.play(jnp.asarray(feats), jnp.asarray(latents), teach, test, _memory_method(cfg)))
    assert out.shape == (levels, len(test), 2)
    keys, d, t = feats[0, teach], n ** (1 / 3), len(test)
    for lv in range(2):
        q = feats[lv, test]
        centre = sum((1 - mom) * mom ** (t - 1 - i) * q[i] for i in range(t)) + mom**t * keys.mean(0)
        ref, _ = np_answer(q - centre, keys, latents[teach], d)
        # the centre is a sum of t + 1 terms: its rounding is inside the bound of a logit whose
        # query terms are |q| + |c|, the sum of |terms| of q - c before it was formed
        bound = attention_bound(np.abs(q) + np.abs(centre), keys, latents[teach], d, dtype=np.float64)
        np.testing.assert_allclose(out[lv], ref, rtol=0, atol=bound)
    assert np.all(np.isnan(out[2]))


def _memory_method(cfg):
    from eval.trials import memory_method

    return memory_method(cfg)
