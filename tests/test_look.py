"""The live system looks at the room first (``eval.look``): the empty room's picture and its checks,
F on the examiner's crop in a session (``eval.session``), and ACQUIRE / USE on frames with nobody
in view (``oneshot.agents``)."""

import dataclasses
import json
import time

import numpy as np
import pytest

from oneshot import memory as M
from oneshot.agents.control import ACQUIRE, USE, ControlAgent
from oneshot.blackboard import Blackboard
from oneshot.errors import InputError, NobodyInView
from oneshot.game import make_steps
from helpers import linear_g, wait_until


@pytest.fixture(scope="module")
def room():
    """(the empty room, the examiner in it at three poses) of one test condition, as the robot sees them."""
    from robots.examiner.conditions import sample_conditions
    from robots.icub.sim import rest_pose
    from robots.scene import World, WorldConfig

    condition = sample_conditions("test", 1, seed=0)[0]
    poses = np.stack([rest_pose()] * 3)
    poses[1, [0, 5]] = -60.0  # both shoulders raised
    poses[2, [3, 8]] = 80.0  # both elbows bent
    with World(WorldConfig(threads=1)) as world:
        return world.empty([condition])[0], world.render(poses, condition)


class Frames:
    """A frame source of given pictures (then None), counting reads."""

    description = "test frames"

    def __init__(self, pictures):
        self.pictures, self.reads = list(pictures), 0

    def read(self):
        self.reads += 1
        return self.pictures.pop(0) if self.pictures else None


