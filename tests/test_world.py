"""The world and its renderer: the examiner is in view where a pinhole camera says, copies the
robot (measured in its own frame on MuJoCo), every condition renders, images are deterministic,
conditions change pixels and never the pose, perception can only get images, and the examiner's
hands are in the frame where the image and MuJoCo's own camera say."""

import ast
import copy
import dataclasses
import pathlib
import warnings

import cv2
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from oneshot.errors import InputError
from robots import scene
from robots.examiner import constants as E
from robots.examiner import conditions as K
from robots.examiner.imitate import targets_batch
from robots.icub import constants as C
from scripts.cli import main
from tests import figcheck
from tests.helpers import examiner_joints, recorded_examiner

ROOT = pathlib.Path(__file__).resolve().parents[1]
POSES = scene.CANONICAL_POSES[:4]


@pytest.fixture(scope="module")
def world():
    with scene.World(scene.WorldConfig(threads=2)) as w:
        yield w


def _still(**kw):
    """A condition without camera jitter or offsets, so geometry can be predicted exactly."""
    return dataclasses.replace(K.Condition(), **kw)


def test_world_model_compiles_and_steps_with_no_mujoco_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene.world_model.cache_clear()
        model = scene.world_model()
    data = mujoco.MjData(model)
    data.ctrl[:] = np.deg2rad(np.tile(C.REST_DEG, 2))
    for _ in range(300):
        mujoco.mj_step(model, data)
    assert [w.number for w in data.warning] == [0] * len(data.warning)
    assert np.all(np.isfinite(data.qpos))


def test_examiner_copies_in_its_own_frame_on_mujoco(world):
    """Zero noise, a tall examiner off to one side (so it is turned toward the robot): the arm
    directions MuJoCo computes, taken into the examiner's body frame, are the robot's mirrored
    directions within 1 deg for every reachable pose."""
    quiet = scene.World(scene.WorldConfig(threads=1, imitation=dataclasses.replace(
        world.config.imitation, noise_deg=0.0)))
    rng = np.random.default_rng(0)
    p = rng.uniform(C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1], (400, 10))
    poses = p[C.within_limits(p[:, :5]) & C.within_limits(p[:, 5:])][:8]
    hinges = examiner_joints(quiet, poses)
    quiet.close()
    cond = _still(stature_m=1.9, lateral_m=0.3, distance_m=1.7)
    model = copy.copy(scene.world_model())
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    scene.apply_condition(model, index, cond)
    padded = np.concatenate([poses, np.repeat(poses[:1], 64 - len(poses), 0)])  # one compiled shape
    targets = np.asarray(targets_batch(padded, "mirror"))[: len(poses)]
    worst = 0.0
    for b in range(len(poses)):
        scene.set_pose(model, data, index, np.broadcast_to(C.REST_DEG, (2, 7)), hinges[b])
        rot = data.xmat[index.ex_root].reshape(3, 3)  # world <- examiner frame
        for i, side in enumerate(E.SIDES):
            pts = [data.site(f"examiner/{side}_{n}").xpos @ rot for n in ("shoulder", "elbow", "wrist")]
            u, w = pts[1] - pts[0], pts[2] - pts[1]
            for got, want in ((u, targets[b, i, 0]), (w, targets[b, i, 1])):
                cos = got @ want / np.linalg.norm(got)
                if _reachable(hinges[b, i]):
                    worst = max(worst, np.degrees(np.arccos(min(1.0, cos))))
    assert worst < 1.0
    assert abs(scene.examiner_yaw(cond)) > 0.1  # the examiner was really turned


def test_arm_directions_are_the_drawn_examiners_on_mujoco(world):
    """Noise on, several takes and a turned examiner: ``World.arm_directions`` equals the upper-arm
    and forearm directions of the examiner MuJoCo poses for the same poses and takes, taken into the
    examiner's frame. Both are float32-exact kinematics of the same hinges, so the bound is float32
    rounding over the 5-joint chain (a few ulp of unit vectors), with a 100x margin: 1e-4."""
    rng = np.random.default_rng(3)
    p = rng.uniform(C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1], (200, 10))
    poses = p[C.within_limits(p[:, :5]) & C.within_limits(p[:, 5:])][:6]
    takes = np.arange(len(poses)) % 3
    got = world.arm_directions(poses, takes)
    assert got.shape == (len(poses), 2, 2, 3)
    hinges = examiner_joints(world, poses, takes)
    assert np.abs(hinges - examiner_joints(world, poses)).max() > 0.1  # the takes' noise really differs
    model = copy.copy(scene.world_model())
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    scene.apply_condition(model, index, _still(stature_m=1.6, lateral_m=-0.3, distance_m=1.9))
    for b in range(len(poses)):
        scene.set_pose(model, data, index, np.broadcast_to(C.REST_DEG, (2, 7)), hinges[b])
        rot = data.xmat[index.ex_root].reshape(3, 3)
        for i, side in enumerate(E.SIDES):
            pts = [data.site(f"examiner/{side}_{n}").xpos @ rot for n in ("shoulder", "elbow", "wrist")]
            for k, d in enumerate((pts[1] - pts[0], pts[2] - pts[1])):
                np.testing.assert_allclose(got[b, i, k], d / np.linalg.norm(d), atol=1e-4)
    assert world.arm_directions(poses[:0]).shape == (0, 2, 2, 3)


