"""External facts pinned with literal numbers, not with the project's own tables.

1. The iCub arm kinematics: iKin's ``iCubArm`` DH tables, hardware v1 (robotology's iKin library,
   ``iCubArm::allocate("left"/"right")``), written out here as literals. An independent float64
   NumPy chain built from them is the reference for the project's JAX kinematics
   (``robots.icub.arm_points``) and for MuJoCo's sites, bodies and joint axes in the committed
   ``icub.xml`` / ``scene.xml``. A test that built its reference from ``robots/icub/constants.py``
   could not see a wrong number there: the MJCF is generated from the same table.
2. The VAE's KL on its test split, against a float64 NumPy reference computed from the trained
   checkpoint's own parameters (encoder re-implemented here), and a bound derived from the data the
   VAE is trained on (both latent dimensions must carry information).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from robots.icub import arm_points
from robots.icub import constants as C
from robots.icub.model import load_model

# ---------------------------------------------------------------------------------------------
# iKin iCubArm, hardware v1. Standard DH: each link is Rz(q + offset) Tz(d) Tx(a) Rx(alpha).
# Rows: torso pitch, torso roll, torso yaw (held at 0), shoulder pitch, shoulder roll, shoulder yaw,
# elbow, wrist prosup, wrist pitch, wrist yaw. Columns: a [mm], d [mm], alpha [deg], offset [deg].

IKIN_V1_LEFT = (
    (32.0, 0.0, 90.0, 0.0),
    (0.0, -5.5, 90.0, -90.0),
    (23.3647, -143.3, -90.0, 105.0),
    (0.0, 107.74, -90.0, 90.0),
    (0.0, 0.0, 90.0, -90.0),
    (15.0, 152.28, -90.0, 75.0),
    (-15.0, 0.0, 90.0, 0.0),
    (0.0, 137.3, 90.0, -90.0),
    (0.0, 0.0, 90.0, 90.0),
    (62.5, -16.0, 0.0, 0.0),
)
IKIN_V1_RIGHT = (
    (32.0, 0.0, 90.0, 0.0),
    (0.0, -5.5, 90.0, -90.0),
    (-23.3647, -143.3, 90.0, -105.0),
    (0.0, -107.74, 90.0, -90.0),
    (0.0, 0.0, -90.0, -90.0),
    (-15.0, -152.28, -90.0, -105.0),
    (15.0, 0.0, 90.0, 0.0),
    (0.0, -137.3, 90.0, -90.0),
    (0.0, 0.0, 90.0, 90.0),
    (62.5, 16.0, 0.0, 180.0),
)
IKIN_V1 = {"left": IKIN_V1_LEFT, "right": IKIN_V1_RIGHT}
# The base transform H0 of both chains: root frame (origin on the torso-pitch axis, z up,
# x backward, +y toward the robot's right) -> the frame before link 0.
IKIN_H0 = ((0.0, -1.0, 0.0, 0.0), (0.0, 0.0, -1.0, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
# Shoulder centre, elbow, wrist, hand: the origins of the frames after links 3, 6, 7 and 9 (0-based).
POINTS = {"shoulder": 3, "elbow": 6, "wrist": 7, "hand": 9}
REACH_M = sum(abs(a) + abs(d) for a, d, _, _ in IKIN_V1_LEFT) / 1000.0
"""Sum of all link lengths (0.71 m): no frame origin is farther than this from the root."""
N_LINKS = 10
F64 = float(np.finfo(np.float64).eps)
F32 = float(np.finfo(np.float32).eps)


def _link(a_mm, d_mm, alpha_deg, theta_deg):
    """Rz(theta) Tz(d) Tx(a) Rx(alpha), as the product of the four elementary motions (float64)."""
    t, al = np.deg2rad(theta_deg), np.deg2rad(alpha_deg)
    rz = np.array([[np.cos(t), -np.sin(t), 0, 0], [np.sin(t), np.cos(t), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    tz = np.eye(4)
    tz[2, 3] = d_mm
    tx = np.eye(4)
    tx[0, 3] = a_mm
    rx = np.array([[1.0, 0, 0, 0], [0, np.cos(al), -np.sin(al), 0], [0, np.sin(al), np.cos(al), 0], [0, 0, 0, 1]])
    return rz @ tz @ tx @ rx


def ikin_frames(q_deg, side):
    """(10, 4, 4) frames root <- frame after link i, translations in metres, torso at 0."""
    theta = np.concatenate([np.zeros(3), np.asarray(q_deg, np.float64)])
    h = np.array(IKIN_H0)
    out = []
    for i, (a, d, alpha, offset) in enumerate(IKIN_V1[side]):
        h = h @ _link(a, d, alpha, theta[i] + offset)
        f = h.copy()
        f[:3, 3] /= 1000.0
        out.append(f)
    return np.stack(out)


def ikin_points(q_deg, side):
    """(4, 3) shoulder centre, elbow, wrist, hand [m]."""
    f = ikin_frames(q_deg, side)
    return np.stack([f[i, :3, 3] for i in POINTS.values()])


# A few poses of each arm [deg] (joints 0-6, YARP order): the DH zero (arms down, elbow straight:
# below iCub_SIM's elbow limit, but a fine pose for the chain), then poses within iCub_SIM's limits:
# the home pose, arm forward, arm raised sideways with the elbow bent, a twisted forearm, two corners.
POSES_DEG = np.array([
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    [-25.0, 20.0, 0.0, 50.0, 0.0, 0.0, 0.0],
    [-90.0, 10.0, 0.0, 20.0, 0.0, 0.0, 0.0],
    [-30.0, 90.0, 45.0, 90.0, 0.0, -45.0, 20.0],
    [-60.0, 40.0, -30.0, 100.0, 80.0, -80.0, -15.0],
    [10.0, 160.8, 80.0, 106.0, -90.0, 0.0, 40.0],
    [-95.0, 0.0, -37.0, 15.5, 90.0, -90.0, -20.0],
])
# A float64 chain of 10 links: each link's rotation entries and translation are 3-term dot
# products and trig values (a few roundings each), compounded over the links, scaled by the reach.
TOL64_M = 8 * N_LINKS * F64 * REACH_M


def test_ikin_reference_reproduces_the_derived_rest_geometry():
    """The literal table's own consequences at q = 0 (arms hanging down): shoulder centre at
    (-10.8, -/+110.1, 175.3) mm (the left arm at y < 0), upper arm 152.28 mm, forearm 137.3 mm,
    wrist centre to palm 64.5 mm (sqrt(62.5^2 + 16^2)); elbow and wrist straight below the shoulder."""
    tol_mm = TOL64_M * 1000.0
    for side, sign in (("left", -1.0), ("right", 1.0)):
        s, e, w, h = ikin_points(np.zeros(7), side) * 1000.0
        np.testing.assert_allclose(s, [-10.8, sign * 110.1, 175.3], atol=0.05)  # given to 0.1 mm
        np.testing.assert_allclose(np.linalg.norm(e - s), 152.28, rtol=0, atol=tol_mm)
        np.testing.assert_allclose(np.linalg.norm(w - e), 137.3, rtol=0, atol=tol_mm)
        np.testing.assert_allclose(np.linalg.norm(h - w), np.hypot(62.5, 16.0), rtol=0, atol=tol_mm)
        np.testing.assert_allclose(np.linalg.norm(h - w), 64.5, atol=0.05)  # given to 0.1 mm
        np.testing.assert_allclose(e[:2], s[:2], rtol=0, atol=tol_mm)
        np.testing.assert_allclose(w[:2], s[:2], rtol=0, atol=tol_mm)
        assert s[2] > e[2] > w[2] > h[2]  # hanging down


def test_project_dh_tables_are_ikin_v1():
    np.testing.assert_array_equal(np.asarray(C.DH_LEFT), np.array(IKIN_V1_LEFT))
    np.testing.assert_array_equal(np.asarray(C.DH_RIGHT), np.array(IKIN_V1_RIGHT))
    np.testing.assert_array_equal(np.asarray(C.H0), np.array(IKIN_H0))
    assert C.POINT_LINKS == tuple(POINTS.values()) and C.POINT_NAMES == tuple(POINTS)


@pytest.mark.parametrize("side", C.SIDES)
def test_arm_points_equal_the_ikin_chain(side):
    rng = np.random.default_rng(11)
    q = np.concatenate([POSES_DEG, rng.uniform(C.LIMITS_DEG[:, 0], C.LIMITS_DEG[:, 1], (5, 7))])
    ref = np.stack([ikin_points(x, side) for x in q])
    with jax.enable_x64(True):
        got = np.asarray(arm_points(jnp.asarray(q, jnp.float64), side))
    assert got.dtype == np.float64 and got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= TOL64_M, np.max(np.abs(got - ref))
    # float32: the same chain with float32 roundings (the angle itself is rounded too: at most
    # 180 deg in radians, |dq| <= pi * eps32, times the reach).
    got32 = np.asarray(arm_points(jnp.asarray(q, jnp.float32), side), np.float64)
    tol32 = 8 * N_LINKS * F32 * REACH_M + N_LINKS * np.pi * F32 * REACH_M
    assert np.max(np.abs(got32 - ref)) <= tol32, np.max(np.abs(got32 - ref))


def test_pose_points_read_the_ten_numbers_right_arm_first():
    """The paper's pose: right arm joints 0-4, then left arm joints 0-4; the wrists (joints 5, 6)
    at iCub_SIM's home, 0 deg. ``pose_points`` gives (right, left) x (shoulder, elbow, wrist, hand)."""
    from robots.icub.kinematics import pose_points, pose_to_arm

    rng = np.random.default_rng(13)
    lim = C.LIMITS_DEG[:5]
    pose = np.concatenate([rng.uniform(lim[:, 0], lim[:, 1], (6, 5)) for _ in range(2)], -1)
    with jax.enable_x64(True):
        right, left = (np.asarray(x) for x in pose_to_arm(jnp.asarray(pose)))
        got = np.asarray(pose_points(jnp.asarray(pose)))
    np.testing.assert_array_equal(right, np.concatenate([pose[:, :5], np.zeros((6, 2))], -1))
    np.testing.assert_array_equal(left, np.concatenate([pose[:, 5:], np.zeros((6, 2))], -1))
    assert got.shape == (6, 2, 4, 3)
    for i, p in enumerate(pose):
        q_right, q_left = np.r_[p[:5], 0.0, 0.0], np.r_[p[5:], 0.0, 0.0]
        assert np.max(np.abs(got[i, 0] - ikin_points(q_right, "right"))) <= TOL64_M
        assert np.max(np.abs(got[i, 1] - ikin_points(q_left, "left"))) <= TOL64_M


