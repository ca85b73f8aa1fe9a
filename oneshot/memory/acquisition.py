"""ACQUIRE: storing pairs in a memory, one (:func:`acquire`) or a batch (:func:`acquire_many`), and
a memory of exactly given pairs (:func:`of_pairs`), with the policies of a full memory ("reject",
"ring", "redundant") and novelty gating.

ACQUIRE is O(n + m) and updates the buffers in place when they are donated
(``jax.jit(acquire, donate_argnums=0)``). That needs care: XLA copies a donated buffer whenever a
value read from it leaves the update (for instance an overwritten key that must leave the running
sum), so ACQUIRE never reads K outside the row update: the running sum is kept only when the config
centres, and the ring policy carries the key it will overwrite next (``ring_next``). ACQUIRE refuses
a pair holding a NaN or an infinity (nothing changes, ``written`` does not grow), so one bad feature
never poisons the memory. A batch may also carry a traced validity mask: a pair marked invalid is
refused the same way, so one compiled program serves every pattern of pairs.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
from jax import Array, lax

from oneshot.errors import InputError
from oneshot.memory.config import MemoryConfig
from oneshot.memory.state import Memory, _check_exact, _check_last, _dot, _normalise, init, is_empty, key_mean
from oneshot.memory.attention import use


def acquire(memory: Memory, key: Array, value: Array) -> Memory:
    """ACQUIRE: store one (key, value) pair.

    O(n + m) and in place when the memory's buffers are donated (``jax.jit(acquire,
    donate_argnums=0)``): no value read from K leaves the update, so XLA needs no copy of it.
    ``novelty`` adds one USE of the key, O(C n); ``full="redundant"`` adds an O(C n) search when the
    memory is full, and with centring also a copy of K on every call (the replaced key must leave
    the running sum). Whether the pair was stored shows as ``written`` growing by one.

    A pair whose key or value holds a NaN or an infinity (in the memory's dtype) is refused like a
    pair that a full "reject" memory refuses: nothing changes (no slot, no key sum, same count and
    ``written``), so one bad feature never poisons the memory. The check is traced logic, so
    ACQUIRE stays jittable and vmappable.

    Args:
      memory: the memory.
      key: (n,) features k = F(image).
      value: (m,) the latent v.

    Returns:
      The new memory.
    """
    cfg = memory.config
    key = _check_exact(cfg, key, (cfg.key_dim,), "key").astype(memory.keys.dtype)
    value = _check_exact(cfg, value, (cfg.value_dim,), "value").astype(memory.values.dtype)
    return _store_one(memory, key, value, None)


def _store_one(memory: Memory, key: Array, value: Array, allowed: Array | None) -> Memory:
    """:func:`acquire` of a checked pair; ``allowed`` () bool (None: True) may refuse it."""
    cfg = memory.config
    cap = cfg.capacity
    full = memory.count >= cap
    store = _finite_pair(key, value)
    if allowed is not None:
        store = store & allowed
    if cfg.novelty is not None:
        answer = use(memory, key)
        far = jnp.sum((answer - value) ** 2) > float(cfg.novelty) ** 2
        store = store & (far | is_empty(memory))
    removed = None
    if cfg.full == "reject":
        store = store & ~full
        slot = jnp.minimum(memory.count, cap - 1)
        count = memory.count + store.astype(jnp.int32)
    elif cfg.full == "ring":
        slot = memory.written % cap
        count = jnp.minimum(memory.written + store.astype(jnp.int32), cap)
        removed = jnp.where(memory.written >= cap, memory.ring_next, 0.0)
    else:
        slot = lax.cond(full, lambda: _nearest_slot(memory, key), lambda: memory.count)
        count = memory.count + (store & ~full).astype(jnp.int32)
        if cfg.tracks_key_sum:
            removed = jnp.where(full, memory.keys[slot], 0.0)
    new = _write(memory, slot, key, value, store)
    new = dataclasses.replace(new, count=count)
    if cfg.tracks_key_sum:
        delta = key if removed is None else key - removed
        new = dataclasses.replace(new, key_sum=memory.key_sum + jnp.where(store, delta, 0.0))
    if cfg.full == "ring":
        new = dataclasses.replace(new, ring_next=new.keys[new.written % cap])
    return new


def _finite_pair(key: Array, value: Array) -> Array:
    """() bool (or (B,) for (B, n) keys and (B, m) values): every number of the pair is finite."""
    return jnp.all(jnp.isfinite(key), axis=-1) & jnp.all(jnp.isfinite(value), axis=-1)


def _write(memory: Memory, slot: Array, key: Array, value: Array, store: Array) -> Memory:
    """Write the pair into ``slot`` when ``store``; the old row is read only inside the update."""
    keys = memory.keys.at[slot].set(jnp.where(store, key, memory.keys[slot]))
    values = memory.values.at[slot].set(jnp.where(store, value, memory.values[slot]))
    valid = memory.valid.at[slot].set(memory.valid[slot] | store)
    return dataclasses.replace(memory, keys=keys, values=values, valid=valid,
                               written=memory.written + store.astype(jnp.int32))


def _nearest_slot(memory: Memory, key: Array) -> Array:
    """() int32, the valid slot whose key is nearest to ``key`` (the most redundant one)."""
    cfg = memory.config
    keys = memory.keys
    if cfg.similarity == "cosine":
        if cfg.center_keys:
            mu = key_mean(memory)
            keys, key = keys - mu, key - mu
        score = _dot(cfg, _normalise(keys), _normalise(key))
    else:
        score = 2.0 * _dot(cfg, keys, key) - jnp.sum(keys * keys, axis=-1)
    score = jnp.where(memory.valid, score, -jnp.inf)
    return jnp.argmax(score).astype(jnp.int32)


def of_pairs(config: MemoryConfig, keys: Array, values: Array, valid: Array | None = None) -> Memory:
    """A memory of exactly these B pairs: ``config`` with capacity B, the pairs ACQUIREd in order.

    With ``valid``, only the pairs marked True are stored (in order, as :func:`acquire_many` does);
    the memory keeps capacity B and the slots the others would have taken stay empty. Its count,
    ``written``, key sum, answers and every statistic are those of ``of_pairs`` on the valid pairs
    alone (its ``ring_next`` is its own ring's next slot, as its capacity is B). ``valid`` may be
    traced: one compiled program serves every pattern of B pairs.

    Args:
      config: the options (its capacity is replaced by B).
      keys: (B, n); values: (B, m).
      valid: (B,) bool, which pairs to store (None: all).
    """
    cfg = dataclasses.replace(config, capacity=keys.shape[0])
    return acquire_many(init(cfg), keys, values, valid)


def acquire_many(memory: Memory, keys: Array, values: Array, valid: Array | None = None) -> Memory:
    """ACQUIRE a batch of pairs, as if one at a time in order.

    Reject and ring policies without novelty gating are one vectorised scatter (in place when
    donated, except ring with centring, which reads the keys it replaces); the others scan
    :func:`acquire`. As in :func:`acquire`, a pair with a non-finite number is refused and the
    pairs after it move up (``written`` grows by the number of pairs stored); so is a pair that
    ``valid`` marks False, which makes the result that of the valid pairs alone.

    Args:
      memory: the memory.
      keys: (B, n) features.
      values: (B, m) latents.
      valid: (B,) bool, which pairs to offer (None: all); may be traced.

    Returns:
      The new memory.
    """
    cfg = memory.config
    keys = _check_last(cfg, keys, "key_dim", "keys")
    values = _check_last(cfg, values, "value_dim", "values")
    if keys.ndim != 2 or values.ndim != 2 or keys.shape[0] != values.shape[0]:
        raise InputError(f"acquire_many: keys must be (B, {cfg.key_dim}) and values (B, {cfg.value_dim}) with the same B, got {keys.shape} and {values.shape}")
    valid = _check_mask(valid, keys.shape[0])
    if keys.shape[0] == 0:
        return memory
    keys = keys.astype(memory.keys.dtype)
    values = values.astype(memory.values.dtype)
    if cfg.novelty is not None or cfg.full == "redundant":
        return _scan_pairs(memory, keys, values, valid)
    finite = _finite_pair(keys, values)
    if valid is not None:
        finite = finite & valid
    if cfg.full == "reject":
        return _scatter_reject(memory, keys, values, finite)
    return _scatter_ring(memory, keys, values, finite)


def _check_mask(valid: Array | None, b: int) -> Array | None:
    """The (B,) bool mask of :func:`acquire_many`, or an error naming what it must be."""
    if valid is None:
        return None
    valid = jnp.asarray(valid)
    if valid.shape != (b,) or valid.dtype != jnp.bool_:
        raise InputError(f"acquire_many: valid must be a ({b},) bool array, one flag per pair, "
                         f"got shape {valid.shape} and dtype {valid.dtype}")
    return valid


def _scan_pairs(memory: Memory, keys: Array, values: Array, valid: Array | None) -> Memory:
    """:func:`acquire_many` as a scan of :func:`acquire` (novelty gating, the redundant policy)."""
    if valid is None:
        def step(mem, kv):
            return _store_one(mem, kv[0], kv[1], None), None

        memory, _ = lax.scan(step, memory, (keys, values))
        return memory

    def masked_step(mem, kvm):
        return _store_one(mem, kvm[0], kvm[1], kvm[2]), None

    memory, _ = lax.scan(masked_step, memory, (keys, values, valid))
    return memory


def _scatter_reject(memory: Memory, keys: Array, values: Array, finite: Array) -> Memory:
    """:func:`acquire_many` for "reject": the pairs to store (``finite``) fill the next slots in order."""
    cfg = memory.config
    cap = cfg.capacity
    rank = jnp.cumsum(finite.astype(jnp.int32)) - 1  # each finite pair's place among the finite ones
    total = jnp.sum(finite.astype(jnp.int32))
    # a refused pair goes to slot ``cap``, out of range, which the scatter drops
    slots = jnp.where(finite, memory.count + rank, cap)
    ok = slots < cap
    new = dataclasses.replace(
        memory,
        keys=memory.keys.at[slots].set(keys, mode="drop"),
        values=memory.values.at[slots].set(values, mode="drop"),
        valid=memory.valid.at[slots].set(True, mode="drop"),
        count=jnp.minimum(memory.count + total, cap).astype(jnp.int32),
        written=memory.written + jnp.sum(ok).astype(jnp.int32),
    )
    if cfg.tracks_key_sum:
        new = dataclasses.replace(new, key_sum=memory.key_sum + jnp.sum(jnp.where(ok[:, None], keys, 0.0), axis=0))
    return new


def _scatter_ring(memory: Memory, keys: Array, values: Array, finite: Array) -> Memory:
    """:func:`acquire_many` for "ring": only the last ``cap`` pairs to store (``finite``) survive."""
    cfg = memory.config
    cap = cfg.capacity
    total = jnp.sum(finite.astype(jnp.int32))
    # A stable sort puts the finite pairs last, in order (the identity when all are finite), so
    # that the last ``cap`` rows hold them.
    skipped = max(keys.shape[0] - cap, 0)
    order = jnp.argsort(finite, stable=True)
    keys, values, finite = keys[order][skipped:], values[order][skipped:], finite[order][skipped:]
    kept = keys.shape[0]
    row = jnp.arange(kept, dtype=jnp.int32)
    pos = memory.written + total - kept + row  # the ring position of each kept row (finite rows only)
    # refused rows go to distinct slots beyond the capacity, which the scatter drops
    slots = jnp.where(finite, pos % cap, cap + row)
    new = dataclasses.replace(
        memory,
        keys=memory.keys.at[slots].set(keys, mode="drop", unique_indices=True),
        values=memory.values.at[slots].set(values, mode="drop", unique_indices=True),
        valid=memory.valid.at[slots].set(True, mode="drop", unique_indices=True),
        count=jnp.minimum(memory.written + total, cap).astype(jnp.int32),
        written=memory.written + total,
    )
    if cfg.tracks_key_sum:
        was = finite & (pos >= cap)
        removed = jnp.sum(jnp.where(was[:, None], memory.keys[jnp.minimum(slots, cap - 1)], 0.0), axis=0)
        new = dataclasses.replace(new, key_sum=memory.key_sum + jnp.sum(jnp.where(finite[:, None], keys, 0.0), axis=0) - removed)
    return dataclasses.replace(new, ring_next=new.keys[new.written % cap])
