"""The imitation game, pure and jittable, written against the generator G.

ACQUIRE: the robot shows G(v) for a latent v, the person copies it, and the pair
(k = F(image of the copy), v) enters the memory. USE: for a new image, q = F(image); the robot
acts G(A(q, K, V)).

The feature extractor F (an ONNX model) runs outside ``jit``: the steps take its output. The
generator G is any JAX function latent (..., m) -> pose (..., p), e.g. the VAE decoder with its
parameters closed over.

Two views of the same game live here:

* the live system's steps, one pair or one image at a time (:func:`acquire_step`, :func:`use_step`,
  :func:`make_steps`);
* a whole game at once (:func:`play`): the features of one room and person under L levels of
  change, the pairs taught at level 0, the test images answered at every level. Simulated trials,
  the offline protocol, the gradient study and the demo's picture all call :func:`play`, so the
  gather "teach at level 0, test at every level" is written once, in :func:`game_arrays`.

Both views USE through :func:`recall`: a memory that centres queries observes them first. In a
whole game each level of change is its own session: the centre adapts to that level's test images,
as the live system's running mean adapts to the room it is in.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from oneshot import memory as M

Generator = Callable[[Array], Array]
"""G: latent (..., m) -> pose (..., p)."""

Method = Callable[..., Array]
"""A way to answer a game: (keys (P, n), values (P, m), queries (..., n), valid (P,) bool or None)
-> latents (..., m). ``valid`` marks the taught pairs among the P given (None: all), so one compiled
program serves every number of taught pairs."""


class UseResult(NamedTuple):
    """What :func:`use_step` returns."""

    latent: Array  # (..., m) v = A(q, K, V), the prior when the memory is empty
    pose: Array  # (..., p) G(v)
    weights: Array | None  # (..., C) attention weights (None when not asked for)
    empty: Array  # () bool, the memory held no pair
    memory: M.Memory  # the memory, its running query mean advanced when it centres queries


class Steps(NamedTuple):
    """Jitted ACQUIRE and USE steps bound to one generator (see :func:`make_steps`)."""

    acquire: Callable[[M.Memory, Array, Array], M.Memory]  # (memory, features, latent)
    use: Callable[[M.Memory, Array], UseResult]


def recall(memory: M.Memory, queries: Array, log_scale: Array | None = None,
           slot_bias: Array | None = None) -> Array:
    """USE on queries (..., n) -> latents (..., m). A memory that centres queries observes them
    first, so the answer adapts to the room they come from.

    Queries (n,) or (T, n) are one session, observed as one batch. Queries (..., T, n) are several:
    each leading index is one session (another room, person or light; a game's level of change),
    whose T queries are observed from the memory as given, so no session's centre sees another's
    queries (and a level with no image of a pose, NaN features, leaves the other levels' answers as
    they are). A memory that does not centre queries answers every query alike.
    """
    if not memory.config.center_queries:
        return M.use(memory, queries, log_scale=log_scale, slot_bias=slot_bias)
    if jnp.ndim(queries) <= 2:
        seen = M.observe(memory, jnp.reshape(queries, (-1, jnp.shape(queries)[-1])))
        return M.use(seen, queries, log_scale=log_scale, slot_bias=slot_bias)
    sessions = jnp.reshape(queries, (-1,) + jnp.shape(queries)[-2:])
    out = jax.vmap(lambda q: recall(memory, q, log_scale=log_scale, slot_bias=slot_bias))(sessions)
    return out.reshape(jnp.shape(queries)[:-1] + out.shape[-1:])


def game_arrays(features: Array, latents: Array, teach: Array, test: Array,
                condition: Array | int | None = None) -> tuple[Array, Array, Array]:
    """The arrays of one game: the pairs taught at level 0 and the test queries at every level.

    Args:
      features: (L, K, n) F of K poses under one base condition (a room and a person) and its L
        levels of change, level 0 unchanged; or (B, L, K, n) of every base condition, with
        ``condition`` the game's.
      latents: (K, m) v of each pose (the robot showed G(v)).
      teach: (P,) indices of the taught poses, in teaching order.
      test: (T,) indices of the test poses.
      condition: () index of the game's base condition in (B, L, K, n) ``features``. Gathering
        keys and queries straight from the whole array lets XLA fuse each gather into its reader;
        gathering the condition's (L, K, n) block first makes it copy that block for every game
        under ``vmap`` (1.5 times slower for 2,000 games of 200 pairs on 384 features).

    Returns:
      (keys (P, n), values (P, m), queries (L, T, n)).
    """
    if condition is not None:
        return features[condition, 0][teach], latents[teach], features[condition][:, test]
    return features[0, teach], latents[teach], features[:, test]


def play(features: Array, latents: Array, teach: Array, test: Array, method: Method,
         count: Array | int | None = None, condition: Array | int | None = None) -> Array:
    """One game: teach the first ``count`` of ``teach`` (all when None) at level 0, then answer
    every test pose at every level.

    ``count`` may be traced: the P taught slots are always given to ``method``, with the first
    ``count`` marked valid, so one compiled program plays every number of taught pairs.
    Each level is its own session (:func:`recall`: a memory that centres queries adapts
    to the level's T test images, not to the other levels').
    ``features`` and ``condition`` are as for :func:`game_arrays`.

    Returns:
      (L, T, m) the answered latents.
    """
    keys, values, queries = game_arrays(features, latents, teach, test, condition)
    valid = None if count is None else jnp.arange(teach.shape[-1]) < count
    return method(keys, values, queries, valid)


def acquire_step(memory: M.Memory, features: Array, latent: Array) -> M.Memory:
    """ACQUIRE: store the pair (k = features of the person's copy of G(v), v), key first as in
    :func:`oneshot.memory.acquire`.

    Args:
      memory: the memory.
      features: (n,) k = F(image of the person copying it).
      latent: (m,) v, the latent whose pose G(v) the robot showed.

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
      :class:`Steps` with ``acquire(memory, features, latent)`` and ``use(memory, features)``.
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