def _reachable(h):
    from robots.examiner.kinematics import to_anatomical

    a = np.asarray(to_anatomical(jnp.asarray(h, jnp.float32)))
    return np.all((a > E.RANGES_DEG[:, 0] + 1e-3) & (a < E.RANGES_DEG[:, 1] - 1e-3))


def _silhouette(world, cond, pose):
    img = world.render(pose[None], cond)[0]
    empty = world.empty([cond])[0]
    mask = np.any(np.abs(img.astype(int) - empty.astype(int)) > 12, axis=-1)
    return img, empty, mask


def test_examiner_fills_the_view_as_a_pinhole_camera_predicts(world):
    """Arms down, 2.3 m away, no jitter: the silhouette's top (hair), bottom (toes) and centre
    column are where the 320x240, fy = 257.34 px eye camera puts them, within 3 px."""
    d, h = 2.3, 1.75
    cond = _still(distance_m=d, stature_m=h)
    pose = np.array([0, 30, 0, 15.5, 0] * 2, float)
    _, _, mask = _silhouette(world, cond, pose)
    rows = np.nonzero(mask.any(axis=1))[0]
    eye = np.array([-0.0628, -0.034, C.ROOT_HEIGHT_M + 0.3408])
    f = C.CAMERA_FY
    top_z, top_x = (0.960 + 0.050) * h, -d - 0.002 * h  # hair top
    toe_x = -d + (0.152 - 0.035) * h  # front of the shoes, on the floor
    top = C.CAMERA_CY - f * (top_z - eye[2]) / (eye[0] - top_x)
    bottom = C.CAMERA_CY + f * eye[2] / (eye[0] - toe_x)
    assert abs(rows[0] - top) < 3 and abs(rows[-1] - bottom) < 3, (rows[0], top, rows[-1], bottom)
    legs = mask[int(bottom) - 40: int(bottom) - 20]
    cols = np.nonzero(legs.any(axis=0))[0]
    centre = C.CAMERA_CX + f * (0.0 - eye[1]) / (eye[0] + d)
    assert abs((cols[0] + cols[-1]) / 2 - centre) < 3
    # A person standing there covers a plausible part of the view: about 0.8 of its height.
    assert 0.7 < (rows[-1] - rows[0]) / C.CAMERA_HEIGHT < 0.9
    # Tilting the robot's gaze up by 8 deg moves the top where the rotated pinhole puts it.
    with scene.World(scene.WorldConfig(threads=1, gaze_pitch_deg=8.0)) as tilted:
        _, _, mask8 = _silhouette(tilted, cond, pose)
    above = np.arctan2(top_z - eye[2], eye[0] - top_x)
    top8 = C.CAMERA_CY - f * np.tan(above - np.deg2rad(8.0))
    assert abs(np.nonzero(mask8.any(axis=1))[0][0] - top8) < 3


def _examiner_box(cond, pose, world):
    """Pixel bounding box (u0, v0, u1, v1) of the examiner's geoms projected through the eye camera."""
    model = copy.copy(scene.world_model())
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    scene.apply_condition(model, index, cond)
    scene.set_pose(model, data, index, np.broadcast_to(C.REST_DEG, (2, 7)),
                   examiner_joints(world, pose[None])[0])
    cam = model.camera(world.config.camera).id
    pos, rot = data.cam_xpos[cam], data.cam_xmat[cam].reshape(3, 3)
    corners = []
    for g in index.ex_geoms:
        size = model.geom_size[g]
        half = {mujoco.mjtGeom.mjGEOM_CAPSULE: (size[0], size[0], size[1] + size[0])}.get(
            model.geom_type[g], size)
        local = np.array(np.meshgrid(*[(-h, h) for h in half])).reshape(3, -1).T
        corners.append(data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T)
    p = (np.concatenate(corners) - pos) @ rot  # camera frame: x right, y up, looking along -z
    u = C.CAMERA_CX + C.CAMERA_FX * p[:, 0] / -p[:, 2]
    v = C.CAMERA_CY - C.CAMERA_FY * p[:, 1] / -p[:, 2]
    return u.min(), v.min(), u.max(), v.max()


def test_every_randomised_condition_renders_with_the_examiner_visible(world):
    base = K.sample_conditions("train", 3, seed=1) + K.sample_conditions("test", 3, seed=1)
    levels = ("mild", "strong", "stranger", "mild", "strong", "stranger")
    conds = base + [K.perturb(c, lvl, 2) for c, lvl in zip(base, levels)]
    pose = np.tile(POSES[1], (len(conds), 1))
    imgs = world.render(pose, conds)
    empty = world.empty(conds)
    assert imgs.shape == (len(conds), 240, 320, 3) and imgs.dtype == np.uint8
    vv, uu = np.mgrid[0:240, 0:320] + 0.5
    for img, emp, cond in zip(imgs, empty, conds):
        # not blank: the examiner and the floor stand out of the backdrop, over half the picture or more
        figcheck.check_image(img, size=((240, 240), (320, 320)), min_ink=0.05, min_hues=1,
                             name=str(cond))
        changed = np.any(img != emp, axis=-1)
        u0, v0, u1, v1 = _examiner_box(cond, POSES[1], world)
        inside = (uu > u0 - 2) & (uu < u1 + 2) & (vv > v0 - 2) & (vv < v1 + 2)
        assert not np.any(changed & ~inside)  # nothing changes outside the examiner's region
        assert changed[inside].mean() > 0.1, cond  # and it is really there, in view (T-pose box)
        assert (min(u1, 320) - max(u0, 0)) * (min(v1, 240) - max(v0, 0)) > 0.1 * 320 * 240


