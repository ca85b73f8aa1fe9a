"""The game on one's own data, offline: ``oneshot teach`` from images and a poses CSV, ``oneshot
answer`` on held-out images or a video; the answers are ``oneshot.memory``'s on the same pairs, the
poses are recovered, and every bad input is one line before any work, with nothing written."""

from __future__ import annotations

import csv

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import cli_error
from oneshot import memory as M
from robots.icub import constants as C
from tolerance import attention_bound, decoder_bound

P = 6  # poses taught


@pytest.fixture(scope="module")
def generator():
    from eval.game import ensure_dataset, ensure_generator
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    path, _ = ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)
    return ensure_generator(path, progress=False)[0]


@pytest.fixture(scope="module")
def scene(tmp_path_factory, generator):
    """P poses of G's prior (to 3 decimals, as a person writes them), the examiner copying each
    rendered twice in one room: ``teach/`` (take 0) and ``test/`` (take 1, a fresh attempt), PNG;
    the empty room; a poses CSV of the joint angles."""
    import cv2

    from eval.game import prior_latents
    from robots.examiner.conditions import sample_conditions
    from robots.scene import World, WorldConfig

    root = tmp_path_factory.mktemp("scene")
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(prior_latents(P, 2, 3))), np.float64).round(3)
    poses = np.clip(poses, C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1])
    condition = sample_conditions("test", 1, seed=0)[0]
    with World(WorldConfig(threads=1)) as world:
        empty = world.empty([condition])[0]
        for take, name in ((0, "teach"), (1, "test")):
            (root / name).mkdir()
            for i, image in enumerate(world.render(poses, condition, takes=np.full(P, take))):
                cv2.imwrite(str(root / name / f"img_{i:03d}.png"), image)
    _write_csv(root / "poses.csv", ["image", *C.POSE_JOINTS], [[f"img_{i:03d}.png", *p] for i, p in enumerate(poses)])
    return root, poses, empty


def _write_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)
    return path


def _images(folder):
    import cv2

    return [cv2.imread(str(p)) for p in sorted(folder.glob("*.png"))]


def _sharp_pixels(empty):
    """A tiny F that tells the examiner's poses apart: the pixel stand-in of the image minus the
    empty room, times 4 (so the paper's dot product over d = 192^(1/3) attends sharply)."""
    from eval.play import pixel_features
    from eval.session import Perception

    def batch(images):
        return np.stack([4 * pixel_features(np.abs(i.astype(np.int16) - empty).astype(np.uint8)) for i in images])

    return Perception("pixels", 192, {"name": "pixels", "identity": "test/sharp-difference"}, batch)


