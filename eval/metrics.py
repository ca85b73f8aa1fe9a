"""Imitation quality: NMAE8 (the headline), per-joint error, Cartesian elbow/wrist error, operational.

For a target robot pose p* and the robot's answer p (10 numbers, degrees; right arm joints 0-4 then
left arm joints 0-4: shoulder pitch, roll, yaw, elbow, wrist prosup), a joint's normalised error is
|p_j - p*_j| / range_j with the joints' iCub_SIM ranges (as the follow-up paper "Robot at the
Mirror", whose 5.0% is the anchor).

* **NMAE8** (the headline, ``nmae``'s default): the mean over the 8 joints that move the arm,
  ``MOVING_JOINTS`` (all but prosup, numbers 4 and 9). Prosup only turns the hand, the arm's points
  do not move with it, and the natural-pose dataset holds it at 0, so its error is about 0 in every
  game: a mean over all 10 numbers is about 8/10 of NMAE8 for no reason.
* **NMAE10**: the mean over all 10 numbers (``nmae10``), kept under that name for comparison with
  earlier 10-joint results.
* ``joint_err``: each of the 10 normalised errors, for per-joint breakdowns.
* The Cartesian error: the mean distance of the elbow and wrist points of both arms, from the JAX
  kinematics.
* A test pose is "operational" when its own NMAE8 is at most ``OPERATIONAL_NMAE`` (the anchor, 5%).

All functions are pure JAX (jittable, differentiable) and broadcast over leading axes. ``mean_ci`` is
the naive normal interval that treats every value as independent; for games that share a base
condition use ``eval.stats.cluster_bootstrap``.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import numpy as np
from jax import Array

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.kinematics import pose_points

OPERATIONAL_NMAE = 0.05
"""A test pose is operational when its NMAE8 is at most this (the paper's anchor, 5%)."""
POSE_RANGE_DEG = C.POSE_LIMITS_DEG[:, 1] - C.POSE_LIMITS_DEG[:, 0]
N_JOINTS = 10
ALL_JOINTS = np.arange(N_JOINTS)
MOVING_JOINTS = np.array([0, 1, 2, 3, 5, 6, 7, 8])
"""The 8 pose numbers that move the arm (its elbow and wrist points): all but prosup, 4 and 9."""
ARM_POINT_JOINTS = MOVING_JOINTS
"""Alias of ``MOVING_JOINTS`` (its earlier name: the joints that move the elbow or wrist points)."""
for _a in (ALL_JOINTS, MOVING_JOINTS):
    _a.setflags(write=False)


def joint_errors(pose: Array, target: Array) -> Array:
    """(..., 10) normalised absolute error |pose - target| / range of each pose number.

    Args:
      pose, target: (..., 10) poses [deg], broadcastable.

    Returns:
      (..., 10) per-joint error, a fraction of each joint's iCub_SIM range.
    """
    for name, x in (("pose", pose), ("target", target)):
        if np.shape(x)[-1:] != (N_JOINTS,):
            raise InputError(f"{name}: expected shape (..., {N_JOINTS}) [deg], got {np.shape(x)}")
    return jnp.abs(pose - target) / jnp.asarray(POSE_RANGE_DEG, jnp.result_type(pose, float))


def select_joints(x: Array, joints: Sequence[int]) -> Array:
    """(..., len(joints)) the listed pose numbers of x (..., 10), by static integer indexing.

    Static indexing, not a gather with an array constant: a jitted gather traced without x64 fails
    when the same function is later called under ``jax.enable_x64``.
    """
    return jnp.stack([x[..., int(j)] for j in joints], axis=-1)


def nmae(pose: Array, target: Array, joints: Sequence[int] | None = MOVING_JOINTS) -> Array:
    """(...,) normalised mean absolute error of poses (..., 10) [deg] over ``joints``.

    Args:
      pose, target: (..., 10) poses [deg].
      joints: the pose numbers averaged; the default, ``MOVING_JOINTS``, gives NMAE8 (the
        headline); None averages all 10 (NMAE10, see ``nmae10``).

    Returns:
      (...,) the mean normalised error.
    """
    err = joint_errors(pose, target)
    if joints is not None:
        err = select_joints(err, joints)
    return jnp.mean(err, axis=-1)


def nmae10(pose: Array, target: Array) -> Array:
    """(...,) NMAE over all 10 pose numbers, prosup included (earlier results' metric)."""
    return nmae(pose, target, None)


def point_errors_mm(pose: Array, target: Array, target_points: Array | None = None) -> tuple[Array, Array]:
    """(elbow (...,), wrist (...,)) mean distance over both arms [mm]; ``target_points``
    (..., 2, 4, 3), when given, are ``pose_points(target)`` computed beforehand."""
    tp = pose_points(target) if target_points is None else target_points
    d = jnp.linalg.norm(pose_points(pose) - tp, axis=-1) * 1000.0  # (..., 2, 4)
    return jnp.mean(d[..., 1], axis=-1), jnp.mean(d[..., 2], axis=-1)


def pose_metrics(pose: Array, target: Array, target_points: Array | None = None) -> dict[str, Array]:
    """Per-pose metrics of answers (..., 10) against targets (..., 10). ``target_points``
    (..., 2, 4, 3), when given, are the targets' arm points (``pose_points(target)``) computed
    beforehand: many answers scored against one target need its kinematics once.

    Returns:
      {"nmae8": (...,) the headline NMAE over the 8 moving joints, "nmae10": (...,) over all 10,
       "joint_err": (..., 10) each joint's |error| / range, "elbow_mm", "wrist_mm": (...,) mean
       distance over both arms [mm], "operational": (...,) 1.0 where NMAE8 <= OPERATIONAL_NMAE}.
    """
    elbow, wrist = point_errors_mm(pose, target, target_points)
    err = joint_errors(pose, target)
    n8 = jnp.mean(select_joints(err, MOVING_JOINTS), axis=-1)
    return {
        "nmae8": n8,
        "nmae10": jnp.mean(err, axis=-1),
        "joint_err": err,
        "elbow_mm": elbow,
        "wrist_mm": wrist,
        "operational": (n8 <= OPERATIONAL_NMAE).astype(jnp.float32),
    }


def mean_ci(values, axis: int = 0, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of its normal 95% confidence interval over ``axis``.

    Treats the values as independent: games that share a base condition are not, and for them this
    interval is too narrow (``eval.stats.cluster_bootstrap`` resamples the conditions).
    """
    v = np.asarray(values, np.float64)
    n = v.shape[axis]
    mean = v.mean(axis=axis)
    half = z * v.std(axis=axis, ddof=1) / np.sqrt(n) if n > 1 else np.full_like(mean, np.nan)
    return mean, half
