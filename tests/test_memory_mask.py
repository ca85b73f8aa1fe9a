"""A memory of masked pairs (of_pairs / acquire_many with ``valid``) is the memory of the valid pairs
alone: same count, written, key sum and answers, with the mask traced (one program for every mask)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from oneshot import memory as M
from oneshot.errors import InputError
from tolerance import attention_bound

N, M_DIM = 12, 2

OPTIONS = [
    {},
    {"similarity": "cosine", "temperature": 0.3},
    {"center_keys": True},
    {"similarity": "cosine", "temperature": 0.3, "center_keys": True},
    {"center_queries": True, "query_momentum": 0.8},
    {"top_k": 3, "chunk": 4},
    {"full": "ring", "center_keys": True},
    {"full": "redundant", "center_keys": True},  # the scan of ACQUIRE
    {"novelty": 0.0},  # the scan of ACQUIRE, gated by novelty
]


def build_and_use(config, keys, values, valid, seen, q):
    """The memory of the (masked) pairs, with ``seen`` queries observed, and its answers to q."""
    mem = M.observe(M.of_pairs(config, keys, values, valid), seen)
    return mem, M.use(mem, q)


built = jax.jit(build_and_use, static_argnums=0)
of_pairs = jax.jit(M.of_pairs, static_argnums=0)
use = jax.jit(M.use)


def masks(rng, k):
    """All valid, one valid, and a random pattern with at least one valid pair."""
    one = np.zeros(k, bool)
    one[rng.integers(k)] = True
    some = rng.random(k) < 0.5
    some[rng.integers(k)] = True
    return [np.ones(k, bool), one, some]


def data(rng, k, dtype):
    keys = (1.5 + rng.normal(size=(k, N))).astype(dtype)
    values = rng.normal(size=(k, M_DIM)).astype(dtype)
    seen = (1.5 + rng.normal(size=(5, N))).astype(dtype)
    q = (1.5 + rng.normal(size=(6, N))).astype(dtype)
    return keys, values, seen, q


def check_same_memory(masked, sub, keys, mask):
    """Every statistic of the masked memory equals that of the memory of the valid pairs alone."""
    s = int(mask.sum())
    assert int(masked.count) == int(sub.count) and int(masked.written) == int(sub.written)
    c = int(sub.count)
    np.testing.assert_array_equal(np.asarray(masked.keys)[:c], np.asarray(sub.keys)[:c])
    np.testing.assert_array_equal(np.asarray(masked.values)[:c], np.asarray(sub.values)[:c])
    np.testing.assert_array_equal(np.asarray(masked.valid), np.arange(len(mask)) < c)
    assert np.all(np.asarray(masked.keys)[c:] == 0.0)  # the slots of refused pairs stay empty
    for name in ("log_scale", "query_mean", "query_decay"):  # none of them reads a key
        np.testing.assert_array_equal(np.asarray(getattr(masked, name)), np.asarray(getattr(sub, name)))
    # sums of the same s keys (k - s exact zeros added), each within eps * s * sum|k| of the exact sum
    eps = float(np.finfo(keys.dtype).eps)
    tol = 2 * eps * s * np.sum(np.abs(keys[mask].astype(np.float64)), axis=0)
    assert np.all(np.abs(np.asarray(masked.key_sum, np.float64) - np.asarray(sub.key_sum, np.float64)) <= tol)


def answer_bound(mem, keys, values, q, dtype):
    """The derived bound of two float answers of this memory's formula (tests/tolerance.py) over the
    stored ``keys`` and ``values`` (a refused pair's slot adds exact zeros, which round nothing)."""
    if len(keys) == 1:
        return 0.0  # one pair takes all the weight, exp(0) = 1: its value exactly
    cfg = mem.config
    kc = np.asarray(M.key_mean(mem)) if cfg.similarity == "cosine" and cfg.center_keys else None
    qc = np.asarray(M.query_centre(mem)) if cfg.center_keys or cfg.center_queries else None
    return attention_bound(q, keys, values, cfg.initial_scale, cfg.similarity, kc, qc, dtype=dtype)


def compare(rng, options, dtype, ks):
    """of_pairs of k masked pairs against of_pairs of the valid ones, for each k and three masks."""
    for k in ks:
        keys, values, seen, q = data(rng, int(k), dtype)
        cfg = M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM, dtype=np.dtype(dtype).name, **options)
        for mask in masks(rng, int(k)):
            masked, out = built(cfg, keys, values, mask, seen, q)
            sub, ref = built(cfg, keys[mask], values[mask], None, seen, q)
            check_same_memory(masked, sub, keys, mask)
            bound = answer_bound(masked, keys[mask], values[mask], q, dtype)
            err = np.max(np.abs(np.asarray(out, np.float64) - np.asarray(ref, np.float64)))
            assert err <= bound, (k, mask, err, bound)


@pytest.mark.parametrize("options", OPTIONS, ids=str)
def test_masked_pairs_equal_the_valid_pairs_alone_in_float64(options):
    with jax.enable_x64(True):
        rng = np.random.default_rng(len(str(options)))
        compare(rng, options, np.float64, ks=[rng.integers(2, 30)])


