"""One NaN or inf feature must never break a memory: ACQUIRE refuses non-finite pairs and says so."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import memory as M
from oneshot.agents.control import ACQUIRE, ControlAgent
from oneshot.agents.perception import Features
from oneshot.agents.whistle import Whistle
from oneshot.blackboard import Blackboard
from oneshot.game import make_steps
from helpers import linear_g as _linear_g, wait_until as _wait

acquire = jax.jit(M.acquire)
acquire_many = jax.jit(M.acquire_many)
use = jax.jit(M.use)

N, C = 6, 4
OPTIONS = [dict(), dict(full="ring", center_keys=True), dict(full="redundant", center_keys=True),
           dict(novelty=0.1), dict(center_queries=True, similarity="cosine")]
BAD = [np.nan, np.inf, -np.inf]


def _filled(rng, count, **options):
    mem = M.init(C, N, 2, **options)
    for _ in range(count):
        mem = acquire(mem, rng.normal(size=N).astype(np.float32) * 3, rng.normal(size=2).astype(np.float32))
    return mem


def _assert_same(a: M.Memory, b: M.Memory):
    for name in M._DATA_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, name)), np.asarray(getattr(b, name)), err_msg=name)


@pytest.mark.parametrize("options", OPTIONS, ids=str)
@pytest.mark.parametrize("bad", BAD, ids=str)
def test_acquire_refuses_a_non_finite_key_or_value_and_changes_nothing(options, bad):
    rng = np.random.default_rng(0)
    for count in (0, 3, C):  # empty, partly filled, full (ring and redundant then overwrite)
        mem = _filled(rng, count, **options)
        key = rng.normal(size=N).astype(np.float32)
        key[2] = bad
        _assert_same(acquire(mem, key, np.zeros(2, np.float32)), mem)
        _assert_same(acquire(mem, np.ones(N, np.float32), np.array([0.0, bad], np.float32)), mem)
    # a float64 feature beyond float32's range is infinite in a float32 memory: refused too
    with np.errstate(over="ignore"):
        _assert_same(acquire(mem, np.full(N, 1e39), np.zeros(2)), mem)


@pytest.mark.parametrize("options", OPTIONS, ids=str)
def test_after_a_nan_feature_the_memory_answers_and_centres_as_without_it(options):
    """The story of the defect: a NaN key made every later USE NaN, for good (the running key mean too)."""
    rng = np.random.default_rng(1)
    keys = rng.normal(size=(6, N)).astype(np.float32) * 3
    values = rng.normal(size=(6, 2)).astype(np.float32)
    poisoned = keys[0].copy()
    poisoned[0] = np.nan
    with_nan, clean = M.init(C, N, 2, **options), M.init(C, N, 2, **options)
    with_nan = acquire(with_nan, poisoned, values[0])
    for k, v in zip(keys[1:], values[1:]):  # more pairs than slots: ring / redundant overwrite
        with_nan, clean = acquire(with_nan, k, v), acquire(clean, k, v)
    _assert_same(with_nan, clean)
    q = rng.normal(size=(3, N)).astype(np.float32)
    assert np.all(np.isfinite(np.asarray(use(with_nan, q))))
    assert np.all(np.isfinite(np.asarray(M.key_mean(with_nan))))


def _sequential(mem, keys, values):
    for k, v in zip(keys, values):
        mem = acquire(mem, k, v)
    return mem


@pytest.mark.parametrize("options,batch", [  # batches within, just past and far past the capacity
    (dict(), 3), (dict(center_keys=True), 7), (dict(full="ring"), 3), (dict(full="ring", center_keys=True), 11),
    (dict(full="redundant"), 7), (dict(novelty=0.1), 7)], ids=str)
def test_acquire_many_skips_non_finite_pairs_as_one_at_a_time(options, batch):
    rng = np.random.default_rng(batch)
    start = _filled(rng, 1, **options)
    keys = rng.normal(size=(batch, N)).astype(np.float32) * 3
    values = rng.normal(size=(batch, 2)).astype(np.float32)
    keys[1, 3] = np.nan
    values[-1, 0] = np.inf
    if batch > 7:
        keys[5:8, 0] = -np.inf  # a run of bad rows inside what the last `capacity` rows would be
    seq = _sequential(start, keys, values)
    many = acquire_many(start, keys, values)
    for name in ("keys", "values", "valid", "count", "written", "ring_next"):
        np.testing.assert_array_equal(np.asarray(getattr(many, name)), np.asarray(getattr(seq, name)), err_msg=name)
    # key_sum: the batched sum rounds in another order; float32 eps x batch x |sum| bounds it
    tol = np.finfo(np.float32).eps * (batch + C) * float(np.abs(np.asarray(seq.keys)).sum(0).max())
    np.testing.assert_allclose(np.asarray(many.key_sum), np.asarray(seq.key_sum), rtol=0, atol=tol)
    assert np.all(np.isfinite(np.asarray(many.keys))) and np.all(np.isfinite(np.asarray(many.values)))
    ok = np.isfinite(keys).all(1) & np.isfinite(values).all(1)
    if options.get("full", "reject") == "redundant" or options.get("novelty") is not None:
        return  # these scan ACQUIRE itself
    # under vmap (as the vectorised trials build memories) each memory skips its own bad pairs
    clean_k, clean_v = np.where(ok[:, None], keys, 1.0), np.where(ok[:, None], values, 0.0)
    stacked = jax.tree.map(lambda *x: jnp.stack(x), start, start)
    both = jax.jit(jax.vmap(M.acquire_many))(stacked, np.stack([keys, clean_k]), np.stack([values, clean_v]))
    one = acquire_many(start, clean_k, clean_v)
    for name in ("keys", "values", "valid", "count", "written"):
        np.testing.assert_array_equal(np.asarray(getattr(both, name)[0]), np.asarray(getattr(many, name)), err_msg=name)
        np.testing.assert_array_equal(np.asarray(getattr(both, name)[1]), np.asarray(getattr(one, name)), err_msg=name)


def test_of_pairs_with_a_nan_pair_holds_the_others():
    keys = np.eye(3, N, dtype=np.float32) * 5
    keys[1, 0] = np.nan
    of_pairs = jax.jit(M.of_pairs, static_argnums=0)
    mem = of_pairs(M.MemoryConfig(capacity=1, key_dim=N, value_dim=2), keys, np.arange(6, dtype=np.float32).reshape(3, 2))
    assert int(mem.count) == 2 and int(mem.written) == 2
    np.testing.assert_array_equal(np.asarray(mem.values[:2]), [[0, 1], [4, 5]])
    assert np.all(np.isfinite(np.asarray(use(mem, keys[2]))))


# ----------------------------------------------------------------------------------------------
# the live control agent says a refused pair


def test_control_agent_refuses_nan_features_says_so_and_keeps_the_latent():
    latents = np.arange(8, dtype=np.float32).reshape(4, 2) / 10
    control = ControlAgent(make_steps(_linear_g), M.init(8, 4, 2), latents)
    board = Blackboard()
    board.add(control)
    with board:
        _wait(lambda: board.read("act") is not None)
        assert board.read("mode") == ACQUIRE
        bad = np.array([1.0, np.nan, 0.0, 2.0], np.float32)
        board.write("features", Features(bad, 3, 0.0, 0.0, 0.0, 0))
        board.write("whistle", Whistle.SHORT)
        _wait(lambda: control.refused == 1)
        _wait(lambda: "not finite" in board.read("status").message)
        message = board.read("status").message
        assert "frame 3" in message and control.pairs == 0
        np.testing.assert_array_equal(board.read("act").latent, latents[0])  # the same latent, to copy again
        good = np.array([1.0, -1.0, 0.5, 2.0], np.float32)
        board.write("features", Features(good, 4, 0.0, 0.0, 0.0, 0))
        board.write("whistle", Whistle.SHORT)
        _wait(lambda: control.pairs == 1)
        stored = board.read("stored")
    assert not board.errors
    np.testing.assert_array_equal(stored.latent, latents[0])
    mem = control.memory
    assert int(mem.count) == int(mem.written) == 1
    np.testing.assert_array_equal(np.asarray(mem.keys[0]), good)


def test_control_agent_counts_pairs_a_full_ring_memory_stores():
    control = ControlAgent(make_steps(_linear_g), M.init(2, 4, 2, full="ring"), np.zeros((5, 2), np.float32))
    board = Blackboard()
    board.add(control)
    with board:
        _wait(lambda: board.read("act") is not None)
        board.write("features", Features(np.ones(4, np.float32), 1, 0.0, 0.0, 0.0, 0))
        for _ in range(3):
            board.write("whistle", Whistle.SHORT)
        _wait(lambda: control.pairs + control.refused == 3)
    assert not board.errors
    assert (control.pairs, control.refused, int(control.memory.written)) == (3, 0, 3)