def test_look_first_takes_the_median_of_its_frames_after_the_delay():
    from eval.look import look_first

    rng = np.random.default_rng(0)
    room = rng.integers(20, 230, (24, 32, 3)).astype(np.uint8)
    noisy = [np.clip(room.astype(int) + rng.integers(-6, 7, room.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    noisy[4] = np.zeros_like(room)  # one frame of something passing: the median ignores it
    waited, said = [], []
    got = look_first(Frames(noisy), frames=9, delay_s=2.5, log=said.append, sleep=waited.append)
    assert waited == [2.5] and "everyone out of the camera's view" in said[0] and "9 frames" in said[0]
    np.testing.assert_array_equal(got, np.median(np.stack(noisy), 0).round().astype(np.uint8))
    assert got.dtype == np.uint8 and np.abs(got.astype(int) - room).max() <= 6  # the noise is gone, not the room
    assert "the camera's noise: 99.9% of a frame's pixels within" in said[1] and len(said) == 2  # +-6: under 12
    loud = [np.clip(room.astype(int) + rng.integers(-30, 31, room.shape), 0, 255).astype(np.uint8) for _ in range(9)]
    said.clear()
    look_first(Frames(loud), frames=9, delay_s=0, log=said.append, sleep=lambda s: None)
    assert len(said) == 3 and "at or over the crop's weak threshold 12" in said[2]
    with pytest.raises(InputError, match=r"test frames: ended after 2 of the 3 frames of the empty room"):
        look_first(Frames(noisy[:2]), frames=3, delay_s=0, log=said.append)
    with pytest.raises(InputError, match=r"frame 1 of the empty room is 16x8, the first 32x24; expected frames of one size"):
        look_first(Frames([room, room[:8, :16]]), frames=2, delay_s=0, log=said.append)
    with pytest.raises(InputError, match=r"expected 1..100 frames and 0..60 s"):
        look_first(Frames([room]), frames=0, delay_s=0)


def test_the_empty_rooms_picture_is_checked_for_size_and_for_a_person(room, tmp_path):
    import cv2

    from eval.look import check_empty, read_empty, save_empty

    empty, people = room
    assert check_empty(empty, people[0]) is empty  # BlazePose finds nobody in the empty room
    for i, person in enumerate(people):  # ... and the examiner, at each pose
        with pytest.raises(InputError, match=r"^--empty x\.png: a person is in view \(BlazePose's person detector, "
                                             r"score 0\.\d\d >= 0\.3\); expected the room with nobody in it$"):
            check_empty(person, people[0], "--empty x.png")
    with pytest.raises(InputError, match=r"^the look: size 160x120 differs from the image's 320x240; take it with "
                                         r"the same camera and size$"):
        check_empty(cv2.resize(empty, (160, 120)), people[0], "the look")
    with pytest.raises(InputError, match=r"expected an \(H, W, 3\) uint8 picture of the empty room"):
        check_empty(empty[..., 0], people[0])
    path = save_empty(tmp_path / "session", empty)
    assert path.name == "empty.png" and np.array_equal(read_empty(path), empty)  # PNG: lossless
    with pytest.raises(InputError, match=r"^--empty .*nothing\.png: no such file; expected a picture of the empty room"):
        read_empty(tmp_path / "nothing.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(InputError, match=r"bad\.png: not an image OpenCV can read; expected a picture of the empty "
                                         r"room taken with this camera$"):
        read_empty(tmp_path / "bad.png")


def test_f_on_the_crop_needs_the_empty_room_and_equals_the_benchmarks_crop_features(room):
    """The session's F of a crop head is the benchmark's (``eval.views.crop_features``, the same
    crop and head) on each image, and says so in its identity; before it has the empty room it
    refuses, and an image with nobody in it raises ``NobodyInView``."""
    from eval import session
    from eval.views import CROP, CROP_HEADS, crop_features
    from oneshot.extractor import load_extractor

    empty, people = room
    f = session.load_perception("dino", "crop_pool4_relative")
    assert f.needs_empty and f.size == 16 * 384 and f.record["crop"] == CROP.describe()
    assert f.record["identity"].endswith("/" + CROP.describe()) and f.record["head"] == "crop_pool4_relative"
    with pytest.raises(InputError, match=r"needs the empty room's picture"):
        f(people[0])
    seen = f.looking_at(empty)
    assert seen.empty is empty and not session.load_perception("pixels").needs_empty
    got = seen.batch(list(people))
    ex = load_extractor(session.extractor_config("crop_pool4_relative"))
    want = crop_features(ex, people, empty, {"h": CROP_HEADS["crop_pool4_relative"]}, CROP)["h"]
    # the same program on the same crops, one batch each: equal but for the order of F's batch
    # reduction (float32: eps x the 384-wide sums x the largest feature, per feature)
    bound = np.finfo(np.float32).eps * 384 * np.abs(want).max()
    np.testing.assert_allclose(got, want, rtol=0, atol=bound)
    np.testing.assert_allclose(seen(people[1]), want[1], rtol=0, atol=bound)
    assert np.abs(want[1] - want[2]).max() > 100 * bound  # other poses, other keys
    with pytest.raises(NobodyInView, match=r"^camera frame 0: nobody in view \(the largest figure"):
        seen(empty)


def _features(q, i):
    from oneshot.agents.perception import Features

    return Features(q, i, 0.0, 0.0, 0.0, 0)


def test_a_frame_with_nobody_in_view_stores_no_pair_and_gets_no_answer():
    """The perception agent writes a frame with nobody in it as features without q; on such a frame
    ACQUIRE refuses the pair, stores nothing and keeps the latent shown, and USE gives no answer."""
    from oneshot.agents import CameraAgent, PerceptionAgent
    from oneshot.agents.whistle import Whistle

    def f(image):
        if image.max() == 0:
            raise NobodyInView("camera frame: nobody in view (test)")
        return image.reshape(-1)[:4].astype(np.float32)

    person = np.full((4, 4, 3), 3, np.uint8)
    nobody = np.zeros((4, 4, 3), np.uint8)
    control = ControlAgent(make_steps(linear_g), M.init(8, 4, 2), np.full((10, 2), 0.5, np.float32))
    perception = PerceptionAgent(f)
    board = Blackboard()
    # the examiner until F has seen them once (a frame can be coalesced away under load), then nobody
    camera = CameraAgent(lambda: person if perception.processed == 0 else nobody, fps=50.0)
    for agent in (camera, perception, control):
        board.add(agent)
    with board:
        wait_until(lambda: perception.absent >= 1 and board.read("features").q is None and board.read("act"))
        feats = board.read("features")
        assert feats.frame_index >= 1 and feats.absent == "camera frame: nobody in view (test)"
        shown = board.read("act").latent
        board.write("whistle", Whistle.SHORT)
        wait_until(lambda: control.refused == 1)
        status = board.read("status").message
        assert status.startswith("ACQUIRE: pair refused, nobody in view in frame ")
        assert "(camera frame: nobody in view (test)); still showing latent [0.5, 0.5]" in status
        assert "whistle again (0 pairs stored)" in status
        assert control.pairs == 0 and int(control.memory.count) == 0 and int(control.memory.written) == 0
        np.testing.assert_array_equal(board.read("act").latent, shown)  # the same latent stays shown
    assert perception.processed >= 1 and not board.errors

    # USE: one answer for the frame with the examiner, none for the frame without
    control = ControlAgent(make_steps(linear_g), M.acquire(M.init(8, 4, 2), np.ones(4, np.float32),
                                                           np.ones(2, np.float32)), mode=USE)
    board = Blackboard()
    board.add(control)
    with board:
        board.write("features", _features(np.ones(4, np.float32), 0))
        # the answer's act on the board (answers counts it just before writing it)
        wait_until(lambda: control.answers == 1 and getattr(board.read("act"), "frame_index", None) == 0)
        acts = board.version("act")
        board.write("features", dataclasses.replace(_features(None, 1), absent="camera frame: nobody in view"))
        wait_until(lambda: control.absent == 1)
        time.sleep(0.05)
        assert board.version("act") == acts and control.answers == 1  # no act: the robot holds its pose
        assert board.read("status").message.startswith("USE: nobody in view in frame 1, no answer; the robot holds")
    assert not board.errors


def _crop_pixels(empty_needed=True):
    """A cheap F on the examiner's crop (the project's crop, then the pixel stand-in for F on it),
    as ``eval.session.Perception`` gives one: it needs the empty room."""
    from eval.play import pixel_features
    from eval.session import Perception
    from eval.views import CROP
    from oneshot.person import person_crops

    def looks_at(empty):
        return lambda images: np.stack([pixel_features(c.image) for c in person_crops(np.stack(images), empty, CROP)])

    def unseen(images):
        raise InputError("needs the empty room")

    return Perception("crop-pixels", 192, {"name": "crop-pixels", "head": "crop", "identity": "crop-pixels"},
                      unseen, looks_at)


def test_play_sim_with_a_crop_head_looks_at_its_empty_room_first(tmp_path, room):
    """A simulated session of an F on the crop: it keeps the simulated empty room as empty.png,
    says so in its setup, and its keys are that F on the examiner's frames against that room."""
    from eval.game import ensure_dataset, ensure_generator
    from eval.play import PlaySpec, run_sim
    from robots.examiner.conditions import sample_conditions
    from robots.scene import World, WorldConfig
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    g, _ = ensure_generator(ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)[0],
                            progress=False)
    spec = PlaySpec(pairs=3, use_poses=2, hold_s=0.8, seconds=50, speed_deg_s=120.0, gif_fps=0.0)
    out = tmp_path / "play"
    said = []
    s = run_sim(spec, out, g, extractor=_crop_pixels(), log=said.append, options="paper")
    assert s["stop_reasons"] == ["examiner: the script is done"] and not s["errors"] and s["pairs"] == 3
    lines = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert lines[0]["empty"] == s["setup"]["empty"] == "the simulated empty room"
    assert any(l.startswith("play: the empty room (the simulated empty room) kept as") for l in said)
    from eval.look import read_empty

    condition = sample_conditions(spec.split, 1, seed=spec.seed)[0]
    with World(WorldConfig(threads=1)) as world:
        empty = world.empty([condition])[0]
        np.testing.assert_array_equal(read_empty(out / "empty.png"), empty)
        f = _crop_pixels().looking_at(empty)
        mem = M.load(out / "memory.npz")
        for i, l in enumerate(l for l in lines if l["event"] == "stored"):
            k = f(world.render(np.asarray(l["examiner_pose"])[None], condition)[0])
            np.testing.assert_allclose(np.asarray(mem.keys[i]), k, atol=1e-6)
    assert any(l["event"] == "use" for l in lines)


def test_play_live_looks_at_the_room_before_the_person_steps_in(tmp_path, room):
    """``run_live`` with an F on the crop and no picture given: the robot asks everyone out, takes
    the first frames as the empty room, checks it and keeps it; a picture with the examiner in it,
    given or looked at, stops the session before it starts, with one line."""
    from eval.play import run_live
    from oneshot.agents.camera import CallableSource
    from robots.icub.sim import SimICub

    empty, people = room
    g = __import__("types").SimpleNamespace(g=linear_g, latent_dim=2, folder="vae-fake")
    pictures = [empty] * 4 + [people[0]] * 400
    said = []
    s = run_live(CallableSource(Frames(pictures).read, description="test camera"), SimICub(), g, tmp_path / "live",
                 audio=_silence(tmp_path), extractor=_crop_pixels(), seconds=1.5, log=said.append,
                 options="paper", look={"frames": 4, "delay_s": 0.0})
    assert s["setup"]["empty"] == "the look at the empty room" and not s["errors"]
    assert any("look at the room first" in l for l in said)
    np.testing.assert_array_equal(__import__("cv2").imread(str(tmp_path / "live" / "empty.png")), empty)
    assert s["answers"] == 0 and s["pairs"] == 0  # ACQUIRE, no whistle: nothing stored
    with pytest.raises(InputError, match=r"^the look at the empty room: a person is in view"):
        run_live(CallableSource(Frames([people[0]] * 6).read), SimICub(), g, tmp_path / "bad",
                 audio=_silence(tmp_path), extractor=_crop_pixels(), seconds=1.0, log=said.append,
                 options="paper", look={"frames": 2, "delay_s": 0.0})
    with pytest.raises(InputError, match=r"^--empty .*person\.png: a person is in view"):
        __import__("cv2").imwrite(str(tmp_path / "person.png"), people[1])
        run_live(CallableSource(Frames([people[0]] * 6).read), SimICub(), g, tmp_path / "bad2",
                 audio=_silence(tmp_path), extractor=_crop_pixels(), seconds=1.0, log=said.append,
                 options="paper", empty=tmp_path / "person.png")
    assert not (tmp_path / "bad" / "memory.npz").exists() and not (tmp_path / "bad2").exists()


def _silence(tmp_path):
    from oneshot.agents.whistle import noise, write_wav

    path = tmp_path / "silence.wav"
    if not path.exists():
        write_wav(path, noise(4 * 44100, 0.001, rng=np.random.default_rng(0)))
    return str(path)


@pytest.mark.parametrize("extra,line", [
    (["--sim", "--empty", "x.png"], "--empty: the simulated session pictures its own empty room; expected --camera "
                                    "SOURCE with --empty"),
    (["--camera", "0", "--empty", "{tmp}/none.png"], "--empty {tmp}/none.png: no such file; expected a picture of "
                                                      "the empty room taken with this camera"),
    (["--sim", "--look-frames", "0"], "--look-frames 0, --look-delay 5: expected 1..100 frames and 0..60 s"),
    (["--sim", "--mirror", "--head", "crop_pool4_relative"],
     "--head crop_pool4_relative: a head on the examiner's crop needs the empty room, which the mirror's session "
     "does not picture; expected a head on the whole image with --mirror"),
    (["--sim", "--quantize", "int8", "--backend", "jax"],
     "quantize int8: runs under onnxruntime only; expected backend onnx, got 'jax'"),
    (["--sim", "--quantize", "int8", "--extractor", "pixels"],
     "--quantize int8: quantises the DINOv2; expected --extractor dino"),
])
def test_play_checks_its_new_options_before_any_work(tmp_path, capsys, monkeypatch, extra, line):
    from eval import game, session
    from helpers import cli_error

    def no_work(*a, **k):
        raise AssertionError("the command started its work before checking its options")

    monkeypatch.setattr(game, "ensure_dataset", no_work)
    monkeypatch.setattr(session, "load_perception", no_work)
    argv = ["play", *[a.format(tmp=tmp_path) for a in extra], "--out", str(tmp_path / "p")]
    assert cli_error(capsys, argv) == "oneshot play: error: " + line.format(tmp=tmp_path)
    assert not (tmp_path / "p").exists()


def test_answer_refuses_a_memory_taught_on_the_crop(tmp_path, capsys):
    from eval.session import META_FORMAT
    from helpers import cli_error

    path = tmp_path / "m.npz"
    M.save(path, M.acquire(M.init(4, 6144, 2), np.ones(6144, np.float32), np.ones(2, np.float32)), {"format": META_FORMAT, "memory_options": "paper",
                                      "features": {"name": "dino", "head": "crop_pool4_relative"}})
    (tmp_path / "frames").mkdir()
    __import__("cv2").imwrite(str(tmp_path / "frames" / "img_000.png"), np.zeros((24, 32, 3), np.uint8))
    assert cli_error(capsys, ["answer", str(path), str(tmp_path / "frames"), "--out", str(tmp_path / "a.csv")]) == (
        f"oneshot answer: error: {path}: field 'meta.features.head' is 'crop_pool4_relative', a head on the examiner's "
        "crop, which needs the empty room (oneshot play looks at it first); expected a memory of a head on the whole "
        "image for oneshot answer")
    assert not (tmp_path / "a.csv").exists()


def test_a_stranger_steps_in_for_use_in_a_simulated_session(tmp_path):
    """``PlaySpec(use_level="stranger")``: ACQUIRE sees the examiner, USE another person in the same
    room: each answer to a new pose is the memory's answer to the stranger's image of it."""
    from eval.game import ensure_dataset, ensure_generator, prior_latents
    from eval.play import PlaySpec, pixel_features, run_sim
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.scene import World, WorldConfig
    from tolerance import attention_bound
    from train.dataset import DatasetConfig

    with pytest.raises(InputError, match=r"use level 'crowd'; expected one of same, stranger"):
        PlaySpec(use_level="crowd")
    with pytest.raises(InputError, match=r"use level 'stranger' with the mirror"):
        PlaySpec(use_level="stranger", mirror=True)
    quick = DatasetConfig.quick()
    g, _ = ensure_generator(ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)[0],
                            progress=False)
    spec = PlaySpec(pairs=2, use_poses=2, hold_s=0.6, seconds=50, speed_deg_s=120.0, gif_fps=0.0,
                    use_level="stranger")
    out = tmp_path / "play"
    s = run_sim(spec, out, g, extractor=pixel_features, log=lambda *a: None, options="paper")
    assert not s["errors"] and s["pairs"] == 2
    lines = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    use = np.asarray(g.g(prior_latents(spec.use_poses, g.latent_dim, spec.seed + 1)), np.float64)
    answers = [l for l in lines if l["event"] == "use" and np.abs(np.asarray(l["examiner_pose"]) - use).max(-1).min() == 0]
    assert answers
    condition = sample_conditions(spec.split, 1, seed=spec.seed)[0]
    stranger = perturb(condition, "stranger", spec.seed + 2)
    assert stranger.skin_rgb != condition.skin_rgb and stranger.hair_rgb != condition.hair_rgb
    mem = M.load(out / "memory.npz")
    keys, values = np.asarray(mem.keys)[:2], np.asarray(mem.values)[:2]
    with World(WorldConfig(threads=1)) as world:
        for l in answers[::3]:
            pose = np.asarray(l["examiner_pose"])[None]
            q, q_examiner = (pixel_features(world.render(pose, c)[0]) for c in (stranger, condition))
            assert np.abs(q - q_examiner).max() > 0.1  # another person's image
            v = np.asarray(M.attend(mem, q).value)
            bound = attention_bound(q, keys, values, float(np.exp(mem.log_scale)), mem.config.similarity)
            np.testing.assert_allclose(l["latent"], v, rtol=0, atol=bound)
