"""How a person copies the robot's pose: same arm directions (mirrored or anatomical), human imprecision.

From the robot's joint angles the iCub kinematics give, per arm, the upper-arm direction (shoulder ->
elbow), the forearm direction (elbow -> wrist) and the palm axis (the line along which the palm
centre sits off the wrist axis; it lies across the body when the arm hangs, as a person's palm
facing the thigh). Body-frame components are (forward, lateral, up).

- ``mirror`` (default, as people facing someone do): the robot's RIGHT arm is copied by the examiner's
  LEFT arm, which lies on the same side of the line between them; a vector keeps its forward, lateral
  and up components, i.e. a reflection of the world's x (dx -> -dx): e = diag(-1, 1, 1) r in terms of
  the robot's root frame r (x backward, y robot's right, z up) and the examiner's frame e (x forward,
  y examiner's left, z up).
- ``anatomical``: the same arm; e = diag(-1, -1, 1) r (a half turn about z).

The arm is solved in closed form (``solve_arm``) in anatomical coordinates (``constants.RANGES_DEG``).
The upper-arm direction fixes flexion and abduction up to one of two branches, (f, a) and
(f + 180, 180 - a): the one with the smaller violation of the human ranges is kept (ties go to the
smaller |f| + |a|). The forearm direction seen after the shortest swing of the hanging arm to that
direction fixes the axial rotation and the elbow flexion; the palm axis fixes pronation modulo 180
degrees (the hand is symmetric), taken in [-90, 90). When the elbow is straight (bend < 0.01 deg) the
rotation is free: it is set to 0 and the palm is turned by pronation alone. Imprecision is Gaussian
noise of ``noise_deg`` on each of the 5 coordinates; then each is clamped to its human range, and
last they are turned into the MJCF's hinge angles (``kinematics.to_hinges``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from robots.examiner import constants as E
from robots.examiner.kinematics import rotation, swing, to_hinges
from robots.icub import constants as C
from robots.icub.kinematics import arm_points, pose_to_arm

MODES = ("mirror", "anatomical")
DEFAULT_NOISE_DEG = 3.0
"""Stated human imprecision: standard deviation of each examiner joint [deg]."""

_ROBOT_TO_EXAMINER = {"mirror": np.diag([-1.0, 1.0, 1.0]), "anatomical": np.diag([-1.0, -1.0, 1.0])}
_STRAIGHT = float(np.sin(np.deg2rad(0.01)))


@dataclasses.dataclass(frozen=True)
class ImitationConfig:
    """How the examiner copies: ``mode`` (static) and imprecision ``noise_deg`` (std per joint)."""

    mode: str = "mirror"
    noise_deg: float = DEFAULT_NOISE_DEG

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not np.isfinite(self.noise_deg) or self.noise_deg < 0:
            raise ValueError(f"noise_deg must be >= 0, got {self.noise_deg}")


def robot_vectors(pose_deg: Array) -> Array:
    """The robot's arm vectors: upper arm, forearm (unit directions) and palm axis.

    The palm axis is the unit part of (hand point - wrist) perpendicular to the forearm: the hand
    frame's 16 mm offset, which is its z axis (iKin's link 9 has alpha = 0) while the wrist's pitch
    and yaw rest at 0.

    Args:
      pose_deg: (10,) the paper's pose, right joints 0-4 then left joints 0-4 [deg].

    Returns:
      (2, 3, 3): robot arm (right, left) x (u, w, n) x xyz in the iCub root frame.
    """
    out = []
    for side, q7 in zip(C.SIDES, pose_to_arm(pose_deg)):
        s, e, w, h = arm_points(q7, side)
        u, f = _unit(e - s), _unit(w - e)
        off = h - w
        out.append(jnp.stack([u, f, _unit(off - jnp.dot(off, f) * f)]))
    return jnp.stack(out)


def _unit(v: Array) -> Array:
    return v / jnp.linalg.norm(v)


def examiner_targets(pose_deg: Array, anatomical: bool | Array = False) -> Array:
    """The vectors each examiner arm must take, in the examiner's frame.

    Args:
      pose_deg: (10,) robot pose [deg].
      anatomical: False for the mirrored copy, True for the same arm (may be traced).

    Returns:
      (2, 3, 3): examiner arm (right, left) x (u, w, n) x xyz.
    """
    m = jnp.where(anatomical, jnp.asarray(_ROBOT_TO_EXAMINER["anatomical"], jnp.float32),
                  jnp.asarray(_ROBOT_TO_EXAMINER["mirror"], jnp.float32))
    v = robot_vectors(pose_deg) @ m
    # robot (right, left) -> examiner (left, right) when mirrored; the same arms when anatomical.
    return jnp.where(anatomical, v, v[::-1])


def _violation(q_deg: Array) -> Array:
    lo, hi = jnp.asarray(E.RANGES_DEG[:, 0]), jnp.asarray(E.RANGES_DEG[:, 1])
    return jnp.sum(jnp.maximum(lo - q_deg, 0.0) + jnp.maximum(q_deg - hi, 0.0))


def solve_arm(vectors: Array, side: str) -> tuple[Array, Array]:
    """Anatomical coordinates that give one examiner arm the target vectors exactly (no limits).

    Args:
      vectors: (3, 3) unit upper-arm direction u, forearm direction w, palm axis n (examiner frame).
      side: "left" or "right" (static).

    Returns:
      q_deg (5,) flexion, abduction, axial rotation, elbow, pronation [deg] (see
      ``constants.RANGES_DEG``), and the total range violation [deg] (0 when humanly reachable).
    """
    if side == "right":  # equal angles on the two arms are mirror images
        vectors = vectors @ jnp.asarray(E.MIRROR_Y, vectors.dtype)
    u, w, n = vectors
    ax = E.AXES["left"]
    lo, hi = E.RANGES_DEG[:2, 0], E.RANGES_DEG[:2, 1]
    a1 = jnp.rad2deg(jnp.arcsin(jnp.clip(u[1], -1.0, 1.0)))
    f1 = jnp.rad2deg(jnp.arctan2(u[0], -u[2]))
    f2, a2 = jnp.where(f1 > 0, f1 - 180.0, f1 + 180.0), 180.0 - a1
    cost = []
    for f, a in ((f1, a1), (f2, a2)):
        fa = jnp.stack([f, a])
        viol = jnp.sum(jnp.maximum(lo - fa, 0.0) + jnp.maximum(fa - hi, 0.0))
        cost.append((viol, viol + 1e-4 * (jnp.abs(f) + jnp.abs(a))))
    second = cost[1][1] < cost[0][1]
    f, a = jnp.where(second, f2, f1), jnp.where(second, a2, a1)

    sw = swing(u)
    wl = sw.T @ w
    s = jnp.hypot(wl[0], wl[1])
    e = jnp.arctan2(s, -wl[2])
    tau = jnp.where(s > _STRAIGHT, jnp.arctan2(-wl[1], wl[0]), 0.0)
    r_hand = sw @ rotation(ax[2], tau) @ rotation(ax[3], e)
    nl = r_hand.T @ n
    p = jnp.where(jnp.hypot(nl[0], nl[1]) > 1e-6, jnp.arctan2(nl[0], nl[1]), 0.0)
    p = p - jnp.pi * jnp.floor(p / jnp.pi + 0.5)
    q = jnp.concatenate([jnp.stack([f, a]), jnp.rad2deg(jnp.stack([tau, e, p]))])
    return q, _violation(q)


def solve(pose_deg: Array, anatomical: bool | Array = False) -> tuple[Array, Array]:
    """The examiner's exact copy of one robot pose in anatomical coordinates (no noise, no limits).

    Args:
      pose_deg: (10,) robot pose [deg].
      anatomical: False for the mirrored copy, True for the same arm (may be traced).

    Returns:
      q_deg (2, 5) examiner arms (right, left) x anatomical coordinates [deg], violation (2,) [deg].
    """
    targets = examiner_targets(pose_deg, anatomical)
    qs, viol = zip(*(solve_arm(targets[i], side) for i, side in enumerate(E.SIDES)))
    return jnp.stack(qs), jnp.stack(viol)


def clamp(q_deg: Array) -> Array:
    """Clamp (..., 5) examiner joints to the human ranges ``constants.RANGES_DEG``."""
    return jnp.clip(q_deg, jnp.asarray(E.RANGES_DEG[:, 0]), jnp.asarray(E.RANGES_DEG[:, 1]))


def perturb(q_deg: Array, key: Array, noise_deg: Array) -> Array:
    """Human imprecision: Gaussian noise of std ``noise_deg`` on each anatomical coordinate, then the
    human ranges: (..., 5) -> (..., 5) [deg]."""
    return clamp(q_deg + jax.random.normal(key, q_deg.shape, q_deg.dtype) * noise_deg)


def hinges(q_deg: Array) -> Array:
    """Both arms' anatomical coordinates (2, 5) -> hinge angles (2, 5) [deg]."""
    return jnp.stack([to_hinges(q_deg[i]) for i in range(len(E.SIDES))])


