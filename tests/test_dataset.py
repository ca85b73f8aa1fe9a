"""IK (FABRIK on the DH chain under limits) and the natural-pose dataset."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot.errors import InputError
from robots.icub import arm_points, constants as C, ik
from robots.icub.collision import CollisionChecker
from train import dataset as ds


def _random_reachable(n, seed=0):
    rng = np.random.default_rng(seed)
    q4 = rng.uniform(C.LIMITS_DEG[:4, 0], C.LIMITS_DEG[:4, 1], (4 * n, 4))
    q7 = ik.arm_q7(q4)
    q7 = q7[C.within_limits(q7)][:n]
    return q7, np.asarray(arm_points(jnp.asarray(q7, jnp.float32), "right"))[:, 2]


BATCH = 256
"""Targets per IK batch in these tests: one size, so the solver compiles once per side for all of them."""


def test_ik_solves_known_reachable_targets():
    q7, targets = _random_reachable(BATCH)
    q, err, ok = ik.solve(targets, "right", restarts=True)
    assert ok.mean() >= 0.99, ok.mean()
    assert np.median(err) < 1e-4
    assert C.within_limits(ik.arm_q7(q), tol=1e-3).all()
    # The wrist really is where the solver says.
    wrist = np.asarray(arm_points(jnp.asarray(ik.arm_q7(q), jnp.float32), "right"))[:, 2]
    np.testing.assert_allclose(np.linalg.norm(wrist - targets, axis=-1), err, atol=2e-5)


def test_ik_mirror_symmetry_and_single_target_jit():
    _, targets = _random_reachable(BATCH, seed=1)
    qr, er, _ = ik.solve(targets, "right")
    ql, el, _ = ik.solve(targets * np.array([1, -1, 1]), "left")
    np.testing.assert_allclose(qr, ql, atol=1e-2)
    q1, e1 = jax.jit(ik.solve_one, static_argnums=(1, 2))(jnp.asarray(targets[0]), "right", ik.IKConfig())
    np.testing.assert_allclose(np.asarray(q1), qr[0], atol=1e-3)


def test_projection_lands_inside_all_constraints():
    rng = np.random.default_rng(2)
    q = rng.uniform(-200, 200, (2000, 4)).astype(np.float32)
    p = np.asarray(jax.vmap(ik.project_constraints)(jnp.asarray(q)))
    assert C.within_limits(ik.arm_q7(p), tol=1e-3).all()
    # Feasible points do not move.
    q7, _ = _random_reachable(200, seed=3)
    p = np.asarray(jax.vmap(ik.project_constraints)(jnp.asarray(q7[:, :4], jnp.float32)))
    assert np.abs(p - q7[:, :4]).max() < 0.01


def test_reach_shell_bounds_every_pose():
    shoulder, dmin, dmax = ds.reach_shell("right")
    q7, targets = _random_reachable(1000, seed=4)
    d = np.linalg.norm(targets - shoulder, axis=-1)
    assert d.min() >= dmin - 1e-5 and d.max() <= dmax + 1e-5


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    config = ds.DatasetConfig(step_mm=40.0, samples=3000, seed=1)
    path = tmp_path_factory.mktemp("ds") / "poses.npz"
    path, data, built = ds.ensure(config, path, progress=False)
    assert built
    return config, path, data


def test_grid_size_matches_paper():
    assert len(ds.grid_targets(ds.DatasetConfig())) == 141_423


def test_dataset_poses_are_legal_collision_free_and_consistent(small):
    config, path, data = small
    joints, kinds = data["joints_deg"].astype(np.float64), data["kind"]
    names = list(data["kind_names"])
    assert names == list(ds.KIND_NAMES)
    # Kinds with equal probability.
    frac = np.bincount(kinds, minlength=4) / len(kinds)
    assert np.all(np.abs(frac - 0.25) < 0.03), frac
    rest = C.IDLE_DEG[:5]
    right, left = joints[:, :5], joints[:, 5:]
    for side_joints, active_kinds in ((right, (1, 2, 3)), (left, (0, 2, 3))):
        active = np.isin(kinds, active_kinds)
        full = np.concatenate([side_joints, np.zeros((len(side_joints), 2))], 1)
        assert C.within_limits(full, tol=1e-3).all()  # idle arms too
        np.testing.assert_allclose(side_joints[~active], np.broadcast_to(rest, side_joints[~active].shape), atol=1e-4)
    sym = kinds == 2
    np.testing.assert_allclose(right[sym], left[sym], atol=1e-5)
    # Stored points are FK of stored joints.
    from robots.icub.kinematics import pose_points

    np.testing.assert_allclose(np.asarray(pose_points(joints)), data["points_m"], atol=1e-5)
    # No pose touches the body or the other arm.
    checker = CollisionChecker()
    wrist = np.zeros((len(joints), 2))
    rb, lb, arms = checker.contacts(np.concatenate([right, wrist], 1), np.concatenate([left, wrist], 1))
    assert not arms.any()
    assert not rb[np.isin(kinds, (1, 2, 3))].any() and not lb[np.isin(kinds, (0, 2, 3))].any()


def test_dataset_reachable_sets_land_within_tolerance(small):
    config, path, data = small
    for side in C.SIDES:
        err = data[f"reach_{side}_error_m"]
        assert len(err) > 100
        assert err.max() < config.tol_mm / 1000
        pts = data[f"reach_{side}_points_m"][:, 2]
        np.testing.assert_allclose(pts, data[f"reach_{side}_targets_m"], atol=1.05e-3)
    meta = ds.meta(data)
    assert meta["counts"]["right"]["reachable"] == meta["counts"]["left"]["reachable"]


def test_dataset_is_reused_when_settings_match(small):
    config, path, data = small
    mtime = path.stat().st_mtime_ns
    _, again, built = ds.ensure(config, path, progress=False)
    assert not built and path.stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(again["joints_deg"], data["joints_deg"])


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(step_mm=0.0), "grid step must be > 0"),
        (dict(step_mm=-5.0), "grid step must be > 0"),
        (dict(x_mm=(10.0, -10.0)), "x range [10.0, -10.0] mm is empty"),
        (dict(samples=0), "sample count must be > 0"),
    ],
)
def test_bad_settings_are_clear_errors(kwargs, message):
    with pytest.raises(InputError, match=message.replace("[", r"\[").replace("]", r"\]")):
        ds.DatasetConfig(**kwargs).validate()


def test_cli_unwritable_path_and_bad_file(tmp_path, capsys):
    from scripts.cli import main

    bad = tmp_path / "file"
    bad.write_text("x")
    # through main, what `python -m scripts.cli` exits with (tests/test_cli_robot.py runs the process)
    assert main(["dataset", "--out", str(bad / "d.npz"), "--step-mm", "40", "--samples", "10"]) == 2
    err = capsys.readouterr().err
    assert "cannot create folder" in err, err
    corrupt = tmp_path / "c.npz"
    corrupt.write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        ds.load(corrupt)
