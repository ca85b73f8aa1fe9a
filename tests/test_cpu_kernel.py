"""The fused CPU kernel of USE (oneshot/csrc/attend_cpu.cc): same answers as NumPy and the XLA path,
taken exactly where it should be, XLA under vmap and for derivatives, and a clean fallback."""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import cpu_kernel
from oneshot import memory as M
from oneshot.errors import InputError

from test_memory import np_attention
from tolerance import attention_bound

use = jax.jit(M.use)
TARGET = f'custom_call_target="{cpu_kernel.TARGET}"'


def xla_use(memory, q):
    """The XLA path of the same USE (what the kernel replaces)."""
    return M.use(memory, q, implementation="xla")


xla_use_jit = jax.jit(xla_use)


def scattered(rng, capacity, n, m, count, poison=1e4, **options):
    """A memory with ``count`` random pairs in random slots (not a prefix) and garbage elsewhere."""
    mem = M.init(capacity, n, m, **options)
    slots = rng.choice(capacity, size=count, replace=False)
    valid = np.zeros(capacity, bool)
    valid[slots] = True
    keys = np.full((capacity, n), poison, np.float32)
    values = np.full((capacity, m), -poison, np.float32)
    keys[slots] = 3.0 + rng.normal(size=(count, n))  # a common component, as DINO features have
    values[slots] = rng.normal(size=(count, m))
    return dataclasses.replace(
        mem, keys=jnp.asarray(keys), values=jnp.asarray(values), valid=jnp.asarray(valid),
        count=jnp.asarray(count, jnp.int32), written=jnp.asarray(count, jnp.int32),
        key_sum=jnp.asarray(keys[valid].sum(0) if mem.config.tracks_key_sum else np.zeros(n, np.float32)),
    ), keys, values, valid


def hlo(fn, *args) -> str:
    return jax.jit(fn).lower(*args).compile().as_text()


MODES = [
    pytest.param({}, id="dot"),
    pytest.param({"similarity": "cosine", "temperature": 0.05}, id="cosine"),
    pytest.param({"similarity": "cosine", "temperature": 0.05, "center_keys": True}, id="cosine-centred"),
    pytest.param({"center_keys": True, "scale": "sqrt"}, id="dot-centred"),
]


def test_the_kernel_builds_here():
    st = cpu_kernel.status()
    assert st["available"], f"the CPU kernel did not build: {st['why']}"
    assert os.path.exists(st["path"])


@pytest.mark.parametrize("options", MODES)
@pytest.mark.parametrize("capacity,n,count,batch", [
    (1000, 384, 1000, 1),   # the benchmark's case: several chunks over the pool threads
    (1000, 384, 37, 3),     # a memory filling up: only blocks with a pair are read
    (4099, 64, 4099, 8),    # capacity not a multiple of the register block, the largest kernel batch
    (7, 13, 5, 2),          # n not a multiple of the vector width
])
def test_kernel_equals_numpy_and_the_xla_path(options, capacity, n, count, batch):
    rng = np.random.default_rng(capacity + n + count)
    mem, keys, values, valid = scattered(rng, capacity, n, 2, count, **options)
    q = jnp.asarray(3.0 + rng.normal(size=(batch, n)), jnp.float32)
    assert TARGET in hlo(M.use, mem, q)
    got = np.asarray(use(mem, q))
    cfg = mem.config
    d = cfg.initial_scale
    centre = keys[valid].mean(0) if cfg.center_keys else None
    degenerate = cfg.similarity == "cosine" and cfg.center_keys and count == 1  # one centred key is 0: 0/0
    bound = attention_bound(q, keys[valid], values[valid], d, cfg.similarity,
                            key_centre=None if degenerate else centre, sides=1)
    if not degenerate:
        ref, _ = np_attention(np.asarray(q), keys, values, valid, d, sim=cfg.similarity, center=centre,
                              kmean=centre if cfg.similarity == "cosine" else None)
        assert np.max(np.abs(got - ref)) <= bound, (np.max(np.abs(got - ref)), bound)  # float64 reference
    xla = np.asarray(xla_use_jit(mem, q))
    assert np.max(np.abs(got - xla)) <= 2 * bound, (np.max(np.abs(got - xla)), 2 * bound)  # both round