def _read_answers(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def test_teach_then_answer_recovers_the_poses_and_answers_as_the_memory(tmp_path, scene, generator, monkeypatch,
                                                                        capsys):
    from eval import offline, session
    from eval.memory_report import draw_pose, pose_renderer
    from eval.metrics import nmae
    from scripts.cli import main

    root, poses, empty = scene
    f = _sharp_pixels(empty)
    monkeypatch.setattr(session, "load_perception", lambda name="dino", head=None: f)
    mem_path, answers, render = tmp_path / "memory.npz", tmp_path / "answers.csv", tmp_path / "render"
    # the paper's rule (each frame answered alike, so the memory itself is the reference below)
    assert main(["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(mem_path), "--quick",
                 "--extractor", "pixels", "--memory-config", "paper"]) == 0
    assert f"teach: wrote {mem_path}: 6 / 64 pairs" in capsys.readouterr().out
    mem = M.load(mem_path)
    # the pairs: F of each teaching image, E(p) of its CSV row
    keys = f.batch(_images(root / "teach"))
    latents = np.asarray(jax.jit(generator.encode_mean)(jnp.asarray(poses, jnp.float32)))
    np.testing.assert_array_equal(np.asarray(mem.keys[:P]), keys)
    np.testing.assert_array_equal(np.asarray(mem.values[:P]), latents)
    assert mem.config == M.MemoryConfig(capacity=64, key_dim=192, value_dim=2)  # the paper's: the defaults
    assert M.read_meta(mem_path)["features"] == f.record and M.read_meta(mem_path)["memory_options"] == "paper"
    # answer takes the options the file records, not the default
    assert main(["answer", str(mem_path), str(root / "test"), "--out", str(answers), "--render", str(render)]) == 0
    assert "memory options paper" in capsys.readouterr().out
    header, rows = _read_answers(answers)
    assert tuple(header) == offline.answer_columns(2)
    assert [r[:2] for r in rows] == [[str(i), f"img_{i:03d}.png"] for i in range(P)]
    got = np.array([r[2:14] for r in rows], float)
    answered, latent, top = got[:, :10], got[:, 10:12], np.array([int(r[14]) for r in rows])
    # the memory's own answers to the held-out images' features (the live USE step answers through
    # M.attend: the same rule in another compiled program, within tests/tolerance.py's bound)
    queries = f.batch(_images(root / "test"))
    d = float(np.exp(mem.log_scale))
    for i, q in enumerate(queries):
        ref = np.asarray(M.attend(mem, jnp.asarray(q)).value)
        np.testing.assert_allclose(latent[i], ref, rtol=0, atol=attention_bound(q, keys, latents, d))
    # the joints are G of the latent (G in another compiled program: tests/tolerance.py's decoder bound)
    half = (generator.cfg.upper_deg - generator.cfg.lower_deg) / 2
    pose_bound = decoder_bound(generator.params["decoder"], latent, half)
    assert np.all(np.abs(answered - np.asarray(generator.g(jnp.asarray(latent, jnp.float32)), np.float64)) <= pose_bound)
    # recovered: each held-out image attends most to its own pose's pair, and the pose answered is
    # nearer to its true pose than to any other taught pose
    assert top.tolist() == list(range(P))
    err = np.asarray(nmae(jnp.asarray(answered[:, None]), jnp.asarray(poses[None])))  # (answer, true pose)
    assert err.argmin(axis=1).tolist() == list(range(P)), err
    # its NMAE is that of G of the memory's answers (the latents above): at most the decoder's
    # rounding, as a share of each joint's range, apart
    from eval.metrics import MOVING_JOINTS, POSE_RANGE_DEG

    ref_nmae = np.asarray(nmae(generator.g(jnp.asarray(latent, jnp.float32)), jnp.asarray(poses)))
    nmae_bound = np.mean((pose_bound / POSE_RANGE_DEG)[:, list(MOVING_JOINTS)], axis=1)
    assert np.all(np.abs(np.diag(err) - ref_nmae) <= nmae_bound)
    # pictures: the frame | the answered pose drawn
    pictures = sorted(render.glob("answer_*.png"))
    assert [p.name for p in pictures] == [offline.RENDER_NAME.format(i) for i in range(P)]
    import cv2

    renderer = pose_renderer()
    try:
        for i in (0, P - 1):
            picture = cv2.imread(str(pictures[i]))
            assert picture.shape == (240 + offline.CAPTION, 320 + 240, 3)
            np.testing.assert_array_equal(picture[:240, 320:], draw_pose(renderer, answered[i]))
    finally:
        renderer.close()


def _stepped(mem, queries, generator):
    """The live USE step on each query in turn, the memory it returns passed on: (latents (T, m),
    latents of each query answered by ``mem`` alone (T, m)). One compiled program, as ``answer``'s."""
    from oneshot.game import make_steps

    steps = make_steps(generator.g, with_weights=True, donate=False)
    threaded, alone, taught = [], [], mem
    for q in queries:
        alone.append(np.asarray(steps.use(taught, jnp.asarray(q)).latent))
        out = steps.use(mem, jnp.asarray(q))
        mem = out.memory
        threaded.append(np.asarray(out.latent))
    return np.array(threaded), np.array(alone)


def test_answer_on_a_video_answers_its_frames_in_order(tmp_path, scene, generator, monkeypatch):
    """The project's default memory (queries centred on the running mean of the frames seen) taught
    and asked through the CLI: each frame is answered by the memory as the frames before it left it
    (this F attends so sharply that the centre barely moves an answer; the real F's test shows it does)."""
    import cv2

    from eval import defaults, session
    from scripts.cli import main

    root, poses, empty = scene
    f = _sharp_pixels(empty)
    monkeypatch.setattr(session, "load_perception", lambda name="dino", head=None: f)
    video = tmp_path / "test.avi"
    frames = _images(root / "test")
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, frames[0].shape[1::-1])
    for frame in frames:
        writer.write(frame)
    writer.release()
    mem_path = tmp_path / "memory.npz"
    assert main(["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(mem_path),
                 "--quick"]) == 0
    mem = M.load(mem_path)
    assert M.read_meta(mem_path)["memory_options"] == defaults.WHOLE_IMAGE_MEMORY and mem.config.center_queries
    assert main(["answer", str(mem_path), str(video), "--out", str(tmp_path / "a.csv")]) == 0
    _, rows = _read_answers(tmp_path / "a.csv")
    assert [r[:2] for r in rows] == [[str(i), str(i)] for i in range(P)]
    cap = cv2.VideoCapture(str(video))
    decoded = [cap.read()[1] for _ in range(P)]
    cap.release()
    threaded, _ = _stepped(mem, f.batch(decoded), generator)  # the frames as OpenCV decodes them
    # the CSV's 9 significant digits give a float32 back exactly
    np.testing.assert_array_equal(np.array([r[12:14] for r in rows], float).astype(np.float32), threaded)
    assert [int(r[14]) for r in rows] == list(range(P))  # JPEG frames still find their own pose


