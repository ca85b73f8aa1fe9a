"""A person's arm directions -> the robot's pose (retargeting, no learning), and the judge that scores
an imitation against the directions seen, without a ground-truth pose.

Directions are (B, 2, 2, 3): examiner arm (right, left) x (upper arm u: shoulder -> elbow, forearm w:
elbow -> wrist) x xyz in the examiner's frame (x forward toward the robot, y the examiner's left,
z up), any positive length (they are normalised). ``mode`` is that of ``imitate.examiner_targets``:
in ``mirror`` the examiner's LEFT arm copies the robot's RIGHT arm and e = diag(-1, 1, 1) r; in
``anatomical`` the same arm and e = diag(-1, -1, 1) r.

**Retargeting** (``robot_pose_from_directions``) inverts ``examiner_targets``: the targets are turned
back into the robot's root frame, and for each robot arm a projected Levenberg-Marquardt solve over
shoulder pitch, roll, yaw and elbow (arm joints 0-3; prosup held at 0, which keeps its coupled limit
for every elbow angle) minimises |u(q) - u*|^2 + |w(q) - w*|^2, the squared chords of the two
direction errors. After every step the joints are projected onto iCub_SIM's limits and the coupled
shoulder limits (``ik.project_constraints``), and a last exact projection (``pose.project_to_limits``)
catches any pose the alternating projections left a hair outside, so every answer is legal. Each arm
starts from the fixed seeds ``SEEDS_DEG`` (the natural-pose seed, the home pose and two spread out
poses) and runs ``RetargetConfig.iterations`` steps.

Which seed's answer is kept: the one of smallest direction error (the larger of the arm's two
angles); answers within ``RetargetConfig.tie_deg`` of that smallest error count as equally good, and
of those the one nearest the natural-pose seed ``C.IK_SEED_DEG`` (Euclidean, degrees) wins. This is
the rule for a free yaw: when the target forearm is parallel to the upper arm (a straight elbow,
which iCub cannot reach: its elbow stops at 15.5 deg, a bend of about 15 deg) every yaw fits
equally, the damping moves each seed only as far as the error asks, and the tie goes to the answer
nearest the seed. Within the robot's limits the bend is at least about 15 deg, so yaw is observable
for every reachable target, though less well as the elbow nears its stop.

**The judge** (``direction_errors_deg``, ``judge_score_deg``) scores a robot pose against the
directions seen: the angle between each detected examiner segment and the one the examiner would show
for that pose (``examiner_targets``); a perfect imitation of the pose scores 0. Note that the robot
has 4 joints per arm for 4 direction numbers (two unit vectors), so retargeting fits noisy directions
exactly where they are reachable: it passes a detection's noise on to the pose, it does not filter it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from oneshot.errors import InputError
from robots.examiner import imitate
from robots.icub import constants as C
from robots.icub.ik import IKConfig, _spd_solve, project_constraints
from robots.icub.pose import project_to_limits

MODES = imitate.MODES
N_SOLVED = 4
"""Joints solved per arm: shoulder pitch, roll, yaw, elbow (arm joints 0-3)."""
CHUNK = 256
"""Arms (two per pose) per jitted call (the last chunk padded): one compilation serves every batch size."""

SEEDS_DEG = (tuple(C.IK_SEED_DEG[:N_SOLVED]), tuple(C.IDLE_DEG[:N_SOLVED]))
"""Fixed start points of every arm's solve [deg]: the natural-pose seed and the idle (home) pose."""


def _seed_grid() -> np.ndarray:
    """(K, 4) the legal poses of a regular grid over joints 0-3 (5 x 5 x 4 x 4 before the coupled
    limits; prosup 0), from which each solve also starts at the ``grid_seeds`` of lowest error."""
    axes = [np.linspace(lo, hi, k) for (lo, hi), k in zip(C.LIMITS_DEG[:N_SOLVED], (5, 5, 4, 4))]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, N_SOLVED)
    q5 = np.concatenate([grid, np.zeros((len(grid), 1))], axis=1)
    return grid[C.within_limits(q5)].astype(np.float32)


