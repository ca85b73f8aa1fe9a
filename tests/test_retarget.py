"""Retargeting a person's arm directions onto the robot, and the judge, against exact references.

The references are the project's own forward kinematics (``imitate.robot_vectors``, itself checked
against MuJoCo and the DH table in ``test_icub_kinematics``) and the directions the examiner would show
for a known pose (``imitate.targets_batch``): retargeting those must give back the pose, and the judge
must score the pose 0 and a known rotation as its angle.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot.errors import InputError
from robots.examiner import imitate, retarget
from robots.icub import constants as C

EPS32 = float(np.finfo(np.float32).eps)
N_POSES = 240
MOVING = [0, 1, 2, 3, 5, 6, 7, 8]


def _legal_poses(n: int, seed: int = 0) -> np.ndarray:
    """(n, 10) poses uniform over the joint box, kept where every limit (coupled ones too) holds."""
    rng = np.random.default_rng(seed)
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    q = rng.uniform(lo, hi, size=(8 * n, 10))
    q[:, [4, 9]] = 0.0
    ok = C.within_limits(q[:, :5]) & C.within_limits(q[:, 5:])
    return q[ok][:n].astype(np.float32)


@pytest.fixture(scope="module")
def poses():
    return _legal_poses(N_POSES)


def _shown(poses, mode):
    return np.asarray(imitate.targets_batch(jnp.asarray(poses), mode))[:, :, :2]


def _all_legal(q):
    return bool(C.within_limits(q[:, :5]).all() and C.within_limits(q[:, 5:]).all())


def test_the_solvers_kinematics_are_the_projects(poses):
    """The chain the solver differentiates gives the same directions as ``imitate.robot_vectors``; its
    Jacobian is that of those directions (central differences in float64 would need x64 on; float32
    differences of step h carry an error of about eps / h + h^2, so the bound is 1e-2 per rad)."""
    mine = np.stack([np.asarray(retarget._arm_directions(jnp.asarray(q[:4]))[0]) for q in poses[:16]])
    ref = np.asarray(jax.vmap(imitate.robot_vectors)(jnp.asarray(poses[:16])))[:, 0, :2]
    # 10 links, each a few roundings of unit-size values, for both sides of the comparison
    assert np.abs(mine - ref).max() <= 2 * 10 * 8 * EPS32
    h = 1e-2  # deg
    for q in poses[:4, :4]:
        _, jac = retarget._arm_directions(jnp.asarray(q))
        for j in range(4):
            dq = np.zeros(4, np.float32)
            dq[j] = h
            up = np.asarray(retarget._arm_directions(jnp.asarray(q + dq))[0])
            down = np.asarray(retarget._arm_directions(jnp.asarray(q - dq))[0])
            numeric = (up - down) / (2 * np.deg2rad(h))
            np.testing.assert_allclose(np.asarray(jac)[:, :, j], numeric, atol=1e-2)


@pytest.mark.parametrize("mode", imitate.MODES)
def test_directions_of_a_legal_pose_give_the_pose_back(poses, mode):
    shown = _shown(poses, mode)
    back = retarget.robot_pose_from_directions(shown, mode)
    assert back.shape == (N_POSES, 10) and back.dtype == np.float32
    assert _all_legal(back)
    assert np.all(back[:, [4, 9]] == 0)
    err = retarget.direction_errors_deg(shown, back, mode)
    assert err.max() <= retarget.RetargetConfig().tol_deg
    joint = np.abs(back - poses)[:, MOVING]
    # 4 joints per arm for 4 direction numbers: the pose is determined, except that yaw is weakly
    # observable as the elbow nears its stop (a bend of about 15 deg), where a tiny direction error
    # allows a few degrees of yaw
    assert np.percentile(joint, 95) < 1e-2
    assert np.mean(joint < 0.1) > 0.98


def test_the_solve_is_at_least_as_good_as_the_truth_under_noise(poses):
    """Directions off by a few degrees are no longer exactly reachable; the answer must fit them at
    least as well as the pose they came from (the solve finds the best fit, not just a fit)."""
    rng = np.random.default_rng(1)
    shown = _shown(poses, "mirror")
    noisy = shown + rng.normal(0, np.deg2rad(4.0), shown.shape)
    back = retarget.robot_pose_from_directions(noisy)
    assert _all_legal(back)
    ours = retarget.direction_errors_deg(noisy, back)
    truth = retarget.direction_errors_deg(noisy, poses)
    sq = lambda e: np.sum(np.sin(np.deg2rad(e) / 2) ** 2, axis=(1, 2))  # the solver's squared chords
    assert np.all(sq(ours) <= sq(truth) + 1e-5)
    assert np.median(truth) > 2.0  # the noise is real: the truth no longer fits exactly


def test_any_directions_give_a_legal_pose():
    """Random unit directions, most unreachable (arms behind the back, across the body): the answer
    is still within every joint and coupled limit, never outside what the robot may be sent."""
    rng = np.random.default_rng(2)
    d = rng.normal(size=(256, 2, 2, 3))
    back = retarget.robot_pose_from_directions(d, "anatomical")
    assert _all_legal(back) and np.isfinite(back).all()


def test_the_judge_scores_the_truth_zero_and_a_rotation_by_its_angle(poses):
    shown = _shown(poses[:32], "mirror")
    assert retarget.judge_score_deg(shown, poses[:32]).max() < 1e-3
    rng = np.random.default_rng(3)
    angle = np.deg2rad(rng.uniform(1, 60, size=(32, 2, 2)))
    axis = np.cross(shown, rng.normal(size=shown.shape))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    # Rodrigues about an axis perpendicular to the direction: it turns by exactly the angle
    turned = np.cos(angle)[..., None] * shown + np.sin(angle)[..., None] * np.cross(axis, shown)
    err = retarget.direction_errors_deg(turned, poses[:32])
    # float32 kinematics: a direction error of a few eps, i.e. about 1e-5 deg
    np.testing.assert_allclose(err, np.rad2deg(angle), atol=1e-3)
    np.testing.assert_allclose(retarget.judge_score_deg(turned, poses[:32]), np.rad2deg(angle).mean(axis=(1, 2)),
                               atol=1e-3)


def test_mirror_and_anatomical_differ_by_the_robots_mirror_image(poses):
    """Shown anatomically, the directions of a pose are those of its mirror image shown mirrored, so
    the two retargets are each other's mirror images (equal joints, arms swapped)."""
    shown = _shown(poses[:32], "anatomical")
    a = retarget.robot_pose_from_directions(shown, "anatomical")
    m = retarget.robot_pose_from_directions(shown, "mirror")
    swapped = np.concatenate([m[:, 5:], m[:, :5]], axis=1)
    np.testing.assert_allclose(retarget.direction_errors_deg(shown, a, "anatomical"),
                               retarget.direction_errors_deg(shown, swapped, "anatomical"), atol=1e-3)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((3, 2, 3)), "expected shape (B, 2, 2, 3)"),
    (np.full((1, 2, 2, 3), np.nan), "directions[0, 0, 0]: expected finite numbers"),
    (np.zeros((1, 2, 2, 3)), "nonzero length"),
    ("not numbers", "numeric array"),
])
def test_bad_directions_are_one_line_errors(bad, message):
    with pytest.raises(InputError) as info:
        retarget.robot_pose_from_directions(bad)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_bad_mode_and_pose_are_one_line_errors(poses):
    shown = _shown(poses[:2], "mirror")
    with pytest.raises(InputError, match="mode: expected one of mirror, anatomical"):
        retarget.robot_pose_from_directions(shown, "sideways")
    with pytest.raises(InputError, match=r"robot_pose_deg: expected finite numbers of shape \(2, 10\)"):
        retarget.judge_score_deg(shown, poses[:3])
    nan = poses[:2].copy()
    nan[0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        retarget.judge_score_deg(shown, nan)


def test_the_peer_answers_the_pose_from_its_directions_and_rest_when_nobody_was_found(poses):
    """``eval.peer.peer_poses`` reads ``pose_dirs`` keys (12 numbers: both arms' upper arm and forearm
    directions): the exact directions of legal poses give them back (NMAE8 under 0.5%, the round
    trip's measured median being 1e-5 deg), and a zero or non-finite key (nobody found) gives the
    robot's rest pose, never a made-up one."""
    from eval.metrics import nmae
    from eval.peer import peer_poses

    keys = _shown(poses[:40], "mirror").reshape(40, 12)
    got = peer_poses(keys)
    assert got.shape == (40, 10) and _all_legal(got)
    assert float(np.mean(np.asarray(nmae(jnp.asarray(got), jnp.asarray(poses[:40]))))) < 0.005
    from robots.icub.sim import rest_pose

    rest = rest_pose()
    nobody = np.stack([np.zeros(12), np.full(12, np.nan)])
    np.testing.assert_array_equal(peer_poses(nobody), np.stack([rest, rest]))
    assert _all_legal(peer_poses(nobody))  # the live system's rest, within every limit
    np.testing.assert_array_equal(peer_poses(np.stack([keys[0], np.zeros(12)]))[0], got[0])