def _eye_pixel(cond, point, world):
    """(u, v) pixel where the eye camera, under ``cond``, sees the world ``point`` (3,) [m]."""
    model = copy.copy(scene.world_model())
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    scene.apply_condition(model, index, cond)
    scene.set_pose(model, data, index, np.broadcast_to(C.REST_DEG, (2, 7)), np.zeros((2, E.N_JOINTS)))
    cam = model.camera(world.config.camera).id
    p = (np.asarray(point) - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)
    return C.CAMERA_CX + C.CAMERA_FX * p[0] / -p[2], C.CAMERA_CY - C.CAMERA_FY * p[1] / -p[2]


def _crowds(n: int, seed: int, perturb_seed: int, pose):
    """n training and n test conditions made crowds, the same without their bystander, and the pose
    for each."""
    rng = np.random.default_rng(perturb_seed)
    bases = K.sample_conditions("train", n, seed=seed) + K.sample_conditions("test", n, seed=seed)
    crowd = [K.perturb(c, "crowd", rng) for c in bases]
    alone = [dataclasses.replace(c, bystander=False) for c in crowd]
    return crowd, alone, np.tile(pose, (len(crowd), 1))


def test_a_crowd_shows_a_bystander_beside_the_examiner_who_hides_none_of_it(world):
    """Each crowd variant against the same condition without its bystander: every pixel of the
    examiner is the same (the bystander stands behind it), a real share of the picture away from
    them changes, around the pixel where the pinhole camera puts the bystander's hips and on its
    side of the examiner; and the room with nobody stays empty of both people."""
    crowd, alone, pose = _crowds(3, 7, 8, POSES[1])
    seen, unseen = world.render(pose, crowd), world.render(pose, alone)
    empty = world.empty(alone)
    np.testing.assert_array_equal(world.empty(crowd), empty)
    for c, a, b, e in zip(crowd, seen, unseen, empty):
        examiner = np.any(b != e, axis=-1)
        changed = np.any(a != b, axis=-1)
        assert examiner.mean() > 0.05  # the examiner is there
        np.testing.assert_array_equal(a[examiner], b[examiner])  # and none of it is hidden
        assert changed.mean() > 0.02, c  # the bystander is (all of ``changed`` lies off the examiner)
        near = cv2.dilate(examiner.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0
        assert (changed & ~near).mean() > 0.015, c  # and mostly over 5 px away from it
        feet, _ = scene.bystander_place(c)
        u, v = _eye_pixel(c, feet + (0.0, 0.0, 0.6 * c.bystander_stature_m), world)
        assert changed[round(v) - 2: round(v) + 3, round(u) - 2: round(u) + 3].all(), (c, u, v)
        cols = np.nonzero(changed.any(axis=0))[0].mean() - np.nonzero(examiner.any(axis=0))[0].mean()
        assert np.sign(cols) == np.sign(c.bystander_beside_m)  # image right = the robot's right


def test_the_true_silhouette_is_the_examiner_s_pixels_and_none_of_the_bystander_s(world):
    """``World.examiner_masks`` (MuJoCo's segmentation) against the pictures: alone in the room, it
    covers the pixels that differ from the empty room (all but antialiased edge pixels); in a
    crowd it is the same silhouette, and no pixel the bystander changed is in it."""
    crowd, alone, pose = _crowds(2, 5, 3, POSES[3])
    true_alone, true_crowd = world.examiner_masks(pose, alone), world.examiner_masks(pose, crowd)
    assert true_alone.shape == (len(alone), 240, 320) and true_alone.dtype == bool
    np.testing.assert_array_equal(true_crowd, true_alone)
    seen, unseen, empty = world.render(pose, crowd), world.render(pose, alone), world.empty(alone)
    for t, a, b, e in zip(true_alone, seen, unseen, empty):
        differs = np.any(b != e, axis=-1)
        assert t.mean() > 0.03 and np.mean(t & differs) / np.mean(t | differs) > 0.9
        assert not np.any(t & np.any(a != b, axis=-1))


def test_the_crop_finds_an_examiner_whose_shirt_matches_the_room(world):
    """A held-out condition of the quick benchmark (a dark purple shirt before a dark backdrop): the
    difference with the room breaks the examiner in two at the waist, and the largest piece is the
    legs, the same for every pose. With the parts joined (the default) the figure holds the examiner
    (found where the quick demo's default was the crop: its keys of this condition were all equal)."""
    from eval import benchmark as B
    from eval.crop_pictures import figure_quality
    from oneshot.person import CropConfig

    cond = B.base_conditions(B.DemoSpec.quick(), "test")[1]
    got = figure_quality(world, POSES, [cond], {"largest": CropConfig(join=0), "joined": CropConfig()}, len(POSES))
    # measured 0.82, 0.44, 0.82, 0.47: with the arms out or up, the legs alone are the largest piece
    assert np.sum(got["largest"]["recall"] < 0.5) >= 2
    # measured 0.82, 0.84, 0.82, 0.79 (the shirt's middle matches the backdrop: a hole in any mask
    # of differences) and precision 0.99
    assert np.all(got["joined"]["recall"] > 0.75) and np.all(got["joined"]["precision"] > 0.9)
    assert np.all(got["joined"]["recall"] >= got["largest"]["recall"])


def test_a_pose_named_by_an_id_is_copied_alike_whatever_its_last_bits(world):
    """Poses solved or decoded on another CPU differ in their last bits; by default the examiner's
    imprecision hashes those bits, so its copy changes entirely. A pool names its poses by id, and
    then one id gives one copy (and another id another)."""
    cond = _still()
    pose = np.array([[-40.0, 60.0, 20.0, 70.0, 0.0, -30.0, 40.0, 10.0, 50.0, 0.0]], np.float32)
    nudged = np.nextafter(pose, np.float32(np.inf))  # one float32 step up in every joint
    def changed(x, y, levels):  # share of pixels that differ by more than ``levels`` in some channel
        return np.mean(np.abs(x.astype(int) - y.astype(int)).max(axis=-1) > levels)

    # Another copy moves the arms by degrees: measured 2.6% of the pixels change by more than 8 levels
    # (another hash) and 3.2% (another id).
    assert changed(world.render(pose, cond)[0], world.render(nudged, cond)[0], 8) > 0.01
    ids = np.array([7])
    same, again = world.render(pose, cond, ids=ids)[0], world.render(nudged, cond, ids=ids)[0]
    assert changed(same, world.render(pose, cond, ids=np.array([8]))[0], 8) > 0.01
    # The same copy: the nudge still moves the examiner's solved joints by about one float32 step,
    # the geometry by ~1e-7 m, an antialiased edge pixel's coverage by ~1e-5 of a pixel, so a
    # pixel may round one level the other way (seen on one Xeon; bit-equal on one EPYC), no more.
    assert changed(same, again, 1) == 0 and changed(same, again, 0) < 1e-3
    masks = world.examiner_masks(pose, cond, ids=ids), world.examiner_masks(nudged, cond, ids=ids)
    assert np.mean(masks[0] != masks[1]) < 1e-3
    with pytest.raises(InputError, match="pose ids"):
        world.render(pose, cond, ids=np.array([1, 2]))


def test_the_absent_bystander_changes_no_pixel():
    """Drawn with the bystander's geoms in a hidden group or hidden under the floor (as every
    condition without one is): the same picture; with a bystander, the group switch shows it."""
    cv = scene._Canvas(160, 120, 0)
    try:
        base = K.sample_conditions("test", 1, seed=9)[0]
        crowd = K.perturb(base, "crowd", 9)
        out = []
        for cond in (base, crowd):
            for grouped in (False, True):
                cv.model.geom_group[cv.index.bystander.geoms] = 5 if grouped else 1
                cv.option.geomgroup[5] = 0
                scene.apply_condition(cv.model, cv.index, cond)
                scene.set_pose(cv.model, cv.data, cv.index, np.broadcast_to(C.REST_DEG, (2, 7)),
                               np.zeros((2, E.N_JOINTS)))
                out.append(np.empty((120, 160, 3), np.uint8))
                cv.draw("left_eye", False, False, out[-1])
    finally:
        cv.close()
    np.testing.assert_array_equal(out[0], out[1])
    assert np.mean(np.any(out[2] != out[3], axis=-1)) > 0.02


def test_images_are_deterministic_for_a_seed_and_thread_count(world):
    conds = K.sample_conditions("train", 4, seed=3)
    a = world.render(POSES, conds)
    b = world.render(POSES, conds)
    with scene.World(scene.WorldConfig(threads=1)) as one:
        c = one.render(POSES, conds)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    with scene.World(scene.WorldConfig(threads=1, noise_seed=1)) as other:
        d = other.render(POSES, conds)
    assert np.mean(np.any(a != d, axis=-1)) > 0.002  # another seed: the examiner's copy differs


def _drawn_per_pose(record, joints):
    """The examiner joint state the renderer drew for each pose, in pose order: each recorded
    picture is matched to its pose by the hinge angles it was posed with (``joints``, (B, 2, 5))."""
    drawn = {}
    for hinges, qpos in record:
        match = [i for i in range(len(joints)) if np.array_equal(hinges, joints[i])]
        assert len(match) == 1, f"a picture posed the examiner with joints of no pose: {hinges}"
        assert match[0] not in drawn, f"pose {match[0]} drawn twice"
        drawn[match[0]] = qpos
    assert sorted(drawn) == list(range(len(joints))), sorted(drawn)
    return [drawn[i] for i in range(len(joints))]


def test_conditions_change_pixels_not_the_pose(world):
    a, b = K.sample_conditions("train", 2, seed=4)
    joints, joints_take = examiner_joints(world, POSES), examiner_joints(world, POSES, takes=[1, 1, 1, 1])
    with recorded_examiner() as record:
        img_a = world.render(POSES, a)
    rec_a = _drawn_per_pose(record, joints)
    with recorded_examiner() as record:
        img_b = world.render(POSES, b)
    rec_b = _drawn_per_pose(record, joints)
    with recorded_examiner() as record:
        world.render(POSES, a, takes=[1, 1, 1, 1])
    rec_take = _drawn_per_pose(record, joints_take)
    for qa, qb, qt in zip(rec_a, rec_b, rec_take):
        np.testing.assert_array_equal(qa, qb)  # the joint state the renderer used
        assert np.abs(qa - qt).max() > np.deg2rad(0.5)  # another take is another attempt
    assert np.mean(np.any(img_a != img_b, axis=-1)) > 0.5


def test_the_robot_is_not_drawn_in_its_own_eye_and_that_changes_no_pixel(world, monkeypatch):
    cond = K.sample_conditions("train", 1, seed=5)[0]
    hidden = world.render(POSES, cond)
    with scene.World(scene.WorldConfig(threads=1)) as w:
        monkeypatch.setattr(scene, "ROBOT_GROUP", 5)  # an empty group: the robot is drawn
        drawn = w.render(POSES, cond)
    np.testing.assert_array_equal(hidden, drawn)


def test_perception_only_gets_images(world):
    out = world.render(POSES, K.Condition())
    assert type(out) is np.ndarray and out.dtype == np.uint8 and out.shape == (4, 240, 320, 3)
    assert out.base is None  # a fresh array, no view into the renderer's state
    state = [v for v in vars(world).values() if isinstance(v, np.ndarray)]
    assert not state  # nothing of the examiner is kept on the world between calls
    # The method package (perception, memory, control) cannot import the simulator at all.
    for path in (ROOT / "oneshot").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("robots", "train", "eval", "scripts") for n in names), path