# The MJCF writes every body position and quaternion with 12 significant digits: each of the 10
# fixed transforms is off by at most 5e-12 (relative, position; radians, rotation), which moves a
# frame origin by at most that times the reach; MuJoCo's own float64 chain adds TOL64_M.
TOL_MJCF_M = 2 * N_LINKS * 5e-12 * REACH_M + TOL64_M


def _mujoco_frames(model, side, q_deg):
    """Root-frame positions of the arm's sites, and its joints' anchors and axes, from MuJoCo C."""
    data = mujoco.MjData(model)
    for j, name in enumerate(C.ARM_JOINTS):
        data.qpos[model.joint(f"{side}_{name}").qposadr[0]] = np.deg2rad(q_deg[j])
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)  # joint anchors and axes (xanchor, xaxis)
    root = model.body("root").id
    r, p = data.xmat[root].reshape(3, 3), data.xpos[root]

    def local(x):
        return (np.asarray(x) - p) @ r

    sites = np.stack([local(data.site_xpos[model.site(f"{side}_{n}").id]) for n in POINTS])
    anchors = np.stack([local(data.xanchor[model.joint(f"{side}_{n}").id]) for n in C.ARM_JOINTS])
    axes = np.stack([data.xaxis[model.joint(f"{side}_{n}").id] @ r for n in C.ARM_JOINTS])
    bodies = {n: local(data.xpos[model.body(f"{side}_{n}_link").id]) for n in C.ARM_JOINTS}
    return sites, anchors, axes, bodies


