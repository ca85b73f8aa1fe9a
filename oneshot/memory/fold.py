"""The XLA evaluation of A(q, K, V) = softmax(s(q, K) / d) V: queries prepared (centred,
normalised, divided by d), logits against blocks of keys, and the fold of those blocks into an
online softmax (or the running top-k), finished into answers.

One fold serves :func:`~oneshot.memory.use` (answers only), :func:`~oneshot.memory.attend` (answers
and weights), the CPU kernel's XLA twin and the sharded USE of :mod:`oneshot.sharding`. Once the
batch × capacity logits would exceed ``max_logits`` the keys are folded in chunks, merging the
softmax by log-sum-exp, so a batch of 4,096 queries over 1,000,000 pairs never materialises the
4·10^9 logits.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array, lax

from oneshot.errors import InputError
from oneshot.memory.config import MemoryConfig
from oneshot.memory.state import Memory, _dot, _neg, _normalise, key_mean, query_centre


def _prepare_queries(memory: Memory, q: Array, log_scale: Array | None) -> Array:
    """(B, n) queries centred, normalised (cosine) and divided by d, ready for q' K^T."""
    return _prepare(memory.config, q.astype(memory.keys.dtype), _query_centre_used(memory),
                    _log_scale(memory, log_scale, memory.keys.dtype))


def _query_centre_used(memory: Memory) -> Array | None:
    cfg = memory.config
    return query_centre(memory) if cfg.center_queries or cfg.center_keys else None


def _log_scale(memory: Memory, log_scale: Array | None, dtype) -> Array:
    return memory.log_scale if log_scale is None else jnp.asarray(log_scale, dtype)


def _prepare(cfg: MemoryConfig, q: Array, centre: Array | None, log_scale: Array) -> Array:
    """:func:`_prepare_queries` on arrays: (q - centre), normalised for cosine, times exp(-log d)."""
    if centre is not None:
        q = q - centre
    if cfg.similarity == "cosine":
        q = _normalise(q)
    return q * jnp.exp(-log_scale)


def _key_centre(memory: Memory) -> Array | None:
    """What the key side of the similarity subtracts: mu_K for centred cosine, else None (for the
    dot product the key side of centring is a constant per query, which softmax ignores)."""
    cfg = memory.config
    return key_mean(memory) if cfg.similarity == "cosine" and cfg.center_keys else None


def _logits(cfg: MemoryConfig, qp: Array, keys: Array, centre: Array | None, bias: Array | None = None) -> Array:
    """(B, c) logits of prepared queries (B, n) against a block of keys (c, n), with the key
    centre of :func:`_key_centre`, plus the block's slot bias (c,) when given."""
    if cfg.similarity == "cosine":
        if centre is not None:
            keys = keys - centre
        keys = _normalise(keys)
    # K q'^T rather than q' K^T: XLA:CPU lowers the latter to a slow loop for a single query
    logits = _dot(cfg, keys, qp.T).T
    return logits if bias is None else logits + bias


class _Softmax(NamedTuple):
    """Running state of an online softmax over blocks of keys (or the current top-k)."""

    mx: Array  # (B,) running maximum logit
    s: Array  # (B,) sum of exp(logit - mx)
    acc: Array  # (B, m) sum of exp(logit - mx) v


class _TopK(NamedTuple):
    """Running state of the top-k fold: the k best slots seen so far."""

    logits: Array  # (B, k) best logits so far (finfo.min where none)
    values: Array  # (B, k, m) their values
    valid: Array  # (B, k)
    slots: Array  # (B, k) int32, their slot indices (anything where not valid)