def test_third_person_view_shows_robot_and_examiner(world):
    pose = POSES[1:2]
    both = world.third_person(pose, K.Condition(), camera="side", width=320, height=240)
    robot = world.third_person(pose, K.Condition(), camera="side", width=320, height=240, examiner=False)
    changed = np.any(np.abs(both.astype(int) - robot.astype(int)) > 12, axis=-1)[0]
    assert both.shape == (1, 240, 320, 3) and 0.02 < changed.mean() < 0.4
    # The examiner stands to the left of the robot in the side view (it is at world x = -2 m).
    cols = np.nonzero(changed.any(axis=0))[0]
    assert cols.mean() < 160


def test_bad_inputs_are_one_line_input_errors(world):
    with pytest.raises(InputError, match=r"shape \(B, 10\)"):
        world.render(np.zeros((2, 9)), K.Condition())
    with pytest.raises(InputError, match="conditions"):
        world.render(np.zeros((2, 10)), [K.Condition()])
    with pytest.raises(InputError, match="finite"):
        world.render(np.full((1, 10), np.nan), K.Condition())


def test_cli_writes_a_contact_sheet(tmp_path, capsys):
    assert main(["world", "--poses", "2", "--conditions", "2", "--out", str(tmp_path)]) == 0
    sheet = figcheck.check_figure(tmp_path / "contact_sheet.png", size=((2 * 240, 2 * 240), (3 * 320, 3 * 320)),
                                  min_hues=2)
    # A row per pose: the robot, then its examiner seen under each condition; six different pictures.
    figcheck.check_panels(figcheck.grid(sheet, 2, 3), count=6, name="contact sheet")
    # Each eye tile differs from the robot tile and from the other condition's tile.
    tiles = [sheet[:240, 320 * k: 320 * (k + 1)].astype(int) for k in range(3)]
    assert np.mean(np.abs(tiles[1] - tiles[2]) > 12) > 0.2
    import json

    meta = json.loads((tmp_path / "contact_sheet.json").read_text())
    assert len(meta["conditions"]) == 2 and len(meta["poses_deg"]) == 2
    assert K.Condition.from_dict(meta["conditions"][0]) == K.sample_conditions("train", 1, 0)[0]
    # The levels sheet: a row per base condition (the contact sheet's first ones), a column per level.
    levels = figcheck.check_figure(tmp_path / "levels_sheet.png", size=((2 * 240, 2 * 240), (5 * 320, 5 * 320)),
                                   min_hues=2)
    figcheck.check_panels(figcheck.grid(levels, 2, 5), count=10, name="levels sheet")
    grid = [[K.Condition.from_dict(d) for d in row] for row in meta["levels_sheet"]["conditions"]]
    assert meta["levels_sheet"]["levels"] == list(K.LEVELS) and len(grid) == 2
    assert [row[0] for row in grid] == K.sample_conditions("train", 2, 0)
    assert [c.bystander for c in grid[0]] == [False, False, False, False, True]
    assert grid[0][3].skin_rgb != grid[0][0].skin_rgb  # the stranger
    # The crop sheet: the first base condition at every level, as the crop view sees it: the eye image
    # with the examiner's square, the mask against the empty room, the crop (scaled to 240 x 240).
    crops = figcheck.check_figure(tmp_path / "crop_sheet.png", size=((5 * 240, 5 * 240), (2 * 320 + 240, 2 * 320 + 240)),
                                  min_hues=2)
    masks = crops[:, 320:640].astype(int)
    assert set(np.unique(masks)) <= {0, 96, 255} and 0.03 < np.mean(masks == 255) < 0.6  # one figure, not the room
    assert np.mean(masks[4 * 240:] == 96) < np.mean(masks[4 * 240:] > 0)  # with a bystander: still mostly the examiner
    crop_tiles = [crops[240 * r:240 * (r + 1), 640:].astype(int) for r in range(5)]
    assert np.mean(np.abs(crop_tiles[0] - crop_tiles[2]) > 12) > 0.05  # strong: other clothes, same blank
    # The augmented copies: a row per base condition, the taught crop, its 3 copies (other colours, size
    # and width), then the same pose's crops at the other levels, which no copy saw.
    copies = figcheck.check_figure(tmp_path / "augment_sheet.png", size=((2 * 224, 2 * 224), (8 * 224, 8 * 224)),
                                   min_hues=3)
    tiles = figcheck.grid(copies, 2, 8)
    figcheck.check_panels(tiles, count=16, name="augment sheet")
    for row in (tiles[:8], tiles[8:]):
        for k in (1, 2, 3):  # every copy differs from the taught crop in much of the figure
            assert np.mean(np.abs(row[k].astype(int) - row[0]) > 12) > 0.03
    assert main(["world", "--poses", "0", "--out", str(tmp_path)]) == 2
    assert "--poses 0" in capsys.readouterr().err
    assert main(["world", "--level-rows", "9", "--out", str(tmp_path)]) == 2
    assert "--level-rows 9: expected 1..8" in capsys.readouterr().err