@pytest.mark.parametrize("options", OPTIONS[:5], ids=str)
def test_masked_pairs_equal_the_valid_pairs_alone_in_float32(options):
    rng = np.random.default_rng(1 + len(str(options)))
    compare(rng, options, np.float32, ks=[1, rng.integers(2, 30)])


@pytest.mark.parametrize("options", [{}, {"similarity": "cosine", "temperature": 0.3, "center_keys": True}],
                         ids=str)
def test_one_compiled_program_serves_every_mask(options):
    rng = np.random.default_rng(5)
    traces = []

    def program(keys, values, valid, seen, q):
        traces.append(valid.shape)  # runs once per trace, never per call
        return build_and_use(cfg, keys, values, valid, seen, q)[1]

    k = 17
    keys, values, seen, q = data(rng, k, np.float32)
    cfg = M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM, **options)
    f = jax.jit(program)
    for mask in masks(rng, k):
        out = f(keys, values, mask, seen, q)
        ref = built(cfg, keys[mask], values[mask], None, seen, q)[1]
        mem = of_pairs(cfg, keys, values, mask)
        assert np.max(np.abs(np.asarray(out) - np.asarray(ref))) <= answer_bound(mem, keys[mask], values[mask], q, np.float32)
    assert traces == [(k,)]
    assert f._cache_size() == 1


def test_no_valid_pair_is_an_empty_memory():
    cfg = M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM, prior=(0.5, -1.0), center_keys=True)
    keys, values, seen, q = data(np.random.default_rng(2), 6, np.float32)
    mem, out = built(cfg, keys, values, np.zeros(6, bool), seen, q)
    assert int(mem.count) == 0 and int(mem.written) == 0 and not np.any(np.asarray(mem.valid))
    np.testing.assert_array_equal(np.asarray(mem.key_sum), np.zeros(N, np.float32))
    np.testing.assert_array_equal(np.asarray(out), np.tile([0.5, -1.0], (6, 1)))


ACQUIRE_OPTIONS = [
    {"full": "reject", "center_keys": True},
    {"full": "ring", "center_keys": True},
    {"full": "redundant", "center_keys": True},
    {"novelty": 0.5},
]


@pytest.mark.parametrize("options", ACQUIRE_OPTIONS, ids=str)
def test_acquire_many_with_a_mask_is_acquire_many_of_the_valid_pairs(options):
    # onto a memory already holding pairs, past its capacity (the ring wraps, reject refuses)
    rng = np.random.default_rng(11)
    cap, k = 10, 14
    with jax.enable_x64(True):
        cfg = M.MemoryConfig(capacity=cap, key_dim=N, value_dim=M_DIM, dtype="float64", **options)
        start = M.acquire_many(M.init(cfg), *data(rng, 4, np.float64)[:2])
        keys, values, _, q = data(rng, k, np.float64)
        many = jax.jit(M.acquire_many)
        for mask in masks(rng, k):
            masked = many(start, keys, values, mask)
            sub = many(start, keys[mask], values[mask])
            for name in M._DATA_FIELDS:
                a, b = np.asarray(getattr(masked, name)), np.asarray(getattr(sub, name))
                if name == "key_sum":  # sums of the same keys with exact zeros interleaved
                    scale = np.abs(np.asarray(start.keys)).sum(0) + np.abs(keys).sum(0)
                    assert np.all(np.abs(a - b) <= 4 * np.finfo(np.float64).eps * (k + 4) * scale), name
                else:
                    np.testing.assert_array_equal(a, b, err_msg=name)
            np.testing.assert_allclose(use(masked, q), use(sub, q), rtol=1e-12, atol=1e-12)


def test_a_masked_memory_saves_and_loads(tmp_path):
    # load checks every invariant (count and valid, key sum, the ring's next key)
    rng = np.random.default_rng(4)
    keys, values, _, q = data(rng, 9, np.float32)
    mask = np.array([1, 0, 1, 1, 0, 0, 1, 0, 1], bool)
    for options in ({"full": "ring", "center_keys": True}, {"center_queries": True}):
        mem = of_pairs(M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM, **options), keys, values, mask)
        back = M.load(M.save(tmp_path / "m.npz", mem), expect=mem.config)
        for name in M._DATA_FIELDS:
            np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(mem, name)))


@pytest.mark.parametrize("valid", [np.ones(5, bool), np.ones((6, 1), bool), np.ones(6, np.int32)],
                         ids=["short", "2-d", "int"])
def test_a_bad_mask_is_one_line_naming_it(valid):
    keys, values, _, _ = data(np.random.default_rng(0), 6, np.float32)
    cfg = M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM)
    with pytest.raises(InputError, match=r"acquire_many: valid must be a \(6,\) bool array") as e:
        M.of_pairs(cfg, keys, values, valid)
    assert "\n" not in str(e.value)


def test_a_mask_of_none_is_the_unmasked_memory():
    keys, values, _, _ = data(np.random.default_rng(3), 7, np.float32)
    cfg = M.MemoryConfig(capacity=1, key_dim=N, value_dim=M_DIM, center_keys=True)
    a = M.of_pairs(cfg, keys, values)
    b = M.of_pairs(cfg, keys, values, np.ones(7, bool))
    for name in M._DATA_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)))
