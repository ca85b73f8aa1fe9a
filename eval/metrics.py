"""Imitation quality: NMAE over joints, Cartesian elbow/wrist error, operational poses, intervals.

For a target robot pose p* and the robot's answer p (10 numbers, degrees; right arm joints 0-4 then
left arm joints 0-4): NMAE = mean_j |p_j - p*_j| / range_j, with the joints' iCub_SIM ranges (as the
follow-up paper "Robot at the Mirror", whose 5.0% is the anchor); the Cartesian error is the mean
distance of the elbow and wrist points of both arms, from the JAX kinematics. A test pose is
"operational" when its own NMAE is at most ``OPERATIONAL_NMAE`` (the anchor, 5%).
All functions are pure JAX (jittable, differentiable) and broadcast over leading axes.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from robots.icub import constants as C
from robots.icub.kinematics import pose_points

OPERATIONAL_NMAE = 0.05
POSE_RANGE_DEG = C.POSE_LIMITS_DEG[:, 1] - C.POSE_LIMITS_DEG[:, 0]
ARM_POINT_JOINTS = np.array([0, 1, 2, 3, 5, 6, 7, 8])
"""The pose numbers that move the elbow or wrist (prosup, 4 and 9, only turns the hands)."""


def nmae(pose: Array, target: Array, joints: np.ndarray | None = None) -> Array:
    """(...,) normalised mean absolute joint error of poses (..., 10) [deg]."""
    err = jnp.abs(pose - target) / jnp.asarray(POSE_RANGE_DEG, jnp.result_type(pose, float))
    if joints is not None:
        # static integer indexing, not a gather with an array constant: a jitted gather traced
        # without x64 fails when the same function is later called under ``jax.enable_x64``
        err = jnp.stack([err[..., int(j)] for j in joints], axis=-1)
    return jnp.mean(err, axis=-1)


def point_errors_mm(pose: Array, target: Array) -> tuple[Array, Array]:
    """(elbow (...,), wrist (...,)) mean distance over both arms [mm]."""
    d = jnp.linalg.norm(pose_points(pose) - pose_points(target), axis=-1) * 1000.0  # (..., 2, 4)
    return jnp.mean(d[..., 1], axis=-1), jnp.mean(d[..., 2], axis=-1)


def pose_metrics(pose: Array, target: Array) -> dict[str, Array]:
    """Per-pose metrics of answers (..., 10) against targets (..., 10), all (...,)."""
    elbow, wrist = point_errors_mm(pose, target)
    n = nmae(pose, target)
    return {
        "nmae": n,
        "nmae_arm_points": nmae(pose, target, ARM_POINT_JOINTS),
        "elbow_mm": elbow,
        "wrist_mm": wrist,
        "operational": (n <= OPERATIONAL_NMAE).astype(jnp.float32),
    }


def mean_ci(values, axis: int = 0, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
    """Mean and half-width of its normal 95% confidence interval over ``axis`` (e.g. games)."""
    v = np.asarray(values, np.float64)
    n = v.shape[axis]
    mean = v.mean(axis=axis)
    half = z * v.std(axis=axis, ddof=1) / np.sqrt(n) if n > 1 else np.full_like(mean, np.nan)
    return mean, half