def test_teach_from_latent_columns_and_with_the_real_f(tmp_path, scene, generator):
    """The latent columns are stored as given; DINOv2 with the default head (4x4 pooled, relative)
    runs on every image, the memory has the default options, and each frame is answered as the
    live USE step answers it after the frames before (a few seconds of F)."""
    from eval import defaults, session
    from scripts.cli import main

    root, _, _ = scene
    rng = np.random.default_rng(0)
    latents = rng.normal(size=(P, 2)).round(4)
    csv_path = _write_csv(tmp_path / "latents.csv", ["latent_0", "latent_1"], latents.tolist())
    mem_path = tmp_path / "memory.npz"
    assert main(["teach", str(root / "teach"), "--poses", str(csv_path), "--out", str(mem_path), "--quick"]) == 0
    mem = M.load(mem_path)
    np.testing.assert_array_equal(np.asarray(mem.values[:P]), latents.astype(np.float32))
    dino = session.load_perception("dino", defaults.WHOLE_IMAGE_HEAD)
    meta = M.read_meta(mem_path)
    assert meta["features"] == dino.record and dino.record["head"] == defaults.WHOLE_IMAGE_HEAD == "pool4_relative"
    assert (dino.record["pool"], dino.record["relative"]) == (4, True) and mem.config.key_dim == dino.size == 16 * 384
    assert meta["memory_options"] == defaults.WHOLE_IMAGE_MEMORY and mem.config.center_queries
    keys = dino.batch(_images(root / "teach"))
    np.testing.assert_allclose(np.asarray(mem.keys[:P]), keys, rtol=0, atol=0)
    assert main(["answer", str(mem_path), str(root / "test"), "--out", str(tmp_path / "a.csv")]) == 0
    _, rows = _read_answers(tmp_path / "a.csv")
    threaded, alone = _stepped(mem, dino.batch(_images(root / "test")), generator)
    np.testing.assert_array_equal(np.array([r[12:14] for r in rows], float).astype(np.float32), threaded)
    assert not np.allclose(threaded[1:], alone[1:])  # each frame moved the centre the next is answered from


