"""The robot at the mirror: the reflection's geometry against MuJoCo's own drawing, the mirror's
conditions, and the mirror game end to end (``oneshot mirror --quick``) with measured quality."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from oneshot.errors import InputError
from robots import mirror as R
from robots.icub import constants as C

LEFT_UP = np.concatenate([C.IDLE_DEG[:5], [-95.0, 40.0, 0.0, 20.0, 0.0]])
"""The right arm at rest, the left arm raised forward and out."""


@pytest.fixture(scope="module")
def world():
    with R.MirrorWorld() as w:
        yield w


def _body_pixels(world, seg: np.ndarray, body: str) -> np.ndarray:
    m = world.model
    ids = np.where(seg >= 0, m.geom_bodyid[np.maximum(seg, 0)], -1)
    ys, xs = np.nonzero(ids == m.body(body).id)
    return np.stack([xs, ys], 1).astype(float)


def test_reflection_is_an_involution_that_flips_the_side_of_the_plane():
    rng = np.random.default_rng(0)
    m, n = R.mirror_plane(R.MirrorCondition(yaw_deg=7, pitch_deg=-4), np.array([0.1, -0.2, 1.0]))
    assert np.linalg.norm(n) == pytest.approx(1.0)
    p = rng.normal(size=(50, 3))
    q = R.reflect_points(p, m, n)
    np.testing.assert_allclose(R.reflect_points(q, m, n), p, atol=1e-12)
    np.testing.assert_allclose((q - m) @ n, -((p - m) @ n), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), 2 * np.abs((p - m) @ n), atol=1e-12)


def test_the_left_arm_appears_on_the_left_of_what_the_robot_sees(world):
    """As in any mirror: the robot's raised left hand is on the left of its image (a person facing
    it raising their left hand would be on its right); the resting right hand lower and right."""
    seg = world.render(LEFT_UP, R.MirrorCondition(), segmentation=True)
    left = _body_pixels(world, seg, "left_wrist_yaw_link")
    right = _body_pixels(world, seg, "right_wrist_yaw_link")
    assert len(left) > 50 and len(right) > 50
    assert left[:, 0].mean() < C.CAMERA_WIDTH / 2 < right[:, 0].mean()
    assert left[:, 1].mean() < right[:, 1].mean()  # raised: higher in the image


@pytest.mark.parametrize("condition", [R.MirrorCondition(), R.MirrorCondition(distance_m=0.9, yaw_deg=5, pitch_deg=-4),
                                       R.MirrorCondition(distance_m=0.45, yaw_deg=-6, pitch_deg=6)])
@pytest.mark.parametrize("pose", [LEFT_UP, np.array([-60.0, 40.0, 10.0, 60.0, 0.0, -30.0, 70.0, -10.0, 40.0, 0.0])])
def test_a_reflected_hand_projected_by_the_eye_lands_on_the_drawn_hand(world, condition, pose):
    """Each hand's centre reflected across the mirror and projected with the eye camera's pinhole
    lands within 2 px of the centroid of the hand's pixels as MuJoCo draws them through the
    reflected camera (the hand is a few pixels across; its visible centroid can shift by about a
    pixel with the view)."""
    seg = world.render(pose, condition, segmentation=True)
    m = world.model
    checked = 0
    for side in C.SIDES:
        bid = m.body(f"{side}_wrist_yaw_link").id
        geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and m.geom_group[g] == 2]
        drawn = _body_pixels(world, seg, f"{side}_wrist_yaw_link")
        projected = world.project(world.data.geom_xpos[geoms], condition).mean(0)
        inside = 10 <= projected[0] <= C.CAMERA_WIDTH - 10 and 10 <= projected[1] <= C.CAMERA_HEIGHT - 10
        if not inside:  # out of the mirror's view: then it is not drawn either
            assert len(drawn) < 20, (side, projected, len(drawn))
            continue
        assert len(drawn) > 20, (side, projected)
        assert np.linalg.norm(projected - drawn.mean(0)) < 2.0, (side, projected, drawn.mean(0))
        checked += 1
    assert checked >= 1


def test_conditions_and_levels_change_what_they_name():
    a, b = R.sample_conditions("train", 3, 0), R.sample_conditions("test", 3, 0)
    assert a != b and R.sample_conditions("test", 3, 0) == b
    base = b[0]
    rng = np.random.default_rng(1)
    assert R.perturb(base, "same", rng) == base
    dirty = R.perturb(base, "dirty", rng)
    assert dirty.smudge > 0 and dirty.distance_m == base.distance_m and dirty.wall_rgb == base.wall_rgb
    tilt = R.perturb(base, "tilt", rng)
    assert 3 <= abs(tilt.yaw_deg) <= 6 and tilt.tint == base.tint
    assert R.perturb(base, "distance", rng).distance_m != base.distance_m
    with pytest.raises(InputError, match="mirror level 'foggy'"):
        R.perturb(base, "foggy", rng)
    with pytest.raises(InputError, match="mirror distance_m 3"):
        R.MirrorCondition(distance_m=3)


def test_a_dirty_mirror_changes_the_picture_not_the_geometry(world):
    clean = R.MirrorCondition()
    dirty = R.MirrorCondition(tint=(0.85, 0.9, 1.0), smudge=0.7, seed=3)
    a, b = world.render(LEFT_UP, clean), world.render(LEFT_UP, dirty)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 3
    np.testing.assert_array_equal(world.render(LEFT_UP, clean, segmentation=True),
                                  world.render(LEFT_UP, dirty, segmentation=True))


def test_the_spec_refuses_bad_sizes():
    from eval.mirror import MirrorSpec

    with pytest.raises(InputError, match="each must be in 0..teach"):
        MirrorSpec(counts=(5, 100)).validate()
    with pytest.raises(InputError, match="at least 2"):
        MirrorSpec(bases=1).validate()


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from scripts.cli import main

    out = tmp_path_factory.mktemp("mirror")
    assert main(["mirror", "--quick", "--out", str(out)]) == 0
    return out, json.loads((out / "mirror.json").read_text())


@pytest.mark.slow
def test_oneshot_mirror_quick_writes_its_results_and_figures(quick_run):
    out, s = quick_run
    for name in ("mirror_game.png", "mirror_curves.png"):
        assert (out / name).stat().st_size > 20_000
    assert s["settle"]["max_error_deg"] <= 0.5 + 1e-9  # every pair stored after the encoders settled
    r = s["heads"]["pixels"]
    assert r["self"]["levels"] == list(R.LEVELS) and len(r["self"]["mean"]) == len(s["spec"]["counts"])
    assert s["run"]["settings"]["MirrorSpec"]["bases"] == 2


def test_self_imitation_at_the_mirror_learns(quick_run):
    """Measured quality (the pixel stand-in for F, 2 mirror rooms): at level ``same`` the error
    falls as mirror pairs are taught, and with all 14 it is well under the mean pose's on the person
    (the same test poses); the mirror alone does not teach the person (above the mean pose)."""
    _, s = quick_run
    r = s["heads"]["pixels"]
    same = [row[0] for row in r["self"]["mean"]]
    assert same[-1] < same[0] - 3.0
    assert same[-1] < 0.6 * r["mean_pose"]["mean"][0]
    assert r["transfer"]["mean"][0] > r["mean_pose"]["mean"][0] - 1.0
    ex = r["examiner"]["mean"]
    assert ex[-1][0] < ex[1][0]  # examiner pairs teach the person


def test_play_sim_mirror_teaches_itself_then_answers_the_examiner(tmp_path):
    """``oneshot play --sim --mirror``: every pair stored at the mirror on the robot's own signal (the
    simulated audio never whistles), one mode change, then USE answers the examiner's poses."""
    from eval import play
    from scripts.cli import main

    whistled = []
    original = play.SimulatedAudio.whistle
    play.SimulatedAudio.whistle = lambda self, kind: whistled.append(kind) or original(self, kind)
    try:
        assert main(["play", "--sim", "--quick", "--mirror", "--extractor", "pixels", "--out", str(tmp_path / "p")]) == 0
    finally:
        play.SimulatedAudio.whistle = original
    s = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert s["pairs"] == 5 and s["short_whistles"] == 5 and s["long_whistles"] == 1 and not s["errors"]
    assert s["answers"] > 0 and whistled == []
    assert (tmp_path / "p" / "play.gif").stat().st_size > 10_000
    from scripts.cli import main as again

    assert again(["play", "--camera", "0", "--mirror", "--out", str(tmp_path / "q")]) == 2  # --mirror needs --sim


