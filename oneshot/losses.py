"""Differentiable imitation losses: how far the pose the memory answers is from the true pose.

The chain a loss differentiates through is query -> A(q, K, V) (the memory) -> G (the decoder) ->
pose -> error; a Cartesian error adds the body's forward kinematics after G. Everything here is
robot-agnostic: the joint ranges and the forward kinematics are passed in (``eval.gradients``
binds the iCub's). All functions are pure JAX, jittable and broadcast over leading axes.

Both errors are made smooth at zero with ``eps`` (sqrt(x^2 + eps^2) - eps instead of |x|), so that
their gradients are defined everywhere; ``eps=0`` gives the plain absolute error / distance.
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp
from jax import Array

from oneshot import memory as M
from oneshot.game import Generator, recall


def smooth_abs(x: Array, eps: float) -> Array:
    """sqrt(x^2 + eps^2) - eps: |x| for |x| >> eps, quadratic near 0, 0 at 0."""
    if eps == 0:
        return jnp.abs(x)
    return jnp.sqrt(x * x + eps * eps) - eps


def joint_error(pose: Array, target: Array, ranges: Array, eps: float = 1e-3) -> Array:
    """(...,) mean over joints of |pose - target| / range (NMAE; smooth within ``eps`` of 0).

    Args:
      pose, target: (..., J) joint angles.
      ranges: (J,) each joint's range, in the poses' unit.
      eps: smoothing, in the poses' unit.
    """
    ranges = jnp.asarray(ranges, jnp.result_type(pose, float))
    return jnp.mean(smooth_abs(pose - target, eps) / ranges, axis=-1)


def point_error(points: Callable[[Array], Array], pose: Array, target: Array, eps: float = 1e-6,
                unit: float = 1.0) -> Array:
    """(...,) mean distance between the body points of two poses (smooth within ``eps`` of 0).

    Args:
      points: pose (..., J) -> points (..., P, 3), the forward kinematics (any number of point axes).
      pose, target: (..., J).
      eps: smoothing, in the points' unit.
      unit: factor on the result (1000 for millimetres from metres).
    """
    d = points(pose) - points(target)
    dist = jnp.sqrt(jnp.sum(d * d, axis=-1) + eps * eps) - eps
    lead = jnp.ndim(pose) - 1
    return unit * jnp.mean(dist.reshape(dist.shape[:lead] + (-1,)), axis=-1)


def imitation_loss(memory: M.Memory, generator: Generator, error: Callable[[Array, Array], Array],
                   queries: Array, targets: Array, log_scale: Array | None = None,
                   slot_bias: Array | None = None) -> Array:
    """() mean error of the answered poses for queries (..., n) against target poses (..., J).

    ``error`` is e.g. ``functools.partial(joint_error, ranges=...)`` or a bound ``point_error``.
    The memory answers as a game's USE does (:func:`oneshot.game.recall`: queries (..., T, n) are
    sessions, each observed first by a memory that centres queries). Gradients flow to the memory's
    keys and values, the queries, ``log_scale`` and ``slot_bias``.
    """
    pose = generator(recall(memory, queries, log_scale=log_scale, slot_bias=slot_bias))
    return jnp.mean(error(pose, targets))
