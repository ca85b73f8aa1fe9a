"""iCub kinematics: JAX DH FK against an independent NumPy DH chain, MuJoCo C and MJX."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from robots.icub import arm_frames, arm_points, constants as C, mirror_pose, point_jacobian, pose_points
from robots.icub.mjcf import SCENE_PATH, XML_PATH, icub_xml, scene_xml
from robots.icub.model import ArmIndex, arms_to_qpos, load_model, mjx_site_points_fn, site_points


def _rot_z(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _rot_x(t):
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def _trans(x=0.0, z=0.0):
    h = np.eye(4)
    h[0, 3], h[2, 3] = x, z
    return h


def reference_points(q_deg, side):
    """Independent NumPy DH chain: the product of elementary motions, link by link, in mm."""
    theta = np.concatenate([np.zeros(3), q_deg])
    h = C.H0.copy()
    origins = []
    for i, (a, d, alpha, off) in enumerate(C.DH[side]):
        h = h @ _rot_z(np.deg2rad(theta[i] + off)) @ _trans(z=d) @ _trans(x=a) @ _rot_x(np.deg2rad(alpha))
        origins.append(h[:3, 3] / 1000.0)
    return np.stack([origins[i] for i in C.POINT_LINKS])


REACH_M = 0.71
"""The arm's reach from the root (shoulder offset + upper arm + forearm + hand), metres."""


def chain_bound(dtype, links=10):
    """Rounding bound of a point at the end of a kinematic chain of ``links`` links in ``dtype``:
    a few roundings per link (a rotation and a translation), each relative to the reach."""
    return 8 * links * float(np.finfo(dtype).eps) * REACH_M


def random_arm(rng, n):
    lo, hi = C.LIMITS_DEG[:, 0], C.LIMITS_DEG[:, 1]
    return rng.uniform(lo, hi, size=(n, 7))


@pytest.mark.parametrize("side", C.SIDES)
def test_fk_matches_numpy_dh_float64_and_float32(side):
    q = random_arm(np.random.default_rng(0), 200)
    ref = np.stack([reference_points(x, side) for x in q])
    with jax.enable_x64(True):
        got64 = np.asarray(jax.jit(arm_points, static_argnums=1)(jnp.asarray(q, jnp.float64), side))
    assert got64.dtype == np.float64
    assert np.max(np.abs(got64 - ref)) < 1e-9
    got32 = np.asarray(jax.jit(arm_points, static_argnums=1)(jnp.asarray(q, jnp.float32), side))
    assert got32.dtype == np.float32
    assert np.max(np.abs(got32 - ref)) <= chain_bound(np.float32)


def test_known_point_and_mirror_symmetry():
    zero = np.zeros(7)
    np.testing.assert_allclose(np.asarray(arm_points(zero, "right"))[0], [-0.01082, 0.11012, 0.1753], atol=2e-5)
    q = random_arm(np.random.default_rng(1), 100)
    right = np.asarray(arm_points(q, "right"))
    left = np.asarray(arm_points(q, "left"))
    np.testing.assert_allclose(left, right * np.array([1, -1, 1]), rtol=0, atol=2 * chain_bound(np.float32))
    # Upper arm, forearm lengths are the DH lengths whatever the pose: in float64, where two chain
    # ends each within chain_bound(float64) per coordinate give a length within 2 sqrt(3) of it
    with jax.enable_x64(True):
        right64 = np.asarray(arm_points(jnp.asarray(q, jnp.float64), "right"))
    assert right64.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(right64[:, 2] - right64[:, 1], axis=-1), 0.1373, rtol=0,
                               atol=2 * np.sqrt(3) * chain_bound(np.float64))
    # Prosup does not move the wrist point.
    q2 = q.copy()
    q2[:, 4] = -q2[:, 4]
    np.testing.assert_allclose(np.asarray(arm_points(q2, "right"))[:, :3], right[:, :3], rtol=0,
                               atol=2 * chain_bound(np.float32))


