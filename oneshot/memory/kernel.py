"""Dispatch of USE to the fused CPU kernel (:mod:`oneshot.cpu_kernel`), which reads only the key
rows holding a pair and folds the softmax as it goes.

USE of up to ``cpu_kernel.MAX_BATCH`` float32 queries on the CPU, without top-k or a slot bias,
runs the kernel; under ``vmap`` (a batch of memories or of query sets) and for derivatives it is the
XLA fold of :mod:`oneshot.memory.fold`, which computes the same function.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax

from oneshot import cpu_kernel
from oneshot.memory.config import MemoryConfig
from oneshot.memory.fold import _finish, _key_centre, _log_scale, _prepare, _query_centre_used, _scan
from oneshot.memory.state import _NORM_EPS, Memory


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
