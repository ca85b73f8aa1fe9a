"""The attention memory of the paper (§2.3): A(q, K, V) = softmax(q K^T / d) V over the stored pairs.

A memory is a pytree of fixed capacity C, so ``jit`` never retraces as it fills. Its array leaves are
the keys K (C, n) (image features), the values V (C, m) (latents), a validity mask, the count, the
running sum of the stored keys (key centring in O(1)), the log of the scale d, and the running mean
of recent queries (query centring). Its static part is a frozen, hashable :class:`MemoryConfig`
carried as pytree metadata: changing it retraces, filling the memory never does.

ACQUIRE is O(n + m) and updates the buffers in place when they are donated
(``jax.jit(acquire, donate_argnums=0)``). That needs care: XLA copies a donated buffer whenever a
value read from it leaves the update (for instance an overwritten key that must leave the running
sum), so ACQUIRE never reads K outside the row update: the running sum is kept only when the config
centres, and the ring policy carries the key it will overwrite next (``ring_next``). ACQUIRE refuses
a pair holding a NaN or an infinity (nothing changes, ``written`` does not grow), so one bad feature
never poisons the memory; :func:`load` checks every invariant of a file before trusting it.

Every function here is pure and works on one memory; queries may carry any leading batch. Batch
independent memories with ``jax.vmap`` (build them under ``jax.vmap`` or stack single memories
with ``jax.tree.map(lambda *x: jnp.stack(x), *memories)``).

The reference configuration is the paper's: dot-product similarity, d = n^(1/3), no centring, no
top-k. The options:

* ``scale``: d = n^(1/3) ("cbrt"), n^(1/2) ("sqrt") or any positive number. The memory keeps
  log d as an array leaf (``log_scale``), and ``use`` accepts a ``log_scale`` argument, so the
  temperature can be learned by differentiating with respect to it.
* ``similarity="cosine"``: logits cos(q, k) / t with t = ``temperature``, on L2-normalised
  (optionally centred) queries and keys.
* ``center_keys``: subtract the mean of the stored keys, mu_K, from keys and query. For the dot
  product the key side only adds a constant to every logit of one query, which softmax ignores, so
  it is applied to the query alone; for cosine it changes the norms and is applied to both.
* ``center_queries``: subtract c = (running mean of recent queries) from the query instead of mu_K.
  c starts at mu_K and moves towards the queries seen by :func:`observe` with momentum
  ``query_momentum`` (c = qbar + beta * mu_K, where qbar is the exponential moving sum of the
  queries and beta = momentum^t the weight still on the prior). It adapts to a new room or shirt
  at test time.
* ``top_k``: attend only to the k stored keys of highest logit.
* ``full``: what ACQUIRE does with a full memory: "reject" the new pair, "ring" overwrite the oldest
  slot, or "redundant": overwrite the stored pair whose key is nearest to the new key (Euclidean
  distance for the dot product, angle for cosine), which costs one O(C n) search when full (and,
  with centring, a copy of K on every ACQUIRE, as the replaced key must leave the running sum).
* ``novelty``: epsilon of novelty-gated acquisition: a pair is stored only when the memory's
  current answer for its key is farther than epsilon (Euclidean, value units) from its value; an
  empty memory always stores. This costs one USE, O(C n).
* ``prior``: the answer of an empty memory (default the origin of the value space).

USE over many keys and a batch of queries is evaluated in chunks of keys with an online
(log-sum-exp merging) softmax once the batch × capacity logits would exceed ``max_logits``, so a
batch of 4,096 queries over 1,000,000 pairs never materialises the 4·10^9 logits. On the CPU, USE of
up to ``cpu_kernel.MAX_BATCH`` float32 queries runs one fused kernel (:mod:`oneshot.cpu_kernel`) that
reads only the key rows holding a pair; under ``vmap`` and for derivatives it is the XLA path.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from oneshot import cpu_kernel
from oneshot.errors import InputError
from oneshot.io import read_npz, write_npz

SCALES = ("cbrt", "sqrt")
SIMILARITIES = ("dot", "cosine")
FULL_POLICIES = ("reject", "ring", "redundant")
PRECISIONS = {"default": lax.Precision.DEFAULT, "high": lax.Precision.HIGH, "highest": lax.Precision.HIGHEST}
DTYPES = ("float32", "float64")
FILE_FORMAT = "oneshot.memory/1"
_NORM_EPS = 1e-12


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """Static configuration of an attention memory (hashable; part of the jit cache key).

    Attributes:
      capacity: C, the number of slots.
      key_dim: n, the feature size (384 for DINO ViT-S).
      value_dim: m, the latent size (2).
      scale: d for the dot product: "cbrt" (n^(1/3), the paper), "sqrt" (n^(1/2)) or a number > 0.
      similarity: "dot" (the paper) or "cosine".
      temperature: t > 0, the divisor of the cosine similarity.
      center_keys: subtract the mean of the stored keys before the similarity.
      center_queries: subtract the running mean of recent queries from the query (see module doc).
      query_momentum: momentum in [0, 1) of the running query mean, per observed query.
      top_k: attend only to the k best keys (None: all).
      full: "reject", "ring" or "redundant": what ACQUIRE does when the memory is full.
      novelty: epsilon of novelty-gated ACQUIRE, in value units (None: store every pair).
      prior: the answer of an empty memory, m numbers (None: zeros).
      chunk: keys per chunk of the online softmax (None: automatic from ``max_logits``).
      max_logits: the most query × key logits that USE materialises at once.
      precision: matrix-product precision, "default", "high" or "highest" (matters on GPUs, where
        "default" is TF32 and the paper's raw logits, around 200, would lose about 0.1).
      dtype: "float32" or "float64" (the latter needs ``jax.enable_x64``).
    """

    capacity: int
    key_dim: int
    value_dim: int
    scale: str | float = "cbrt"
    similarity: str = "dot"
    temperature: float = 0.1
    center_keys: bool = False
    center_queries: bool = False
    query_momentum: float = 0.99
    top_k: int | None = None
    full: str = "reject"
    novelty: float | None = None
    prior: tuple[float, ...] | None = None
    chunk: int | None = None
    max_logits: int = 1 << 26
    precision: str = "highest"
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for name in ("capacity", "key_dim", "value_dim", "max_logits"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise _config_error(name, "a positive integer", v)
        if isinstance(self.scale, str):
            if self.scale not in SCALES:
                raise _config_error("scale", f"one of {SCALES} or a number > 0", self.scale)
        elif not (_is_real(self.scale) and float(self.scale) > 0):
            raise _config_error("scale", f"one of {SCALES} or a number > 0", self.scale)
        _check_choice("similarity", self.similarity, SIMILARITIES)
        if not (_is_real(self.temperature) and float(self.temperature) > 0):
            raise _config_error("temperature", "a number > 0", self.temperature)
        for name in ("center_keys", "center_queries"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise _config_error(name, "true or false", v)
            object.__setattr__(self, name, bool(v))
        if not (_is_real(self.query_momentum) and 0.0 <= float(self.query_momentum) < 1.0):
            raise _config_error("query_momentum", "a number in [0, 1)", self.query_momentum)
        if self.top_k is not None and (not _is_int(self.top_k) or self.top_k < 1):
            raise _config_error("top_k", "None or a positive integer", self.top_k)
        _check_choice("full", self.full, FULL_POLICIES)
        if self.novelty is not None:
            infinite = isinstance(self.novelty, (float, np.floating)) and self.novelty == math.inf
            if not ((_is_real(self.novelty) or infinite) and float(self.novelty) >= 0):
                raise _config_error("novelty", "None or a number >= 0", self.novelty)
        if self.prior is not None:
            if not isinstance(self.prior, (list, tuple, np.ndarray)) or not all(_is_real(x) for x in self.prior):
                raise _config_error("prior", f"None or value_dim={self.value_dim} finite numbers", self.prior)
            prior = tuple(float(x) for x in self.prior)
            if len(prior) != self.value_dim:
                raise InputError(f"memory config: prior must have value_dim={self.value_dim} numbers, got {len(prior)}")
            object.__setattr__(self, "prior", prior)
        if self.chunk is not None and (not _is_int(self.chunk) or self.chunk < 1):
            raise _config_error("chunk", "None or a positive integer", self.chunk)
        _check_choice("precision", self.precision, tuple(PRECISIONS))
        _check_choice("dtype", self.dtype, DTYPES)

    @property
    def initial_scale(self) -> float:
        """d for the dot product, t for cosine, as the config states it."""
        if self.similarity == "cosine":
            return float(self.temperature)
        if self.scale == "cbrt":
            return float(self.key_dim) ** (1.0 / 3.0)
        if self.scale == "sqrt":
            return float(self.key_dim) ** 0.5
        return float(self.scale)

    @property
    def tracks_key_sum(self) -> bool:
        """Whether ACQUIRE keeps the running key sum (only centring needs it)."""
        return self.center_keys or self.center_queries

    @property
    def prior_value(self) -> np.ndarray:
        """(m,) the answer of an empty memory."""
        if self.prior is None:
            return np.zeros(self.value_dim)
        return np.asarray(self.prior, dtype=float)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["prior"] is not None:
            d["prior"] = list(d["prior"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MemoryConfig:
        if not isinstance(d, dict):
            raise InputError(f"memory config: expected a JSON object of config fields, got {type(d).__name__}")
        fields = dataclasses.fields(cls)
        unknown = sorted(set(d) - {f.name for f in fields})
        if unknown:
            raise InputError(f"memory config: unknown fields {unknown}")
        missing = [f.name for f in fields if f.default is dataclasses.MISSING and f.name not in d]
        if missing:
            raise InputError(f"memory config: missing fields {missing}")
        return cls(**d)


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    """A finite real number (not a bool, a string or a container)."""
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
            and math.isfinite(float(v)))


def _config_error(name: str, expected: str, got: Any) -> InputError:
    return InputError(f"memory config: {name} must be {expected}, got {got!r}")


def _check_choice(name: str, v: Any, choices: tuple[str, ...]) -> None:
    if not isinstance(v, str) or v not in choices:
        raise _config_error(name, f"one of {choices}", v)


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


class Attention(NamedTuple):
    """What :func:`attend` returns."""

    value: Array  # (..., m) A(q, K, V), or the prior when the memory is empty
    weights: Array  # (..., C) softmax weights over the slots (zero on empty slots)
    empty: Array  # () bool, the memory holds no pair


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


IMPLEMENTATIONS = (None, "xla", "cpu_kernel")


def use(memory: Memory, query: Array, log_scale: Array | None = None, slot_bias: Array | None = None,
        implementation: str | None = None) -> Array:
    """The memory's answer A(q, K, V) = softmax(s(q, K) / d) V over the stored pairs.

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
    q = _check_last(cfg, query, "key_dim", "query")
    batch = q.shape[:-1]
    q = q.reshape(-1, cfg.key_dim).astype(memory.keys.dtype)
    bias = _check_bias(cfg, slot_bias, q.dtype)
    why_not = "" if implementation == "xla" else (
        "a slot bias is given" if bias is not None else _kernel_refusal(memory, q))
    if implementation == "cpu_kernel" and why_not:
        raise InputError(f"use: the CPU kernel does not apply: {why_not}")
    if implementation != "xla" and not why_not:
        value = _kernel_answer(memory, q, log_scale)
    else:
        value = _finish(cfg, _scan_keys(memory, _prepare_queries(memory, q, log_scale), bias), memory.values.dtype)
    return value.reshape(batch + (cfg.value_dim,))


def attend(memory: Memory, query: Array, log_scale: Array | None = None, slot_bias: Array | None = None) -> Attention:
    """The answer with its attention weights and the 'empty' flag.

    This materialises the (..., C) weights; for large batches over large memories use :func:`use`.

    Args:
      memory: the memory.
      query: (..., n) features q.
      log_scale: () log d (or log t); defaults to ``memory.log_scale``.
      slot_bias: (C,) log-weights added to the logits (see :func:`use`).

    Returns:
      :class:`Attention` with value (..., m), weights (..., C) (all zero when empty) and empty ().
    """
    cfg = memory.config
    q = _check_last(cfg, query, "key_dim", "query")
    batch = q.shape[:-1]
    qp = _prepare_queries(memory, q.reshape(-1, cfg.key_dim), log_scale)
    logits = _logits(cfg, qp, memory.keys, _key_centre(memory), _check_bias(cfg, slot_bias, qp.dtype))
    valid = jnp.broadcast_to(memory.valid, logits.shape)
    if cfg.top_k is not None and cfg.top_k < cfg.capacity:
        masked = jnp.where(valid, logits, _neg(logits.dtype))
        _, idx = lax.top_k(masked, cfg.top_k)
        chosen = jnp.put_along_axis(jnp.zeros(logits.shape, bool), idx, True, axis=-1, inplace=False)
        valid = valid & chosen
    safe = jnp.where(valid, logits, _neg(logits.dtype))
    mx = jnp.max(safe, axis=-1, keepdims=True)
    p = jnp.where(valid, jnp.exp(safe - mx), 0.0)
    s = jnp.sum(p, axis=-1, keepdims=True)
    nonempty = (s > 0) | jnp.isnan(s)  # a NaN feature answers NaN, not the prior
    weights = p / jnp.where(nonempty, s, 1.0)
    value = _dot(cfg, weights, memory.values)
    prior = jnp.asarray(cfg.prior_value, value.dtype)
    value = jnp.where(nonempty, value, prior)
    return Attention(
        value=value.reshape(batch + (cfg.value_dim,)),
        weights=weights.reshape(batch + (cfg.capacity,)),
        empty=is_empty(memory),
    )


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
    cap = cfg.capacity
    full = memory.count >= cap
    store = _finite_pair(key, value)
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


def of_pairs(config: MemoryConfig, keys: Array, values: Array) -> Memory:
    """A memory of exactly these B pairs: ``config`` with capacity B, the pairs ACQUIREd in order.

    Args:
      config: the options (its capacity is replaced by B).
      keys: (B, n); values: (B, m).
    """
    cfg = dataclasses.replace(config, capacity=keys.shape[0])
    return acquire_many(init(cfg), keys, values)


def acquire_many(memory: Memory, keys: Array, values: Array) -> Memory:
    """ACQUIRE a batch of pairs, as if one at a time in order.

    Reject and ring policies without novelty gating are one vectorised scatter (in place when
    donated, except ring with centring, which reads the keys it replaces); the others scan
    :func:`acquire`. As in :func:`acquire`, a pair with a non-finite number is refused and the
    pairs after it move up (``written`` grows by the number of pairs stored).

    Args:
      memory: the memory.
      keys: (B, n) features.
      values: (B, m) latents.

    Returns:
      The new memory.
    """
    cfg = memory.config
    keys = _check_last(cfg, keys, "key_dim", "keys")
    values = _check_last(cfg, values, "value_dim", "values")
    if keys.ndim != 2 or values.ndim != 2 or keys.shape[0] != values.shape[0]:
        raise InputError(f"acquire_many: keys must be (B, {cfg.key_dim}) and values (B, {cfg.value_dim}) with the same B, got {keys.shape} and {values.shape}")
    b = keys.shape[0]
    if b == 0:
        return memory
    keys = keys.astype(memory.keys.dtype)
    values = values.astype(memory.values.dtype)
    cap = cfg.capacity
    if cfg.novelty is not None or cfg.full == "redundant":
        def step(mem, kv):
            return acquire(mem, kv[0], kv[1]), None

        memory, _ = lax.scan(step, memory, (keys, values))
        return memory
    finite = _finite_pair(keys, values)
    rank = jnp.cumsum(finite.astype(jnp.int32)) - 1  # each finite pair's place among the finite ones
    total = jnp.sum(finite.astype(jnp.int32))
    if cfg.full == "reject":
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
    # Ring: only the last ``cap`` finite pairs survive. A stable sort puts the finite pairs last, in
    # order (the identity when all are finite), so that the last ``cap`` rows hold them.
    skipped = max(b - cap, 0)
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


def save(path: str | os.PathLike, memory: Memory) -> Path:
    """Write a memory (any leading batch of memories) and its config to an .npz file, atomically."""
    arrays = {name: np.asarray(getattr(memory, name)) for name in _DATA_FIELDS}
    return write_npz(
        path,
        format=np.array(FILE_FORMAT),
        config=np.array(json.dumps(memory.config.to_dict())),
        **arrays,
    )


def load(path: str | os.PathLike, expect: MemoryConfig | None = None) -> Memory:
    """Read a memory written by :func:`save`, checking every invariant of the file first.

    The file is not trusted: besides the format, the config and the shapes, each field must hold
    what ACQUIRE could have made (for each memory of a batch):

    * ``count`` and ``written``: integers; 0 <= count <= capacity; ``written`` equals ``count``
      ("reject"), is at least ``count`` ("redundant"), or has min(written, capacity) = count
      ("ring");
    * ``valid``: bool, exactly the first ``count`` slots;
    * every float field finite in the config's dtype, ``query_decay`` in [0, 1];
    * with centring, ``key_sum`` the sum of the valid keys (within the rounding of ``written``
      running-sum updates); with the ring policy, ``ring_next`` the key at slot written % capacity.

    A float64 memory needs jax's x64 mode: loading one without it raises (it would otherwise
    become float32 silently).

    Args:
      path: the .npz file.
      expect: if given, the config the file must hold (else :class:`InputError` naming the fields
        that differ).

    Returns:
      The memory, its arrays on the default device.

    Raises:
      InputError: one line naming the file, the field and what it should hold.
    """
    path = Path(path)
    data = read_npz(path, "memory file")
    if "format" not in data or str(data["format"]) != FILE_FORMAT:
        raise InputError(f"{path}: not a oneshot memory file (field 'format' is not {FILE_FORMAT!r})")
    try:
        config = MemoryConfig.from_dict(json.loads(str(data["config"])))
    except (KeyError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: memory config missing or not JSON ({e})") from None
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    if expect is not None and expect != config:
        diff = [f"{f.name}={getattr(config, f.name)!r} (expected {getattr(expect, f.name)!r})"
                for f in dataclasses.fields(MemoryConfig) if getattr(config, f.name) != getattr(expect, f.name)]
        raise InputError(f"{path}: memory config differs: " + ", ".join(diff))
    if jax.dtypes.canonicalize_dtype(jnp.dtype(config.dtype)) != jnp.dtype(config.dtype):
        raise InputError(f"{path}: config field 'dtype' is {config.dtype!r} but jax's x64 mode is off, so the "
                         "memory would silently become float32; enable it first "
                         "(jax.config.update('jax_enable_x64', True) or JAX_ENABLE_X64=1)")
    c, n, m = config.capacity, config.key_dim, config.value_dim
    trailing = {"keys": (c, n), "values": (c, m), "valid": (c,), "count": (), "written": (), "key_sum": (n,), "ring_next": (n,),
                "log_scale": (), "query_mean": (n,), "query_decay": ()}
    missing = [k for k in _DATA_FIELDS if k not in data]
    if missing:
        raise InputError(f"{path}: memory file lacks fields {missing}")
    batch = data["count"].shape
    for name, shape in trailing.items():
        want = batch + shape
        if data[name].shape != want:
            raise InputError(f"{path}: field {name!r} has shape {data[name].shape}, config (capacity={c}, key_dim={n}, value_dim={m}) needs {want}")
    arrays = _checked_fields(path, config, data)
    leaves = {name: jnp.asarray(a) for name, a in arrays.items()}
    return Memory(config=config, **leaves)


_FLOAT_FIELDS = ("keys", "values", "key_sum", "ring_next", "log_scale", "query_mean", "query_decay")


def _checked_fields(path: Path, cfg: MemoryConfig, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The file's data fields in the memory's dtypes, once every invariant of :func:`load` holds."""

    def bad(name: str, what: str) -> InputError:
        return InputError(f"{path}: field {name!r} {what}")

    def first(x: np.ndarray) -> Any:
        return np.asarray(x).ravel()[0].item()

    for name in ("count", "written"):
        if data[name].dtype.kind not in "iu":
            raise bad(name, f"has dtype {data[name].dtype}; expected an integer")
    if data["valid"].dtype != np.bool_:
        raise bad("valid", f"has dtype {data['valid'].dtype}; expected bool")
    for name in _FLOAT_FIELDS:
        if data[name].dtype.kind not in "fiu":
            raise bad(name, f"has dtype {data[name].dtype}; expected {cfg.dtype}")
    cap = cfg.capacity
    count = data["count"].astype(np.int64)
    written = data["written"].astype(np.int64)
    valid = data["valid"]
    if np.any((count < 0) | (count > cap)):
        raise bad("count", f"is {first(count[(count < 0) | (count > cap)])}; expected 0 to capacity={cap}")
    if np.any((written < 0) | (written > np.iinfo(np.int32).max)):
        raise bad("written", f"is {first(written[(written < 0) | (written > np.iinfo(np.int32).max)])}; "
                  f"expected 0 to {np.iinfo(np.int32).max}")
    held = valid.sum(axis=-1)
    if np.any(held != count):
        i = np.argwhere(held != count)[0]
        raise bad("count", f"is {count[tuple(i)]} but field 'valid' marks {held[tuple(i)]} slots; expected the number of valid slots")
    if np.any(valid != (np.arange(cap) < count[..., None])):
        raise bad("valid", "marks slots other than the first 'count'; expected slots 0 .. count-1 valid and no other")
    if cfg.full == "reject" and np.any(written != count):
        i = tuple(np.argwhere(written != count)[0])
        raise bad("written", f"is {written[i]} but 'count' is {count[i]}; a 'reject' memory stores each pair once, expected written = count")
    if cfg.full == "redundant" and np.any(written < count):
        i = tuple(np.argwhere(written < count)[0])
        raise bad("written", f"is {written[i]} but 'count' is {count[i]}; expected written >= count")
    if cfg.full == "ring" and np.any(np.minimum(written, cap) != count):
        i = tuple(np.argwhere(np.minimum(written, cap) != count)[0])
        raise bad("written", f"is {written[i]} but 'count' is {count[i]}; a ring memory has count = min(written, capacity={cap})")
    dt = np.dtype(cfg.dtype)
    out: dict[str, np.ndarray] = {"valid": valid, "count": count.astype(np.int32), "written": written.astype(np.int32)}
    with np.errstate(over="ignore", invalid="ignore"):
        for name in _FLOAT_FIELDS:
            x = data[name].astype(dt)
            if not np.all(np.isfinite(x)):
                raise bad(name, f"holds NaN or inf (as {cfg.dtype}); expected finite numbers")
            out[name] = x
    decay = out["query_decay"]
    if np.any((decay < 0) | (decay > 1)):
        raise bad("query_decay", f"is {first(decay[(decay < 0) | (decay > 1)])}; expected a number in [0, 1]")
    keys = out["keys"]
    if cfg.tracks_key_sum:
        # Each ACQUIRE moves the running sum by at most two roundings of at most eps * |sum|, and
        # |sum| <= count * max|k|; the batched ACQUIRE's sums stay within the same bound; x2 margin.
        ref = np.sum(np.where(valid[..., None], keys.astype(np.float64), 0.0), axis=-2)
        scale = np.max(np.abs(keys), axis=(-2, -1), initial=0.0) * np.maximum(count, 1)
        tol = 4.0 * float(np.finfo(dt).eps) * np.maximum(written, 1) * scale
        err = np.max(np.abs(out["key_sum"] - ref), axis=-1, initial=0.0)
        if np.any(err > tol):
            i = tuple(np.argwhere(err > tol)[0])
            raise bad("key_sum", f"is {err[i]:.3g} away from the sum of the valid keys (rounding allows {tol[i]:.3g}); "
                      "expected the sum of the valid keys")
    if cfg.full == "ring":
        nxt = np.take_along_axis(keys, (written % cap)[..., None, None].astype(np.int64), axis=-2)[..., 0, :]
        if not np.array_equal(out["ring_next"], nxt):
            raise bad("ring_next", "differs from the key at slot written % capacity; expected that key (the ring's next overwrite)")
    return out


# ---------------------------------------------------------------------------------------------
# internals


def _neg(dtype) -> Array:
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
    logits: Array  # (B, k) best logits so far (finfo.min where none)
    values: Array  # (B, k, m) their values
    valid: Array  # (B, k)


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


def _scan_keys(memory: Memory, qp: Array, bias: Array | None = None):
    """Fold blocks of the memory's keys into an online-softmax (or top-k) state; one block when small.

    ``bias`` (C,) is added to the logits of each slot (None: no bias)."""
    return _scan(memory.config, memory.keys, memory.values, memory.valid, _key_centre(memory), qp, bias)


def _scan(cfg: MemoryConfig, all_keys: Array, all_values: Array, all_valid: Array, centre: Array | None,
          qp: Array, bias: Array | None = None):
    """:func:`_scan_keys` on the arrays it reads (keys (C, n), values (C, m), valid (C,), centre)."""
    b = qp.shape[0]
    chunk = _chunk_size(cfg, b)
    n_full, rem = divmod(cfg.capacity, chunk)
    dt = qp.dtype
    if cfg.top_k is None:
        state = _Softmax(jnp.full((b,), _neg(dt)), jnp.zeros((b,), dt), jnp.zeros((b, cfg.value_dim), dt))
        fold = _fold_softmax
    else:
        k = min(cfg.top_k, cfg.capacity)
        state = _TopK(jnp.full((b, k), _neg(dt)), jnp.zeros((b, k, cfg.value_dim), dt), jnp.zeros((b, k), bool))
        fold = _fold_topk

    def block(start, size):
        keys = lax.dynamic_slice_in_dim(all_keys, start, size)
        values = lax.dynamic_slice_in_dim(all_values, start, size)
        valid = lax.dynamic_slice_in_dim(all_valid, start, size)
        b = None if bias is None else lax.dynamic_slice_in_dim(bias, start, size)
        return keys, values, valid, b

    if n_full == 1 and rem == 0:
        return fold(cfg, centre, state, qp, all_keys, all_values, all_valid, bias)
    if n_full > 0:
        def body(st, i):
            return fold(cfg, centre, st, qp, *block(i * chunk, chunk)), None

        state, _ = lax.scan(body, state, jnp.arange(n_full, dtype=jnp.int32))
    if rem:
        start = n_full * chunk
        state = fold(cfg, centre, state, qp, all_keys[start:], all_values[start:], all_valid[start:],
                     None if bias is None else bias[start:])
    return state


def _fold_softmax(cfg: MemoryConfig, centre: Array | None, st: _Softmax, qp: Array, keys: Array, values: Array,
                  valid: Array, bias: Array | None = None) -> _Softmax:
    logits = _logits(cfg, qp, keys, centre, bias)
    neg = _neg(logits.dtype)
    safe = jnp.where(valid, logits, neg)
    mx = jnp.maximum(st.mx, jnp.max(safe, axis=-1))
    p = jnp.where(valid, jnp.exp(safe - mx[:, None]), 0.0)
    alpha = jnp.exp(st.mx - mx)
    s = st.s * alpha + jnp.sum(p, axis=-1)
    acc = st.acc * alpha[:, None] + _dot(cfg, p, values)
    return _Softmax(mx, s, acc)


def _fold_topk(cfg: MemoryConfig, centre: Array | None, st: _TopK, qp: Array, keys: Array, values: Array,
               valid: Array, bias: Array | None = None) -> _TopK:
    logits = _logits(cfg, qp, keys, centre, bias)
    neg = _neg(logits.dtype)
    safe = jnp.where(valid, logits, neg)
    kc = min(st.logits.shape[1], keys.shape[0])
    top, idx = lax.top_k(safe, kc)
    cand_logits = jnp.concatenate([st.logits, top], axis=1)
    cand_values = jnp.concatenate([st.values, values[idx]], axis=1)
    cand_valid = jnp.concatenate([st.valid, valid[idx]], axis=1)
    ranked = jnp.where(cand_valid, cand_logits, neg)
    best, pick = lax.top_k(ranked, st.logits.shape[1])
    return _TopK(
        best,
        jnp.take_along_axis(cand_values, pick[:, :, None], axis=1),
        jnp.take_along_axis(cand_valid, pick, axis=1),
    )


def _finish(cfg: MemoryConfig, state, dtype) -> Array:
    """(B, m) answers from a folded state; the prior where nothing was valid."""
    if isinstance(state, _TopK):
        neg = _neg(state.logits.dtype)
        safe = jnp.where(state.valid, state.logits, neg)
        mx = jnp.max(safe, axis=-1, keepdims=True)
        p = jnp.where(state.valid, jnp.exp(safe - mx), 0.0)
        state = _Softmax(mx[:, 0], jnp.sum(p, axis=-1), jnp.sum(p[:, :, None] * state.values, axis=1))
    nonempty = (state.s > 0) | jnp.isnan(state.s)  # a NaN feature answers NaN, not the prior
    value = state.acc / jnp.where(nonempty, state.s, 1.0)[:, None]
    return jnp.where(nonempty[:, None], value, jnp.asarray(cfg.prior_value, dtype))


# ---------------------------------------------------------------------------------------------
# The fused CPU kernel (oneshot.cpu_kernel) for small batches; XLA under vmap and for derivatives.


def _kernel_refusal(memory: Memory, q: Array) -> str:
    """Why USE of these (B, n) queries does not go to the fused CPU kernel ("" if it does);
    decided at trace time."""
    cfg = memory.config
    if cfg.top_k is not None and cfg.top_k < cfg.capacity:
        return "top_k is set"
    if q.shape[0] > cpu_kernel.MAX_BATCH:
        return f"{q.shape[0]} queries > cpu_kernel.MAX_BATCH = {cpu_kernel.MAX_BATCH}"
    if memory.keys.dtype != jnp.float32 or memory.values.dtype != jnp.float32 or q.dtype != jnp.float32:
        return "the memory is not float32"
    if cfg.similarity == "dot" and cfg.capacity * cfg.key_dim > cpu_kernel.MAX_DOT_FLOATS:
        # keys beyond the caches: XLA's matrix-vector product streams them as fast
        return f"dot product over capacity x key_dim > cpu_kernel.MAX_DOT_FLOATS = {cpu_kernel.MAX_DOT_FLOATS}"
    if jax.default_backend() != "cpu":
        return f"the default backend is {jax.default_backend()}"
    if not cpu_kernel.available():
        return cpu_kernel.status()["why"]
    return ""


def _kernel_mode(cfg: MemoryConfig) -> str:
    return "dot" if cfg.similarity == "dot" else ("cosine_centred" if cfg.center_keys else "cosine")


_ABSENT = np.zeros((0,), np.float32)  # an absent centre: a size-0 literal, no XLA op


def _kernel_answer(memory: Memory, q: Array, log_scale: Array | None) -> Array:
    """(B, m) answers of raw queries (B, n) through the kernel; only the arrays it reads enter (so
    jit drops the rest)."""
    qc, kc = _query_centre_used(memory), _key_centre(memory)
    return _kernel_pairs(memory.config, memory.keys, memory.values, memory.valid, q,
                         _ABSENT if qc is None else qc, _ABSENT if kc is None else kc,
                         _log_scale(memory, log_scale, q.dtype))


def _xla_pairs(cfg: MemoryConfig, keys: Array, values: Array, valid: Array, q: Array, query_centre: Array,
               key_centre: Array, log_scale: Array) -> Array:
    """What the kernel computes, on the XLA path (size-0 centres are absent)."""
    qp = _prepare(cfg, q, query_centre if query_centre.shape[0] else None, log_scale)
    state = _scan(cfg, keys, values, valid, key_centre if key_centre.shape[0] else None, qp)
    return _finish(cfg, state, values.dtype)


def _kernel_call(cfg: MemoryConfig, keys, values, valid, q, query_centre, key_centre, log_scale) -> Array:
    prior = np.asarray(cfg.prior_value, np.float32)
    return cpu_kernel.attend(keys, values, valid, q, query_centre, key_centre, log_scale, prior,
                             _kernel_mode(cfg), _NORM_EPS)


@jax.custom_batching.custom_vmap
def _kernel_unbatched(cfg_box, *arrays):
    return _kernel_call(cfg_box.config, *arrays)


@_kernel_unbatched.def_vmap
def _kernel_vmap_rule(axis_size, in_batched, cfg_box, *arrays):
    # A batch of memories or of query sets: XLA's batched matrix products, not a loop of kernels.
    axes = [0 if b else None for b in in_batched[1:]]
    fn = functools.partial(_xla_pairs, cfg_box.config)
    return jax.vmap(fn, in_axes=axes, axis_size=axis_size)(*arrays), True


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _kernel_pairs(cfg: MemoryConfig, *arrays) -> Array:
    return lax.platform_dependent(*arrays, cpu=lambda *a: _kernel_unbatched(_ConfigBox(cfg), *a),
                                  default=functools.partial(_xla_pairs, cfg))


@_kernel_pairs.defjvp
def _kernel_pairs_jvp(cfg, primals, tangents):
    # Derivatives (and their primal) come from the XLA path, which computes the same function.
    return jax.jvp(functools.partial(_xla_pairs, cfg), primals, tangents)


@functools.partial(jax.tree_util.register_dataclass, data_fields=[], meta_fields=["config"])
@dataclasses.dataclass(frozen=True)
class _ConfigBox:
    """A static config as an (array-less) pytree, so that custom_vmap can carry it."""

    config: MemoryConfig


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