def test_mirror_pose_mirrors_both_arms_in_dh_and_mujoco():
    """mirror_pose(p) puts every arm point at the mirror (y -> -y) of p's point on the other arm, in
    the DH kinematics (float64, within two chain ends' rounding) and in MuJoCo's model; and mirroring
    twice gives the pose back exactly. A pose whose arms differ must change (the exchange is real)."""
    rng = np.random.default_rng(5)
    right, left = random_arm(rng, 200), random_arm(rng, 200)
    pose = np.concatenate([right[:, :5], left[:, :5]], 1).astype(np.float32)  # the exchange is exact
    mirrored = np.asarray(mirror_pose(pose))
    assert np.array_equal(np.asarray(mirror_pose(mirrored)), pose)
    assert np.all(np.abs(mirrored - pose).max(1) > 1.0)
    flip_y = np.array([1.0, -1.0, 1.0])
    with jax.enable_x64(True):
        pts = np.asarray(pose_points(jnp.asarray(pose, jnp.float64)))  # (N, 2, 4, 3)
        got = np.asarray(pose_points(jnp.asarray(mirrored, jnp.float64)))
    np.testing.assert_allclose(got, pts[:, ::-1] * flip_y, rtol=0, atol=2 * chain_bound(np.float64))
    model = load_model(scene=False)
    rest = np.broadcast_to(C.REST_DEG[5:7], (len(pose), 2))
    arms = lambda p: [np.concatenate([p[:, s:s + 5], rest], 1) for s in (0, 5)]  # noqa: E731
    mj, mj_mirrored = (site_points(model, arms_to_qpos(model, *arms(p))) for p in (pose, mirrored))
    # MuJoCo's model agrees with the DH points within 1e-6 m (test above): twice that here
    np.testing.assert_allclose(mj_mirrored, mj[:, ::-1] * flip_y, rtol=0, atol=2e-6)


def test_any_batch_shape_and_frames_are_rotations():
    q = random_arm(np.random.default_rng(2), 12).reshape(3, 4, 7)
    pts = arm_points(q, "left")
    assert pts.shape == (3, 4, 4, 3)
    frames = np.asarray(arm_frames(q, "left"), dtype=np.float64)
    r = frames[..., :3, :3]
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_jacobian_matches_finite_differences():
    q = random_arm(np.random.default_rng(3), 5)
    with jax.enable_x64(True):
        q64 = jnp.asarray(q, jnp.float64)
        jac = np.asarray(point_jacobian(q64, "right", "wrist"))
        eps = 1e-6
        for j in range(7):
            dq = np.zeros(7)
            dq[j] = eps
            fd = (np.asarray(arm_points(q64 + dq, "right"))[:, 2] - np.asarray(arm_points(q64 - dq, "right"))[:, 2]) / (2 * eps)
            np.testing.assert_allclose(jac[..., j], fd, atol=1e-8)


@pytest.mark.parametrize("side", C.SIDES)
def test_elbow_wrist_jacobian_equals_autodiff(side):
    """The one-pass geometric Jacobian (IK's) equals jax.jacfwd of the FK, per radian, for every
    number of leading joints up to 5; its points are the FK's elbow and wrist."""
    from robots.icub.kinematics import elbow_wrist_jacobian

    q = random_arm(np.random.default_rng(7), 6).reshape(2, 3, 7)
    with jax.enable_x64(True):
        q64 = jnp.asarray(q, jnp.float64)
        fk = np.asarray(arm_points(q64, side))
        per_deg = np.stack([np.asarray(point_jacobian(q64, side, p)) for p in ("elbow", "wrist")], -3)
        for n in (1, 4, 5):
            pts, jac = (np.asarray(x) for x in elbow_wrist_jacobian(q64, side, n_joints=n))
            assert pts.shape == (2, 3, 2, 3) and jac.shape == (2, 3, 2, 3, n)
            # float64 chains of 10 links (a few roundings each) over a 0.71 m reach; per radian
            # from per degree multiplies the error by 180 / pi
            tol = chain_bound(np.float64)
            np.testing.assert_allclose(pts, fk[..., 1:3, :], rtol=0, atol=tol)
            np.testing.assert_allclose(jac, np.rad2deg(per_deg[..., :n]), rtol=0, atol=tol * 180 / np.pi)
    # the wrist's pitch and yaw come after both points: asking for their columns is an error
    for n in (0, 6, 7):
        with pytest.raises(ValueError, match="n_joints must be an integer 1..5"):
            elbow_wrist_jacobian(q, side, n_joints=n)


def test_generated_mjcf_files_are_current():
    assert XML_PATH.read_text() == icub_xml()
    assert SCENE_PATH.read_text() == scene_xml()


@pytest.fixture(scope="module")
def configs():
    rng = np.random.default_rng(4)
    return random_arm(rng, 1000), random_arm(rng, 1000)


def test_mujoco_sites_equal_dh_fk(configs):
    right, left = configs
    model = load_model(scene=False)
    qpos = arms_to_qpos(model, right, left)
    mj = site_points(model, qpos)
    with jax.enable_x64(True):
        fk_r = np.asarray(arm_points(jnp.asarray(right), "right"))
        fk_l = np.asarray(arm_points(jnp.asarray(left), "left"))
    assert np.max(np.abs(mj[:, 0] - fk_r)) < 1e-6
    assert np.max(np.abs(mj[:, 1] - fk_l)) < 1e-6


def test_mjx_kinematics_vmapped_equals_mujoco(configs):
    right, left = configs
    model = load_model(scene=False)
    qpos = arms_to_qpos(model, right, left)
    mj = site_points(model, qpos)
    got = np.asarray(mjx_site_points_fn(model)(jnp.asarray(qpos, jnp.float32)))
    assert got.shape == mj.shape
    # MJX in float32 along the kinematic tree (every body of the model) against MuJoCo in float64
    assert np.max(np.abs(got - mj)) <= chain_bound(np.float32, links=model.nbody)