# --- Hands in view: where the examiner's fingertips fall in the eye image, without rendering. ---

RAISED = np.array([0, 160, 0, 15.5, 0] * 2, float)  # both arms up high, out to the sides
LOWERED = np.array([0, 30, 0, 15.5, 0] * 2, float)  # both arms down, a little away from the body
REACHING = np.array([-95, 60, 0, 15.5, 0] * 2, float)  # both arms up in front: one hand just in view


def _posed(world, cond, hinges):
    """A fresh world model under ``cond`` with the examiner posed at ``hinges`` (2, 5) [deg]:
    (model, data, eye camera id)."""
    model = copy.copy(scene.world_model())
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    scene.apply_condition(model, index, cond, world.config.gaze_pitch_deg)
    scene.set_pose(model, data, index, np.broadcast_to(C.REST_DEG, (2, 7)), hinges)
    return model, data, model.camera(world.config.camera).id


def _near(mask, u, v, r):
    """Whether ``mask`` has a True pixel whose centre lies within ``r`` px of (u, v)."""
    vv, uu = np.nonzero(mask)
    return bool(np.any(np.hypot(uu + 0.5 - u, vv + 0.5 - v) <= r))


def test_hands_in_view_agree_with_the_image(world):
    """At the space's closest distance and tallest stature, raised hands leave the frame and
    lowered ones stay in; reaching up in front at the defaults keeps one hand just in and puts the
    other just out. In the image, an in-view fingertip's pixel lies on the examiner's silhouette
    (within 2 px: rasterisation covers pixel centres inside the edge, 1 px, and the tessellated
    ellipsoid keeps its tip as a vertex) and nothing of the examiner lies 6 px beyond it along the
    hand; an out-of-view hand's arm leaves the picture where the line wrist -> fingertip crosses
    the border, within the hand's projected half-width + 2 px."""
    space = K.DEFAULT_SPACE
    close = _still(distance_m=space.distance_m[0], stature_m=space.stature_m[1])
    poses = np.stack([RAISED, LOWERED, REACHING])
    conds = [close, close, K.Condition()]
    seen = world.hands_in_view(poses, conds)
    np.testing.assert_array_equal(seen, [[False, False], [True, True], [True, False]])
    uvd = world.hand_pixels(poses, conds)
    assert np.all(uvd[..., 2] > 1.0)  # all in front of the eye, a metre or more away
    changed = np.any(world.render(poses, conds) != world.empty(conds), axis=-1)
    hinges = examiner_joints(world, poses)
    for b, cond in enumerate(conds):
        model, data, cam = _posed(world, cond, hinges[b])
        for h, side in enumerate(E.SIDES):
            u, v, d = uvd[b, h]
            wu, wv, _ = scene.eye_pixels(model, data, cam, data.site(f"examiner/{side}_wrist").xpos, 320, 240)[0]
            along = np.array([u - wu, v - wv]) / np.hypot(u - wu, v - wv)
            if seen[b, h]:
                assert _near(changed[b], u, v, 2.0), (b, side, u, v)
                assert not _near(changed[b], u + 6 * along[0], v + 6 * along[1], 2.0), (b, side)
                continue
            assert v < 0  # above the picture
            if 0 <= wv < 240 and 0 <= wu < 320:  # the wrist is in: find where the hand leaves
                t = -wv / along[1]
                half = C.CAMERA_FY * model.geom_size[model.geom(f"examiner/{side}_hand").id].max() / d
                assert _near(changed[b, :1], wu + t * along[0], 0.5, half + 2.0), (b, side)
            else:  # the arm leaves through the top on the hand's side of the body
                cols = np.nonzero(changed[b, 0])[0]
                assert np.any(np.sign(cols + 0.5 - 160) == np.sign(u - 160)), (b, side)
    assert not seen[2, 1] and 0 <= _wrist_row(world, conds[2], hinges[2], "left") < 240  # the exit case ran


