"""The memory itself: the :class:`Memory` pytree and what reads or moves its statistics without
storing a pair (:func:`init`, :func:`is_empty`, :func:`key_mean`, :func:`query_centre`,
:func:`observe`), with the array checks and products that every operation on a memory shares.

A memory has fixed capacity C, so ``jit`` never retraces as it fills. Its array leaves are the keys
K (C, n), the values V (C, m), a validity mask, the count, the number of pairs written, the running
sum of the stored keys (key centring in O(1)), the key a ring ACQUIRE overwrites next, the log of
the scale d, and the running mean of recent queries (query centring). Its static part is the frozen
:class:`~oneshot.memory.config.MemoryConfig`, carried as pytree metadata.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from oneshot.errors import InputError
from oneshot.memory.config import PRECISIONS, MemoryConfig

_NORM_EPS = 1e-12  # added to |x|^2 before the L2 normalisation of cosine similarity

_DATA_FIELDS = ("keys", "values", "valid", "count", "written", "key_sum", "ring_next", "log_scale", "query_mean",
                "query_decay")


@functools.partial(jax.tree_util.register_dataclass, data_fields=list(_DATA_FIELDS), meta_fields=["config"])
@dataclasses.dataclass(frozen=True)
class Memory:
    """An attention memory: array leaves plus its static :class:`MemoryConfig`.

    Attributes:
      keys: K, (C, n) stored features; slots not valid hold anything.
      values: V, (C, m) stored latents.
      valid: (C,) bool, which slots hold a pair.
      count: () int32, the number of valid slots.
      written: () int32, the number of pairs stored since ``init`` (the ring cursor).
      key_sum: (n,) the sum of the valid keys (mu_K = key_sum / count), kept only when the config
        centres (``config.tracks_key_sum``); zeros otherwise.
      ring_next: (n,) the key in the slot that a ring ACQUIRE overwrites next (so that ACQUIRE
        never reads K, which would cost XLA a copy of it).
      log_scale: () log d (dot) or log t (cosine).
      query_mean: (n,) the exponential moving sum of observed queries, qbar.
      query_decay: () beta, the weight of mu_K in the query centre c = qbar + beta mu_K.
      config: the static configuration.
    """

    keys: Array
    values: Array
    valid: Array
    count: Array
    written: Array
    key_sum: Array
    ring_next: Array
    log_scale: Array
    query_mean: Array
    query_decay: Array
    config: MemoryConfig


def init(config: MemoryConfig | int, key_dim: int | None = None, value_dim: int | None = None, **options: Any) -> Memory:
    """An empty memory.

    Args:
      config: a :class:`MemoryConfig`, or the capacity C (then ``key_dim`` and ``value_dim`` are
        required and ``options`` are the other config fields).
      key_dim: n, the feature size.
      value_dim: m, the value (latent) size.
      **options: further :class:`MemoryConfig` fields.

    Returns:
      A memory with no valid slot and log_scale = log of the config's d (or t).
    """
    if not isinstance(config, MemoryConfig):
        if key_dim is None or value_dim is None:
            raise InputError("memory.init: give a MemoryConfig, or capacity, key_dim and value_dim")
        config = MemoryConfig(capacity=config, key_dim=key_dim, value_dim=value_dim, **options)
    elif key_dim is not None or value_dim is not None or options:
        raise InputError("memory.init: give either a MemoryConfig or capacity, key_dim, value_dim and options")
    dt = jnp.dtype(config.dtype)
    c, n, m = config.capacity, config.key_dim, config.value_dim
    return Memory(
        keys=jnp.zeros((c, n), dt),
        values=jnp.zeros((c, m), dt),
        valid=jnp.zeros((c,), bool),
        count=jnp.zeros((), jnp.int32),
        written=jnp.zeros((), jnp.int32),
        key_sum=jnp.zeros((n,), dt),
        ring_next=jnp.zeros((n,), dt),
        log_scale=jnp.asarray(math.log(config.initial_scale), dt),
        query_mean=jnp.zeros((n,), dt),
        query_decay=jnp.ones((), dt),
        config=config,
    )


def is_empty(memory: Memory) -> Array:
    """() bool: the memory holds no pair."""
    return memory.count == 0


def key_mean(memory: Memory) -> Array:
    """(n,) mu_K, the mean of the stored keys (zeros when empty).

    O(n) from the running sum when the config centres; otherwise one O(C n) pass over K.
    """
    den = jnp.maximum(memory.count, 1).astype(memory.keys.dtype)
    if memory.config.tracks_key_sum:
        return memory.key_sum / den
    return jnp.sum(jnp.where(memory.valid[:, None], memory.keys, 0.0), axis=0) / den


def query_centre(memory: Memory) -> Array:
    """(n,) the vector subtracted from queries: c = qbar + beta mu_K (query centring), else mu_K."""
    if memory.config.center_queries:
        return memory.query_mean + memory.query_decay * key_mean(memory)
    return key_mean(memory)


def observe(memory: Memory, queries: Array) -> Memory:
    """Advance the running query mean by queries seen at test time, in order (row-major).

    Args:
      memory: the memory.
      queries: (n,) or (..., n) features q; the leading axes are flattened in C order and taken as
        consecutive observations.

    Returns:
      The memory with ``query_mean`` and ``query_decay`` advanced; nothing else changes.
    """
    cfg = memory.config
    q = _check_last(cfg, queries, "key_dim", "query").reshape(-1, cfg.key_dim).astype(memory.query_mean.dtype)
    t = q.shape[0]
    mom = float(cfg.query_momentum)
    w = (1.0 - mom) * mom ** np.arange(t - 1, -1, -1, dtype=float)
    total = mom**t
    return dataclasses.replace(
        memory,
        query_mean=total * memory.query_mean + _dot(cfg, jnp.asarray(w, q.dtype), q),
        query_decay=total * memory.query_decay,
    )



# ---------------------------------------------------------------------------------------------
# shared by every operation on a memory


def _neg(dtype) -> Array:
    """The most negative finite number of ``dtype``: the logit of a slot that takes no weight."""
    return jnp.asarray(jnp.finfo(dtype).min, dtype)


def _check_last(cfg: MemoryConfig, x: Array, dim: str, what: str) -> Array:
    x = jnp.asarray(x)
    size = getattr(cfg, dim)
    if x.ndim < 1 or x.shape[-1] != size:
        raise InputError(f"memory: {what} must have {dim}={size} numbers in its last axis, got shape {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(cfg.dtype)
    return x


def _check_exact(cfg: MemoryConfig, x: Array, shape: tuple[int, ...], what: str) -> Array:
    x = jnp.asarray(x)
    if x.shape != shape:
        dim = "key_dim" if what == "key" else "value_dim"
        raise InputError(f"memory: {what} must have shape {shape} ({dim}={shape[0]}), got {x.shape}; use acquire_many for a batch")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(cfg.dtype)
    return x


def _normalise(x: Array) -> Array:
    return x * lax.rsqrt(jnp.sum(x * x, axis=-1, keepdims=True) + _NORM_EPS)


def _dot(cfg: MemoryConfig, a: Array, b: Array) -> Array:
    return jnp.matmul(a, b, precision=PRECISIONS[cfg.precision])

