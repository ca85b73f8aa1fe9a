"""The live system's control and action agents, the MuJoCo backend and ``oneshot play`` end to end."""

import dataclasses
import json
import time

import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import memory as M
from oneshot.agents.control import ACQUIRE, USE, ControlAgent
from oneshot.agents.perception import Features
from oneshot.agents.whistle import Whistle
from oneshot.blackboard import Blackboard
from oneshot.game import make_steps
from helpers import linear_g as _linear_g, wait_until as _wait
from tolerance import attention_bound


@pytest.fixture(scope="module")
def generator():
    from eval.game import ensure_dataset, ensure_generator
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    path, _ = ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)
    g, _ = ensure_generator(path, progress=False)
    return g


def test_sim_robot_moves_at_the_speed_limit():
    from robots.icub.sim import SimICub, rest_pose

    robot = SimICub(max_speed_deg_s=60.0)
    np.testing.assert_allclose(robot.read_pose(), rest_pose(), atol=1e-6)
    goal = rest_pose()
    goal[0], goal[8] = -85.0, 90.0  # 60 and 40 deg away
    robot.send_pose(goal)
    trace = []
    for _ in range(12):
        robot.advance(0.1)
        trace.append(robot.read_pose())
    trace = np.array(trace)
    speed = np.abs(np.diff(trace, axis=0)) / 0.1
    assert speed.max() <= 60.0 * 1.05  # never faster than the limit
    # After 0.5 s each joint has covered about 30 deg (set point at 60 deg/s, a few ms of lag).
    assert 25.0 <= abs(trace[4, 0] - rest_pose()[0]) <= 30.5
    assert 25.0 <= abs(trace[4, 8] - rest_pose()[8]) <= 30.5
    for _ in range(4):
        robot.advance(0.25)
    assert robot.settled(0.5)
    np.testing.assert_allclose(robot.read_pose(), goal, atol=0.5)
    # Out-of-limit commands go to the nearest legal pose (iCub_SIM's ranges, iKin's coupled shoulder limits).
    from robots.icub.constants import within_limits

    sent = robot.send_pose(np.full(10, 500.0))
    assert within_limits(sent[:5]) and within_limits(sent[5:])


def test_control_stores_only_on_short_whistles_and_loses_none():
    steps = make_steps(_linear_g)
    latents = np.arange(20, dtype=np.float32).reshape(10, 2) / 10
    control = ControlAgent(steps, M.init(16, 4, 2), latents)
    board = Blackboard()
    board.add(control)
    with board:
        _wait(lambda: board.read("act") is not None)
        assert board.read("mode") == ACQUIRE
        np.testing.assert_allclose(board.read("act").latent, latents[0])
        for i in range(5):  # features alone store nothing
            board.write("features", Features(np.full(4, i, np.float32), i, 0.0, 0.0, 0.0, 0))
        time.sleep(0.2)
        assert control.pairs == 0
        q = np.array([1.0, -2.0, 3.0, 0.5], np.float32)
        board.write("features", Features(q, 10, 0.0, 0.0, 0.0, 0))
        for _ in range(3):  # a burst of whistles: every one is handled
            board.write("whistle", Whistle.SHORT)
        _wait(lambda: control.pairs == 3)
        np.testing.assert_allclose(board.read("act").latent, latents[3])
        board.write("whistle", Whistle.LONG)
        _wait(lambda: board.read("mode") == USE)
        v0 = board.version("act")
        board.write("features", Features(q, 11, 0.0, 0.0, 0.0, 0))
        _wait(lambda: board.version("act") > v0)
        act = board.read("act")
    assert not board.errors
    mem = control.memory
    assert int(mem.count) == 3
    np.testing.assert_allclose(np.asarray(mem.keys[:3]), np.tile(q, (3, 1)))
    np.testing.assert_allclose(np.asarray(mem.values[:3]), latents[:3])
    # The answer is the memory's: A(q, K, V) through oneshot.memory directly, and G of it.
    # Three equal keys: equal logits, weights 1/3 each, so either path (the step's jitted USE, the
    # memory's own) computes the mean of three positive values with a few float32 roundings (the
    # weight or the division, two additions), within 2 eps32 of it relative; two such paths differ
    # by at most 4 eps32, and G's x 10 adds one more rounding.
    eps = np.finfo(np.float32).eps
    ref = np.asarray(M.use(mem, jnp.asarray(q)))
    np.testing.assert_allclose(act.latent, ref, rtol=4 * eps)
    np.testing.assert_allclose(act.pose, np.asarray(_linear_g(jnp.asarray(ref))), rtol=5 * eps)
    np.testing.assert_allclose(ref, latents[:3].mean(0), rtol=4 * eps)  # equal keys: the mean value