@pytest.fixture
def no_work(monkeypatch):
    """Loading G or F, or running F, fails: what is refused must be refused before them."""
    from eval import game, session

    def fail(*a, **k):
        raise AssertionError("the command started its work before checking its input")

    monkeypatch.setattr(game, "ensure_dataset", fail)
    monkeypatch.setattr(session, "load_perception", fail)


def _bad_csv(tmp_path, scene, header=None, rows=None, edit=None):
    root, poses, _ = scene
    header = header or ["image", *C.POSE_JOINTS]
    rows = rows or [[f"img_{i:03d}.png", *p] for i, p in enumerate(poses)]
    rows = [list(r) for r in rows]
    if edit:
        edit(header, rows)
    return _write_csv(tmp_path / "bad.csv", header, rows)


def _set(row, col, value):
    def edit(header, rows):
        rows[row][header.index(col)] = value
    return edit


@pytest.mark.parametrize("kind, expected", [
    ("missing column", "bad.csv: column 'left_elbow' is missing; expected all 10 joint columns (right_shoulder_pitch, "),
    ("misspelt column", "bad.csv: column 'left_elbow' is missing (the header has the unknown column 'left_elbo'); "
                        "expected all 10 joint columns"),
    ("unknown column", "bad.csv: unknown column 'notes'; expected only right_shoulder_pitch, "),
    ("too few rows", "bad.csv: 5 rows; expected 6, one row per image of "),
    ("short row", "bad.csv: row 2 (line 3) has 10 fields; expected 11, one per column of the header"),
    ("not a number", "bad.csv: row 3 (line 4), column 'right_elbow': 'ninety' is not a finite number; expected an "
                     "angle in degrees"),
    ("not finite", "bad.csv: row 1 (line 2), column 'left_shoulder_yaw': 'nan' is not a finite number"),
    ("out of range", "bad.csv: row 4 (line 5), column 'right_elbow': 120 deg is outside the joint's range; expected "
                     "15.5 to 106 deg (iCub_SIM's limits)"),
    ("wrong image", "bad.csv: row 2 (line 3), column 'image': 'img_000.png'; expected 'img_001.png' (image 2 of "
                    "the images of "),
    ("both kinds", "bad.csv: header has joint columns (right_shoulder_pitch, ...) and latent columns (latent_0, "),
    ("latent gap", "bad.csv: latent columns latent_0, latent_2; expected latent_0, latent_1"),
])
def test_bad_poses_csv_is_one_line_before_any_work(tmp_path, scene, capsys, no_work, kind, expected):
    root = scene[0]
    edits = {
        "missing column": lambda h, r: [h.pop(h.index("left_elbow"))] + [x.pop(9) for x in r],
        "misspelt column": lambda h, r: h.__setitem__(h.index("left_elbow"), "left_elbo"),
        "unknown column": lambda h, r: [h.append("notes")] + [x.append("ok") for x in r],
        "too few rows": lambda h, r: r.pop(),
        "short row": lambda h, r: r[1].pop(),
        "not a number": _set(2, "right_elbow", "ninety"),
        "not finite": _set(0, "left_shoulder_yaw", "nan"),
        "out of range": _set(3, "right_elbow", "120"),
        "wrong image": _set(1, "image", "img_000.png"),
        "both kinds": lambda h, r: [h.append("latent_0")] + [x.append(0.0) for x in r],
        "latent gap": None,
    }
    if kind == "latent gap":
        path = _write_csv(tmp_path / "bad.csv", ["latent_0", "latent_2"], [[0.0, 0.0]] * P)
    else:
        path = _bad_csv(tmp_path, scene, edit=edits[kind])
    out = tmp_path / "memory.npz"
    line = cli_error(capsys, ["teach", str(root / "teach"), "--poses", str(path), "--out", str(out)])
    assert line.startswith(f"oneshot teach: error: {tmp_path / expected}"), line
    assert not out.exists()