@pytest.mark.parametrize("options", MODES[:3])
def test_empty_memory_answers_the_prior(options):
    mem = M.init(64, 16, 2, prior=(0.25, -1.5), **options)
    q = jnp.ones((2, 16), jnp.float32)
    assert TARGET in hlo(M.use, mem, q)
    np.testing.assert_array_equal(np.asarray(use(mem, q)), [[0.25, -1.5], [0.25, -1.5]])


def test_a_nan_feature_gives_nan_on_both_paths():
    rng = np.random.default_rng(4)
    mem, *_ = scattered(rng, 1000, 384, 2, 1000)
    q = jnp.asarray(rng.normal(size=(2, 384)), jnp.float32).at[1, 7].set(jnp.nan)
    for impl in (None, "xla"):
        got = np.asarray(jax.jit(lambda m, q: M.use(m, q, implementation=impl))(mem, q))
        assert np.isfinite(got[0]).all() and np.isnan(got[1]).all(), impl
    att = jax.jit(M.attend)(mem, q)
    assert np.isfinite(np.asarray(att.value[0])).all() and np.isnan(np.asarray(att.value[1])).all()


def test_kernel_is_taken_only_where_it_applies():
    rng = np.random.default_rng(0)
    mem, *_ = scattered(rng, 200, 32, 2, 50)
    q1 = jnp.ones((32,), jnp.float32)
    assert TARGET in hlo(M.use, mem, q1)
    assert TARGET not in hlo(M.use, mem, jnp.ones((cpu_kernel.MAX_BATCH + 1, 32), jnp.float32))
    top = dataclasses.replace(mem, config=dataclasses.replace(mem.config, top_k=5))
    assert TARGET not in hlo(M.use, top, q1)
    assert TARGET not in hlo(lambda m, q: M.use(m, q, slot_bias=jnp.zeros(200)), mem, q1)
    # a batch of memories or of query sets goes to XLA's batched products
    stacked = jax.tree.map(lambda *x: jnp.stack(x), mem, mem)
    assert TARGET not in hlo(jax.vmap(M.use), stacked, jnp.ones((2, 32), jnp.float32))
    assert TARGET not in hlo(jax.vmap(M.use, in_axes=(None, 0)), mem, jnp.ones((4, 1, 32), jnp.float32))
    # derivatives come from the XLA path too
    assert TARGET not in hlo(jax.grad(lambda q: M.use(mem, q).sum()), q1)
    # asked for by name: the kernel, or an error that says why not
    assert TARGET in hlo(lambda m, q: M.use(m, q, implementation="cpu_kernel"), mem, q1)
    assert TARGET not in hlo(lambda m, q: M.use(m, q, implementation="xla"), mem, q1)
    with pytest.raises(InputError, match="CPU kernel does not apply: top_k is set"):
        M.use(top, q1, implementation="cpu_kernel")
    with pytest.raises(InputError, match="implementation must be one of"):
        M.use(mem, q1, implementation="cuda")


@pytest.mark.parametrize("options", MODES[:3])
def test_vmap_over_memories_equals_kernel_calls(options):
    rng = np.random.default_rng(1)
    mems = [scattered(rng, 300, 48, 2, c, **options)[0] for c in (0, 1, 120, 300)]
    q = jnp.asarray(3.0 + rng.normal(size=(4, 48)), jnp.float32)
    one = np.stack([np.asarray(use(m, q[i])) for i, m in enumerate(mems)])
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *mems)
    batched = np.asarray(jax.jit(jax.vmap(M.use))(stacked, q))
    for i, m in enumerate(mems):
        v = np.asarray(m.valid)
        if not v.any():
            np.testing.assert_array_equal(batched[i], one[i])  # the prior, exactly
            continue
        keys = np.asarray(m.keys)[v]
        centre = keys.mean(0) if m.config.center_keys and v.sum() > 1 else None
        bound = attention_bound(q[i], keys, np.asarray(m.values)[v], m.config.initial_scale,
                                m.config.similarity, key_centre=centre)
        assert np.max(np.abs(batched[i] - one[i])) <= bound, (i, np.max(np.abs(batched[i] - one[i])), bound)