def test_empty_memory_in_use_rests_and_says_so():
    from oneshot.agents.action import ActionAgent
    from robots.icub.sim import SimICub, rest_pose

    control = ControlAgent(make_steps(_linear_g), M.init(8, 4, 2), mode=USE)
    action = ActionAgent(_linear_g, SimICub(), rest_pose=rest_pose(), period=0.02)
    board = Blackboard()
    board.add(control)
    board.add(action)
    with board:
        board.write("features", Features(np.ones(4, np.float32), 0, board.clock(), 0.0, 0.0, 0))
        _wait(lambda: board.read("status") is not None and board.read("status").empty)
        _wait(lambda: action.commands >= 1)
        time.sleep(0.1)
    assert not board.errors and control.answers == 1
    assert board.read("act").latent is None
    assert "empty" in board.read("status").message
    np.testing.assert_allclose(board.read("robot").target, rest_pose())
    np.testing.assert_allclose(board.read("robot").pose, rest_pose(), atol=0.5)


def test_live_use_centres_queries_on_the_running_mean_a_resumed_memory_kept(tmp_path):
    """The whole image's default memory centres each query on the running mean of the queries seen
    (``adaptive_cosine_m0.8_t0.05``; the project's default, cosine t = 0.01 on the crop, does not). Resumed from a
    file (``SavedMemory.start``, into more slots) it keeps that mean; the live USE step advances it
    once per answered frame (the agent's warm-up step not at all), and each answer is that of the
    memory as the frames before left it: the step applied frame after frame, bit for bit (one
    compiled program on the same numbers)."""
    from eval import defaults, session

    rng = np.random.default_rng(3)
    n, mom = 8, 0.8
    cfg = session.memory_config(5, n, 2, defaults.WHOLE_IMAGE_MEMORY)
    assert cfg.center_queries and cfg.query_momentum == mom
    taught = M.acquire_many(M.init(cfg), jnp.asarray(rng.normal(size=(5, n)) * 3, jnp.float32),
                            jnp.asarray(rng.uniform(-1, 1, size=(5, 2)), jnp.float32))
    seen = M.observe(taught, jnp.asarray(rng.normal(size=(4, n)), jnp.float32))  # an earlier session's frames
    path = M.save(tmp_path / "memory.npz", seen, {"memory_options": defaults.WHOLE_IMAGE_MEMORY})
    saved = session.SavedMemory.open(path)
    start = saved.start(16, 4)
    assert start.config.capacity == 16
    np.testing.assert_array_equal(np.asarray(start.query_mean), np.asarray(seen.query_mean))
    assert float(start.query_decay) == float(seen.query_decay) == pytest.approx(mom**4, rel=1e-6)
    steps = make_steps(_linear_g)
    control = ControlAgent(steps, start, mode=USE)
    queries = rng.normal(size=(6, n)).astype(np.float32) * 3
    answers = []
    board = Blackboard()
    board.add(control)
    with board:
        _wait(lambda: board.read("status") is not None)
        for i, q in enumerate(queries):
            v0 = board.version("act")
            board.write("features", Features(q, i, 0.0, 0.0, 0.0, 0))
            _wait(lambda: board.version("act") > v0)
            answers.append(np.asarray(board.read("act").latent))
    assert not board.errors and control.answers == len(queries)
    ref, expected, alone = session.SavedMemory.open(path).start(16, 4), [], []
    for q in queries:
        alone.append(np.asarray(steps.use(start, jnp.asarray(q)).latent))  # each frame as if the first
        out = steps.use(ref, jnp.asarray(q))
        ref = out.memory
        expected.append(np.asarray(out.latent))
    np.testing.assert_array_equal(np.array(answers), np.array(expected))
    assert not np.allclose(np.array(expected)[1:], np.array(alone)[1:])  # the mean moved with every frame
    decay = np.float32(seen.query_decay)
    for _ in queries:  # observe multiplies the key mean's weight by m, once per query (float32)
        decay = np.float32(np.float32(mom) * decay)
    assert np.float32(control.memory.query_decay) == decay
    np.testing.assert_array_equal(np.asarray(control.memory.query_mean), np.asarray(ref.query_mean))