def test_bad_images_video_and_memory_are_one_line(tmp_path, scene, capsys, no_work):
    root = scene[0]
    csv_path = root / "poses.csv"
    fake = tmp_path / "clip.mp4"
    fake.write_text("not a video")
    out = tmp_path / "memory.npz"
    assert cli_error(capsys, ["teach", str(fake), "--poses", str(csv_path), "--out", str(out)]) == (
        f"oneshot teach: error: IMAGES_OR_VIDEO {fake}: cannot open it as a video (OpenCV reads no frame); expected "
        "a video file or a folder of images")
    (tmp_path / "none").mkdir()
    assert "the folder holds no images" in cli_error(capsys, ["teach", str(tmp_path / "none"), "--poses", str(csv_path),
                                                              "--out", str(out)])
    assert cli_error(capsys, ["teach", str(root / "teach"), "--poses", str(tmp_path / "no.csv"), "--out", str(out)]) \
        == f"oneshot teach: error: --poses {tmp_path / 'no.csv'}: no such file; expected a CSV of one row per image"
    assert "--capacity 3: the CSV has 6 rows" in cli_error(
        capsys, ["teach", str(root / "teach"), "--poses", str(csv_path), "--out", str(out), "--capacity", "3"])
    assert not out.exists()
    empty = M.save(tmp_path / "empty.npz", M.init(4, 192, 2))
    assert cli_error(capsys, ["answer", str(empty), str(root / "test"), "--out", str(tmp_path / "a.csv")]) == (
        f"oneshot answer: error: {empty}: the memory holds no pairs; expected a taught memory")
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "answer_00000.png").write_bytes(b"earlier")
    assert "holds answer_*.png pictures of an earlier run" in cli_error(
        capsys, ["answer", str(empty), str(root / "test"), "--out", str(tmp_path / "a.csv"), "--render", str(tmp_path / "r")])
    assert not (tmp_path / "a.csv").exists() and (tmp_path / "r" / "answer_00000.png").read_bytes() == b"earlier"


