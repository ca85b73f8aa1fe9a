"""The simulated examiner: MJCF body, JAX kinematics against MuJoCo, imitation accuracy and noise,
conditions (splits, levels, serialisation)."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from oneshot.errors import InputError
from robots.examiner import constants as E
from robots.examiner import conditions as K
from robots.examiner.imitate import noisy_hinges_batch, perturb, solve_batch, targets_batch
from robots.examiner.kinematics import arm_points, arm_vectors, to_anatomical, to_hinges
from robots.examiner.mjcf import XML_PATH, examiner_xml
from robots.icub import constants as C

NOISE = 3.0
N = 2048
CHUNK = 64
"""Batched library calls take CHUNK rows, as ``World`` makes them: each compiles once per session."""


def _robot_poses(n, seed):
    """Random robot poses within iCub_SIM's joint and coupled shoulder limits: (n, 10) float32."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1], size=(20 * n, 10))
    ok = C.within_limits(p[:, :5]) & C.within_limits(p[:, 5:])
    assert ok.sum() >= n
    return p[ok][:n].astype(np.float32)


def _chunked(fn, *arrays):
    """Apply ``fn`` CHUNK rows at a time (the last chunk padded by repeating its first row)."""
    n = len(arrays[0])
    outs = []
    for k in range(0, n, CHUNK):
        part = [a[k:k + CHUNK] for a in arrays]
        m = len(part[0])
        part = [jnp.concatenate([a, jnp.repeat(a[:1], CHUNK - m, 0)]) for a in part]
        out = fn(*part)
        outs.append([np.asarray(o)[:m] for o in (out if isinstance(out, tuple) else (out,))])
    res = [np.concatenate(c) for c in zip(*outs)]
    return res[0] if len(res) == 1 else tuple(res)


def _solve(poses, mode):
    return _chunked(lambda p: solve_batch(p, mode), jnp.asarray(poses))


def _noisy(q, keys, noise):
    return _chunked(lambda a, k: noisy_hinges_batch(a, k, jnp.float32(noise)), jnp.asarray(q), keys)


_hinges = jax.jit(jax.vmap(jax.vmap(to_hinges)))
_anatomical = jax.jit(jax.vmap(jax.vmap(to_anatomical)))
_vectors = jax.jit(jax.vmap(arm_vectors, in_axes=(0, None)), static_argnums=1)


@pytest.fixture(scope="module")
def poses():
    return _robot_poses(N, 0)


def _angle_deg(a, b, line=False):
    c = np.sum(a * b, -1)
    return np.degrees(np.arccos(np.clip(np.abs(c) if line else c, -1.0, 1.0)))


def _set_examiner(model, data, q_deg, prefix=""):
    for i, side in enumerate(E.SIDES):
        for j, name in enumerate(E.ARM_JOINTS):
            data.qpos[model.joint(f"{prefix}{side}_{name}").qposadr[0]] = np.deg2rad(q_deg[i, j])


def test_committed_xml_is_the_generators_output():
    assert XML_PATH.read_text() == examiner_xml()


def test_model_loads_and_steps_with_no_mujoco_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    _set_examiner(model, data, rng.uniform(E.RANGES_DEG[:, 0], E.RANGES_DEG[:, 1], (2, 5)))
    start = data.qpos.copy()
    for _ in range(500):
        mujoco.mj_step(model, data)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    assert np.all(np.isfinite(data.qpos))
    # Gravity-compensated and damped: the arms hold the pose they were put in.
    assert np.max(np.abs(data.qpos - start)) < np.deg2rad(0.5)


