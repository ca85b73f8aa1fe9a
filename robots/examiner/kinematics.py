"""Forward kinematics of the examiner's arms in JAX (the model the MJCF body implements).

Pure functions of one arm's 5 joint angles; batch them with ``jax.vmap``. Frames and vectors are
in the examiner's frame (x forward, y left, z up); ``side`` is static.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jax import Array

from robots.examiner import constants as E
from robots.examiner.mjcf import shoulder_centre

DOWN = np.array([0.0, 0.0, -1.0])
"""Direction of every arm segment at the zero pose."""


def rotation(axis: Array, angle: Array) -> Array:
    """Rotation matrix of ``angle`` [rad] about the unit ``axis`` (3,), Rodrigues' formula: (3, 3).

    A NumPy ``axis`` (a joint's, known when tracing) stays a constant of the traced graph.
    """
    dtype = jnp.result_type(angle, jnp.float32)
    if isinstance(axis, np.ndarray):
        k_np = np.cross(np.eye(3), axis)  # [axis]_x, the cross-product matrix
        k, k2 = jnp.asarray(k_np, dtype), jnp.asarray(k_np @ k_np, dtype)
    else:
        a = jnp.asarray(axis, dtype)
        zero = jnp.zeros((), dtype)
        k = jnp.stack([jnp.stack([zero, -a[2], a[1]]), jnp.stack([a[2], zero, -a[0]]),
                       jnp.stack([-a[1], a[0], zero])])
        k2 = k @ k
    return jnp.eye(3, dtype=dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * k2


def arm_frames(q_deg: Array, side: str) -> tuple[Array, Array, Array]:
    """Orientations of the upper arm, forearm and hand bodies of one arm.

    Args:
      q_deg: (5,) flexion, abduction, rotation, elbow, pronation in degrees.
      side: "left" or "right".

    Returns:
      (R_upper, R_fore, R_hand), each (3, 3): examiner frame <- body frame.
    """
    if side not in E.SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    q = jnp.deg2rad(jnp.asarray(q_deg))
    axes = E.AXES[side]
    r = [rotation(axes[j], q[j]) for j in range(E.N_JOINTS)]
    upper = r[0] @ r[1] @ r[2]
    fore = upper @ r[3]
    return upper, fore, fore @ r[4]


def arm_vectors(q_deg: Array, side: str) -> Array:
    """Unit vectors of one arm: upper arm (shoulder -> elbow), forearm (elbow -> wrist), palm axis.

    Args:
      q_deg: (5,) joint angles [deg].
      side: "left" or "right".

    Returns:
      (3, 3) rows u, w, n in the examiner's frame; n is the hand's thin axis (sign meaningless).
    """
    upper, fore, hand = arm_frames(q_deg, side)
    down = jnp.asarray(DOWN, upper.dtype)
    return jnp.stack([upper @ down, fore @ down, hand @ jnp.asarray(E.PALM_AXIS, upper.dtype)])


def arm_points(q_deg: Array, side: str, stature_m: float = E.NOMINAL_STATURE_M) -> Array:
    """Shoulder centre, elbow, wrist and hand tip of one arm in metres.

    Args:
      q_deg: (5,) joint angles [deg].
      side: "left" or "right".
      stature_m: the examiner's stature H [m].

    Returns:
      (4, 3) points in the examiner's frame (origin on the floor between the feet).
    """
    v = arm_vectors(q_deg, side)
    s = jnp.asarray(shoulder_centre(side) * stature_m, v.dtype)
    e = s + E.UPPER_ARM * stature_m * v[0]
    w = e + E.FOREARM * stature_m * v[1]
    return jnp.stack([s, e, w, w + E.HAND * stature_m * v[1]])


def swing(u: Array) -> Array:
    """The shortest rotation taking the hanging direction (0, 0, -1) to the unit vector ``u``.

    Args:
      u: (3,) unit direction in the left arm's frame.

    Returns:
      (3, 3) rotation. For u straight up (where the shortest swing is not unique) it is the half
      turn about the forward axis, the path of pure abduction.
    """
    d = jnp.asarray(DOWN, u.dtype)
    axis = jnp.cross(d, u)
    s = jnp.linalg.norm(axis)
    c = jnp.dot(d, u)
    safe = s > 1e-6
    axis = jnp.where(safe, axis / jnp.where(safe, s, 1.0), jnp.array([1.0, 0.0, 0.0], u.dtype))
    angle = jnp.where(safe, jnp.arctan2(s, c), jnp.where(c > 0, 0.0, jnp.pi))
    return rotation(axis, angle)


def twist_offset(flexion_deg: Array, abduction_deg: Array) -> Array:
    """Axial rotation [deg] that flexion then abduction put into the upper arm (Codman's paradox).

    The arm's axial rotation (``constants.RANGES_DEG`` row 2) is this offset plus the rotation hinge's
    angle. The same on both arms (equal angles are mirror images).
    """
    ax = E.AXES["left"]
    r = rotation(ax[0], jnp.deg2rad(flexion_deg)) @ rotation(ax[1], jnp.deg2rad(abduction_deg))
    m = swing(r @ jnp.asarray(DOWN, r.dtype)).T @ r
    return jnp.rad2deg(jnp.arctan2(m[0, 1], m[0, 0]))


def _wrap_deg(x: Array) -> Array:
    return jnp.rad2deg(jnp.arctan2(jnp.sin(jnp.deg2rad(x)), jnp.cos(jnp.deg2rad(x))))


def to_hinges(anatomical_deg: Array) -> Array:
    """Anatomical coordinates -> hinge angles of one arm: (5,) -> (5,) [deg] (rotation row differs)."""
    a = jnp.asarray(anatomical_deg)
    r = _wrap_deg(a[2] - twist_offset(a[0], a[1]))
    return a.at[2].set(r)


def to_anatomical(hinges_deg: Array) -> Array:
    """Hinge angles -> anatomical coordinates of one arm: (5,) -> (5,) [deg]."""
    q = jnp.asarray(hinges_deg)
    return q.at[2].set(_wrap_deg(q[2] + twist_offset(q[0], q[1])))