SEED_GRID_DEG = _seed_grid()
_NATURAL = np.asarray(C.IK_SEED_DEG[:N_SOLVED], np.float32)
_MIRROR_Y = np.diag([1.0, -1.0, 1.0])
_TO_EXAMINER = {"mirror": np.diag([-1.0, 1.0, 1.0]), "anatomical": np.diag([-1.0, -1.0, 1.0])}


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    """Static settings of the retargeting solve (hashable: part of the jit cache key)."""

    iterations: int = 40
    damping: float = 1e-4
    """Initial Levenberg-Marquardt damping [1 per rad^2 of the squared chord]; it shrinks by 3 on a
    step that lowers the error (to no less than ``min_damping``) and grows by 10 on one that does
    not (the step is then not taken): at a limit, where the projected step may not descend, a few
    refusals turn it into a short projected-gradient step, which does."""
    min_damping: float = 1e-6
    grid_seeds: int = 3
    """How many of ``SEED_GRID_DEG``'s poses (those of lowest error) seed each solve."""
    tie_deg: float = 1e-3
    """Seeds whose direction errors are within this of the best are equally good (then nearest the
    natural pose wins)."""
    tol_deg: float = 1e-2
    """Stated stopping tolerance: a reachable target is matched to within this angle [deg]."""
    ik: IKConfig = IKConfig()
    """Supplies the joint limits and the coupled shoulder limits used by the projection."""


def _unit(v: Array) -> Array:
    return v / jnp.linalg.norm(v, axis=-1, keepdims=True)


def _dh_link(a_mm: float, d_mm: float, alpha_deg: float) -> np.ndarray:
    """The constant part Tz(d) Tx(a) Rx(alpha) of a standard DH link, 4x4, metres."""
    ca, sa = np.cos(np.deg2rad(alpha_deg)), np.sin(np.deg2rad(alpha_deg))
    return np.array([[1.0, 0.0, 0.0, a_mm / 1000.0], [0.0, ca, -sa, 0.0], [0.0, sa, ca, d_mm / 1000.0],
                     [0.0, 0.0, 0.0, 1.0]])