def _chunk_size(cfg: MemoryConfig, batch: int) -> int:
    if cfg.chunk is not None:
        return min(cfg.chunk, cfg.capacity)
    return max(1, min(cfg.capacity, cfg.max_logits // max(batch, 1)))


def _check_bias(cfg: MemoryConfig, bias: Array | None, dtype) -> Array | None:
    if bias is None:
        return None
    bias = jnp.asarray(bias)
    if bias.shape != (cfg.capacity,):
        raise InputError(f"slot_bias must have shape (capacity,) = ({cfg.capacity},), got {tuple(bias.shape)}")
    return bias.astype(dtype)


def _scan_keys(memory: Memory, qp: Array, bias: Array | None = None, keep_logits: bool = False):
    """Fold blocks of the memory's keys into an online-softmax (or top-k) state; one block when small.

    ``bias`` (C,) is added to the logits of each slot (None: no bias). With ``keep_logits`` it
    returns (state, the (B, C) logits it folded), from which :func:`attend` forms its weights."""
    return _scan(memory.config, memory.keys, memory.values, memory.valid, _key_centre(memory), qp, bias,
                 keep_logits)


def _initial_state(cfg: MemoryConfig, b: int, dt):
    """The fold's state before any key: nothing seen, for b queries."""
    if cfg.top_k is None:
        return _Softmax(jnp.full((b,), _neg(dt)), jnp.zeros((b,), dt), jnp.zeros((b, cfg.value_dim), dt))
    k = min(cfg.top_k, cfg.capacity)
    return _TopK(jnp.full((b, k), _neg(dt)), jnp.zeros((b, k, cfg.value_dim), dt), jnp.zeros((b, k), bool),
                 jnp.zeros((b, k), jnp.int32))


def _scan(cfg: MemoryConfig, all_keys: Array, all_values: Array, all_valid: Array, centre: Array | None,
          qp: Array, bias: Array | None = None, keep_logits: bool = False):
    """:func:`_scan_keys` on the arrays it reads (keys (C, n), values (C, m), valid (C,), centre)."""
    b = qp.shape[0]
    chunk = _chunk_size(cfg, b)
    n_full, rem = divmod(cfg.capacity, chunk)
    state = _initial_state(cfg, b, qp.dtype)
    fold = _fold_softmax if cfg.top_k is None else _fold_topk
    logits = []

    def block(start, size):
        keys = lax.dynamic_slice_in_dim(all_keys, start, size)
        values = lax.dynamic_slice_in_dim(all_values, start, size)
        valid = lax.dynamic_slice_in_dim(all_valid, start, size)
        b = None if bias is None else lax.dynamic_slice_in_dim(bias, start, size)
        return keys, values, valid, b, start

    if n_full == 1 and rem == 0:
        state, lg = fold(cfg, centre, state, qp, all_keys, all_values, all_valid, bias, 0)
        logits.append(lg)
    else:
        if n_full > 0:
            def body(st, i):
                st, lg = fold(cfg, centre, st, qp, *block(i * chunk, chunk))
                return st, (lg if keep_logits else None)

            state, ys = lax.scan(body, state, jnp.arange(n_full, dtype=jnp.int32))
            if keep_logits:
                logits.append(jnp.moveaxis(ys, 0, 1).reshape(b, n_full * chunk))
        if rem:
            start = n_full * chunk
            state, lg = fold(cfg, centre, state, qp, all_keys[start:], all_values[start:], all_valid[start:],
                             None if bias is None else bias[start:], start)
            logits.append(lg)
    return (state, jnp.concatenate(logits, axis=1)) if keep_logits else state


def _fold_softmax(cfg: MemoryConfig, centre: Array | None, st: _Softmax, qp: Array, keys: Array, values: Array,
                  valid: Array, bias: Array | None, start) -> tuple[_Softmax, Array]:
    """Merge one block of keys (its first slot ``start``, unused here) into the online softmax;
    also the block's (B, c) logits."""
    logits = _logits(cfg, qp, keys, centre, bias)
    neg = _neg(logits.dtype)
    safe = jnp.where(valid, logits, neg)
    mx = jnp.maximum(st.mx, jnp.max(safe, axis=-1))
    p = jnp.where(valid, jnp.exp(safe - mx[:, None]), 0.0)
    alpha = jnp.exp(st.mx - mx)
    s = st.s * alpha + jnp.sum(p, axis=-1)
    acc = st.acc * alpha[:, None] + _dot(cfg, p, values)
    return _Softmax(mx, s, acc), logits


def _fold_topk(cfg: MemoryConfig, centre: Array | None, st: _TopK, qp: Array, keys: Array, values: Array,
               valid: Array, bias: Array | None, start) -> tuple[_TopK, Array]:
    """Merge one block of keys, whose first slot is ``start``, into the running top-k; also the
    block's (B, c) logits."""
    logits = _logits(cfg, qp, keys, centre, bias)
    neg = _neg(logits.dtype)
    safe = jnp.where(valid, logits, neg)
    kc = min(st.logits.shape[1], keys.shape[0])
    top, idx = lax.top_k(safe, kc)
    cand_logits = jnp.concatenate([st.logits, top], axis=1)
    cand_values = jnp.concatenate([st.values, values[idx]], axis=1)
    cand_valid = jnp.concatenate([st.valid, valid[idx]], axis=1)
    cand_slots = jnp.concatenate([st.slots, idx.astype(jnp.int32) + start], axis=1)
    ranked = jnp.where(cand_valid, cand_logits, neg)
    best, pick = lax.top_k(ranked, st.logits.shape[1])
    return _TopK(
        best,
        jnp.take_along_axis(cand_values, pick[:, :, None], axis=1),
        jnp.take_along_axis(cand_valid, pick, axis=1),
        jnp.take_along_axis(cand_slots, pick, axis=1),
    ), logits


def _top_weights(state: _TopK) -> tuple[Array, Array]:
    """(B, k) exp(logit - max) of the top-k state (zero where not valid) and (B,) their maximum."""
    safe = jnp.where(state.valid, state.logits, _neg(state.logits.dtype))
    mx = jnp.max(safe, axis=-1, keepdims=True)
    return jnp.where(state.valid, jnp.exp(safe - mx), 0.0), mx[:, 0]


def _as_softmax(state) -> _Softmax:
    """The folded state as an online-softmax state (a top-k state is reduced over its k slots)."""
    if isinstance(state, _TopK):
        p, mx = _top_weights(state)
        return _Softmax(mx, jnp.sum(p, axis=-1), jnp.sum(p[:, :, None] * state.values, axis=1))
    return state


def _nonempty(s: Array) -> Array:
    """Where a softmax sum means some pair took weight; a NaN feature answers NaN, not the prior."""
    return (s > 0) | jnp.isnan(s)


def _finish(cfg: MemoryConfig, state, dtype) -> Array:
    """(B, m) answers from a folded state; the prior where nothing was valid."""
    state = _as_softmax(state)
    nonempty = _nonempty(state.s)
    value = state.acc / jnp.where(nonempty, state.s, 1.0)[:, None]
    return jnp.where(nonempty[:, None], value, jnp.asarray(cfg.prior_value, dtype))