def test_proportions_are_drillis_and_contini():
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    h = E.NOMINAL_STATURE_M
    z = {n: data.site(n).xpos[2] / h for n in ("left_shoulder", "left_elbow", "left_wrist", "left_hand")}
    np.testing.assert_allclose(z["left_shoulder"], 0.818, atol=1e-6)
    np.testing.assert_allclose(z["left_elbow"], 0.818 - 0.186, atol=1e-6)  # 0.632H: D&C's 0.630H
    np.testing.assert_allclose(z["left_wrist"], 0.818 - 0.186 - 0.146, atol=1e-6)  # D&C's 0.485H
    np.testing.assert_allclose(z["left_hand"], 0.818 - 0.186 - 0.146 - 0.108, atol=1e-6)
    np.testing.assert_allclose(data.site("eyes").xpos[2] / h, 0.936, atol=1e-6)
    # Outer edges of the hanging upper arms span the shoulder width; the hair tops out at ~H.
    ua = model.geom("left_upper_arm")
    np.testing.assert_allclose(2 * (data.geom("left_upper_arm").xpos[1] + ua.size[0]) / h, 0.259, atol=1e-6)
    tops = [data.geom(g).xpos[2] + model.geom(g).size[2] for g in ("head", "hair")]
    assert 0.995 < max(tops) / h < 1.015


def test_jax_kinematics_matches_mujoco():
    model = mujoco.MjModel.from_xml_path(str(XML_PATH))
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    worst = 0.0
    for _ in range(20):
        q = rng.uniform(E.HINGE_RANGES_DEG[:, 0], E.HINGE_RANGES_DEG[:, 1], (2, 5))
        _set_examiner(model, data, q)
        mujoco.mj_kinematics(model, data)
        for i, side in enumerate(E.SIDES):
            sites = np.stack([data.site(f"{side}_{p}").xpos for p in ("shoulder", "elbow", "wrist", "hand")])
            worst = max(worst, np.abs(sites - np.asarray(arm_points(q[i], side))).max())
            palm = data.geom(f"{side}_hand").xmat.reshape(3, 3)[:, 1]
            worst = max(worst, 1 - abs(palm @ np.asarray(arm_vectors(q[i], side))[2]))
    assert worst < 2e-6


def test_hinges_and_anatomical_coordinates_round_trip():
    rng = np.random.default_rng(2)
    q = jnp.asarray(rng.uniform(E.RANGES_DEG[:, 0], E.RANGES_DEG[:, 1], (500, 5)), jnp.float32)
    hinges = jax.vmap(to_hinges)(q)
    back = np.asarray(jax.vmap(to_anatomical)(hinges))
    err = np.abs((back - np.asarray(q) + 180) % 360 - 180)
    assert err.max() < 1e-3
    # Pure abduction to 90 deg: the rotation hinge and the axial rotation agree (no Codman offset);
    # flexion 90 then abduction 90 ends lateral with a 90 deg axial offset.
    v = np.asarray(to_anatomical(jnp.array([0.0, 90.0, 25.0, 90.0, 0.0])))
    np.testing.assert_allclose(v[2], 25.0, atol=1e-4)
    v = np.asarray(to_anatomical(jnp.array([90.0, 90.0, 0.0, 90.0, 0.0])))
    np.testing.assert_allclose(abs(v[2]), 90.0, atol=1e-3)


def test_mirror_and_anatomical_sides_follow_the_geometry():
    """Robot's right arm raised sideways (+y root = robot's right): the mirroring examiner raises
    its LEFT arm toward its left (+y of its frame), the anatomical one its RIGHT arm to its right."""
    pose = np.array([C.REST_DEG[:5].tolist() * 2], np.float32)
    pose[0, :5] = (0.0, 90.0, 0.0, 15.5, 0.0)
    for mode, side, sign in (("mirror", "left", 1.0), ("anatomical", "right", -1.0)):
        q, viol = _solve(pose, mode)
        h = np.asarray(_hinges(jnp.asarray(q)))
        i = E.SIDES.index(side)
        assert viol[0, i] == 0.0
        u = np.asarray(arm_vectors(h[0, i], side))[0]
        assert sign * u[1] > 0.95  # lateral, toward that arm's own side
        other = np.asarray(arm_vectors(h[0, 1 - i], E.SIDES[1 - i]))[0]
        assert other[2] < -0.5  # the other arm stays low (the robot's rest arm)