def _wrist_row(world, cond, hinges, side):
    model, data, cam = _posed(world, cond, hinges)
    return scene.eye_pixels(model, data, cam, data.site(f"examiner/{side}_wrist").xpos, 320, 240)[0, 1]


def test_eye_pixels_match_mujocos_own_camera_and_the_frustum_edges(world):
    """Against MuJoCo's visualiser camera (``mjv_updateScene``: its position, forward and up, and
    its frustum, widened to the image's aspect as the renderer does): the same pixels for the hands
    and for random points in front, in a 200 x 100 image of a tilted gaze under a jittered
    condition, within 64 float32 eps x the image width (the visualiser's camera is float32). And on
    known points: the optical axis hits the image centre, the frustum's edges its borders, a point
    behind the camera is out of the frame."""
    cond = K.perturb(K.sample_conditions("test", 1, seed=11)[0], "mild", 11)
    model, data, cam = _posed(world, cond, np.zeros((2, E.N_JOINTS)))
    width, height = 200, 100
    rng = np.random.default_rng(0)
    pts = np.concatenate([data.site_xpos[[model.site(s).id for s in scene.HAND_SITES]],
                          data.cam_xpos[cam] + rng.uniform((-4, -1, -1), (-1, 1, 1), (16, 3))])
    got = scene.eye_pixels(model, data, cam, pts, width, height)
    vcam = mujoco.MjvCamera()
    vcam.type, vcam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, cam
    scn = mujoco.MjvScene(model, maxgeom=1000)
    mujoco.mjv_updateScene(model, data, mujoco.MjvOption(), None, vcam, mujoco.mjtCatBit.mjCAT_ALL, scn)
    gl = mujoco.mjv_averageCamera(scn.camera[0], scn.camera[1])  # the mono view of the stereo pair
    assert gl.frustum_width == 0 and gl.frustum_center == 0  # widened by the viewport's aspect
    fwd, up = np.asarray(gl.forward, float), np.asarray(gl.up, float)
    rel = pts - np.asarray(gl.pos, float)
    depth = rel @ fwd
    x, y = gl.frustum_near * (rel @ np.cross(fwd, up)) / depth, gl.frustum_near * (rel @ up) / depth
    half = 0.5 * width / height * (gl.frustum_top - gl.frustum_bottom)
    want = np.stack([(x + half) / (2 * half) * width,
                     (gl.frustum_top - y) / (gl.frustum_top - gl.frustum_bottom) * height, depth], -1)
    np.testing.assert_allclose(got, want, rtol=0, atol=64 * np.finfo(np.float32).eps * width)
    # Known points, from the camera's own axes (columns of cam_xmat: right, up, backward).
    rot, pos = data.cam_xmat[cam].reshape(3, 3), data.cam_xpos[cam]
    t = np.tan(np.deg2rad(model.cam_fovy[cam]) / 2)
    known = {(0.0, 0.0): (width / 2, height / 2), (0.0, t): (width / 2, 0.0),
             (t * width / height, -t): (width, height), (-t * width / height, 0.0): (0.0, height / 2)}
    for (a, b), uv in known.items():
        p = pos + 2.5 * (a * rot[:, 0] + b * rot[:, 1] - rot[:, 2])
        np.testing.assert_allclose(scene.eye_pixels(model, data, cam, p, width, height)[0],
                                   (*uv, 2.5), rtol=0, atol=64 * np.finfo(float).eps * width)
    inside = scene.eye_pixels(model, data, cam, pos + 2.5 * (0.99 * t * rot[:, 1] - rot[:, 2]), width, height)
    behind = scene.eye_pixels(model, data, cam, pos + 2.5 * rot[:, 2], width, height)
    assert scene.in_frame(model, inside, width, height).all()
    assert np.isnan(behind[0, :2]).all() and not scene.in_frame(model, behind, width, height).any()
    edge = scene.eye_pixels(model, data, cam, pos + 2.5 * (1.01 * t * rot[:, 1] - rot[:, 2]), width, height)
    assert not scene.in_frame(model, edge, width, height).any()


