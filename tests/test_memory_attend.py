"""attend and use evaluate one fold: attend's answer is use's, and its weights are that fold's softmax."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from oneshot import memory as M
from tolerance import attention_bound

use = jax.jit(M.use, static_argnames="implementation")
attend = jax.jit(M.attend)
observe = jax.jit(M.observe)

N, M_DIM, CAP, COUNT = 16, 3, 23, 17

OPTIONS = [
    {},
    {"similarity": "cosine", "temperature": 0.3},
    {"center_keys": True},
    {"similarity": "cosine", "temperature": 0.3, "center_keys": True},
    {"center_queries": True, "query_momentum": 0.8},
    {"chunk": 5},  # 4 blocks of 5 keys and a remainder of 3
    {"similarity": "cosine", "temperature": 0.3, "center_keys": True, "chunk": 5},
    {"top_k": 4},
    {"top_k": 4, "chunk": 5},
    {"top_k": 30},  # k beyond the capacity: every valid pair
]


def memory_of(rng, dtype, **options):
    """A memory with COUNT of CAP slots filled by keys with a common offset (so centring matters),
    with some queries observed when it centres queries; and a batch of queries."""
    keys = (2.0 + rng.normal(size=(COUNT, N))).astype(dtype)
    values = rng.normal(size=(COUNT, M_DIM)).astype(dtype)
    mem = M.acquire_many(M.init(CAP, N, M_DIM, dtype=np.dtype(dtype).name, **options), keys, values)
    if mem.config.center_queries:
        mem = observe(mem, (2.0 + rng.normal(size=(6, N))).astype(dtype))
    q = (2.0 + rng.normal(size=(4, 2, N))).astype(dtype)
    return mem, keys, values, q


def centres(mem):
    """The key centre and query centre that the memory's USE subtracts (None where none)."""
    cfg = mem.config
    kc = np.asarray(M.key_mean(mem)) if cfg.similarity == "cosine" and cfg.center_keys else None
    qc = np.asarray(M.query_centre(mem)) if cfg.center_keys or cfg.center_queries else None
    return kc, qc


@pytest.mark.parametrize("options", OPTIONS, ids=str)
def test_attend_value_is_use_bit_for_bit_in_float64(options):
    rng = np.random.default_rng(len(str(options)))
    with jax.enable_x64(True):
        mem, keys, values, q = memory_of(rng, np.float64, **options)
        out = np.asarray(use(mem, q))
        att = attend(mem, q)
        np.testing.assert_array_equal(np.asarray(att.value), out)
        w = np.asarray(att.weights)
        assert w.shape == q.shape[:-1] + (CAP,)
        assert np.all(w[..., COUNT:] == 0.0)  # empty slots take no weight
        k = COUNT if options.get("top_k") is None else min(options["top_k"], COUNT)
        assert np.all(np.count_nonzero(w, axis=-1) == k)
        # the weights are the fold's softmax: they sum to one and weigh the values into the answer
        np.testing.assert_allclose(w.sum(-1), 1.0, rtol=0, atol=4 * CAP * np.finfo(np.float64).eps)
        bound = attention_bound(q, keys, values, mem.config.initial_scale, mem.config.similarity,
                                *centres(mem), dtype=np.float64)
        assert np.max(np.abs(w @ np.asarray(mem.values) - out)) <= bound


@pytest.mark.parametrize("options", OPTIONS, ids=str)
def test_attend_value_is_use_within_rounding_in_float32(options):
    # on the CPU, use of float32 queries runs the fused kernel (no top-k), attend the XLA fold
    rng = np.random.default_rng(len(str(options)))
    mem, keys, values, q = memory_of(rng, np.float32, **options)
    att = np.asarray(attend(mem, q).value)
    bound = attention_bound(q, keys, values, mem.config.initial_scale, mem.config.similarity, *centres(mem))
    for implementation in (None, "xla"):
        out = np.asarray(use(mem, q, implementation=implementation))
        assert np.max(np.abs(att - out)) <= bound


@pytest.mark.parametrize("options", [{}, {"top_k": 4, "chunk": 5}], ids=str)
def test_attend_with_slot_bias_is_use_with_slot_bias(options):
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        mem, _, _, q = memory_of(rng, np.float64, **options)
        b = rng.normal(size=CAP)
        np.testing.assert_array_equal(np.asarray(attend(mem, q, slot_bias=b).value),
                                      np.asarray(use(mem, q, slot_bias=b)))


def test_attend_of_an_empty_memory_is_the_prior_with_no_weight():
    with jax.enable_x64(True):
        mem = M.init(CAP, N, M_DIM, dtype="float64", prior=(1.0, -2.0, 0.5), top_k=4, chunk=5)
        att = attend(mem, np.ones((3, N)))
        np.testing.assert_array_equal(np.asarray(att.value), np.tile([1.0, -2.0, 0.5], (3, 1)))
        np.testing.assert_array_equal(np.asarray(att.weights), np.zeros((3, CAP)))
        assert bool(att.empty)