@pytest.mark.parametrize("mode", ["mirror", "anatomical"])
def test_zero_noise_matches_robot_directions_within_1_deg_when_reachable(poses, mode):
    q, viol = _solve(poses, mode)
    targets = _chunked(lambda p: targets_batch(p, mode), jnp.asarray(poses))
    hinges = np.asarray(_hinges(jnp.asarray(q)))
    for i, side in enumerate(E.SIDES):
        got = np.asarray(_vectors(jnp.asarray(hinges[:, i]), side))
        ok = viol[:, i] == 0
        assert ok.mean() > 0.8  # most robot poses are humanly reachable
        assert _angle_deg(got[ok, 0], targets[ok, i, 0]).max() < 1.0  # upper arm
        assert _angle_deg(got[ok, 1], targets[ok, i, 1]).max() < 1.0  # forearm
        assert _angle_deg(got[ok, 2], targets[ok, i, 2], line=True).max() < 1.0  # palm axis


def test_imitation_stays_within_human_ranges_and_is_seeded(poses):
    q, _ = _solve(poses, "mirror")
    keys = jax.random.split(jax.random.key(0), N)
    hinges = _noisy(q, keys, 10.0)
    anat = np.asarray(_anatomical(jnp.asarray(hinges)))
    lo, hi = E.RANGES_DEG[:, 0], E.RANGES_DEG[:, 1]
    assert np.all((anat >= lo - 1e-3) & (anat <= hi + 1e-3))
    np.testing.assert_array_equal(hinges[:CHUNK], _noisy(q[:CHUNK], keys[:CHUNK], 10.0))
    other = _noisy(q[:CHUNK], jax.random.split(jax.random.key(1), CHUNK), 10.0)
    assert np.median(np.abs(other - hinges[:CHUNK])) > 2.0


def test_noise_statistics_match_the_stated_noise():
    n = 20000
    mid = jnp.asarray(E.RANGES_DEG.mean(axis=1), jnp.float32)
    keys = jax.random.split(jax.random.key(3), n)
    noisy = np.asarray(jax.vmap(lambda k: perturb(mid, k, NOISE))(keys)) - np.asarray(mid)
    np.testing.assert_allclose(noisy.std(axis=0), NOISE, rtol=0.03)
    assert np.all(np.abs(noisy.mean(axis=0)) < 4 * NOISE / np.sqrt(n))
    # Normal, not just the right variance: 68.3% within one sigma, 95.4% within two.
    np.testing.assert_allclose(np.mean(np.abs(noisy) < NOISE), 0.683, atol=0.01)
    np.testing.assert_allclose(np.mean(np.abs(noisy) < 2 * NOISE), 0.954, atol=0.005)


def test_direction_noise_is_the_joint_noise_carried_through_the_kinematics(poses):
    """The mean squared error of the upper arm and forearm directions (radians) equals the
    first-order prediction sigma^2 * |d(direction)/d(coordinates)|_F^2 within 10%."""
    q, viol = _solve(poses, "mirror")
    lo, hi = E.RANGES_DEG[:, 0], E.RANGES_DEG[:, 1]
    keep = (viol[:, 1] == 0) & np.all((q[:, 1] > lo + 4 * NOISE) & (q[:, 1] < hi - 4 * NOISE), -1)
    assert keep.sum() > 300
    clean = np.array(q[:, 1])
    clean[~keep] = E.RANGES_DEG.mean(axis=1)

    def dirs(a):
        return arm_vectors(to_hinges(a), "left")[:2]

    @jax.jit
    def measure(clean, key):
        jac = jax.vmap(jax.jacfwd(dirs))(clean)  # (n, 2, 3, 5) per degree
        predicted = NOISE**2 * jnp.sum(jac**2, axis=(2, 3))
        keys = jax.random.split(key, (8, len(clean)))
        noisy = jax.vmap(jax.vmap(perturb, in_axes=(0, 0, None)), in_axes=(None, 0, None))(clean, keys, NOISE)
        err = jax.vmap(jax.vmap(dirs))(noisy) - jax.vmap(dirs)(clean)
        return predicted, jnp.mean(jnp.sum(err**2, -1), axis=0)

    predicted, measured = (np.asarray(x)[keep] for x in measure(jnp.asarray(clean), jax.random.key(10)))
    np.testing.assert_allclose(measured.mean(0), predicted.mean(0), rtol=0.1)
    # In degrees: flexion moves the upper arm by cos(abduction) per degree, abduction by 1, so its
    # RMS direction error lies between sigma and sqrt(2) sigma.
    rms_upper = np.degrees(np.sqrt(measured[:, 0].mean()))
    assert 0.95 * NOISE < rms_upper < 1.05 * np.sqrt(2) * NOISE