def _rz(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


_DH = C.DH["right"]
_BASE = C.H0 @ _rz(np.deg2rad(_DH[0, 3])) @ _dh_link(*_DH[0, :3]) @ _rz(np.deg2rad(_DH[1, 3])) \
    @ _dh_link(*_DH[1, :3]) @ _rz(np.deg2rad(_DH[2, 3])) @ _dh_link(*_DH[2, :3])
"""Root <- frame before the right arm's first joint (the torso links at 0)."""
_ARM_LINKS = np.stack([_dh_link(*row[:3]) for row in _DH[3:8]])
_ARM_OFFSETS = np.deg2rad(_DH[3:8, 3])


def _combine(cols, weights):
    """sum_i weights[i] cols[i] over the nonzero constant weights (the unrolled product with a constant)."""
    terms = [float(wt) * col for wt, col in zip(weights, cols) if abs(wt) > 1e-12]
    return sum(terms[1:], terms[0]) if terms else jnp.zeros_like(cols[0])


def _frames(q4_deg: Array) -> tuple[list[Array], list[Array]]:
    """Origins and z axes (each (3,), root frame) of the right arm's frames before arm joint 0
    through after prosup (at 0): 6 of each; the shoulder centre is the second origin, the elbow
    the fifth and the wrist the sixth (``constants.POINT_LINKS``).

    A frame is kept as its three column vectors and its origin: each link T Rz(theta) L mixes two
    columns by cos and sin, then the columns by L's constant rotation, so the program is a few
    dozen vector operations (small batched matrix products are slow on the CPU, and the scalar
    entry-by-entry chain is slow to compile).
    """
    q = jnp.deg2rad(jnp.concatenate([q4_deg, jnp.zeros(1, q4_deg.dtype)])) + _ARM_OFFSETS.astype(q4_deg.dtype)
    c, s = jnp.cos(q), jnp.sin(q)
    cols = [jnp.asarray(_BASE[:3, j], q.dtype) for j in range(3)]
    origin = jnp.asarray(_BASE[:3, 3], q.dtype)
    origins, axes = [origin], [cols[2]]
    for i in range(5):
        turned = [c[i] * cols[0] + s[i] * cols[1], c[i] * cols[1] - s[i] * cols[0], cols[2]]
        link = _ARM_LINKS[i]
        origin = origin + _combine(turned, link[:3, 3])
        cols = [_combine(turned, link[:3, j]) for j in range(3)]
        origins.append(origin)
        axes.append(cols[2])
    return origins, axes


def _arm_directions(q4_deg: Array) -> tuple[Array, Array]:
    """(4,) right-arm joints 0-3 [deg] (prosup 0) -> unit upper-arm and forearm directions (2, 3) in
    the iCub root frame, and their Jacobian (2, 3, 4) [per rad].

    Joint j turns about the z axis of the frame before its link, so a point p moves by z x (p - o)
    per rad; the shoulder centre does not move, and d(v / |v|) = (I - d d^T) dv / |v|, d = v / |v|.
    """
    o, z = _frames(q4_deg)
    z4, o4 = jnp.stack(z[:4]), jnp.stack(o[:4])
    moves = [jnp.cross(z4, o[k] - o4).T for k in (4, 5)]  # (3, 4) per point: elbow, wrist
    out, jac = [], []
    # upper arm: shoulder (after link 3, fixed) -> elbow (after link 6); forearm: elbow -> wrist (link 7)
    for v, jv in ((o[4] - o[1], moves[0]), (o[5] - o[4], moves[1] - moves[0])):
        length = jnp.linalg.norm(v)
        d = v / length
        out.append(d)
        jac.append((jv - jnp.outer(d, d @ jv)) / length)
    return jnp.stack(out), jnp.stack(jac)


def _angles_deg(a: Array, b: Array) -> Array:
    """Angle between unit vectors (..., 3) [deg], accurate near 0 (atan2 of |a x b| and a . b)."""
    return jnp.rad2deg(jnp.arctan2(jnp.linalg.norm(jnp.cross(a, b), axis=-1), jnp.sum(a * b, axis=-1)))


def _solve_seed(target: Array, seed_deg: Array, config: RetargetConfig):
    """Projected Levenberg-Marquardt from one seed, right-arm chain: (q (4,) [deg], error (2,) [deg])."""

    def cost(q):
        r = _arm_directions(q)[0] - target
        return jnp.sum(r * r)

    def step(_, state):
        q, c, lam = state
        dirs, jac = _arm_directions(q)
        r, jac = (dirs - target).reshape(-1), jac.reshape(-1, N_SOLVED)
        h = jac.T @ jac + lam * jnp.eye(N_SOLVED, dtype=q.dtype)
        trial = project_constraints(q - jnp.rad2deg(_spd_solve(h, jac.T @ r)), config.ik)
        c_trial = cost(trial)
        better = c_trial < c
        return jnp.where(better, trial, q), jnp.where(better, c_trial, c), jnp.where(better, jnp.maximum(lam / 3.0, config.min_damping), lam * 10.0)

    q0 = project_constraints(seed_deg, config.ik)
    lam0 = jnp.asarray(config.damping, q0.dtype)
    q, _, _ = jax.lax.fori_loop(0, config.iterations, step, (q0, cost(q0), lam0))
    return q, _angles_deg(_arm_directions(q)[0], target)


def _solve_arm(target: Array, config: RetargetConfig):
    """One right arm's (2, 3) target: solves from ``SEEDS_DEG`` and the ``config.grid_seeds`` poses
    of ``SEED_GRID_DEG`` nearest the target (lowest error), and the kept answer by the rule in the
    module docstring."""
    grid = jnp.asarray(SEED_GRID_DEG, target.dtype)
    cost = jax.vmap(lambda q: jnp.sum((_arm_directions(q)[0] - target) ** 2))(grid)
    nearest = grid[jax.lax.top_k(-cost, config.grid_seeds)[1]]
    seeds = jnp.concatenate([jnp.asarray(SEEDS_DEG, target.dtype), nearest])
    q, err = jax.vmap(lambda s: _solve_seed(target, s, config))(seeds)
    worst = jnp.max(err, axis=-1)
    near = jnp.linalg.norm(q - jnp.asarray(_NATURAL, q.dtype), axis=-1)
    tied = worst <= jnp.min(worst) + config.tie_deg
    k = jnp.argmin(jnp.where(tied, near, jnp.inf))
    return q[k], err[k]


def _solve_batch_impl(targets: Array, config: RetargetConfig):
    """(N, 2, 3) unit targets of RIGHT robot arms, root frame -> q (N, 4) [deg], err (N, 2) [deg].

    A left arm is solved as the right arm with its targets mirrored (y -> -y): iCub's left arm is
    the right one's mirror image at equal joint values (``kinematics.mirror_pose``).
    """
    return jax.vmap(lambda t: _solve_arm(t, config))(targets)


_solve_batch = jax.jit(_solve_batch_impl, static_argnums=1)


def _check_mode(mode) -> None:
    if mode not in MODES:
        raise InputError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")


def _unit_directions(directions) -> np.ndarray:
    """Validate (B, 2, 2, 3) directions and normalise them (float64)."""
    try:
        d = np.asarray(directions, np.float64)
    except (TypeError, ValueError):
        raise InputError("directions: expected a numeric array of shape (B, 2, 2, 3)") from None
    if d.ndim != 4 or d.shape[1:] != (2, 2, 3) or d.shape[0] < 1:
        raise InputError(f"directions: expected shape (B, 2, 2, 3) (examiner arm right/left x upper arm/"
                         f"forearm x xyz) with B >= 1, got {d.shape}")
    bad = ~np.isfinite(d).all(axis=-1)
    if bad.any():
        b, arm, seg = np.argwhere(bad)[0]
        raise InputError(f"directions[{b}, {arm}, {seg}]: expected finite numbers, got {d[b, arm, seg].tolist()}")
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    if (norm <= 0).any():
        b, arm, seg, _ = np.argwhere(norm <= 0)[0]
        raise InputError(f"directions[{b}, {arm}, {seg}]: expected a vector of nonzero length, got a zero vector")
    return d / norm


def _to_robot(unit: np.ndarray, mode: str) -> np.ndarray:
    """Examiner-frame targets (B, examiner arm, 2, 3) -> robot-frame targets (B, robot arm, 2, 3)."""
    r = unit @ _TO_EXAMINER[mode]  # the maps are diagonal +-1: their own inverses
    return r[:, ::-1] if mode == "mirror" else r


def _legal(q4: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 4) float32 poses within every limit: the exact projection where a float32
    answer breaks one (pulled 1e-3 deg toward the natural seed so that float32 rounding keeps it in)."""
    q4 = np.array(q4, np.float32)
    q5 = np.concatenate([q4, np.zeros((len(q4), 1), np.float32)], axis=1)
    for i in np.flatnonzero(~C.within_limits(q5)):
        p = project_to_limits(q5[i].astype(np.float64))[:N_SOLVED]
        step = p - _NATURAL
        q4[i] = (_NATURAL + step * (1.0 - 1e-3 / max(float(np.linalg.norm(step)), 1e-3))).astype(np.float32)
    return q4


def robot_pose_from_directions(directions, mode: str = "mirror",
                               config: RetargetConfig = RetargetConfig()) -> np.ndarray:
    """The robot pose whose arm directions best match a person's (the inverse of ``examiner_targets``).

    Args:
      directions: (B, 2, 2, 3) examiner arm (right, left) x (upper arm u, forearm w) x xyz in the
        examiner's frame; any nonzero finite length (normalised here).
      mode: "mirror" (the examiner's left arm copies the robot's right) or "anatomical" (same arm).
      config: static solver settings.

    Returns:
      (B, 10) float32 robot poses [deg], right joints 0-4 then left joints 0-4, prosup (4 and 9) at 0,
      every one within iCub_SIM's limits and the coupled shoulder limits.

    Raises:
      InputError: a wrong shape, a non-finite or zero vector, or an unknown mode.
    """
    _check_mode(mode)
    targets = _to_robot(_unit_directions(directions), mode)
    n = len(targets)
    targets[:, 1] = targets[:, 1] @ _MIRROR_Y  # the left arm, solved as its mirror image
    arms = targets.reshape(2 * n, 2, 3).astype(np.float32)
    padded = np.concatenate([arms, np.repeat(arms[:1], -len(arms) % CHUNK, axis=0)])
    q = np.concatenate([np.asarray(_solve_batch(jnp.asarray(padded[k:k + CHUNK]), config)[0])
                        for k in range(0, len(padded), CHUNK)])[:2 * n]
    q = _legal(q).reshape(n, 2, N_SOLVED)
    zeros = np.zeros((n, 2, 1), np.float32)
    return np.concatenate([q, zeros], axis=-1).reshape(n, 10)


def direction_errors_deg(directions, robot_pose_deg, mode: str = "mirror") -> np.ndarray:
    """The judge: how far a robot pose is from the directions a person showed, with no true pose.

    For each examiner segment, the angle between the detected direction and the one the examiner
    would show for ``robot_pose_deg`` (``imitate.examiner_targets``), compared in float64.

    Args:
      directions: (B, 2, 2, 3) as for ``robot_pose_from_directions``.
      robot_pose_deg: (B, 10) robot poses [deg] (finite).
      mode: "mirror" or "anatomical".

    Returns:
      (B, 2, 2) angles in [0, 180] deg: examiner arm (right, left) x (upper arm, forearm).

    Raises:
      InputError: bad directions (as above), a pose array not (B, 10) finite, or an unknown mode.
    """
    _check_mode(mode)
    unit = _unit_directions(directions)
    pose = np.asarray(robot_pose_deg, np.float64)
    if pose.shape != (len(unit), 10) or not np.isfinite(pose).all():
        raise InputError(f"robot_pose_deg: expected finite numbers of shape ({len(unit)}, 10) [deg], "
                         f"got shape {pose.shape}" + ("" if pose.shape != (len(unit), 10) else " with non-finite values"))
    shown = np.asarray(imitate.targets_batch(pose.astype(np.float32), mode)[:, :, :2], np.float64)
    return angles_deg(unit, shown / np.linalg.norm(shown, axis=-1, keepdims=True))


def angles_deg(a, b) -> np.ndarray:
    """Angles [deg] between unit vectors along the last axis, in float64 and accurate near 0 (atan2
    of |a x b| and a . b), as the judge compares directions (the NumPy twin of the solver's)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.rad2deg(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


def judge_score_deg(directions, robot_pose_deg, mode: str = "mirror") -> np.ndarray:
    """The judge's score of each imitation: the mean of its 4 ``direction_errors_deg`` [deg].

    Args:
      directions: (B, 2, 2, 3) examiner directions (see ``robot_pose_from_directions``).
      robot_pose_deg: (B, 10) robot poses [deg].
      mode: "mirror" or "anatomical".

    Returns:
      (B,) mean angle [deg]; 0 for the pose the examiner copied exactly.
    """
    return direction_errors_deg(directions, robot_pose_deg, mode).mean(axis=(1, 2))
