"""Forward kinematics of the iCub arms from the iKin v1 DH tables, in JAX.

Pure and jittable; any batch shape; degrees in, metres out, iCub root frame. The torso links are
held at 0. ``side`` is static (a Python string).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from robots.icub import constants as C


def _check_side(side: str) -> None:
    if side not in C.SIDES:
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")


def _chain(q_deg: Array, side: str, n_links: int = 10) -> list[tuple[list[list[Array]], list[Array]]]:
    """The first ``n_links`` frames root <- frame i as (rotation rows, translation) of arrays.

    Written entry by entry on arrays of the batch shape, so XLA fuses the whole chain into
    elementwise loops (batched 4x4 matmuls are slow on the CPU).
    """
    _check_side(side)
    q_deg = jnp.asarray(q_deg)
    if q_deg.shape[-1] != C.N_ARM:
        raise ValueError(f"q_deg must have 7 arm joints in its last axis, got shape {q_deg.shape}")
    q = jnp.deg2rad(q_deg.astype(_float_dtype(q_deg)))
    r = [[float(C.H0[i, j]) for j in range(3)] for i in range(3)]
    p = [float(C.H0[i, 3]) for i in range(3)]
    frames = []
    for i, (a_mm, d_mm, alpha_deg, off_deg) in enumerate(C.DH[side][:n_links]):
        a, d = a_mm / 1000.0, d_mm / 1000.0
        ca, sa = float(np.cos(np.deg2rad(alpha_deg))), float(np.sin(np.deg2rad(alpha_deg)))
        if i < C.N_TORSO_LINKS:
            ct, st = float(np.cos(np.deg2rad(off_deg))), float(np.sin(np.deg2rad(off_deg)))
        else:
            t = q[..., i - C.N_TORSO_LINKS] + np.deg2rad(off_deg).astype(q.dtype)
            ct, st = jnp.cos(t), jnp.sin(t)
        # The link Rz(theta) Tz(d) Tx(a) Rx(alpha), entry by entry.
        lr = [[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]]
        lp = [a * ct, a * st, d]
        p = [p[k] + r[k][0] * lp[0] + r[k][1] * lp[1] + r[k][2] * lp[2] for k in range(3)]
        r = [[r[k][0] * lr[0][j] + r[k][1] * lr[1][j] + r[k][2] * lr[2][j] for j in range(3)]
             for k in range(3)]
        frames.append((r, p))
    return frames


def _float_dtype(x: Array):
    return x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32


def _stack_last(values, shape, dtype) -> Array:
    return jnp.stack([jnp.broadcast_to(jnp.asarray(v, dtype), shape) for v in values], -1)


def arm_frames(q_deg: Array, side: str) -> Array:
    """Frames after each of the 10 DH links of one arm chain (torso links at 0).

    Args:
      q_deg: (..., 7) arm joint angles in degrees (YARP order, see ``constants.ARM_JOINTS``).
      side: "left" or "right".

    Returns:
      (..., 10, 4, 4) homogeneous transforms root <- frame i (i = 0..9), translations in metres.
    """
    q_deg = jnp.asarray(q_deg)
    dtype, shape = _float_dtype(q_deg), q_deg.shape[:-1]
    out = []
    for r, p in _chain(q_deg, side):
        rows = [_stack_last((*r[k], p[k]), shape, dtype) for k in range(3)]
        rows.append(_stack_last((0.0, 0.0, 0.0, 1.0), shape, dtype))
        out.append(jnp.stack(rows, -2))
    return jnp.stack(out, -3)


def arm_points(q_deg: Array, side: str) -> Array:
    """Shoulder centre, elbow, wrist and hand of one arm.

    Args:
      q_deg: (..., 7) arm joint angles in degrees.
      side: "left" or "right".

    Returns:
      (..., 4, 3) positions in metres in the iCub root frame: the origins of the DH frames after
      links 3, 6, 7 and 9 (see ``constants.POINT_NAMES``).
    """
    q_deg = jnp.asarray(q_deg)
    dtype, shape = _float_dtype(q_deg), q_deg.shape[:-1]
    frames = _chain(q_deg, side)
    return jnp.stack([_stack_last(frames[i][1], shape, dtype) for i in C.POINT_LINKS], -2)


def elbow_wrist_jacobian(q_deg: Array, side: str, n_joints: int = 4) -> tuple[Array, Array]:
    """Elbow and wrist points and their geometric Jacobian for the first ``n_joints`` arm joints.

    For a revolute joint on link i the column is z_{i-1} x (p - o_{i-1}); one pass of the chain,
    several times cheaper than ``jax.jacfwd``.

    Args:
      q_deg: (..., 7) degrees.
      side: "left" or "right".
      n_joints: how many arm joints (from shoulder pitch) get a column, 1 to 5: the elbow and wrist
        points move with shoulder pitch, roll, yaw and the elbow (prosup turns about the forearm, its
        column is 0); the wrist's pitch and yaw come after both points, so they have no column.

    Returns:
      points (..., 2, 3) [m] (elbow, wrist) and jacobian (..., 2, 3, n_joints) [m per rad].
    """
    if not isinstance(n_joints, int) or not 1 <= n_joints <= 5:
        raise ValueError(f"elbow_wrist_jacobian: n_joints must be an integer 1..5 (the joints up to prosup), "
                         f"got {n_joints!r}")
    q_deg = jnp.asarray(q_deg)
    dtype, shape = _float_dtype(q_deg), q_deg.shape[:-1]
    frames = _chain(q_deg, side, n_links=8)
    pts = [[jnp.broadcast_to(jnp.asarray(x, dtype), shape) for x in frames[i][1]] for i in (6, 7)]
    cols = []
    for j in range(n_joints):
        r, o = frames[C.N_TORSO_LINKS + j - 1]
        z = [jnp.broadcast_to(jnp.asarray(r[k][2], dtype), shape) for k in range(3)]
        per_point = []
        for p in pts:
            v = [p[k] - o[k] for k in range(3)]
            per_point.append(jnp.stack([z[1] * v[2] - z[2] * v[1], z[2] * v[0] - z[0] * v[2],
                                        z[0] * v[1] - z[1] * v[0]], -1))
        cols.append(jnp.stack(per_point, -2))
    points = jnp.stack([jnp.stack(p, -1) for p in pts], -2)
    return points, jnp.stack(cols, -1)


def pose_to_arm(pose_deg: Array, rest_deg=C.REST_DEG[5:]) -> tuple[Array, Array]:
    """Split the paper's 10 pose numbers into two 7-joint arm vectors.

    Args:
      pose_deg: (..., 10) right joints 0-4 then left joints 0-4, degrees.
      rest_deg: (2,) values for the wrist pitch and yaw (not part of the pose).

    Returns:
      (right (..., 7), left (..., 7)) in degrees.
    """
    pose_deg = jnp.asarray(pose_deg)
    wrist = jnp.broadcast_to(jnp.asarray(rest_deg, pose_deg.dtype), pose_deg.shape[:-1] + (2,))
    right = jnp.concatenate([pose_deg[..., :5], wrist], axis=-1)
    left = jnp.concatenate([pose_deg[..., 5:10], wrist], axis=-1)
    return right, left


def pose_points(pose_deg: Array) -> Array:
    """Arm points of a 10-number pose: (..., 10) degrees -> (..., 2, 4, 3) metres (right, left)."""
    right, left = pose_to_arm(pose_deg)
    return jnp.stack([arm_points(right, "right"), arm_points(left, "left")], axis=-3)


def mirror_pose(pose_deg: Array) -> Array:
    """The pose's mirror image across the robot's sagittal plane (the x-z plane of the root frame):
    (..., 10) -> (..., 10) degrees, the two arms' numbers exchanged.

    iCub's left arm is the right arm's mirror in its DH table and joint signs alike: equal joint
    values on the two arms put their points at mirror positions (y -> -y, every other coordinate
    the same), so mirroring a pose needs no sign change, only the exchange. (Tested against the DH
    points and MuJoCo.) Prosupination, which the mirror also maps to itself, is exchanged with its arm.
    """
    pose_deg = jnp.asarray(pose_deg)
    half = pose_deg.shape[-1] // 2
    return jnp.concatenate([pose_deg[..., half:], pose_deg[..., :half]], axis=-1)


def point_jacobian(q_deg: Array, side: str, point: str = "wrist") -> Array:
    """Jacobian of one arm point with respect to the 7 joints, through ``jax.jacfwd``.

    Args:
      q_deg: (..., 7) degrees.
      side: "left" or "right".
      point: one of ``constants.POINT_NAMES``.

    Returns:
      (..., 3, 7) metres per degree.
    """
    k = C.POINT_NAMES.index(point)

    def one(q):
        return arm_points(q, side)[k]

    jac = jax.jacfwd(one)
    q_deg = jnp.asarray(q_deg)
    flat = q_deg.reshape(-1, C.N_ARM)
    return jax.vmap(jac)(flat).reshape(q_deg.shape[:-1] + (3, C.N_ARM))