def _anatomical(mode: str) -> Array:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return jnp.asarray(mode == "anatomical")


@jax.jit
def _solve_batch(poses_deg, anatomical):
    return jax.vmap(solve, in_axes=(0, None))(poses_deg, anatomical)


@jax.jit
def _targets_batch(poses_deg, anatomical):
    return jax.vmap(examiner_targets, in_axes=(0, None))(poses_deg, anatomical)


def solve_batch(poses_deg: Array, mode: str = "mirror") -> tuple[Array, Array]:
    """``solve`` over a batch (jitted; both modes share one compilation).

    Args:
      poses_deg: (B, 10) robot poses [deg].
      mode: "mirror" or "anatomical".

    Returns:
      (B, 2, 5) anatomical coordinates [deg] and (B, 2) range violations [deg].
    """
    return _solve_batch(jnp.asarray(poses_deg, jnp.float32), _anatomical(mode))


def targets_batch(poses_deg: Array, mode: str = "mirror") -> Array:
    """``examiner_targets`` over a batch: (B, 10) -> (B, 2, 3, 3)."""
    return _targets_batch(jnp.asarray(poses_deg, jnp.float32), _anatomical(mode))


@jax.jit
def noisy_hinges_batch(q_deg: Array, keys: Array, noise_deg: Array) -> Array:
    """``perturb`` then ``hinges`` over a batch: (B, 2, 5) anatomical, (B,) keys -> (B, 2, 5) hinges."""
    return jax.vmap(lambda q, k: hinges(perturb(q, k, noise_deg)))(q_deg, keys)