@pytest.mark.parametrize("scene", [False, True], ids=["icub.xml", "scene.xml"])
def test_mujoco_model_follows_the_ikin_chain(scene):
    """Sites (shoulder, elbow, wrist, hand), joint anchors and axes (joint j turns about z of the
    frame after link 2 + j), and body origins of MuJoCo's model equal the literal chain."""
    model = load_model(scene=scene)
    for side in C.SIDES:
        for q in POSES_DEG:
            f = ikin_frames(q, side)
            sites, anchors, axes, bodies = _mujoco_frames(model, side, q)
            assert np.max(np.abs(sites - ikin_points(q, side))) <= TOL_MJCF_M
            for j, name in enumerate(C.ARM_JOINTS):
                frame = f[2 + j]
                assert np.max(np.abs(anchors[j] - frame[:3, 3])) <= TOL_MJCF_M, (side, name)
                assert np.max(np.abs(bodies[name] - frame[:3, 3])) <= TOL_MJCF_M, (side, name)
                assert np.max(np.abs(axes[j] - frame[:3, 2])) <= TOL_MJCF_M / REACH_M, (side, name)


# ---------------------------------------------------------------------------------------------
# The VAE's KL


@pytest.fixture(scope="module")
def small_vae(tmp_path_factory):
    """The VAE trained as ``train-vae`` trains it (default model and hyper-parameters, 10 epochs) on
    1,800 synthetic poses (one smooth parameter per arm; 1,500 train / 300 test), its metrics as
    ``train.vae.evaluate`` reports them, and its checkpoint folder (``params.npz``, ``config.json``)."""
    from oneshot import vae
    from train import vae as T

    ds = T.synthetic_pose_dataset(1800, seed=1, arm_dim=1)
    cfg, tcfg = T.default_model_config(), T.TrainConfig()
    train, test = T.split_dataset(ds, tcfg.test_fraction, tcfg.seed)
    res = T.train_vae(train, test, cfg, tcfg)
    metrics = T.evaluate(cfg, tcfg, res.params, test, n_prior=1000, seed=tcfg.seed)
    out = vae.save_checkpoint(tmp_path_factory.mktemp("vae"), cfg, res.params)
    return out, metrics, ds, test