# -- conditions ---------------------------------------------------------------------------------

def _hue_bin(rgb, bins=12):
    import colorsys

    return int(colorsys.rgb_to_hsv(*rgb)[0] * 360 // (360 / bins))


def test_conditions_are_seeded_and_the_splits_have_disjoint_palettes():
    a = K.sample_conditions("train", 40, seed=5)
    assert a == K.sample_conditions("train", 40, seed=5)
    assert a != K.sample_conditions("train", 40, seed=6)
    b = K.sample_conditions("test", 40, seed=5)
    for cond, parity in [(c, 0) for c in a] + [(c, 1) for c in b]:
        for field in ("shirt_rgb", "trousers_rgb", "backdrop_rgb", "floor_rgb"):
            rgb = getattr(cond, field)
            if max(rgb) - min(rgb) > 0.02:  # hue is meaningful
                assert _hue_bin(rgb) % 2 == parity, (field, rgb)
        assert K.SKIN_TONES.index(cond.skin_rgb) % 2 == parity
        assert K.HAIR_COLOURS.index(cond.hair_rgb) % 2 == parity
    space = K.DEFAULT_SPACE
    for c in a + b:
        assert space.distance_m[0] <= c.distance_m <= space.distance_m[1]
        assert all(abs(x) <= space.camera_tilt_deg for x in c.camera_tilt_deg)
    assert {c.backdrop for c in a} == set(K.SPLIT_BACKDROPS["train"])
    assert {c.backdrop for c in b} == set(K.SPLIT_BACKDROPS["test"])


def test_levels_change_what_they_name():
    base = K.sample_conditions("test", 1, seed=1)[0]
    assert K.perturb(base, "same", 0) is base
    mild = K.perturb(base, "mild", 0)
    strong = K.perturb(base, "strong", 0)
    mild_fields = {"light_azimuth_deg", "light_elevation_deg", "light_intensity", "ambient",
                   "distance_m", "lateral_m", "camera_shift_m", "camera_tilt_deg"}
    strong_fields = mild_fields | {"shirt_rgb", "trousers_rgb", "sleeves", "backdrop", "backdrop_rgb",
                                   "floor_rgb", "stature_m", "build"}
    for variant, allowed in ((mild, mild_fields), (strong, strong_fields)):
        changed = {f.name for f in dataclasses.fields(base) if getattr(variant, f.name) != getattr(base, f.name)}
        assert changed <= allowed
        assert len(changed) >= len(allowed) - 3  # (sleeves/backdrop may be redrawn equal)
        assert variant.split == base.split and variant.skin_rgb == base.skin_rgb
    assert abs(mild.distance_m - base.distance_m) <= K.DEFAULT_SPACE.mild_distance_m + 1e-9
    assert _hue_bin(strong.shirt_rgb) % 2 == 1  # still the test palette


def test_conditions_are_hashable_and_round_trip_through_json():
    import json

    c = K.sample_conditions("train", 3, seed=2)
    assert len({*c, *c}) == 3
    back = [K.Condition.from_dict(json.loads(json.dumps(x.to_dict()))) for x in c]
    assert back == c
    with pytest.raises(InputError, match="condition.distance_m"):
        K.Condition.from_dict({**c[0].to_dict(), "distance_m": 9.0})
    with pytest.raises(InputError, match="unknown field 'colour'"):
        K.Condition.from_dict({"colour": 1})
    with pytest.raises(InputError, match="split"):
        K.sample_conditions("val", 2)
    with pytest.raises(InputError, match="level"):
        K.perturb(c[0], "huge", 0)