def test_answer_refuses_another_f_and_teach_keeps_an_earlier_memory(tmp_path, scene, capsys, monkeypatch):
    from eval import session
    from scripts.cli import main

    root, _, empty = scene
    monkeypatch.setattr(session, "load_perception", lambda name="dino", head=None: _sharp_pixels(empty))
    out = tmp_path / "memory.npz"
    args = ["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(out), "--quick"]
    assert main(args) == 0 and main(args) == 0
    assert f"kept the memory that was at {out} as {tmp_path / 'memory.1.npz'}" in capsys.readouterr().out
    assert (tmp_path / "memory.1.npz").read_bytes() != b"" and M.load(tmp_path / "memory.1.npz").config.key_dim == 192
    line = cli_error(capsys, ["answer", str(out), str(root / "test"), "--out", str(tmp_path / "a.csv"),
                              "--extractor", "dino"])
    assert line == (f"oneshot answer: error: --extractor dino: {out} was taught with F 'pixels' (field "
                    "'meta.features.name'); expected that or no option")


@pytest.mark.slow
def test_answer_takes_the_head_and_options_recorded_and_refuses_others(tmp_path, scene, capsys, monkeypatch):
    """``answer`` builds F with the head the memory records and answers with its option set; a file
    saved before the record (a CLS head as its pool grid, no option set) is the old CLS/paper setup
    when its config is the paper's, and refused otherwise; a head or option set other than the
    record's is one line naming the file, the field and the value expected, before F or G loads."""
    from eval import defaults, game, session
    from eval.session import Perception
    from scripts.cli import main

    root, _, empty = scene
    sharp = _sharp_pixels(empty)
    made = []

    def perception(name="dino", head=None):  # F as a memory of these records asks for it
        made.append((name, head))
        return Perception(name, sharp.size, dict(record, head=head) if name == "dino" else sharp.record, sharp.batch)

    record = {"name": "dino", "model": "dinov2-s14", "pool": 4, "relative": True, "identity": "test/sharp"}
    monkeypatch.setattr(session, "load_perception", perception)
    taught = tmp_path / "taught.npz"
    assert main(["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(taught), "--quick",
                 "--head", "pool4_relative"]) == 0
    assert made == [("dino", "pool4_relative")] and M.read_meta(taught)["features"]["head"] == "pool4_relative"
    a = ["answer", str(taught), str(root / "test"), "--out"]
    assert main(a + [str(tmp_path / "a.csv")]) == 0 and made[-1] == ("dino", "pool4_relative")
    # a file of the paper's options from before the record: its pool grid says CLS, it answers as the CLS/paper setup
    record = dict(record, pool=0, relative=False)
    paper = M.MemoryConfig(capacity=64, key_dim=192, value_dim=2)  # MemoryConfig's defaults: the paper's rule
    old = M.save(tmp_path / "old.npz", M.of_stored(paper, *M.pairs(M.load(taught))), {"features": record})
    assert main(["answer", str(old), str(root / "test"), "--out", str(tmp_path / "b.csv")]) == 0
    assert made[-1] == ("dino", "cls") and "memory options paper" in capsys.readouterr().out

    def no_work(*a, **k):
        raise AssertionError("answer loaded F or G before checking the memory's record")

    monkeypatch.setattr(game, "ensure_dataset", no_work)
    monkeypatch.setattr(session, "load_perception", no_work)
    csv = str(tmp_path / "c.csv")
    assert cli_error(capsys, a + [csv, "--head", "cls"]) == (
        f"oneshot answer: error: --head cls: {taught} was taught with the head 'pool4_relative' (field "
        "'meta.features.head'); expected that or no option")
    assert cli_error(capsys, a + [csv, "--memory-config", "paper"]) == (
        f"oneshot answer: error: --memory-config paper: {taught} was taught with the option set "
        f"'{defaults.WHOLE_IMAGE_MEMORY}' (field 'meta.memory_options'); expected that or no option")
    assert cli_error(capsys, ["answer", str(old), str(root / "test"), "--out", csv, "--head", "pool4_relative"]) == (
        f"oneshot answer: error: --head pool4_relative: {old} was taught with the head 'cls' (field "
        "'meta.features.head'); expected that or no option")
    bare = M.save(tmp_path / "bare.npz", M.load(taught))  # the default's config, no record at all
    assert cli_error(capsys, ["answer", str(bare), str(root / "test"), "--out", csv]) == (
        f"oneshot answer: error: {bare}: memory config field 'similarity' is 'cosine'; expected 'dot' (the paper's "
        "options, as a file that records none (field 'meta.memory_options') is taken to hold; give --memory-config "
        "NAME of its options)")
    assert cli_error(capsys, ["answer", str(bare), str(root / "test"), "--out", csv, "--memory-config",
                              defaults.WHOLE_IMAGE_MEMORY]) == (
        f"oneshot answer: error: {bare}: records no feature head (field 'meta.features.head'); expected a file that "
        "does, or --head NAME of its keys")
    assert not (tmp_path / "c.csv").exists()


def test_an_unreadable_image_writes_nothing(tmp_path, scene, capsys, monkeypatch):
    """F meets a broken image only after the CSV passed: the error names it and no file is written
    (the answers CSV and the memory are written whole, at the end)."""
    import shutil

    from eval import session

    root, _, empty = scene
    monkeypatch.setattr(session, "load_perception", lambda name="dino", head=None: _sharp_pixels(empty))
    broken = tmp_path / "frames"
    shutil.copytree(root / "test", broken)
    (broken / "img_005.png").write_bytes(b"not a png")
    out = tmp_path / "memory.npz"
    line = cli_error(capsys, ["teach", str(broken), "--poses", str(root / "poses.csv"), "--out", str(out), "--quick"])
    assert line == (f"oneshot teach: error: {broken / 'img_005.png'}: not an image OpenCV can read; expected a "
                    "colour image")
    assert cli_error(capsys, ["answer", str(tmp_path / "missing.npz"), str(broken), "--out", str(tmp_path / "a.csv")]) \
        == f"oneshot answer: error: {tmp_path / 'missing.npz'}: no such memory file"
    from scripts.cli import main

    assert main(["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(out), "--quick"]) == 0
    line = cli_error(capsys, ["answer", str(out), str(broken), "--out", str(tmp_path / "a.csv"), "--render",
                              str(tmp_path / "r")])
    assert line.endswith(f"{broken / 'img_005.png'}: not an image OpenCV can read; expected a colour image")
    assert not (tmp_path / "a.csv").exists() and not (tmp_path / "r").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "memory.npz"]


def test_answer_judge_scores_each_frame_and_has_no_score_where_nobody_is(tmp_path, scene, capsys, monkeypatch):
    """``answer --judge --empty``: a judge_deg column, the judge's score of each answer against its
    frame (``eval.judge.Judge``, recomputed here, to the CSV's 9 digits), an angle for each frame
    with the examiner, and empty for a frame of the empty room, never a made-up score. (How well the
    judge scores is measured in ``test_pose`` and ``oneshot pose-eval``: this tall examiner near the
    camera has the head above the frame, BlazePose's hardest case, 26-81 deg off for the copied pose.)"""
    import shutil

    import cv2

    from eval import session
    from eval.judge import Judge
    from scripts.cli import main

    root, poses, empty = scene
    monkeypatch.setattr(session, "load_perception", lambda name="dino", head=None: _sharp_pixels(empty))
    mem_path = tmp_path / "memory.npz"
    assert main(["teach", str(root / "teach"), "--poses", str(root / "poses.csv"), "--out", str(mem_path), "--quick",
                 "--extractor", "pixels"]) == 0
    frames = tmp_path / "frames"
    shutil.copytree(root / "test", frames)
    cv2.imwrite(str(frames / "img_999.png"), empty)  # nobody in view
    cv2.imwrite(str(tmp_path / "empty.png"), empty)
    capsys.readouterr()
    answers = tmp_path / "answers.csv"
    assert main(["answer", str(mem_path), str(frames), "--out", str(answers), "--judge",
                 "--empty", str(tmp_path / "empty.png")]) == 0
    assert f"over {P} frames with a person; nobody found in 1" in capsys.readouterr().out
    header, rows = _read_answers(answers)
    assert header[-1] == "judge_deg" and len(rows) == P + 1 and rows[-1][-1] == ""
    judge = Judge(empty)
    # The CSV holds the answered joints to 9 digits; the judge takes them to float32, where the
    # rounded and the exact angle may land one ulp apart: each of a segment's <= 4 joints then turns
    # its direction by eps32 x |q| <= eps32 x 180 deg, plus the CSV's own 9 digits of the score.
    bound = 4 * float(np.finfo(np.float32).eps) * 180.0 + 180.0 * 1e-9
    for row, image in zip(rows[:P], _images(frames)):
        got = float(row[-1])
        assert got == pytest.approx(judge.score(image, np.array(row[2:12], float)), abs=bound)
        assert 0.0 <= got <= 180.0


def test_answer_judge_options_are_checked_before_any_work(tmp_path, scene, capsys, no_work):
    root, _, _ = scene
    mem = tmp_path / "m.npz"
    out = str(tmp_path / "a.csv")
    assert "--empty: only used with --judge" in cli_error(capsys, ["answer", str(mem), str(root / "test"), "--out", out,
                                                                    "--empty", "x.png"])
    (tmp_path / "x.png").write_bytes(b"not a png")
    line = cli_error(capsys, ["answer", str(mem), str(root / "test"), "--out", out, "--judge", "--empty",
                              str(tmp_path / "x.png")])
    assert "x.png: not an image OpenCV can read" in line