def test_the_vectorised_games_equal_each_game_played_alone():
    """``eval.mirror.games`` (vmap over base conditions and masks, one compilation) against each
    game played by itself: equal to float32 rounding, whatever order either sums in.

    The memory is the paper's rule (dot product over d = n^(1/3) = 2), so the bound is derived: a
    logit q.k / d of n = 8 unit-normal features (|q||k| ~ 8) rounds by at most n u |q||k| / d ~ 2e-6
    (u = 6e-8), which moves a softmax weight, and so the answer and its NMAE8 (here ~0.14, far from
    0), by ~4e-6 relative at most: under 1e-5. (A cosine memory at temperature 0.05 would multiply
    that by 1/0.05: no derived 1e-5 bound for it.)"""
    import jax.numpy as jnp

    from eval import session
    from eval.metrics import nmae
    from eval.mirror import MirrorSpec, games
    from eval.trials import memory_method

    rng = np.random.default_rng(0)
    spec = MirrorSpec(bases=2, poses=10, teach=6, counts=(2, 6), examiner_counts=(0, 3), extractor="pixels",
                      memory="paper")
    B, L, K, n, m = 2, 3, 10, 8, 2
    mirror, person = rng.normal(size=(B, L, K, n)).astype(np.float32), rng.normal(size=(B, L, K, n)).astype(np.float32)
    latents = rng.normal(size=(K, m)).astype(np.float32)
    w = rng.normal(size=(m, 10)).astype(np.float32)
    g = lambda z: 30.0 * jnp.tanh(z @ w)  # a stand-in generator: latents -> 10 angles [deg]
    shown = np.asarray(g(jnp.asarray(latents)))
    out = games(spec, mirror, person, latents, shown, g)
    method = memory_method(session.memory_config(6, n, m, spec.memory))
    for b in range(B):
        for i, k in enumerate(spec.counts):
            valid = jnp.arange(6) < k
            lat = method(jnp.asarray(mirror[b, 0, :6]), jnp.asarray(latents[:6]), jnp.asarray(mirror[b, :, 6:]), valid)
            want = np.asarray(nmae(g(lat), jnp.asarray(shown[6:])[None]).mean(-1))
            np.testing.assert_allclose(out["self"][b, i], want, rtol=1e-5)
    assert out["self"].shape == (B, 2, L) and out["mixed"].shape == (B, 2, L)
    assert np.all(np.isnan(out["examiner"][:, 0])) and np.all(np.isfinite(out["examiner"][:, 1]))


