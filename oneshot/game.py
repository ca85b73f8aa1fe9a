"""The imitation game's two steps (paper §3), pure and jittable, written against the generator G.

ACQUIRE: the robot shows G(v) for a latent v, the person copies it, and the pair
(k = F(image of the copy), v) enters the memory. USE: for a new image, q = F(image); the robot
acts G(A(q, K, V)).

The feature extractor F (an ONNX model) runs outside ``jit``: the steps take its output. The
generator G is any JAX function latent (..., m) -> pose (..., p), e.g. the VAE decoder with its
parameters closed over. The same steps serve vectorised simulated trials (``jax.vmap`` over
memories and features), the offline protocol and the live system.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
from jax import Array

from oneshot import memory as M

Generator = Callable[[Array], Array]


class UseResult(NamedTuple):
    """What :func:`use_step` returns."""

    latent: Array  # (..., m) v = A(q, K, V), the prior when the memory is empty
    pose: Array  # (..., p) G(v)
    weights: Array | None  # (..., C) attention weights (None when not asked for)
    empty: Array  # () bool, the memory held no pair
    memory: M.Memory  # the memory, its running query mean advanced when it centres queries


class Steps(NamedTuple):
    """Jitted ACQUIRE and USE steps bound to one generator (see :func:`make_steps`)."""

    acquire: Callable[[M.Memory, Array, Array], M.Memory]
    use: Callable[[M.Memory, Array], UseResult]


def acquire_step(memory: M.Memory, latent: Array, features: Array) -> M.Memory:
    """ACQUIRE: store the pair (k = features of the person's copy of G(v), v).

    Args:
      memory: the memory.
      latent: (m,) v, the latent whose pose G(v) the robot showed.
      features: (n,) k = F(image of the person copying it).

    Returns:
      The new memory (the pair may be refused by the full policy, the novelty gate, or a NaN or
      infinity in ``features`` or ``latent``; ``written`` grows by one only when it is stored).
    """
    return M.acquire(memory, features, latent)


def use_step(memory: M.Memory, features: Array, generator: Generator, with_weights: bool = True) -> UseResult:
    """USE: answer a new image's features with a pose.

    When the memory centres queries, the features first advance its running query mean (so the
    step adapts to a new room at test time) and the advanced memory is returned.

    Args:
      memory: the memory.
      features: (..., n) q = F(image), any leading batch.
      generator: G, latent (..., m) -> pose (..., p).
      with_weights: also return the (..., C) attention weights.

    Returns:
      :class:`UseResult` (latent, pose, weights, empty, memory).
    """
    if memory.config.center_queries:
        memory = M.observe(memory, features)
    if with_weights:
        att = M.attend(memory, features)
        latent, weights = att.value, att.weights
    else:
        latent, weights = M.use(memory, features), None
    return UseResult(latent, generator(latent), weights, M.is_empty(memory), memory)


def make_steps(generator: Generator, *, with_weights: bool = True, donate: bool = True) -> Steps:
    """Jitted steps bound to G; they compile once per memory config and feature batch shape.

    USE never copies the memory: its jitted part returns only the (n,) running query mean, and the
    memory returned is the one passed in (with that mean replaced when it centres queries).

    Args:
      generator: G, latent (..., m) -> pose (..., p).
      with_weights: whether USE returns the attention weights.
      donate: donate the memory's buffers to ACQUIRE, so that it updates them in place (the
        memory passed in must not be used afterwards; use the one returned).

    Returns:
      :class:`Steps` with ``acquire(memory, latent, features)`` and ``use(memory, features)``.
    """
    acquire = jax.jit(acquire_step, donate_argnums=(0,) if donate else ())

    @jax.jit
    def use_core(memory, features):
        out = use_step(memory, features, generator, with_weights)
        return out._replace(memory=None), (out.memory.query_mean, out.memory.query_decay)

    def use(memory: M.Memory, features: Array) -> UseResult:
        out, (query_mean, query_decay) = use_core(memory, features)
        if memory.config.center_queries:
            memory = dataclasses.replace(memory, query_mean=query_mean, query_decay=query_decay)
        return out._replace(memory=memory)

    return Steps(acquire=acquire, use=use)