def test_hands_in_view_shapes_and_takes_change_only_the_noise(world):
    """(B, 2) bool and (B, 2, 3) float64, also for B = 0; the examiner joints are the very ones
    ``render`` draws (recorded from both); takes: default = take 0, another take moves the hands,
    and without noise no take changes anything."""
    poses = np.stack([RAISED, LOWERED, REACHING, POSES[0]])
    conds = K.sample_conditions("test", 4, seed=12)
    seen, uvd = world.hands_in_view(poses, conds), world.hand_pixels(poses, conds)
    assert seen.shape == (4, 2) and seen.dtype == bool and uvd.shape == (4, 2, 3) and uvd.dtype == np.float64
    assert world.hands_in_view(np.zeros((0, 10)), []).shape == (0, 2)
    np.testing.assert_array_equal(seen, scene.in_frame(scene.world_model(), uvd, 320, 240))
    with recorded_examiner() as drawn:
        world.render(poses, conds, takes=[0, 1, 2, 3])
    with recorded_examiner() as measured:
        world.hands_in_view(poses, conds, takes=[0, 1, 2, 3])
    assert sorted(h.tobytes() for h, _ in drawn) == sorted(h.tobytes() for h, _ in measured)
    np.testing.assert_array_equal(uvd, world.hand_pixels(poses, conds, takes=[0, 0, 0, 0]))
    other = world.hand_pixels(poses, conds, takes=[1, 1, 1, 1])
    assert np.abs(other - uvd)[..., :2].max() > 0.5  # another attempt
    for b, cond in enumerate(conds):  # a function of the examiner's joints of that take, nothing else
        model, data, cam = _posed(world, cond, examiner_joints(world, poses[b:b + 1], takes=[1])[0])
        sites = [model.site(s).id for s in scene.HAND_SITES]
        np.testing.assert_array_equal(other[b], scene.eye_pixels(model, data, cam, data.site_xpos[sites], 320, 240))
    quiet = scene.World(scene.WorldConfig(threads=1, imitation=dataclasses.replace(world.config.imitation,
                                                                                    noise_deg=0.0)))
    try:
        still = [quiet.hand_pixels(poses, conds, takes=[t] * 4) for t in (0, 5)]
    finally:
        quiet.close()
    np.testing.assert_array_equal(still[0], still[1])
    assert np.abs(still[0] - uvd)[..., :2].max() > 0.5  # the noise was really on in ``world``
    with scene.World(scene.WorldConfig(threads=1, gaze_pitch_deg=8.0)) as tilted:  # the gaze counts
        up = tilted.hand_pixels(poses[:1], conds[0])[0]
    model, data, cam = _posed(tilted, conds[0], examiner_joints(world, poses[:1])[0])
    np.testing.assert_array_equal(up, scene.eye_pixels(model, data, cam, data.site_xpos[sites], 320, 240))
    # Tilting up by 8 deg moves a point at elevation a down by fy (tan a - tan(a - 8 deg)) >= fy 2 tan 4 deg.
    assert np.all(up[:, 1] - uvd[0, :, 1] > C.CAMERA_FY * 2 * np.tan(np.deg2rad(4.0)))


