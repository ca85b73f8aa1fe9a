"""NMAE8 (the headline), NMAE10 and the per-joint error against a float64 NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import metrics
from oneshot.errors import InputError
from robots.icub import constants as C

LO, HI = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
MOVING = [0, 1, 2, 3, 5, 6, 7, 8]  # written out: right arm joints 0-3, left arm joints 0-3
# float32: each normalised error <= 1 rounds once in the difference and once in the division, and a
# mean of up to 10 of them adds at most 10 roundings
TOL = 12 * np.finfo(np.float32).eps


def _poses(rng, shape):
    return rng.uniform(LO, HI, shape + (10,)), rng.uniform(LO, HI, shape + (10,))


def test_moving_joints_are_all_but_prosup():
    assert metrics.MOVING_JOINTS.tolist() == MOVING
    assert metrics.ARM_POINT_JOINTS is metrics.MOVING_JOINTS
    assert not metrics.MOVING_JOINTS.flags.writeable


def test_nmae8_nmae10_and_joint_err_against_numpy():
    rng = np.random.default_rng(0)
    a, b = _poses(rng, (7, 30))
    per_joint = np.abs(a - b) / (HI - LO)
    m = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(a), jnp.asarray(b)).items()}
    assert set(m) == {"nmae8", "nmae10", "joint_err", "elbow_mm", "wrist_mm", "operational"}
    assert m["joint_err"].shape == (7, 30, 10) and m["nmae8"].shape == (7, 30)
    np.testing.assert_allclose(m["joint_err"], per_joint, rtol=0, atol=TOL)
    np.testing.assert_allclose(m["nmae8"], per_joint[..., MOVING].mean(-1), rtol=0, atol=TOL)
    np.testing.assert_allclose(m["nmae10"], per_joint.mean(-1), rtol=0, atol=TOL)
    np.testing.assert_allclose(metrics.nmae(a, b), m["nmae8"], rtol=0, atol=TOL)  # the default is NMAE8
    np.testing.assert_allclose(metrics.nmae10(a, b), m["nmae10"], rtol=0, atol=TOL)
    np.testing.assert_allclose(metrics.nmae(a, b, [3, 8]), per_joint[..., [3, 8]].mean(-1), rtol=0, atol=TOL)
    with jax.enable_x64(True):  # float64 in, float64 out: equal to float64 rounding
        n8 = np.asarray(metrics.nmae(jnp.asarray(a), jnp.asarray(b)))
        assert n8.dtype == np.float64
        np.testing.assert_allclose(n8, per_joint[..., MOVING].mean(-1), rtol=4 * np.finfo(float).eps)


def test_prosup_changes_nmae10_not_nmae8():
    rng = np.random.default_rng(1)
    a, b = _poses(rng, (40,))
    turned = a.copy()
    turned[:, [4, 9]] = rng.uniform(LO[[4, 9]], HI[[4, 9]], (40, 2))
    m, t = (metrics.pose_metrics(jnp.asarray(x), jnp.asarray(b)) for x in (a, turned))
    np.testing.assert_array_equal(np.asarray(t["nmae8"]), np.asarray(m["nmae8"]))
    change10 = np.abs(np.asarray(t["nmae10"]) - np.asarray(m["nmae10"]))
    ref = np.abs(((np.abs(turned - b) - np.abs(a - b))[:, [4, 9]] / (HI - LO)[[4, 9]]).sum(-1)) / 10
    np.testing.assert_allclose(change10, ref, rtol=0, atol=2 * TOL)
    assert np.sum(ref > 4 * TOL) >= 38  # (the two prosup changes may nearly cancel in a pose or two)
    # prosup exact, the rest wrong: NMAE10 is 8/10 of NMAE8 (the reason NMAE8 is the headline)
    held = b.copy()
    held[:, MOVING] = a[:, MOVING]
    np.testing.assert_allclose(np.asarray(metrics.nmae10(jnp.asarray(b), jnp.asarray(held))),
                               0.8 * np.asarray(metrics.nmae(jnp.asarray(b), jnp.asarray(held))), rtol=0, atol=TOL)


def test_operational_uses_nmae8():
    """Poses whose moving joints sit at 4.5% of their ranges but whose prosups are far off: NMAE8
    4.5% (operational), NMAE10 far above 5%; and 5.5% on the moving joints is never operational."""
    b = np.tile((LO + HI) / 2.0, (2, 1))
    a = b.copy()
    a[0, MOVING] += 0.045 * (HI - LO)[MOVING]
    a[1, MOVING] += 0.055 * (HI - LO)[MOVING]
    a[:, [4, 9]] = LO[[4, 9]]  # half a range away
    m = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(a), jnp.asarray(b)).items()}
    np.testing.assert_allclose(m["nmae8"], [0.045, 0.055], rtol=0, atol=TOL)
    assert np.all(m["nmae10"] > 0.13)
    np.testing.assert_array_equal(m["operational"], [1.0, 0.0])


def test_pose_metrics_jit_and_bad_shapes():
    rng = np.random.default_rng(2)
    a, b = _poses(rng, (5,))
    jitted = jax.jit(metrics.pose_metrics)(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    eager = metrics.pose_metrics(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32))
    tol_mm = 2 * 8 * 10 * np.finfo(np.float32).eps * 710.0  # two float32 chains of 10 links, 710 mm reach
    for k in eager:
        np.testing.assert_allclose(np.asarray(jitted[k]), np.asarray(eager[k]), rtol=0,
                                   atol=tol_mm if k.endswith("_mm") else 2 * TOL)
    g = jax.grad(lambda x: metrics.nmae(x, jnp.asarray(b, jnp.float32)).sum())(jnp.asarray(a, jnp.float32))
    sign = np.sign(a - b) / (HI - LO) / 8
    sign[:, [4, 9]] = 0.0  # prosup does not enter NMAE8
    # each element: the cotangent 1/8 (exact) times sign (exact) over the joint's range: at most
    # three float32 roundings, no reduction
    np.testing.assert_allclose(np.asarray(g), sign, rtol=4 * np.finfo(np.float32).eps, atol=0)
    with pytest.raises(InputError, match="pose"):
        metrics.nmae(jnp.zeros((3, 8)), jnp.zeros((3, 8)))
