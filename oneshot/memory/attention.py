"""USE: the memory's answer A(q, K, V) = softmax(s(q, K) / d) V (:func:`use`), and the same answer
with its attention weights (:func:`attend`).

Both evaluate one fold (:mod:`oneshot.memory.fold`); :func:`attend` adds the weights, formed from
the logits that fold saw and its maximum and softmax sum, so its answer is :func:`use`'s XLA answer. On the
CPU, :func:`use` of a few float32 queries runs the fused kernel instead (:mod:`oneshot.memory.kernel`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
from jax import Array

from oneshot.errors import InputError
from oneshot.memory.fold import (_as_softmax, _check_bias, _finish, _nonempty,
                                 _prepare_queries, _scan_keys, _top_weights, _TopK)
from oneshot.memory.kernel import _kernel_answer, _kernel_refusal
from oneshot.memory.local import corrected
from oneshot.memory.state import Memory, _check_last, _neg, is_empty


class Attention(NamedTuple):
    """What :func:`attend` returns."""

    value: Array  # (..., m) A(q, K, V), or the prior when the memory is empty
    weights: Array  # (..., C) softmax weights over the slots (zero on empty slots)
    empty: Array  # () bool, the memory holds no pair


IMPLEMENTATIONS = (None, "xla", "cpu_kernel")


def use(memory: Memory, query: Array, log_scale: Array | None = None, slot_bias: Array | None = None,
        implementation: str | None = None) -> Array:
    """The memory's answer A(q, K, V) = softmax(s(q, K) / d) V over the stored pairs (with
    ``local_linear``, that answer with its first-order bias removed: :mod:`oneshot.memory.local`).

    Args:
      memory: the memory (its config picks similarity, centring, top-k).
      query: (..., n) features q, any leading batch.
      log_scale: () log d (or log t for cosine); defaults to ``memory.log_scale``. Pass it to
        differentiate with respect to the temperature.
      slot_bias: (C,) log-weights b added to the logits, softmax(s / d + b): pair i counts
        exp(b_i) times. Zeros give the plain answer, and the gradient with respect to b at zero
        is each pair's influence (how the answer moves as the pair is weighted up or removed).
      implementation: None (automatic): the fused CPU kernel (:mod:`oneshot.cpu_kernel`) where it
        applies (CPU, float32, at most ``cpu_kernel.MAX_BATCH`` queries, no top-k, no slot bias;
        XLA under ``vmap`` and for derivatives), XLA otherwise; "xla": always XLA; "cpu_kernel":
        the kernel, or an error saying why it does not apply.

    Returns:
      (..., m) the answer; the config's prior where the memory is empty (NaN only for a NaN
      feature).
    """
    cfg = memory.config
    if implementation not in IMPLEMENTATIONS:
        raise InputError(f"use: implementation must be one of {IMPLEMENTATIONS}, got {implementation!r}")
    q, batch = _flat_queries(memory, query)
    bias = _check_bias(cfg, slot_bias, q.dtype)
    why_not = "" if implementation == "xla" else (
        "a slot bias is given" if bias is not None else
        "local_linear is set" if cfg.local_linear is not None else _kernel_refusal(memory, q))
    if implementation == "cpu_kernel" and why_not:
        raise InputError(f"use: the CPU kernel does not apply: {why_not}")
    if implementation != "xla" and not why_not:
        value = _kernel_answer(memory, q, log_scale)
    elif cfg.local_linear is not None:
        value = attend(memory, query, log_scale, slot_bias).value.reshape(-1, cfg.value_dim)
    else:
        value = _finish(cfg, _fold(memory, q, log_scale, bias), memory.values.dtype)
    return value.reshape(batch + (cfg.value_dim,))


def attend(memory: Memory, query: Array, log_scale: Array | None = None, slot_bias: Array | None = None) -> Attention:
    """The answer with its attention weights and the 'empty' flag.

    The answer is that of :func:`use` on the XLA path (the same fold: equal bit for bit where the
    compiler evaluates the fold alike); the weights are exp(logit - max) / sum with the fold's max
    and sum, over the valid slots (over the chosen k with ``top_k``). This materialises the (..., C)
    weights; for large batches over large memories use :func:`use`.

    Args:
      memory: the memory.
      query: (..., n) features q.
      log_scale: () log d (or log t); defaults to ``memory.log_scale``.
      slot_bias: (C,) log-weights added to the logits (see :func:`use`).

    Returns:
      :class:`Attention` with value (..., m), weights (..., C) (all zero when empty) and empty ().
    """
    cfg = memory.config
    q, batch = _flat_queries(memory, query)
    bias = _check_bias(cfg, slot_bias, q.dtype)
    state, logits = _fold(memory, q, log_scale, bias, keep_logits=True)
    value = _finish(cfg, state, memory.values.dtype)
    weights = _weights(memory, state, logits)
    if cfg.local_linear is not None:
        value = corrected(memory, q, weights, value)
    return Attention(
        value=value.reshape(batch + (cfg.value_dim,)),
        weights=weights.reshape(batch + (cfg.capacity,)),
        empty=is_empty(memory),
    )


def _weights(memory: Memory, state, logits: Array | None) -> Array:
    """(B, C) softmax weights from the folded state and the (B, C) logits it folded (unused with top-k):
    exp(logit - max) / sum, zero on slots that take no part (not valid, or not among the top k)."""
    total = _as_softmax(state)
    den = jnp.where(_nonempty(total.s), total.s, 1.0)[:, None]
    if isinstance(state, _TopK):
        p, _ = _top_weights(state)
        rows = jnp.arange(p.shape[0])[:, None]
        # slots not valid carry weight 0 (and may repeat), so adding is safe
        return jnp.zeros((p.shape[0], memory.config.capacity), p.dtype).at[rows, state.slots].add(p / den)
    safe = jnp.where(memory.valid, logits, _neg(logits.dtype))
    return jnp.where(memory.valid, jnp.exp(safe - total.mx[:, None]), 0.0) / den


def _flat_queries(memory: Memory, query: Array) -> tuple[Array, tuple[int, ...]]:
    """(B, n) queries in the memory's dtype, and the leading batch shape they came with."""
    cfg = memory.config
    q = _check_last(cfg, query, "key_dim", "query")
    return q.reshape(-1, cfg.key_dim).astype(memory.keys.dtype), q.shape[:-1]


def _fold(memory: Memory, q: Array, log_scale: Array | None, bias: Array | None, keep_logits: bool = False):
    """The folded state of (B, n) queries (with the logits folded, if asked): the one XLA evaluation
    that :func:`use` finishes into answers and :func:`attend` also turns into weights."""
    return _scan_keys(memory, _prepare_queries(memory, q, log_scale), bias, keep_logits)