def _numpy_encoder(out):
    """The checkpoint's encoder in float64 NumPy: Dense -> ReLU -> ... -> Dense, output (mu, logvar);
    and the fan-in summed over its layers."""
    from helpers import checkpoint_f64

    cfg, p, mid, half = checkpoint_f64(out)
    layers = len(cfg["encoder_widths"]) + 1
    m = cfg["latent_dim"]

    def encode(q_deg):
        x = (np.asarray(q_deg, np.float64) - mid) / half
        for i in range(layers):
            x = x @ p[f"encoder/Dense_{i}/kernel"] + p[f"encoder/Dense_{i}/bias"]
            if i < layers - 1:
                x = np.maximum(x, 0.0)
        return x[:, :m], x[:, m:]

    return encode, cfg["n_joints"] + sum(cfg["encoder_widths"])


def test_vae_test_kl_equals_a_numpy_reference_and_uses_both_latents(small_vae):
    """The ``test_kl`` that ``train-vae`` reports is the mean KL(q(z|x) || N(0, I)) over the test
    split, recomputed here from the checkpoint's parameters; and no latent dimension collapsed."""
    out, metrics, ds, test = small_vae
    # The test split as train.vae documents it: a seeded permutation, its first round(N / 6) poses.
    n = len(ds.joints_deg)
    n_test = int(round(n / 6))
    test_idx = np.sort(np.random.default_rng(0).permutation(n)[:n_test])
    assert metrics["n_test"] == n_test
    np.testing.assert_array_equal(test.joints_deg, ds.joints_deg[test_idx])
    encode, fan_in = _numpy_encoder(out)
    mu, logvar = encode(ds.joints_deg[test_idx])
    # KL(N(mu, diag e^logvar) || N(0, I)) = 0.5 sum(mu^2 + e^logvar - 1 - logvar), per pose.
    terms = mu**2 + np.exp(logvar) - 1.0 - logvar
    per_pose = 0.5 * terms.sum(-1)
    ref = float(per_pose.mean())
    # The metric is float32: the encoder's dot products (fan-in summed over layers) and a mean over
    # n_test poses, each rounding at most eps32 of the largest per-pose magnitude.
    scale = float(np.max(0.5 * (mu**2 + np.exp(logvar) + 1.0 + np.abs(logvar)).sum(-1)))
    tol = F32 * (n_test + fan_in) * scale
    assert abs(metrics["test_kl"] - ref) <= tol, (metrics["test_kl"], ref, tol)
    # The data has one free parameter per arm, and a quarter of its poses move the two arms
    # independently (kind "different"): a latent dimension that carried nothing (its posterior the
    # prior: mu constant, sigma 1) could not reconstruct them. So each dimension must be
    # informative: its posterior means spread across the test poses by more than its posterior's own
    # variance (a signal-to-noise ratio above 1); a collapsed one has a ratio near 0.
    sig2 = np.exp(logvar)
    snr = mu.var(0) / sig2.mean(0)
    assert np.all(snr > 1.0), snr
