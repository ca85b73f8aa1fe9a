"""The attention memory against NumPy references, its gradients, batching, policies and files."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from oneshot import memory as M
from oneshot.errors import InputError
from tolerance import attention_bound

# jitted once per shape and config: much faster to compile than eager op-by-op dispatch
use = jax.jit(M.use)
attend = jax.jit(M.attend)
acquire = jax.jit(M.acquire)
acquire_many = jax.jit(M.acquire_many)
observe = jax.jit(M.observe)


# ----------------------------------------------------------------------------------------------
# references and data


def np_attention(q, keys, values, valid, d, *, sim="dot", center=None, kmean=None, top_k=None):
    """NumPy float64 reference: softmax(s(q, K) / d) V over the valid rows only."""
    q = np.asarray(q, np.float64)
    keys = np.asarray(keys, np.float64)[valid]
    values = np.asarray(values, np.float64)[valid]
    if center is not None:
        q = q - center
    if sim == "cosine":
        if kmean is not None:
            keys = keys - kmean
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        keys = keys / np.linalg.norm(keys, axis=-1, keepdims=True)
    logits = q @ keys.T / d
    if top_k is not None and top_k < logits.shape[-1]:
        kth = np.sort(logits, axis=-1)[..., -top_k][..., None]
        logits = np.where(logits >= kth, logits, -np.inf)
    logits = logits - logits.max(-1, keepdims=True)
    w = np.exp(logits)
    w /= w.sum(-1, keepdims=True)
    return w @ values, w


def stored(keys, values, capacity, poison=None, **options):
    """A memory holding ``keys``/``values`` in its first slots, built directly from its leaves.

    ACQUIRE is tested on its own below; building test memories this way spends no compilation.
    With ``poison`` the empty slots hold that garbage (they must be ignored exactly).
    """
    mem = M.init(capacity, keys.shape[1], values.shape[1], **options)
    dt = np.dtype(mem.config.dtype)
    count = len(keys)
    valid = np.arange(capacity) < count
    k = np.full((capacity, keys.shape[1]), 0.0 if poison is None else poison, dt)
    v = np.full((capacity, values.shape[1]), 0.0 if poison is None else -poison, dt)
    k[:count], v[:count] = keys, values
    return dataclasses.replace(
        mem,
        keys=jnp.asarray(k),
        values=jnp.asarray(v),
        valid=jnp.asarray(valid),
        count=jnp.asarray(count, jnp.int32),
        written=jnp.asarray(count, jnp.int32),
        key_sum=jnp.asarray(np.asarray(keys, dt).sum(0) if mem.config.tracks_key_sum else np.zeros(keys.shape[1], dt)),
        ring_next=jnp.asarray(k[count % capacity]),
    )


def filled(rng, capacity, n, m, count, poison=1e4, **options):
    """A memory with ``count`` random normal pairs and garbage in its empty slots."""
    dt = np.dtype(options.get("dtype", "float32"))
    keys = rng.normal(size=(count, n)).astype(dt)
    values = rng.normal(size=(count, m)).astype(dt)
    return stored(keys, values, capacity, poison=poison, **options), keys, values


@jax.jit
def use_and_attend(mem, q):
    return M.use(mem, q), M.attend(mem, q)


def dino_like(rng, poses=40, views=2, n=384, common=33.0, pose_norm=18.0, noise=8.0, gain=0.05):
    """Synthetic CLS-like features: a large common component (norm ~40, cosine ~0.73 between poses).

    Returns features (views, poses, n) = g (c + s(v) + e) with s a smooth function of the latent v
    (poses, 2), e per-image noise and g a per-image gain in [1 - gain, 1 + gain]; and W (n, 16),
    the basis of the pose subspace.
    """
    c = rng.normal(size=n)
    c *= common / np.linalg.norm(c)
    v = rng.uniform(-1, 1, size=(poses, 2))
    w = rng.normal(size=(n, 16))
    phase = rng.uniform(0, 2 * np.pi, 16)
    freq = rng.normal(size=(16, 2)) * 1.5
    s = np.cos(v @ freq.T + phase) @ w.T
    s -= s.mean(0)
    s *= pose_norm / np.linalg.norm(s, axis=1).mean()
    e = rng.normal(size=(views, poses, n)) * noise / np.sqrt(n)
    g = rng.uniform(1 - gain, 1 + gain, size=(views, poses, 1))
    return (g * (c + s + e)).astype(np.float32), v.astype(np.float32), w


# ----------------------------------------------------------------------------------------------
# USE against references


CASES = [
    # n, m, capacity, count, query batch, chunk
    (5, 2, 8, 8, (), None),
    (384, 2, 16, 9, (3,), None),
    (7, 3, 10, 1, (2, 4), None),
    (384, 2, 70, 50, (4,), 16),   # 4 chunks of 16 keys and a remainder of 6
]


@pytest.mark.parametrize("n,m,cap,count,batch,chunk", CASES)
def test_use_equals_numpy_softmax_and_ignores_empty_slots(n, m, cap, count, batch, chunk):
    rng = np.random.default_rng(n + cap)
    with jax.enable_x64(True):
        mem, keys, values = filled(rng, cap, n, m, count, dtype="float64", chunk=chunk)
        q = rng.normal(size=batch + (n,))
        ref, w_ref = np_attention(q, keys, values, np.ones(count, bool), n ** (1 / 3))
        out, att = use_and_attend(mem, q)
        assert out.shape == batch + (m,)
        np.testing.assert_allclose(out, ref, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(att.value, ref, rtol=1e-11, atol=1e-12)
        valid = np.asarray(mem.valid)
        np.testing.assert_allclose(np.asarray(att.weights)[..., valid], w_ref, rtol=1e-11, atol=1e-14)
        assert np.all(np.asarray(att.weights)[..., ~valid] == 0.0)
    if n == 384:
        mem32, keys, values = filled(rng, cap, n, m, count, chunk=chunk)
        q = rng.normal(size=batch + (n,)).astype(np.float32)
        ref, _ = np_attention(q, keys, values, np.ones(count, bool), n ** (1 / 3))
        np.testing.assert_allclose(use(mem32, q), ref, rtol=2e-4, atol=2e-5)


OPTIONS = [
    dict(scale="sqrt"),
    dict(center_keys=True),
    dict(similarity="cosine", temperature=0.2),
    dict(similarity="cosine", temperature=0.2, center_keys=True),
    dict(top_k=3),
    dict(top_k=3, chunk=5, similarity="cosine", center_keys=True, temperature=0.3),
    dict(center_keys=True, center_queries=True, query_momentum=0.5),
]


@pytest.mark.parametrize("options", OPTIONS, ids=lambda o: ",".join(f"{k}={v}" for k, v in o.items()))
def test_options_equal_their_numpy_formulas(options):
    rng = np.random.default_rng(3)
    n, m, cap, count = 12, 2, 24, 17
    with jax.enable_x64(True):
        mem, keys, values = filled(rng, cap, n, m, count, dtype="float64", **options)
        q = rng.normal(size=(6, n)) + 0.5
        if options.get("center_queries"):
            seen = rng.normal(size=(5, n)) + 2.0
            mem = observe(mem, seen)
            mom = options["query_momentum"]
            qbar = sum((1 - mom) * mom ** (4 - i) * seen[i] for i in range(5))
            centre = qbar + mom**5 * keys.mean(0)
        elif options.get("center_keys"):
            centre = keys.mean(0)
        else:
            centre = None
        sim = options.get("similarity", "dot")
        d = {"sqrt": n**0.5, "cbrt": n ** (1 / 3)}.get(options.get("scale", "cbrt"), options.get("scale"))
        if sim == "cosine":
            d = options["temperature"]
        kmean = keys.mean(0) if options.get("center_keys") else None
        ref, w_ref = np_attention(q, keys, values, np.ones(count, bool), d, sim=sim, center=centre,
                                  kmean=kmean, top_k=options.get("top_k"))
        out, att = use_and_attend(mem, q)
        np.testing.assert_allclose(out, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(att.value, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(np.asarray(att.weights)[:, :count], w_ref, rtol=1e-10, atol=1e-14)
        if options.get("top_k"):
            assert np.all(np.sum(np.asarray(att.weights) > 0, axis=-1) == options["top_k"])


def test_one_pair_answers_its_own_key_at_real_feature_magnitudes():
    rng = np.random.default_rng(0)
    feats, latents, _ = dino_like(rng)
    key, value = feats[0, 7], latents[7]
    assert 35 < np.linalg.norm(key) < 45
    mem = acquire(M.init(100, 384, 2), key, value)
    # the raw logit q.k / d is about 1600 / 7.27 = 220: exp overflows float32 without log-sum-exp
    assert float(key @ key / 384 ** (1 / 3)) > 150
    out = use(mem, np.stack([key, feats[1, 3], 3 * key]))
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, np.broadcast_to(value, (3, 2)))


def test_distinct_stored_keys_answer_their_own_values_at_real_magnitudes():
    rng = np.random.default_rng(1)
    n, poses = 384, 30
    common = rng.normal(size=n)
    common *= 33 / np.linalg.norm(common)
    pose = rng.normal(size=(poses, n))
    pose *= 21 / np.linalg.norm(pose, axis=1, keepdims=True)
    keys = (common + pose).astype(np.float32)
    cos = (keys @ keys.T) / np.outer(np.linalg.norm(keys, axis=1), np.linalg.norm(keys, axis=1))
    assert 0.6 < cos[~np.eye(poses, dtype=bool)].mean() < 0.8
    values = rng.uniform(-1, 1, size=(poses, 2)).astype(np.float32)
    mem = acquire_many(M.init(64, n, 2), keys, values)
    d = n ** (1 / 3)
    logits = keys.astype(np.float64) @ keys.T.astype(np.float64) / d
    w = np.exp(logits - logits.max(-1, keepdims=True))
    exact = (w / w.sum(-1, keepdims=True)) @ values  # in float64: each key's own value, to 1e-6
    np.testing.assert_allclose(exact, values, rtol=0, atol=1e-6)
    np.testing.assert_allclose(use(mem, keys), exact, rtol=0, atol=attention_bound(keys, keys, values, d))


# ----------------------------------------------------------------------------------------------
# empty memory and gradients


EMPTY_CONFIGS = [dict(chunk=4), dict(similarity="cosine", center_keys=True, center_queries=True, prior=(0.25, -0.5)),
                 dict(top_k=2)]


@pytest.mark.parametrize("options", EMPTY_CONFIGS, ids=str)
def test_empty_memory_answers_the_prior_with_a_flag_and_finite_gradients(options):
    mem = M.init(8, 6, 2, **options)
    q = jnp.arange(12.0).reshape(2, 6)
    prior = np.asarray(options.get("prior", (0.0, 0.0)), np.float32)

    def loss(q, keys, values, log_scale):
        m = dataclasses.replace(mem, keys=keys, values=values)
        return jnp.sum(M.use(m, q, log_scale) ** 2) + jnp.sum(M.attend(m, q, log_scale).value)

    @jax.jit
    def everything(mem, q):
        grads = jax.grad(loss, argnums=(0, 1, 2, 3))(q, mem.keys, mem.values, mem.log_scale)
        return M.use(mem, q), M.attend(mem, q), grads

    out, att, grads = everything(mem, q)
    assert bool(att.empty)
    np.testing.assert_array_equal(out, np.broadcast_to(prior, (2, 2)))
    np.testing.assert_array_equal(att.value, np.broadcast_to(prior, (2, 2)))
    np.testing.assert_array_equal(att.weights, 0.0)
    for g in grads:
        assert np.all(np.isfinite(g))
        np.testing.assert_array_equal(g, 0.0)


def test_one_pair_gradients_are_finite_and_exact():
    key = jnp.linspace(-2.0, 2.0, 6)
    mem = acquire(M.init(5, 6, 2), key, jnp.array([0.3, -0.7]))

    def loss(q, keys, values, log_scale):
        m = dataclasses.replace(mem, keys=keys, values=values)
        return jnp.sum(use(m, q, log_scale) * jnp.array([1.0, 2.0]))

    gq, gk, gv, gs = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3)))(key * 40.0, mem.keys, mem.values, mem.log_scale)
    for g in (gq, gk, gv, gs):
        assert np.all(np.isfinite(g))
    # One valid slot: its weight is exp(0) / exp(0) = 1 exactly and the empty slots' exp(-inf) = 0
    # exactly, so the answer is the value and softmax's backward w (g - sum w g) is 0 exactly, in any
    # IEEE arithmetic and summation order.
    for g in (gq, gk, gs):
        np.testing.assert_array_equal(g, 0.0)
    np.testing.assert_allclose(gv[0], [1.0, 2.0])
    np.testing.assert_array_equal(gv[1:], 0.0)


GRAD_CONFIGS = [dict(chunk=5), dict(similarity="cosine", center_keys=True, temperature=0.5, top_k=4)]


@pytest.mark.parametrize("options", GRAD_CONFIGS, ids=str)
def test_gradients_pass_check_grads(options):
    rng = np.random.default_rng(11)
    with jax.enable_x64(True):
        mem, _, _ = filled(rng, 10, 5, 2, 7, poison=3.0, dtype="float64", **options)
        q = rng.normal(size=(3, 5))

        def f(q, keys, values, log_scale):
            m = dataclasses.replace(mem, keys=keys, values=values)
            return use(m, q, log_scale)

        args = (q, mem.keys, mem.values, mem.log_scale + 0.3)
        check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


# ----------------------------------------------------------------------------------------------
# batches of memories, policies, novelty, errors


def test_vmap_over_64_memories_equals_64_separate_calls():
    rng = np.random.default_rng(5)
    n, m, cap, b = 16, 2, 12, 64
    add = acquire
    mems = []
    for i in range(b):
        mem = M.init(cap, n, m, center_keys=True)
        for _ in range(i % 5):
            mem = add(mem, rng.normal(size=n), rng.normal(size=m))
        mems.append(mem)
    stacked = jax.tree.map(lambda *x: np.stack(x), *mems)
    q = rng.normal(size=(b, 3, n)).astype(np.float32)
    batched = jax.jit(jax.vmap(M.attend))(stacked, q)
    single = attend
    for i in range(b):
        one = single(mems[i], q[i])
        v = np.asarray(mems[i].valid)
        if v.sum() > 1:  # vmap batches the products: another summation order, within rounding
            keys = np.asarray(mems[i].keys)[v]
            bound = attention_bound(q[i], keys, np.asarray(mems[i].values)[v], mems[i].config.initial_scale,
                                    key_centre=keys.mean(0))
            assert np.max(np.abs(batched.value[i] - one.value)) <= bound
            # a weight moves by at most 2 w e for a logit error e; the value bound has 2 e max|v|
            assert np.max(np.abs(batched.weights[i] - one.weights)) <= bound / np.abs(np.asarray(mems[i].values)[v]).max()
        else:  # no pair (the prior) or one (weight 1): exact
            np.testing.assert_array_equal(batched.value[i], one.value)
            np.testing.assert_array_equal(batched.weights[i], one.weights)
        assert bool(batched.empty[i]) == (i % 5 == 0)
    new_k, new_v = rng.normal(size=(b, n)), rng.normal(size=(b, m))
    grown = jax.jit(jax.vmap(M.acquire))(stacked, new_k, new_v)
    for i in (0, 3, 63):
        ref = add(mems[i], new_k[i], new_v[i])
        # copies, counts and one float32 addition of the same two numbers (key_sum + key): exact
        for name in ("keys", "values", "valid", "count", "key_sum"):
            np.testing.assert_array_equal(getattr(grown, name)[i], getattr(ref, name), err_msg=name)


F32 = float(np.finfo(np.float32).eps)


def key_sum_bound(offered, steps):
    """Bound of a float32 running key sum over ``steps`` ACQUIREs of the ``offered`` keys against
    its exact value: each step adds a key and may subtract an evicted one (2 roundings), each of
    at most eps32 times the sum of the |keys| ever offered."""
    return F32 * (2 * steps + 1) * np.abs(np.asarray(offered, np.float64)).sum(0)


def _fill_one_by_one(mem, keys, values):
    add = acquire
    for k, v in zip(keys, values):
        mem = add(mem, k, v)
    return mem


@pytest.mark.parametrize("policy,centre", [("reject", False), ("ring", False), ("ring", True), ("redundant", False),
                                           ("redundant", True)])
def test_filling_past_capacity_follows_the_policy(policy, centre):
    rng = np.random.default_rng(2)
    cap, n = 4, 8
    keys = rng.normal(size=(6, n)).astype(np.float32) * 5
    values = np.arange(12, dtype=np.float32).reshape(6, 2)
    if policy == "redundant":
        keys[4] = keys[1] + 0.01   # nearly a copy of pair 1: it replaces pair 1
        keys[5] = keys[3] - 0.01   # and this one replaces pair 3
    mem = _fill_one_by_one(M.init(cap, n, 2, full=policy, center_keys=centre), keys, values)
    expect = {"reject": [0, 1, 2, 3], "ring": [4, 5, 2, 3], "redundant": [0, 4, 2, 5]}[policy]
    np.testing.assert_array_equal(mem.values, values[expect])
    np.testing.assert_array_equal(mem.keys, keys[expect])
    assert int(mem.count) == cap
    assert int(mem.written) == (4 if policy == "reject" else 6)
    exact = keys[expect].astype(np.float64)
    bound = key_sum_bound(keys, len(keys))  # against the exact sum of the float32 keys
    # the mean divides the sum by the count: one rounding more
    assert np.all(np.abs(np.asarray(M.key_mean(mem), np.float64) - exact.mean(0))
                  <= bound / cap + F32 * np.abs(exact.mean(0)))
    if centre:
        assert np.all(np.abs(np.asarray(mem.key_sum, np.float64) - exact.sum(0)) <= bound)
    batch = acquire_many(M.init(cap, n, 2, full=policy, center_keys=centre), keys, values)
    for name in ("keys", "values", "valid", "count", "written"):
        np.testing.assert_array_equal(getattr(batch, name), getattr(mem, name))
    # one sum over the batch against the running sum: both round, in other orders
    assert np.all(np.abs(np.asarray(batch.key_sum, np.float64) - np.asarray(mem.key_sum, np.float64))
                  <= 2 * key_sum_bound(keys, len(keys)))


def test_ring_batches_longer_than_capacity_keep_the_last_pairs():
    rng = np.random.default_rng(4)
    keys, values = rng.normal(size=(11, 3)), rng.normal(size=(11, 2))
    start = acquire_many(M.init(4, 3, 2, full="ring", center_keys=True), keys[:1], values[:1])
    seq = _fill_one_by_one(start, keys[1:], values[1:])
    many = acquire_many(start, keys[1:], values[1:])
    np.testing.assert_array_equal(many.keys, seq.keys)  # the same float32 copies of the same pairs
    np.testing.assert_array_equal(many.values, seq.values)
    # the float64 keys rounded once to float32 (eps32 / 2 each), then summed as they came and went
    bound = key_sum_bound(keys, len(keys)) + F32 * np.abs(keys[7:]).sum(0)
    assert np.all(np.abs(np.asarray(many.key_sum, np.float64) - keys[7:].sum(0)) <= bound)
    assert int(many.written) == int(seq.written) == 11


def test_novelty_gating_stores_only_pairs_the_memory_gets_wrong():
    rng = np.random.default_rng(6)
    n = 32
    keys = rng.normal(size=(3, n)).astype(np.float32) * 3
    mem = M.init(10, n, 2, novelty=0.1)
    mem = acquire(mem, keys[0], jnp.array([0.5, 0.5]))
    assert int(mem.count) == 1
    same = acquire(mem, keys[0] + 0.01, jnp.array([0.55, 0.5]))   # answer 0.05 away: not novel
    assert int(same.count) == 1 and int(same.written) == 1
    new = acquire(mem, keys[1], jnp.array([-0.5, 0.5]))           # answer 1.0 away: novel
    assert int(new.count) == 2
    np.testing.assert_allclose(use(new, keys[1]), [-0.5, 0.5], atol=1e-5)
    batch = acquire_many(M.init(10, n, 2, novelty=0.1), np.stack([keys[0], keys[0] + 0.01, keys[1]]),
                           np.array([[0.5, 0.5], [0.55, 0.5], [-0.5, 0.5]]))
    assert int(batch.count) == 2
    np.testing.assert_allclose(batch.values[:2], [[0.5, 0.5], [-0.5, 0.5]])


def test_mismatched_dimensions_are_clear_errors():
    mem = M.init(4, 384, 2)
    with pytest.raises(InputError, match=r"key must have shape \(384,\).*got \(512,\)"):
        acquire(mem, np.zeros(512), np.zeros(2))
    with pytest.raises(InputError, match=r"value must have shape \(2,\).*got \(3,\)"):
        acquire(mem, np.zeros(384), np.zeros(3))
    with pytest.raises(InputError, match=r"query must have key_dim=384.*\(5, 383\)"):
        use(mem, np.zeros((5, 383)))
    with pytest.raises(InputError, match=r"keys must have key_dim=384"):
        acquire_many(mem, np.zeros((3, 10)), np.zeros((3, 2)))
    with pytest.raises(InputError, match=r"key must have shape"):
        acquire(mem, jnp.zeros(100), jnp.zeros(2))
    with pytest.raises(InputError, match="scale must be"):
        M.init(4, 8, 2, scale="cube")
    with pytest.raises(InputError, match="prior must have value_dim=2"):
        M.init(4, 8, 2, prior=(1.0,))
    with pytest.raises(InputError, match="full must be"):
        M.init(4, 8, 2, full="evict")


def test_scale_rules_set_the_initial_log_scale():
    for options, d in [(dict(), 384 ** (1 / 3)), (dict(scale="sqrt"), 384**0.5), (dict(scale=3.5), 3.5),
                       (dict(similarity="cosine", temperature=0.05), 0.05)]:
        # log d is made in float64 and stored in float32: exp of it (in float64) is off by at most
        # that one rounding, eps32 / 2 x |log d|, relative (twice that allowed)
        np.testing.assert_allclose(np.exp(np.float64(M.init(2, 384, 2, **options).log_scale)), d,
                                   rtol=F32 * abs(np.log(d)))


def test_acquire_is_in_place_with_donation_and_never_retraces():
    traces = []

    def counted(mem, k, v):
        traces.append(1)
        return acquire(mem, k, v)

    step = jax.jit(counted, donate_argnums=0)
    mem = M.init(16, 8, 2, full="ring")
    rng = np.random.default_rng(0)
    for _ in range(20):
        old = mem
        mem = step(mem, rng.normal(size=8).astype(np.float32), rng.normal(size=2).astype(np.float32))
        assert old.keys.is_deleted()
    assert len(traces) == 1
    assert int(mem.count) == 16 and int(mem.written) == 20


@pytest.mark.parametrize("options", [dict(), dict(full="ring", center_keys=True), dict(full="redundant"),
                                     dict(center_queries=True)], ids=str)
def test_acquire_compiles_without_copying_the_keys(options):
    cap, n = 1000, 24
    mem = M.init(cap, n, 2, **options)
    hlo = jax.jit(M.acquire, donate_argnums=0).lower(mem, jnp.ones(n), jnp.ones(2)).compile().as_text()
    copies = [line for line in hlo.splitlines() if " copy(" in line and (f"[{cap},{n}]" in line or f"[{cap}]" in line)]
    assert copies == []


def test_observe_is_the_sequential_moving_mean():
    rng = np.random.default_rng(8)
    mem = acquire_many(M.init(6, 4, 2, center_queries=True, query_momentum=0.8),
                         rng.normal(size=(3, 4)), rng.normal(size=(3, 2)))
    qs = rng.normal(size=(2, 3, 4))
    batched = observe(mem, qs)
    seq = mem
    for q in qs.reshape(-1, 4):
        seq = observe(seq, q)
    # a weighted sum of the 6 queries (float32 weights, one dot product) against 6 steps of
    # m <- 0.8 m + 0.2 q (3 roundings each, carried on with weight <= 1): eps32 (4 t + 2) sum w |q|
    t = 6
    w = 0.2 * 0.8 ** np.arange(t - 1, -1, -1)
    bound = F32 * (4 * t + 2) * (w @ np.abs(qs.reshape(-1, 4).astype(np.float32).astype(np.float64)))
    assert np.all(np.abs(np.asarray(batched.query_mean, np.float64) - np.asarray(seq.query_mean, np.float64)) <= bound)
    # 0.8^6 in float64, rounded to float32, times the decay 1.0: within one float32 rounding
    np.testing.assert_allclose(batched.query_decay, 0.8**6, rtol=F32)
    # before any query the centre is 0 + 1.0 mu_K: exactly mu_K, in any order of operations
    np.testing.assert_array_equal(M.query_centre(mem), M.key_mean(mem))


# ----------------------------------------------------------------------------------------------
# files


def test_save_load_roundtrip_and_clear_errors(tmp_path):
    rng = np.random.default_rng(9)
    mem = acquire_many(M.init(7, 5, 2, similarity="cosine", top_k=3, prior=(0.1, 0.2)),
                         rng.normal(size=(4, 5)), rng.normal(size=(4, 2)))
    path = M.save(tmp_path / "mem.npz", mem)
    back = M.load(path, expect=mem.config)
    assert back.config == mem.config
    for name in ("keys", "values", "valid", "count", "written", "key_sum", "log_scale"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mem, name))
    q = rng.normal(size=(3, 5))
    np.testing.assert_array_equal(use(back, q), use(mem, q))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mem.npz"]

    with pytest.raises(InputError, match=r"key_dim=5 \(expected 384\)"):
        M.load(path, expect=M.MemoryConfig(7, 384, 2, similarity="cosine", top_k=3, prior=(0.1, 0.2)))
    with pytest.raises(InputError, match="no such memory file"):
        M.load(tmp_path / "missing.npz")
    np.savez(tmp_path / "other.npz", keys=np.zeros((7, 5)))
    with pytest.raises(InputError, match="not a oneshot memory file"):
        M.load(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        M.load(tmp_path / "junk.npz")
    with np.load(path) as z:
        fields = dict(z)
    fields["keys"] = np.zeros((7, 6), np.float32)
    np.savez(tmp_path / "bad.npz", **fields)
    with pytest.raises(InputError, match=r"field 'keys' has shape \(7, 6\)"):
        M.load(tmp_path / "bad.npz")


# ----------------------------------------------------------------------------------------------
# why centring and cosine: measured on DINO-like synthetic features


def _quality(mem, queries, latents):
    att = attend(mem, queries)
    w = np.asarray(att.weights)[:, : len(latents)]
    err = float(np.linalg.norm(np.asarray(att.value) - latents, axis=-1).mean())
    entropy = float(-(w * np.log(np.where(w > 0, w, 1.0))).sum(-1).mean())
    hit = float((w.argmax(-1) == np.arange(len(latents))).mean())
    return err, entropy, hit


def test_centring_and_cosine_beat_the_raw_rule_on_a_large_common_component():
    rng = np.random.default_rng(0)
    feats, latents, _ = dino_like(rng, poses=40)
    nf = np.linalg.norm(feats[0], axis=1)
    cos = (feats[0] @ feats[0].T) / np.outer(nf, nf)
    assert 35 < nf.mean() < 45 and 0.65 < cos[~np.eye(40, dtype=bool)].mean() < 0.8

    def quality(**options):
        return _quality(stored(feats[0], latents, 48, **options), feats[1], latents)       # another image of each taught pose

    paper = quality()
    centred = quality(center_keys=True)
    cosine = quality(similarity="cosine", temperature=0.1)
    cos_centred = quality(similarity="cosine", temperature=0.1, center_keys=True)
    mean_answer = float(np.linalg.norm(latents - latents.mean(0), axis=-1).mean())
    # the raw dot product is biased by the common component: it picks the right pose < 50% of times
    assert paper[2] < 0.5 and paper[0] > 0.14
    assert centred[0] < 0.85 * paper[0]
    # cosine without centring squeezes all similarities into [0.7, 1]: attention is nearly uniform
    assert cosine[1] > 0.8 * np.log(40) and cosine[0] > 0.35 * mean_answer
    # centring restores the range: sharper (1.5 nats less entropy) and half the raw rule's error
    assert cos_centred[1] < cosine[1] - 1.5
    assert cos_centred[0] < 0.6 * paper[0] and cos_centred[2] > 0.75


def test_query_centring_adapts_to_a_shifted_room():
    rng = np.random.default_rng(0)
    feats, latents, basis = dino_like(rng, poses=40)
    shift = basis @ rng.normal(size=16)
    shift *= 20.0 / np.linalg.norm(shift)
    room_b = (feats[1] + shift).astype(np.float32)   # same poses seen in another room / shirt
    opts = dict(similarity="cosine", temperature=0.1, center_keys=True)
    keyed = stored(feats[0], latents, 48, **opts)
    adaptive = stored(feats[0], latents, 48, center_queries=True, query_momentum=0.9, **opts)
    err_home = _quality(keyed, feats[1], latents)[0]
    err_keyed = _quality(keyed, room_b, latents)[0]
    # before any observation the query centre is the key mean: the same answers, in another
    # program's summation order; the error (a mean of 2-d norms) moves by at most sqrt(2) times the
    # answers' derived float32 bound (~0.03 here; a memory that does not centre errs by 0.3)
    mu = feats[0].mean(0)
    bound = np.sqrt(2) * attention_bound(feats[1], feats[0], latents, 0.1, "cosine", key_centre=mu, query_centre=mu)
    assert abs(_quality(adaptive, feats[1], latents)[0] - err_home) <= bound
    err_adapted = _quality(observe(adaptive, room_b), room_b, latents)[0]
    assert err_keyed > 1.5 * err_home
    assert err_adapted < 0.7 * err_keyed and err_adapted < 1.25 * err_home


@pytest.mark.parametrize("options", [dict(), dict(chunk=4), dict(top_k=3, chunk=5)], ids=str)
def test_slot_bias_weights_pairs_as_numpy_and_minus_inf_removes_them(options):
    """softmax(s / d + b) V: the bias multiplies pair i's weight by exp(b_i), in use and attend,
    through chunked and top-k folds; b_i = -inf is the memory without pair i."""
    rng = np.random.default_rng(21)
    cap, n, m, count = 12, 6, 2, 9
    with jax.enable_x64(True):
        mem, keys, values = filled(rng, cap, n, m, count, dtype="float64", **options)
        q = rng.normal(size=(4, n))
        b = np.concatenate([rng.normal(size=count), rng.normal(size=cap - count) * 100])  # empty slots stay empty
        d = n ** (1 / 3)
        logits = q @ keys.T / d + b[:count]
        if "top_k" in options:
            kth = np.sort(logits, -1)[:, -options["top_k"]][:, None]
            logits = np.where(logits >= kth, logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        ref = (w / w.sum(-1, keepdims=True)) @ values
        np.testing.assert_allclose(M.use(mem, q, slot_bias=jnp.asarray(b)), ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(M.attend(mem, q, slot_bias=jnp.asarray(b)).value, ref, rtol=1e-10, atol=1e-12)
        removed = np.zeros(cap)
        removed[2] = -np.inf
        keep = np.arange(count) != 2
        ref2, _ = np_attention(q, keys[keep], values[keep], np.ones(count - 1, bool), d,
                               top_k=options.get("top_k"))
        np.testing.assert_allclose(M.use(mem, q, slot_bias=jnp.asarray(removed)), ref2, rtol=1e-10, atol=1e-12)
        with pytest.raises(InputError, match=r"slot_bias must have shape \(capacity,\) = \(12,\)"):
            M.use(mem, q, slot_bias=jnp.zeros(5))  # inside x64: the float64 memory stays float64