def test_out_of_view_fraction_counts_every_pose_under_every_condition(world):
    """Raised and lowered arms at the closest distance: half the images; with the reaching pose
    (one hand out) under the defaults too, every pose under every condition counted as the
    per-image answers say."""
    space = K.DEFAULT_SPACE
    close = _still(distance_m=space.distance_m[0], stature_m=space.stature_m[1])
    assert scene.out_of_view_fraction(world, np.stack([RAISED, LOWERED]), [close]) == 0.5
    poses, conds = np.stack([RAISED, LOWERED, REACHING]), [close, K.Condition()]
    want = np.mean([not world.hands_in_view(p[None], c).all() for p in poses for c in conds])
    assert scene.out_of_view_fraction(world, poses, conds) == want
    assert 0.5 <= want < 1.0  # lowered hands stay in view even at the defaults
    from oneshot.errors import InputError

    with pytest.raises(InputError, match="out of view"):
        scene.out_of_view_fraction(world, poses, [])


def test_the_crop_quality_probe_reports_every_setting_at_every_level(monkeypatch, capsys, tmp_path):
    """``scripts/crop_quality.py`` on one training condition and one pose per level: a row per level
    and setting, shares in [0, 1], joining never below the largest figure's recall, the JSON written."""
    import json

    from scripts import crop_quality

    crop_quality.main(["--conditions", "1", "--poses", "1", "--out", str(tmp_path / "q.json")])
    r = json.loads((tmp_path / "q.json").read_text())
    assert list(r["levels"]) == list(crop_quality.LEVELS) and len(r["settings"]) == len(crop_quality.settings())
    for row in r["levels"].values():
        assert all(0 <= c[k] <= 1 for c in row.values() for k in ("missed", "recall", "precision"))
        largest, joined = row["largest figure (join 0)"], row["parts joined (join 21)"]
        assert joined["recall"] >= largest["recall"] and joined["images"] == 1
    assert "| crowd |" in capsys.readouterr().out


def test_the_crop_key_probe_finds_the_true_crop_s_key_alone_and_writes_its_sheet(tmp_path):
    """``scripts/crop_keys.py`` on one training condition and one pose at ``same`` and ``crowd``: with
    nobody else in view the found crop's key is the true crop's (cosine >= 0.9; at least 0.989 in 98%
    of 192 such images, README), every cosine in [-1, 1], the JSON and the sheet written."""
    import json

    from scripts import crop_keys

    out, png = tmp_path / "k.json", tmp_path / "k.png"
    crop_keys.main(["--conditions", "1", "--poses", "1", "--levels", "same", "crowd", "--rows", "1",
                    "--out", str(out), "--sheet", str(png)])
    r = json.loads(out.read_text())
    assert list(r["levels"]) == ["same", "crowd"] and len(r["settings"]) == len(crop_keys.settings())
    for row in r["levels"].values():
        assert all(-1 <= c["mean"] <= 1 and c["images"] == 1 for c in row.values())
    assert all(c["mean"] >= 0.9 for c in r["levels"]["same"].values())
    assert png.stat().st_size > 0


def test_the_world_digest_leaves_out_only_modules_the_world_never_imports():
    """``eval.game.world_code_digest`` keys every cached pool; a module it leaves out (``NOT_DRAWN``)
    must not be imported by any module it hashes, so that editing it cannot change an image."""
    from eval.game import NOT_DRAWN, world_code_files

    files = world_code_files()
    assert files and not any(f.name in NOT_DRAWN for f in files)
    for f in files:
        if f.suffix != ".py":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, (ast.Import, ast.ImportFrom)) else []
            module = node.module or "" if isinstance(node, ast.ImportFrom) else ""
            for name in names + [module]:
                assert not any(name.split(".")[-1] == m[:-3] for m in NOT_DRAWN), (f.name, name)