def _lines(out):
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def test_play_sim_end_to_end_matches_the_offline_memory(tmp_path, generator):
    """The live system against ``oneshot.memory`` on the same images, with the paper's rule (a
    memory that answers each query alike: the reference below needs no running mean); the judge on
    (it reads frames only): every USE answer has its score, the summary their median."""
    from eval import session
    from eval.play import PlaySpec, pixel_features, pose_nmae, run_sim
    from robots.examiner.conditions import sample_conditions
    from robots.scene import World, WorldConfig

    spec = PlaySpec(pairs=3, use_poses=2, hold_s=0.8, seconds=50, speed_deg_s=120.0, gif_fps=3.0, judge=True)
    out = tmp_path / "play"
    s = run_sim(spec, out, generator, extractor=session.load_perception("pixels"), log=lambda *a: None,
                options="paper")
    assert s["stop_reasons"] == ["examiner: the script is done"] and not s["errors"] and not s["stuck"]
    lines = _lines(out)
    setup = {"extractor": "pixels", "head": None, "memory_options": "paper", "nuisance": None}
    assert lines[0] == {"event": "setup", **setup} and s["setup"] == setup
    stored = [l for l in lines if l["event"] == "stored"]
    uses = [l for l in lines if l["event"] == "use"]
    # Pairs only on whistles: one per short whistle; the long whistle toggled to USE.
    assert s["pairs"] == len(stored) == s["short_whistles"] == 3 and s["long_whistles"] == 1 and s["mode"] == USE
    assert [l["event"] for l in lines].index("use") > [l["event"] for l in lines].index("stored") + 1
    # USE answers every frame: consecutive frame indices (the fake F never drops one).
    frames = [l["frame"] for l in uses]
    assert len(uses) == s["answers"] >= 8 and frames == list(range(frames[0], frames[0] + len(frames)))
    # The same images through oneshot.memory directly give the same keys, answers and errors.
    condition = sample_conditions(spec.split, 1, seed=spec.seed)[0]
    mem = M.load(out / "memory.npz")
    ref = M.init(spec.capacity, mem.config.key_dim, 2)  # MemoryConfig's defaults: the paper's rule
    assert mem.config == ref.config
    with World(WorldConfig(threads=1)) as world:
        def feats(pose):
            return pixel_features(world.render(np.asarray(pose)[None], condition)[0])

        for i, l in enumerate(stored):
            k = feats(l["examiner_pose"])
            np.testing.assert_allclose(np.asarray(mem.keys[i]), k, atol=1e-6)
            np.testing.assert_allclose(np.asarray(mem.values[i]), l["latent"])
            ref = M.acquire(ref, jnp.asarray(k), jnp.asarray(l["latent"], jnp.float32))
            # the examiner copied the robot's settled pose, within a degree of G(v)
            assert np.max(np.abs(np.asarray(l["examiner_pose"]) - l["pose"])) <= 1.0
        g = generator.g
        for l in uses[:: max(1, len(uses) // 6)]:
            # the live USE step returns the weights too, so it answers through M.attend
            q = feats(l["examiner_pose"])
            v = np.asarray(M.attend(ref, jnp.asarray(q)).value)
            # two float32 programs of one rule (tests/tolerance.py), plus the stored keys' own
            # difference from these (<= 1e-6 each, above) carried through the logits
            keys, values = np.asarray(ref.keys)[:int(ref.count)], np.asarray(ref.values)[:int(ref.count)]
            d = float(np.exp(ref.log_scale))
            bound = attention_bound(q, keys, values, d, ref.config.similarity) \
                + 2 * np.abs(q).sum() * 1e-6 / d * np.abs(values).max()
            np.testing.assert_allclose(l["latent"], v, rtol=0, atol=bound)
            pose = np.asarray(g(jnp.asarray(v)))
            assert l["nmae8"] == pytest.approx(pose_nmae(pose, np.asarray(l["examiner_pose"])), abs=1e-6)
    assert int(mem.count) == 3
    judged = [l["judge_deg"] for l in uses]
    scores = [j for j in judged if j is not None]
    assert len(scores) >= len(uses) // 2 and all(0.0 <= j <= 180.0 for j in scores)
    assert s["use_judged"] == len(scores) and s["use_judge_deg_median"] == pytest.approx(np.median(scores))
    assert not any("judge_deg" in l for l in stored)
    assert (out / "play.gif").stat().st_size > 1000
    assert all(0 <= x < 1.0 for x in s["latency_s"])


def test_camera_ending_stops_cleanly_and_saves_the_memory(tmp_path, generator):
    from eval.play import PlaySpec, pixel_features, run_sim

    def dying(scene, n=64):
        count = [0]

        def frame():
            count[0] += 1
            return scene() if count[0] <= n else None
        return frame

    spec = PlaySpec(pairs=50, use_poses=1, seconds=30, speed_deg_s=120.0, gif_fps=0.0)
    out = tmp_path / "dies"
    s = run_sim(spec, out, generator, extractor=pixel_features, camera_fn=dying, log=lambda *a: None)
    (reason,) = s["stop_reasons"]
    assert reason == "camera: frame: ended after 64 frames", reason
    assert not s["stuck"] and not s["errors"]
    mem = M.load(out / "memory.npz")
    stored = [l for l in _lines(out) if l["event"] == "stored"]
    assert 1 <= s["pairs"] == int(mem.count) == len(stored) < 50
    np.testing.assert_allclose(np.asarray(mem.values[: len(stored)]), [l["latent"] for l in stored])


def test_play_cli_with_yarp_robot_stops_when_the_server_goes_away(tmp_path, generator):
    import threading

    import cv2

    from scripts.cli import main
    from tests.fake_yarp import FakeYarp
    from oneshot.agents.whistle import noise, whistle_tone, write_wav

    frames = tmp_path / "frames"
    frames.mkdir()
    rng = np.random.default_rng(0)
    for i in range(200):
        cv2.imwrite(str(frames / f"{i:04d}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    audio = np.concatenate([noise(44100, 0.01, rng=rng), whistle_tone(0.4, rng=rng), noise(8 * 44100, 0.01, rng=rng)])
    write_wav(tmp_path / "audio.wav", audio)
    server = FakeYarp()
    def stop_after_commands():  # the server goes away once the robot is being driven
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            sets = [c for c in server.commands("/icubSim/right_arm/rpc:i") if c.startswith("set poss")]
            if len(sets) >= 1:
                break
            time.sleep(0.05)
        time.sleep(2.5)
        server.stop()

    timer = threading.Thread(target=stop_after_commands)
    timer.start()
    out = tmp_path / "live"
    try:
        rc = main(["play", "--camera", str(frames), "--robot", f"yarp://127.0.0.1:{server.port}", "--quick",
                   "--audio", str(tmp_path / "audio.wav"), "--extractor", "pixels", "--seconds", "15",
                   "--out", str(out)])
    finally:
        timer.join()
        server.stop()
    s = json.loads((out / "summary.json").read_text())
    assert rc == 1
    assert any(r.startswith("action: failed: YarpError: /icubSim/") for r in s["stop_reasons"]), s["stop_reasons"]
    assert s["pairs"] == 1 and s["short_whistles"] == 1  # the whistle in the WAV stored one pair
    mem = M.load(out / "memory.npz")
    assert int(mem.count) == 1
    # the project's default memory, the benchmark's chosen option set at the session's capacity
    from eval.trials import candidate_configs

    chosen = _benchmark_default()["memory"]
    assert mem.config == dataclasses.replace(candidate_configs(mem.config.key_dim, 2)[chosen], capacity=64)
    # a YARP robot's joint ranges are recorded with the setup (the fake's boards do not tell theirs)
    assert s["setup"] == {"extractor": "pixels", "head": None, "memory_options": chosen, "nuisance": None,
                          "robot_limits": "iCub_SIM's ranges"}
    assert {k: v for k, v in s["setup"].items() if k != "robot_limits"} == {
        k: v for k, v in _lines(out)[0].items() if k != "event"}
    assert M.read_meta(out / "memory.npz")["memory_options"] == chosen
    assert any(c.startswith("set poss") for c in server.commands("/icubSim/right_arm/rpc:i"))


_FAKE_G = __import__("types").SimpleNamespace(folder=__import__("pathlib").Path("vae-fake"), latent_dim=2)
"""What a test that never plays needs of G: the name and latent size a memory file records."""


BENCHMARK_RECORD = __import__("pathlib").Path(__file__).resolve().parents[1] / "docs/results/benchmark_full/benchmark.json.gz"
"""The committed full benchmark run, whose ``default`` the project's default must be."""


def _benchmark_default() -> dict:
    """The ``default`` the full benchmark recorded: {"head", "memory", "selection"}."""
    import gzip

    record = json.loads(gzip.decompress(BENCHMARK_RECORD.read_bytes()))
    return {**record["default"], "whole_image": record["default_whole_image"]}


def test_the_default_is_the_one_the_full_benchmark_chose():
    from eval import defaults
    from eval.game import HEADS
    from eval.trials import candidate_configs

    from eval.views import CROP_HEADS

    chosen = _benchmark_default()
    assert (defaults.HEAD, defaults.MEMORY) == (chosen["head"], chosen["memory"])
    assert chosen["selection"]["chosen"] == f"{defaults.HEAD}/{defaults.MEMORY}"
    image = chosen["whole_image"]  # the same rule among the whole image's heads, on the same games
    assert (defaults.WHOLE_IMAGE_HEAD, defaults.WHOLE_IMAGE_MEMORY) == (image["head"], image["memory"])
    assert image["selection"]["games"] == chosen["selection"]["games"]
    assert {n: s for n, s in chosen["selection"]["scores"].items() if n.split("/")[0] in HEADS} == image["selection"]["scores"]
    assert defaults.RECORD == BENCHMARK_RECORD
    assert defaults.HEAD in {**HEADS, **CROP_HEADS} and defaults.MEMORY in candidate_configs()
    assert defaults.WHOLE_IMAGE_HEAD in HEADS and defaults.WHOLE_IMAGE_MEMORY in candidate_configs()
    # the record is a run of the benchmark as the code defines it now
    from eval.benchmark import VERSION, BenchmarkSpec

    import gzip

    record = json.loads(gzip.decompress(BENCHMARK_RECORD.read_bytes()))
    assert record["benchmark"] == json.loads(json.dumps(BenchmarkSpec.full().to_json())) and record["benchmark"]["version"] == VERSION


class _FakeExtractor:
    """What ``eval.session.load_perception`` needs of an extractor; the config it was made with kept."""

    def __init__(self, config):
        self.config = config
        self.identity = f"fake/pool{config.pool}/relative{config.relative}"
        self.feature_size = 384 * max(config.pool, 1) ** 2

    def __call__(self, images):
        return np.zeros((len(images), self.feature_size), np.float32)


def test_play_builds_the_default_head_and_memory_and_the_papers_by_name(tmp_path, monkeypatch):
    """``play --sim`` asks F for the crop's 8x8 relative head and builds the benchmark's cosine memory
    (t = 0.01, nothing centred); ``--head pool4_relative --memory-config adaptive_cosine_m0.8_t0.05``
    the whole image's default; ``--head cls --memory-config paper`` gives the setup every session had
    before: the CLS token, MemoryConfig's defaults."""
    from eval import game, play
    from oneshot import extractor as E
    from scripts.cli import main

    asked, seen = [], {}
    monkeypatch.setattr(E, "load_extractor", lambda config: asked.append(config) or _FakeExtractor(config))
    monkeypatch.setattr(game, "ensure_dataset", lambda **k: ("dataset.npz", False))
    monkeypatch.setattr(game, "ensure_generator", lambda d, **k: (_FAKE_G, False))

    def fake_run_sim(spec, out, generator, extractor, **kw):  # the memory run_sim would start
        memory, _ = play._start_memory(spec.capacity, extractor.size, 2, kw["resume"], spec.pairs,
                                       lambda *a: None, kw["options"])
        seen.update(kw, config=memory.config, features=extractor.record)
        return {"pairs": spec.pairs, "answers": 0, "errors": [], "refused": 0, "previous_memory": None}

    monkeypatch.setattr(play, "run_sim", fake_run_sim)
    assert main(["play", "--sim", "--out", str(tmp_path / "default")]) == 0
    assert asked == [E.ExtractorConfig(pool=8, relative=True)]
    c = seen["config"]
    assert (c.capacity, c.key_dim, c.similarity, c.temperature, c.center_keys, c.center_queries) \
        == (64, 64 * 384, "cosine", 0.01, False, False)
    assert seen["options"] == seen["meta"]["memory_options"] == "cosine_t0.01"
    assert seen["meta"]["features"] == seen["features"] and seen["features"]["head"] == "crop_pool8_relative"
    asked.clear()
    assert main(["play", "--sim", "--head", "pool4_relative", "--memory-config", "adaptive_cosine_m0.8_t0.05",
                 "--out", str(tmp_path / "image")]) == 0
    assert asked == [E.ExtractorConfig(pool=4, relative=True)]
    c = seen["config"]
    assert (c.capacity, c.key_dim, c.similarity, c.temperature, c.center_keys, c.center_queries, c.query_momentum) \
        == (64, 16 * 384, "cosine", 0.05, True, True, 0.8)
    asked.clear()
    assert main(["play", "--sim", "--head", "cls", "--memory-config", "paper", "--out", str(tmp_path / "paper")]) == 0
    assert asked == [E.ExtractorConfig()] and asked[0].pool == 0  # the CLS token
    assert seen["config"] == M.MemoryConfig(capacity=64, key_dim=384, value_dim=2)  # dot, d = n^(1/3), no centring
    assert seen["meta"]["memory_options"] == "paper" and seen["features"]["head"] == "cls"


@pytest.mark.parametrize("command", ["play", "teach", "answer"])
def test_a_crop_head_off_play_or_an_unknown_name_is_one_line_before_any_work(tmp_path, capsys, monkeypatch, command):
    """``play`` takes the crop heads (it looks at the empty room first, ``tests/test_look.py``);
    ``teach`` and ``answer``, which picture no empty room, refuse them."""
    from eval import game, session
    from helpers import cli_error

    def no_work(*a, **k):
        raise AssertionError("the command started its work before checking its options")

    monkeypatch.setattr(game, "ensure_dataset", no_work)
    monkeypatch.setattr(session, "load_perception", no_work)
    base = {"play": ["play", "--sim", "--out", str(tmp_path / "p")],
            "teach": ["teach", str(tmp_path), "--poses", str(tmp_path / "p.csv"), "--out", str(tmp_path / "m.npz")],
            "answer": ["answer", str(tmp_path / "m.npz"), str(tmp_path), "--out", str(tmp_path / "a.csv")]}[command]
    if command != "play":
        assert cli_error(capsys, base + ["--head", "crop_pool4_relative"]) == (
            f"oneshot {command}: error: --head crop_pool4_relative: a head on the examiner's crop needs the room's "
            "empty picture, which oneshot play takes (it looks at the room first) and this command does not; "
            "expected a head on the whole image: cls, pool4_relative")
    heads = "cls, pool4_relative, crop_pool4_relative, crop_pool8_relative (the heads on the whole image and on the " \
        "examiner's crop)" \
        if command == "play" else "cls, pool4_relative (the heads on the whole image)"
    assert cli_error(capsys, base + ["--head", "pool8"]).endswith(f"--head pool8: expected one of {heads}")
    assert cli_error(capsys, base + ["--memory-config", "cosine"]).startswith(
        f"oneshot {command}: error: --memory-config cosine: expected one of paper, cosine_t0.01, ")
    assert list(tmp_path.iterdir()) == []


def test_play_sizes_the_memory_to_the_pairs_asked_for(tmp_path, monkeypatch):
    """``play --sim --pairs 100`` used to teach into a 64-slot memory: 36 pairs rejected, no USE."""
    from eval import game, play
    from oneshot.errors import InputError
    from scripts.cli import main

    assert play.PlaySpec(pairs=5).capacity == 64
    assert play.PlaySpec(pairs=100).capacity >= 100
    with pytest.raises(InputError, match="capacity 64 < 100 pairs"):
        play.PlaySpec(pairs=100, capacity=64)
    seen = {}

    def fake_run_sim(spec, out, generator, extractor, **kw):
        seen["spec"] = spec
        return {"pairs": spec.pairs, "answers": 3, "errors": [], "refused": 0, "previous_memory": None}

    monkeypatch.setattr(game, "ensure_dataset", lambda **k: ("dataset.npz", False))
    monkeypatch.setattr(game, "ensure_generator", lambda d, **k: (_FAKE_G, False))
    monkeypatch.setattr(play, "run_sim", fake_run_sim)
    assert main(["play", "--sim", "--pairs", "100", "--extractor", "pixels", "--out", str(tmp_path / "p")]) == 0
    assert seen["spec"].pairs == 100 and seen["spec"].capacity >= 100


def test_play_reaches_a_real_icub_by_its_prefix_and_limits(tmp_path, monkeypatch):
    """``--robot-prefix /icub --max-speed --rate`` reach the YARP client; a bad prefix or limit is a
    one-line error before the dataset, the generator or the robot is touched; the real client then
    talks to ``/icub/<arm>/rpc:i`` ports (a fake server with that prefix)."""
    from eval import game, play
    from robots.icub import yarp
    from scripts.cli import main
    from tests.fake_yarp import FakeYarp

    touched = []
    monkeypatch.setattr(game, "ensure_dataset", lambda **k: touched.append("dataset") or ("dataset.npz", False))
    monkeypatch.setattr(game, "ensure_generator", lambda d, **k: (_FAKE_G, False))
    base = ["play", "--camera", "0", "--robot", "yarp://127.0.0.1:1", "--out", str(tmp_path / "p")]
    for bad in (["--robot-prefix", "icub"], ["--robot-prefix", "/ic ub"], ["--robot-prefix", "/"],
                ["--max-speed", "0"], ["--rate", "1000"]):
        assert main(base + bad) == 2, bad
    assert not touched
    made = {}

    class Client(yarp.ICubSim):  # the real client, its arguments recorded
        def __init__(self, address, **kw):
            made.update(kw, address=address)
            super().__init__(address, **kw)

    def fake_live(camera, robot, *a, **k):
        made["encoders"] = robot.read_pose()
        robot.close()
        return {"pairs": 0, "answers": 0, "errors": [], "refused": 0}

    server = FakeYarp(prefix="/icub")
    try:
        monkeypatch.setattr(yarp, "ICubSim", Client)
        monkeypatch.setattr(play, "run_live", fake_live)
        monkeypatch.setattr("scripts.cmd_play.run_live", fake_live)
        rc = main(["play", "--camera", "0", "--robot", f"yarp://127.0.0.1:{server.port}", "--robot-prefix", "/icub",
                   "--max-speed", "20", "--rate", "10", "--extractor", "pixels", "--out", str(tmp_path / "q")])
    finally:
        server.stop()
    assert rc == 0 and made["prefix"] == "/icub" and made["max_speed_deg_s"] == 20 and made["rate_hz"] == 10
    assert made["encoders"].shape == (10,)
    assert any(n.startswith("/icub/right_arm/rpc:i") for n, _ in server.log)


def test_play_dry_run_prints_the_first_commands_and_sends_none(tmp_path, capsys):
    """``--dry-run`` reads the robot and prints each arm's first command toward the rest pose, at the
    speed limit, and the server receives no motion command; without a YARP robot it is refused."""
    from scripts.cli import main
    from tests.fake_yarp import FakeYarp

    assert main(["play", "--sim", "--dry-run", "--out", str(tmp_path / "d")]) == 2
    server = FakeYarp()
    try:
        rc = main(["play", "--camera", "0", "--robot", f"yarp://127.0.0.1:{server.port}", "--dry-run",
                   "--max-speed", "10", "--out", str(tmp_path / "d")])
        cmds = {n: [c for c in server.commands(n)] for n in ("/icubSim/right_arm/rpc:i", "/icubSim/left_arm/rpc:i")}
    finally:
        server.stop()
    out = capsys.readouterr().out
    assert rc == 0 and "nothing was sent" in out and not (tmp_path / "d").exists()
    from robots.icub import constants as C
    from robots.icub.yarp import STEP_HORIZON_S, project_to_limits

    start = np.array(next(x for x in out.splitlines() if "pose now" in x).split("pose now [")[1].split("]")[0]
                     .split(","), float)
    for k, (name, seen) in enumerate(cmds.items()):
        assert seen and all(not c.startswith("set") for c in seen), seen  # encoders read, nothing moved
        line = next(x for x in out.splitlines() if f"would send to {name}: set poss (" in x)
        first = np.array(line.split("set poss (")[1].rstrip(")").split(), float)
        assert first.shape == (16,)
        # The first step: at most 10 deg/s x the step horizon from where the arm is, projected onto
        # the legal poses (the fake arm starts outside iKin's coupled limits, and the projection
        # onto those linear limits moves no two points further apart than they were).
        now = start[5 * k:5 * k + 5]
        assert np.linalg.norm(first[:5] - project_to_limits(now)) <= 10 * STEP_HORIZON_S * np.sqrt(5) + 0.01
        assert ("outside iKin's coupled" in out) == bool(np.any(C.coupled_margins(now) < -1e-6))


def _scripted_session(steps, out, value, capacity=2, whistles=3):
    """A session of the control agent and a script that shows features then whistles ``whistles``
    times, saved by ``run_system``: (summary, log lines)."""
    from eval.play import run_system
    from oneshot.agents import FunctionAgent, StopAgent

    control = ControlAgent(steps, M.init(capacity, 4, 2), np.full((10, 2), value, np.float32))
    sent = []

    def script(agent, wake):
        if agent.read("act") is None:
            return
        if not sent:
            agent.write("features", Features(np.ones(4, np.float32), 0, 0.0, 0.0, 0.0, 0))
            for _ in range(whistles):
                agent.write("whistle", Whistle.SHORT)
            sent.append(True)
        elif control.short_whistles == whistles:
            raise StopAgent("script done")

    lines = []
    s = run_system([control, FunctionAgent("script", script, period=0.01, stops_system=True)], control, None,
                   out, 30.0, log=lines.append)
    return s, lines


def test_refused_pairs_are_said_and_the_previous_memory_is_kept(tmp_path):
    steps = make_steps(_linear_g)
    out = tmp_path / "play"
    s, lines = _scripted_session(steps, out, 1.0)
    assert s["stop_reasons"] == ["script: script done"] and not s["errors"]
    # Three whistles into a 2-slot memory: 2 stored, the third refused, and the log says so.
    assert (s["pairs"], s["refused"], s["capacity"]) == (2, 1, 2)
    assert any("1 short whistle(s) stored no pair" in l and "2 of 2 pairs, full" in l for l in lines), lines
    assert s["previous_memory"] is None
    # A second session into the same folder keeps the first one's memory, and says where.
    s2, lines2 = _scripted_session(steps, out, 2.0, capacity=4, whistles=1)
    assert s2["previous_memory"] == str(out / "memory.1.npz") and s2["refused"] == 0
    assert any(f"kept the previous session's memory as {out / 'memory.1.npz'}" in l for l in lines2), lines2
    first, second = M.load(out / "memory.1.npz"), M.load(out / "memory.npz")
    assert int(first.count) == 2 and np.all(np.asarray(first.values[:2]) == 1.0)
    assert int(second.count) == 1 and np.all(np.asarray(second.values[:1]) == 2.0)
    assert sorted(p.name for p in out.iterdir()) == ["memory.1.npz", "memory.npz", "summary.json"]


def _session_memory(tmp_path, name, count=3, key_dim=None, meta=None, option_set="paper", **options):
    """A saved memory of ``count`` random pairs with a session's option set (the paper's, as every
    session had before the default; changed by ``options``), and its pairs."""
    from eval import session

    key_dim = key_dim or session.load_perception("pixels").size
    rng = np.random.default_rng(0)
    keys = rng.normal(size=(count, key_dim)).astype(np.float32)
    latents = rng.normal(size=(count, 2)).astype(np.float32)
    cfg = dataclasses.replace(session.memory_config(4, key_dim, 2, option_set), **options)
    path = M.save(tmp_path / name, M.acquire_many(M.init(cfg), keys, latents), meta)
    return path, keys, latents


def test_play_resumes_a_saved_memory_and_appends_to_it(tmp_path, capsys, generator):
    """``play --memory FILE``: the saved pairs come first, the new ones append, USE answers with all
    of them, the log and the summary say it resumed and from which file, the file is untouched; the
    session goes on with the option set the file records (the paper's), not the default."""
    from eval import session
    from robots.examiner.conditions import sample_conditions
    from robots.scene import World, WorldConfig
    from scripts.cli import main
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    meta = session.memory_meta(session.load_perception("pixels"), generator, quick.step_mm, quick.samples, "paper")
    saved, keys, latents = _session_memory(tmp_path, "saved.npz", meta=meta)
    before = saved.read_bytes()
    out = tmp_path / "play"
    assert main(["play", "--sim", "--quick", "--extractor", "pixels", "--pairs", "2", "--use-poses", "1",
                 "--memory", str(saved), "--out", str(out)]) == 0
    assert "play: wrote" in (printed := capsys.readouterr().out) and "2 pairs after the 3 resumed" in printed
    mem = M.load(out / "memory.npz")
    lines = _lines(out)
    # the 4-slot file, grown to a session's capacity (room for the 2 pairs asked for and more)
    summary = json.loads((out / "summary.json").read_text())
    assert lines[0] == {"event": "setup", "extractor": "pixels", "head": None, "memory_options": "paper",
                        "nuisance": None}
    assert lines[1] == {"event": "resumed", "from": str(saved), "pairs": 3, "capacity": 64, "capacity_in_file": 4}
    assert summary["resumed"] == {k: v for k, v in lines[1].items() if k != "event"}
    assert summary["setup"] == {k: v for k, v in lines[0].items() if k != "event"}
    assert summary["run"]["settings"]["PlayConfig"]["memory_config"] == "paper"
    assert mem.config == dataclasses.replace(M.load(saved).config, capacity=64)
    stored = [l for l in lines if l["event"] == "stored"]
    assert int(mem.count) == 5 and [l["pair"] for l in stored] == [4, 5]
    np.testing.assert_array_equal(np.asarray(mem.keys[:3]), keys)
    np.testing.assert_array_equal(np.asarray(mem.values[:3]), latents)
    np.testing.assert_allclose(np.asarray(mem.values[3:5]), [l["latent"] for l in stored])
    from eval.game import prior_latents

    first = next(l for l in lines if l["event"] == "show")  # the prior's latents after the 3 resumed
    np.testing.assert_array_equal(np.float32(first["latent"]), prior_latents(3 + 2 + 64, 2, 0)[3])
    assert M.read_meta(out / "memory.npz") == meta and saved.read_bytes() == before
    # a USE answer is the five pairs' answer (tests/tolerance.py: two float32 programs of one rule)
    use = next(l for l in lines if l["event"] == "use")
    with World(WorldConfig(threads=1)) as world:
        image = world.render(np.asarray(use["examiner_pose"])[None], sample_conditions("test", 1, seed=0)[0])[0]
    q = session.load_perception("pixels")(image)
    k, v = np.asarray(mem.keys[:5]), np.asarray(mem.values[:5])
    bound = attention_bound(q, k, v, float(np.exp(mem.log_scale))) + 2 * np.abs(q).sum() * 1e-6 / float(
        np.exp(mem.log_scale)) * np.abs(v).max()  # the stored keys' own rendering difference, as above
    np.testing.assert_allclose(use["latent"], np.asarray(M.attend(mem, jnp.asarray(q)).value), rtol=0, atol=bound)


def test_play_refuses_a_memory_of_another_f_or_options_before_any_work(tmp_path, capsys, monkeypatch):
    from eval import game
    from helpers import cli_error

    def no_work(*a, **k):
        raise AssertionError("play started its work before checking the memory")

    monkeypatch.setattr(game, "ensure_dataset", no_work)
    out = tmp_path / "play"
    base = ["play", "--sim", "--extractor", "pixels", "--out", str(out), "--memory"]
    path, _, _ = _session_memory(tmp_path, "small.npz", key_dim=5)
    assert cli_error(capsys, base + [str(path)]) == (
        f"oneshot play: error: {path}: memory config field 'key_dim' is 5; expected 192 (the size of this "
        "session's features: pixels (16x12 grey, standardised))")
    path, _, _ = _session_memory(tmp_path, "cosine.npz", similarity="cosine")  # no record: the paper's, or refused
    assert cli_error(capsys, base + [str(path)]) == (
        f"oneshot play: error: {path}: memory config field 'similarity' is 'cosine'; expected 'dot' (the paper's "
        "options, as a file that records none (field 'meta.memory_options') is taken to hold; give --memory-config "
        "NAME of its options)")
    path, _, _ = _session_memory(tmp_path, "adaptive.npz", meta={"memory_options": "adaptive_cosine_m0.8_t0.05"},
                                 option_set="adaptive_cosine_m0.8_t0.05")
    assert cli_error(capsys, base + [str(path), "--memory-config", "paper"]) == (
        f"oneshot play: error: --memory-config paper: {path} was taught with the option set "
        "'adaptive_cosine_m0.8_t0.05' (field 'meta.memory_options'); expected that or no option")
    path, _, _ = _session_memory(tmp_path, "lies.npz", meta={"memory_options": "adaptive_cosine_m0.8_t0.05"},
                                 option_set="adaptive_cosine_m0.5_t0.05")
    assert cli_error(capsys, base + [str(path)]) == (
        f"oneshot play: error: {path}: memory config field 'query_momentum' is 0.5; expected 0.8 (the option set "
        "'adaptive_cosine_m0.8_t0.05' of field 'meta.memory_options')")
    path, _, _ = _session_memory(tmp_path, "dino.npz", meta={"features": {"name": "dino", "model": "dinov2-s14",
                                                                         "identity": "abc"}})
    assert cli_error(capsys, base + [str(path)]).startswith(
        f"oneshot play: error: {path}: field 'meta.features' records keys of dinov2-s14, CLS token (identity abc); "
        "expected pixels (16x12 grey, standardised)")
    (tmp_path / "text.npz").write_text("not a memory")
    assert f"{tmp_path / 'text.npz'}: not a readable .npz memory file" in cli_error(capsys, base + [str(tmp_path / "text.npz")])
    assert not out.exists()


def test_play_refuses_a_memory_of_another_g(tmp_path, capsys, generator):
    from helpers import cli_error

    base = ["play", "--sim", "--quick", "--extractor", "pixels", "--out", str(tmp_path / "play"), "--memory"]
    path, _, _ = _session_memory(tmp_path, "g.npz", meta={"generator": {"folder": "vae-other"}})
    assert cli_error(capsys, base + [str(path)]).startswith(
        f"oneshot play: error: {path}: field 'meta.generator.folder' is 'vae-other'; expected '{generator.folder.name}'")
    from eval import session

    cfg = session.memory_config(4, 192, 3, "paper")
    M.save(tmp_path / "v3.npz", M.init(cfg))
    assert cli_error(capsys, base + [str(tmp_path / "v3.npz")]).startswith(
        f"oneshot play: error: {tmp_path / 'v3.npz'}: memory config field 'value_dim' is 3; expected 2")
    assert not (tmp_path / "play").exists()