@pytest.mark.parametrize("options", [MODES[0], MODES[2]])
def test_gradients_through_the_kernel_path_equal_the_xla_path(options):
    rng = np.random.default_rng(2)
    mem, *_ = scattered(rng, 100, 24, 2, 60, **options)
    q = jnp.asarray(3.0 + rng.normal(size=(24,)), jnp.float32)

    def loss(fn):
        def f(keys, values, q, log_scale):
            m = dataclasses.replace(mem, keys=keys, values=values, log_scale=log_scale)
            return jnp.sum(jnp.sin(fn(m, q)))
        return jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))

    args = (mem.keys, mem.values, q, mem.log_scale)
    for g_kernel, g_xla in zip(loss(M.use)(*args), loss(xla_use)(*args)):
        np.testing.assert_allclose(np.asarray(g_kernel), np.asarray(g_xla), atol=1e-5, rtol=1e-4)
    # forward-mode too (jvp): the tangent of the answer along a random query direction
    dq = jnp.asarray(rng.normal(size=q.shape), jnp.float32)
    _, t_kernel = jax.jit(lambda q, dq: jax.jvp(lambda x: M.use(mem, x), (q,), (dq,)))(q, dq)
    _, t_xla = jax.jit(lambda q, dq: jax.jvp(lambda x: xla_use(mem, x), (q,), (dq,)))(q, dq)
    np.testing.assert_allclose(np.asarray(t_kernel), np.asarray(t_xla), atol=1e-5, rtol=1e-4)


def test_concurrent_callers_get_their_own_answers():
    # Four Python threads share XLA's pool with the kernel's helpers: no deadlock, and every answer
    # is bit for bit the one of a call alone (chunks are fixed and merged in order, whoever runs them).
    rng = np.random.default_rng(3)
    mem, keys, values, valid = scattered(rng, 2000, 128, 2, 2000)
    qs = jnp.asarray(3.0 + rng.normal(size=(64, 128)), jnp.float32)
    alone = [np.asarray(use(mem, q)) for q in qs]
    bound = attention_bound(qs, keys[valid], values[valid], mem.config.initial_scale)
    assert np.max(np.abs(np.stack(alone) - np.asarray(jax.jit(jax.vmap(lambda q: xla_use(mem, q)))(qs)))) <= bound

    def run(i):
        return i, np.asarray(use(mem, qs[i]))

    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        for i, got in pool.map(run, [i % 64 for i in range(800)]):
            np.testing.assert_array_equal(got, alone[i])


FALLBACK = textwrap.dedent("""
    import json, logging, sys
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    import jax, jax.numpy as jnp, numpy as np
    from oneshot import cpu_kernel, memory as M
    mem = M.of_pairs(M.MemoryConfig(capacity=8, key_dim=4, value_dim=2),
                     jnp.eye(4, dtype=jnp.float32), jnp.arange(8, dtype=jnp.float32).reshape(4, 2))
    hlo = jax.jit(M.use).lower(mem, jnp.ones(4)).compile().as_text()
    print(json.dumps({"status": cpu_kernel.status(), "kernel": cpu_kernel.TARGET in hlo,
                      "answer": np.asarray(jax.jit(M.use)(mem, 100 * jnp.eye(4)[1])).tolist()}))
""")


def test_turned_off_use_stays_on_xla(monkeypatch):
    monkeypatch.setenv("ONESHOT_CPU_KERNEL", "0")
    monkeypatch.setattr(cpu_kernel, "_state", {})
    st = cpu_kernel.status()
    assert not st["available"] and "turned off" in st["why"]
    mem = M.of_pairs(M.MemoryConfig(capacity=8, key_dim=4, value_dim=2), jnp.eye(4, dtype=jnp.float32),
                     jnp.arange(8, dtype=jnp.float32).reshape(4, 2))
    assert TARGET not in hlo(lambda m, q: M.use(m, q), mem, jnp.ones(4))
    with pytest.raises(InputError, match="turned off by ONESHOT_CPU_KERNEL=0"):
        M.use(mem, jnp.ones(4), implementation="cpu_kernel")


def test_a_failed_build_leaves_use_on_xla(tmp_path):
    # a fresh process, an empty cache and a compiler that always fails
    false = subprocess.run(["which", "false"], capture_output=True, text=True).stdout.strip()
    env = {**os.environ, "ONESHOT_CACHE": str(tmp_path), "CXX": false}
    r = subprocess.run([sys.executable, "-c", FALLBACK], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert not out["status"]["available"] and "build or load failed" in out["status"]["why"]
    assert not out["kernel"]
    np.testing.assert_allclose(out["answer"], [2.0, 3.0], atol=1e-3)  # the pair of key e_1
    assert "CPU attention kernel unavailable" in r.stderr