def test_joint_ranges_and_actuators_follow_icub_sim():
    model = load_model(scene=True)
    idx = ArmIndex.of(model)
    for side in C.SIDES:
        for j, name in enumerate(C.ARM_JOINTS):
            jnt = model.joint(f"{side}_{name}")
            np.testing.assert_allclose(np.rad2deg(jnt.range), C.LIMITS_DEG[j], atol=1e-9)
            np.testing.assert_allclose(np.rad2deg(model.actuator_ctrlrange[idx.ctrl[side][j]]), C.LIMITS_DEG[j], atol=1e-9)
    for side in C.SIDES:
        cam = model.camera(f"{side}_eye")
        assert np.isclose(cam.fovy[0], 50.0, atol=1e-3)
        assert tuple(model.cam_resolution[cam.id]) == (C.CAMERA_WIDTH, C.CAMERA_HEIGHT)


def test_scene_steps_one_second_without_warnings():
    model = load_model(scene=True)
    data = mujoco.MjData(model)
    data.qpos[:] = arms_to_qpos(model, C.REST_DEG, C.REST_DEG)
    data.ctrl[:] = data.qpos[model.actuator_trnid[:, 0]]
    for _ in range(int(1.0 / model.opt.timestep)):
        mujoco.mj_step(model, data)
    assert all(w.number == 0 for w in data.warning), [(i, w.number) for i, w in enumerate(data.warning)]
    assert np.all(np.isfinite(data.qpos))


def test_mjx_steps_scene_without_nan():
    from mujoco import mjx

    model = load_model(scene=True)
    mx = mjx.put_model(model)
    rng = np.random.default_rng(5)
    qpos = jnp.asarray(arms_to_qpos(model, random_arm(rng, 1)[0], random_arm(rng, 1)[0]), jnp.float32)
    d = mjx.make_data(mx).replace(qpos=qpos, ctrl=qpos[jnp.asarray(model.actuator_trnid[:, 0])])
    # Compiled at LLVM -O0 without its expensive passes: the same XLA program in about half the
    # compile time (its last bits may round otherwise, e.g. where -O2 would fuse a multiply-add);
    # what is tested is that the step stays finite and advances time, not its speed or its last bits.
    step = jax.jit(mjx.step).lower(mx, d).compile({"xla_backend_optimization_level": 0,
                                                     "xla_llvm_disable_expensive_passes": True})
    for _ in range(50):
        d = step(mx, d)
    assert np.all(np.isfinite(np.asarray(d.qpos))) and np.all(np.isfinite(np.asarray(d.qvel)))
    assert float(d.time) > 0.09


def test_position_actuators_hold_commanded_poses():
    model = load_model(scene=True)
    idx = ArmIndex.of(model)
    rng = np.random.default_rng(6)
    errors = []
    probe = mujoco.MjData(model)
    while len(errors) < 20:
        right, left = random_arm(rng, 1)[0], random_arm(rng, 1)[0]
        probe.qpos[:] = arms_to_qpos(model, right, left)
        mujoco.mj_forward(model, probe)
        if probe.ncon:  # a target inside the body cannot be reached: not a test of the servo
            continue
        data = mujoco.MjData(model)
        data.qpos[:] = arms_to_qpos(model, C.REST_DEG, C.REST_DEG)
        target = arms_to_qpos(model, right, left)
        data.ctrl[:] = target[model.actuator_trnid[:, 0]]
        for _ in range(int(2.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
        for side in C.SIDES:
            errors.append(np.rad2deg(np.abs(data.qpos[idx.qpos[side]] - target[idx.qpos[side]])))
    errors = np.concatenate(errors)
    assert errors.max() < 0.5, errors.max()


def test_coupled_constraints():
    assert not C.coupled_violations(C.IK_SEED_DEG).any()
    # The arm pressed against the torso: roll below 26.42 - 0.0427 yaw.
    v = C.coupled_violations(np.array([-30.0, 10.0, 0.0, 50.0, 0.0]))
    assert v[3] and v.sum() == 1
    # |prosup| <= 302.5 - 2.5 elbow: elbow 100 leaves 52.5 deg of prosup.
    assert C.coupled_violations(np.array([-30.0, 40.0, 0.0, 100.0, 60.0]))[5]
    assert not C.coupled_violations(np.array([-30.0, 40.0, 0.0, 100.0, 50.0])).any()
    assert C.within_limits(np.array([-30.0, 40.0, 0.0, 100.0, 50.0, 0, 0]))
    assert not C.within_limits(np.array([-30.0, 40.0, 0.0, 120.0, 0.0, 0, 0]))