def test_a_mirror_the_robot_cannot_see_itself_in_is_a_one_line_error(world):
    with pytest.raises(InputError, match=r"base 0 level tilt: the robot does not see itself in the mirror .*"
                                         r"distance_m 2, yaw_deg 20, pitch_deg 20"):
        world.check_in_view(LEFT_UP, R.MirrorCondition(distance_m=2.0, yaw_deg=20, pitch_deg=20), "base 0 level tilt")
    world.check_in_view(LEFT_UP, R.MirrorCondition(), "base 0 level same")  # in view: no error
    with pytest.raises(InputError, match=r"mirror yaw_deg 25: expected -20..20 deg"):
        R.MirrorCondition(yaw_deg=25)
    with pytest.raises(InputError, match=r"mirror pitch_deg -30: expected -20..20 deg"):
        R.MirrorCondition(pitch_deg=-30)
    with pytest.raises(InputError, match="mirror smudge 2"):
        R.MirrorCondition(smudge=2)


def test_a_pose_that_does_not_settle_is_skipped_and_never_stored():
    """With no time to settle every pose times out: each is said and none stored, and the game
    refuses to run on fewer poses than it was asked for."""
    from eval.mirror import MirrorSpec, check_settled, settle

    shown = np.array([LEFT_UP, np.concatenate([C.IDLE_DEG[:5], C.IDLE_DEG[:5]])])
    arms, secs, err, ok = settle(shown, settle_deg=0.5, settle_s=0.01)
    assert not ok[0] and err[0] > 0.5  # 0.01 s is far too short to raise the arm
    arms, secs, err, ok = settle(shown, settle_deg=0.5, settle_s=6.0)
    assert ok.all() and err.max() <= 0.5
    said = []
    spec = MirrorSpec(bases=2, poses=2, teach=1, counts=(1,), examiner_counts=(0, 1), extractor="pixels")
    with pytest.raises(InputError, match=r"1 of 2 poses did not settle within --settle-s 0.01"):
        check_settled(dataclasses.replace(spec, settle_s=0.01), np.array([False, True]), said.append)
    assert said == ["mirror: pose 0 did not settle within 0.01 s (to 0.5 deg); skipped"]


def test_pose_keys_find_the_robot_from_its_own_silhouette(world):
    """BlazePose's arm directions on the reflection, its square from the robot's own silhouette:
    (N, 12) keys, unit directions where a skeleton is found, zeros where not; found in most of a
    handful of poses (58% of the full run's mirror images)."""
    from eval.mirror import MirrorSpec
    from eval.mirror_keys import MirrorKeys

    feats = MirrorKeys(MirrorSpec(heads=("pose_dirs",)).validate())
    assert feats.needs_masks
    poses = [LEFT_UP, np.concatenate([C.IDLE_DEG[:5], C.IDLE_DEG[:5]]),
             np.array([-60.0, 40.0, 10.0, 60.0, 0.0, -30.0, 70.0, -10.0, 40.0, 0.0])]
    c = R.MirrorCondition()
    images = np.stack([world.render(p, c) for p in poses])
    masks = np.stack([world.body_mask(p, c) for p in poses])
    keys = feats(images, masks=masks)["pose_dirs"]
    assert keys.shape == (3, 12)
    found = np.abs(keys).sum(1) > 0
    assert found.sum() >= 1 and feats.found == [found.mean()]
    np.testing.assert_allclose(np.linalg.norm(keys[found].reshape(-1, 4, 3), axis=-1), 1.0, atol=1e-5)
