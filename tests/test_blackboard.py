"""The blackboard and the agent framework: acceptance rule, expiry, concurrency, wakes, stop, errors;
the camera and perception agents on folders, video files and callables with a fake extractor."""

import random
import threading
import time

import cv2
import numpy as np
import pytest

from oneshot.agents import CameraAgent, FunctionAgent, PerceptionAgent, StopAgent
from oneshot.agents.base import Agent
from oneshot.blackboard import ERRORS, Blackboard
from oneshot.errors import InputError
from oneshot.io import write_png

JOIN_S = 5.0


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t
        self._lock = threading.Lock()

    def __call__(self):
        with self._lock:
            return self.t

    def advance(self, dt):
        with self._lock:
            self.t += dt


def _agent_threads():
    return [t for t in threading.enumerate() if t.name.startswith("agent-") and t.is_alive()]


@pytest.fixture(autouse=True)
def no_threads_left():
    yield
    assert not _agent_threads(), "agent threads left running"


def _wait_until(cond, timeout=JOIN_S):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return cond()


# -- the acceptance rule -------------------------------------------------------------------------

def test_priority_rule():
    bb = Blackboard(clock=FakeClock())
    assert bb.read("a", "none") == "none" and bb.entry("a") is None and bb.version("a") == 0
    assert bb.write("a", 1, priority=2)
    assert not bb.write("a", 2, priority=1)  # lower priority, value still valid (forever)
    assert bb.read("a") == 1
    assert bb.write("a", 3, priority=2)  # equal priority is accepted
    assert bb.write("a", 4, priority=7)
    assert not bb.write("a", 5, priority=6.99)
    e = bb.entry("a")
    assert (e.value, e.version, e.priority) == (4, 3, 7)  # three accepted writes


def test_expiry_with_injected_clock():
    clock = FakeClock()
    bb = Blackboard(clock=clock)
    assert bb.write("x", "held", validity=2.0, priority=5, writer="w")
    clock.advance(1.999)
    assert bb.read("x") == "held" and bb.entry("x").writer == "w"
    assert not bb.write("x", "low", priority=1)
    clock.advance(0.001)  # exactly at validity: expired
    assert bb.read("x", "gone") == "gone" and bb.entry("x") is None and "x" not in bb.names()
    assert bb.version("x") == 1
    assert bb.write("x", "low", priority=1)  # an expired value no longer blocks lower priorities
    assert bb.read("x") == "low" and bb.version("x") == 2
    # Validity 0 holds forever.
    assert bb.write("y", "forever", priority=5)
    clock.advance(1e9)
    assert not bb.write("y", "late", priority=4)
    assert bb.read("y") == "forever"
    with pytest.raises(ValueError, match="validity"):
        bb.write("z", 0, validity=-1)


def test_expiry_under_concurrency():
    """A high-priority value with validity holds off many lower writers until it expires, then not."""
    clock = FakeClock()
    bb = Blackboard(clock=clock)
    assert bb.write("cmd", "boss", validity=1.0, priority=9)
    go, phase2 = threading.Event(), threading.Event()
    accepted = {0: [], 1: []}

    def writer(k):
        go.wait(JOIN_S)
        for i in range(300):
            if bb.write("cmd", (k, i), priority=1):
                accepted[0].append((k, i))
        phase2.wait(JOIN_S)
        for i in range(300, 400):
            if bb.write("cmd", (k, i), priority=1):
                accepted[1].append((k, i))

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    go.set()
    time.sleep(0.05)
    clock.advance(1.0)
    phase2.set()
    for t in threads:
        t.join(JOIN_S)
    assert not any(t.is_alive() for t in threads)
    # Before expiry every lower write may only have been accepted after the clock moved (none while
    # the boss value held); after expiry all 600 lower writes of phase 2 were accepted.
    assert len(accepted[1]) == 600
    assert bb.version("cmd") == 1 + len(accepted[0]) + len(accepted[1])
    assert bb.read("cmd") != "boss"


def test_wait_for_a_newer_version():
    bb = Blackboard()
    t0 = time.monotonic()
    assert bb.wait_for("v", after=0, timeout=0.05) is None
    assert 0.04 < time.monotonic() - t0 < 1.0
    timer = threading.Timer(0.05, lambda: bb.write("v", "new"))
    timer.start()
    e = bb.wait_for("v", after=0, timeout=JOIN_S)
    timer.join(JOIN_S)
    assert (e.value, e.version) == ("new", 1)
    assert bb.wait_for("v", after=0, timeout=0) == e  # already newer: returns at once


# -- concurrency: no lost accepted write ---------------------------------------------------------

class Recorder(Agent):
    """Records every event entry it is handed, and what it reads on each coalesced wake."""

    def __init__(self, name, events=(), triggers=(), delay=0.0):
        super().__init__(name, events=events, triggers=triggers)
        self.events_seen, self.reads, self.delay = [], [], delay

    def step(self, wake):
        self.events_seen.extend(wake.events)
        for n in sorted(wake.names):
            self.reads.append(self.board.entry(n))
        if self.delay:
            time.sleep(self.delay)


def test_many_writers_and_readers_lose_no_accepted_write():
    bb = Blackboard()
    log = Recorder("log", events=("x", "y"))
    slow = Recorder("slow", triggers=("x",), delay=0.002)
    bb.add(log)
    bb.add(slow)
    n_writers, n_writes = 6, 400
    accepted = {"x": [], "y": []}
    refused_y = []
    lock = threading.Lock()
    start = threading.Barrier(n_writers + 2 + 4)
    stop_readers = threading.Event()
    reader_ok = []

    def x_writer(k):
        start.wait(JOIN_S)
        for i in range(n_writes):
            assert bb.write("x", (k, i), writer=f"w{k}")  # priority 0 forever: always accepted
            with lock:
                accepted["x"].append((k, i))

    def y_writer(k):
        rng = random.Random(k)
        start.wait(JOIN_S)
        for i in range(n_writes):
            p = rng.randint(0, 60)
            ok = bb.write("y", (k, i, p), priority=p)
            with lock:
                (accepted["y"] if ok else refused_y).append((k, i, p))

    def reader():
        start.wait(JOIN_S)
        last_version, last_by_writer, ok = 0, {}, True
        while not stop_readers.is_set():
            e = bb.entry("x")
            if e is None:
                continue
            k, i = e.value
            ok &= e.version >= last_version and i >= last_by_writer.get(k, -1)
            last_version, last_by_writer[k] = e.version, i
        reader_ok.append(ok)

    with bb:
        threads = [threading.Thread(target=x_writer, args=(k,)) for k in range(n_writers)]
        threads += [threading.Thread(target=y_writer, args=(k,)) for k in range(2)]
        readers = [threading.Thread(target=reader) for _ in range(4)]
        for t in threads + readers:
            t.start()
        for t in threads:
            t.join(JOIN_S)
        stop_readers.set()
        for t in readers:
            t.join(JOIN_S)
        total = len(accepted["x"]) + len(accepted["y"])
        assert _wait_until(lambda: len(log.events_seen) == total)
        assert _wait_until(lambda: slow.reads and slow.reads[-1].version == bb.version("x"))
    assert not any(t.is_alive() for t in threads + readers)
    assert reader_ok == [True] * 4

    xs = [e for e in log.events_seen if e.name == "x"]
    ys = [e for e in log.events_seen if e.name == "y"]
    # Every accepted write was handed to the event subscriber exactly once, in version order.
    assert sorted(e.value for e in xs) == sorted(accepted["x"]) and len(xs) == n_writers * n_writes
    assert [e.version for e in xs] == list(range(1, len(xs) + 1))
    assert sorted(e.value for e in ys) == sorted(accepted["y"])
    assert [e.version for e in ys] == list(range(1, len(ys) + 1))
    # Each writer's own writes keep their order; the final value is the last accepted write.
    for k in range(n_writers):
        mine = [e.value[1] for e in xs if e.value[0] == k]
        assert mine == list(range(n_writes))
    assert bb.read("x") == xs[-1].value and bb.read("y") == ys[-1].value
    # Priorities (validity 0): accepted priorities never decrease, and a refused write was lower
    # than the value it met (which is at most the final priority).
    prios = [e.priority for e in ys]
    assert prios == sorted(prios)
    assert refused_y and all(p < prios[-1] for _, _, p in refused_y)
    # The slow trigger agent coalesced many writes per wake and always read newer or equal values.
    assert slow.stats()["steps"] < len(xs) / 4 and slow.stats()["coalesced"] > 0
    versions = [e.version for e in slow.reads]
    assert versions == sorted(versions)
    assert bb.errors == []


# -- wakes, timers, stop, errors -----------------------------------------------------------------

def test_triggers_fire_and_coalesce_to_the_latest_value():
    bb = Blackboard()
    seen, woke = [], threading.Event()

    def on_a(agent, wake):
        seen.append((wake.names, agent.read("a")))
        woke.set()
        time.sleep(0.05)

    agent = bb.add(FunctionAgent("on-a", on_a, triggers=("a",)))
    with bb:
        bb.write("b", 1)
        assert not woke.wait(0.1)  # other names do not wake it
        bb.write("a", 0)
        assert woke.wait(JOIN_S)
        for i in range(1, 21):
            bb.write("a", i)
        assert not bb.write("a", -1, priority=-1)  # a refused write wakes no one
        assert _wait_until(lambda: seen and seen[-1][1] == 20)
        time.sleep(0.1)
    assert all(names == frozenset({"a"}) for names, _ in seen)
    assert seen[-1][1] == 20 and -1 not in [v for _, v in seen]
    assert 2 <= len(seen) <= 6  # 21 writes, a handful of wakes
    assert agent.stats()["coalesced"] >= 15


def test_value_present_at_attach_wakes_the_agent():
    bb = Blackboard()
    bb.write("a", "already")
    got = []
    bb.add(FunctionAgent("late", lambda ag, w: got.append(ag.read("a")), triggers=("a",)))
    with bb:
        assert _wait_until(lambda: got == ["already"])


def test_timer_agent_ticks_at_its_period():
    bb = Blackboard()
    ticks = []
    agent = bb.add(FunctionAgent("tick", lambda ag, w: ticks.append((w.timer, time.monotonic())), period=0.02))
    with bb:
        time.sleep(0.3)
    assert all(timer for timer, _ in ticks)
    assert 8 <= len(ticks) <= 16
    gaps = np.diff([t for _, t in ticks])
    assert np.median(gaps) == pytest.approx(0.02, abs=0.01)
    assert agent.end_reason == "stopped"


def test_exception_is_reported_and_does_not_stop_others():
    bb = Blackboard()
    ticks = []

    def boom(agent, wake):
        raise RuntimeError("sensor on fire")

    flaky_calls = []

    def flaky(agent, wake):
        flaky_calls.append(1)
        if len(flaky_calls) <= 2:
            raise ValueError(f"bad frame {len(flaky_calls)}")

    class BadSetup(Agent):
        def setup(self):
            raise OSError("no device")

        def step(self, wake):
            raise AssertionError("never")

    bb.add(FunctionAgent("boom", boom, triggers=("go",)))
    bb.add(FunctionAgent("flaky", flaky, triggers=("go",), on_error="continue"))
    bb.add(FunctionAgent("tick", lambda ag, w: ticks.append(1), period=0.01))
    bb.add(BadSetup("badsetup"))
    with bb:
        bb.write("go", 1)
        assert _wait_until(lambda: len(bb.errors) >= 3)
        n = len(ticks)
        for i in range(2, 5):
            bb.write("go", i)
            time.sleep(0.03)
        assert _wait_until(lambda: len(flaky_calls) >= 4 and len(ticks) > n + 3)
        agents = {a.name: a for a in bb.agents}
        assert not agents["boom"].alive and agents["tick"].alive and agents["flaky"].alive
    errors = bb.errors
    by_agent = {}
    for e in errors:
        by_agent.setdefault(e.agent, []).append(e)
    assert [e.error for e in by_agent["boom"]] == ["RuntimeError: sensor on fire"]  # stopped after one
    assert [e.error for e in by_agent["flaky"]] == ["ValueError: bad frame 1", "ValueError: bad frame 2"]
    assert [(e.where, e.error) for e in by_agent["badsetup"]] == [("setup", "OSError: no device")]
    assert "sensor on fire" in by_agent["boom"][0].traceback and "Traceback" in by_agent["boom"][0].traceback
    assert bb.read(ERRORS) == tuple(errors)
    assert agents["boom"].end_reason == "failed: RuntimeError: sensor on fire"
    assert agents["badsetup"].end_reason == "failed in setup: OSError: no device"
    assert not bb.write(ERRORS, (), priority=1e9)  # nobody overwrites the error record


def test_continue_gives_up_after_max_errors_in_a_row():
    bb = Blackboard()

    def always(agent, wake):
        raise ValueError("broken model")

    agent = bb.add(FunctionAgent("fails", always, period=0.005, on_error="continue", max_errors=3, stops_system=True))
    with bb:
        assert bb.wait(JOIN_S)
    assert len(bb.errors) == 3
    assert agent.end_reason == "failed: ValueError: broken model (3 steps in a row)"
    assert bb.stop_reasons == ["fails: failed: ValueError: broken model (3 steps in a row)"]


def test_stop_joins_every_thread_quickly():
    bb = Blackboard()

    class Sleeper(Agent):
        def step(self, wake):
            self.sleep(100.0)  # returns as soon as a stop is requested

    spins = []
    bb.add(Sleeper("sleeper"))
    bb.add(FunctionAgent("spinner", lambda ag, w: spins.append(time.sleep(0.001))))
    bb.add(FunctionAgent("waiter", lambda ag, w: None, triggers=("never",)))
    bb.add(FunctionAgent("timer", lambda ag, w: None, period=10.0))
    with bb:
        assert _wait_until(lambda: len(spins) > 3)
        assert len(_agent_threads()) == 4
        assert all(t.daemon for t in _agent_threads())  # daemons: one stuck past stop() never keeps the process alive
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 1.0
    assert not _agent_threads()
    assert {a.name: a.end_reason for a in bb.agents} == dict.fromkeys(["sleeper", "spinner", "waiter", "timer"], "stopped")


def test_a_draining_consumer_records_every_event_written_before_the_stop():
    # A producer writes faster than a slow consumer steps, so events are still queued when the
    # stop comes; the consumer, made with drain=True, is stopped after the producer has ended and
    # steps once more on that backlog: it records every write, in order.
    bb = Blackboard()
    written, seen = [], []

    def produce(agent, wake):
        written.append(len(written))
        agent.write("tick", written[-1])

    def consume(agent, wake):
        seen.extend(e.value for e in wake.events)
        time.sleep(0.02)

    recorder = bb.add(FunctionAgent("recorder", consume, events=("tick",), drain=True))
    bb.add(FunctionAgent("producer", produce, period=0.001))
    with bb:
        assert _wait_until(lambda: len(written) > 50)
    assert len(written) > 50 and seen == written
    assert recorder.end_reason == "stopped" and recorder.stats()["steps"] >= 2


def test_stop_reports_a_stuck_agent():
    bb = Blackboard()
    release = threading.Event()
    bb.add(FunctionAgent("stuck", lambda ag, w: release.wait(JOIN_S)))
    bb.start()
    time.sleep(0.05)
    assert bb.stop(timeout=0.1) == ["stuck"]
    release.set()
    assert bb.stop(timeout=JOIN_S) == []


def test_agent_ending_can_stop_the_system():
    bb = Blackboard()
    steps = []

    def three_then_done(agent, wake):
        steps.append(1)
        if len(steps) == 3:
            raise StopAgent("source ended after 3 items")

    bb.add(FunctionAgent("src", three_then_done, period=0.01, stops_system=True))
    bb.add(FunctionAgent("other", lambda ag, w: None, period=0.01))
    with bb:
        assert bb.wait(JOIN_S)
    assert bb.stop_reasons == ["src: source ended after 3 items"]


def test_names_must_be_unique_and_no_adding_after_stop():
    bb = Blackboard()
    bb.add(FunctionAgent("a", lambda ag, w: None, period=1.0))
    with pytest.raises(ValueError, match="already attached"):
        bb.add(FunctionAgent("a", lambda ag, w: None, period=1.0))
    bb.start()
    bb.stop()
    with pytest.raises(RuntimeError, match="after stop"):
        bb.add(FunctionAgent("b", lambda ag, w: None, period=1.0))


# -- camera and perception -----------------------------------------------------------------------

def _coded_image(i, shape=(48, 64)):
    """An image whose colour encodes its index (recoverable after mild compression)."""
    img = np.zeros(shape + (3,), np.uint8)
    img[..., 0] = (i * 37) % 256
    img[..., 1] = (i * 11) % 256
    img[..., 2] = 128
    return img


def _fake_extractor(delay):
    calls = []

    def extract(image):
        calls.append(1)
        time.sleep(delay)
        return image.reshape(-1, 3).mean(axis=0).astype(np.float32)

    return extract, calls


def test_camera_folder_ends_cleanly_and_perception_follows(tmp_path):
    for i in range(6):
        write_png(tmp_path / f"img_{i:03d}.png", _coded_image(i))
    (tmp_path / "notes.txt").write_text("not an image")
    bb = Blackboard()
    extract, _ = _fake_extractor(0.0)
    feats = []
    cam = bb.add(CameraAgent(tmp_path, fps=50))
    bb.add(PerceptionAgent(extract))
    bb.add(FunctionAgent("sink", lambda ag, w: feats.extend(e.value for e in w.events), events=("features",)))
    with bb:
        assert bb.wait(JOIN_S)
        assert _wait_until(lambda: feats and feats[-1].frame_index == 5)
    assert bb.stop_reasons == [f"camera: {tmp_path}: ended after 6 frames"]
    assert cam.end_reason == f"{tmp_path}: ended after 6 frames"
    for f in feats:
        np.testing.assert_allclose(f.q, _coded_image(f.frame_index).reshape(-1, 3).mean(0))
        assert f.time >= f.frame_time
    assert bb.read("camera").index == 5
    np.testing.assert_array_equal(bb.read("camera").image, _coded_image(5))


def test_camera_video_file(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 100.0, (64, 48))
    assert writer.isOpened()
    for i in range(8):
        writer.write(_coded_image(i))
    writer.release()
    bb = Blackboard()
    frames = []
    cam = bb.add(CameraAgent(path))  # paced at the file's 100 frames/s
    bb.add(FunctionAgent("sink", lambda ag, w: frames.extend(e.value for e in w.events), events=("camera",)))
    t0 = time.monotonic()
    with bb:
        assert bb.wait(JOIN_S)
        assert _wait_until(lambda: len(frames) == 8)
    assert time.monotonic() - t0 >= 0.06
    assert cam.source.fps == pytest.approx(100.0)
    assert [f.index for f in frames] == list(range(8))
    for f in frames:
        assert np.abs(f.image.astype(int) - _coded_image(f.index)).mean() < 6
    assert bb.stop_reasons == [f"camera: {path}: ended after 8 frames"]


def test_camera_sources_that_cannot_open(tmp_path):
    with pytest.raises(InputError, match="neither a webcam index, a video file nor a folder"):
        CameraAgent(tmp_path / "missing.mp4")
    with pytest.raises(InputError, match="holds no images"):
        CameraAgent(tmp_path)
    (tmp_path / "bad.avi").write_bytes(b"not a video")
    with pytest.raises(InputError, match="cannot open video file"):
        CameraAgent(tmp_path / "bad.avi")
    with pytest.raises(InputError, match="fps must be > 0"):
        CameraAgent(lambda: None, fps=0)


def test_bad_frame_from_a_callable_is_reported_and_stops_the_camera():
    bb = Blackboard()
    frames = iter([_coded_image(0), np.zeros((4, 4), np.float32)])
    bb.add(CameraAgent(lambda: next(frames), fps=200))
    with bb:
        assert bb.wait(JOIN_S)
    assert len(bb.errors) == 1 and "camera frame 1" in bb.errors[0].error
    assert bb.stop_reasons[0].startswith("camera: failed: InputError: camera frame 1")


def test_perception_drops_stale_frames_and_never_repeats_one():
    n_frames = 120
    counter = iter(range(n_frames))

    def source():
        i = next(counter, None)
        return None if i is None else _coded_image(i)

    bb = Blackboard()
    extract, calls = _fake_extractor(0.02)
    feats = []
    bb.add(CameraAgent(source, fps=400))
    per = bb.add(PerceptionAgent(extract))
    bb.add(FunctionAgent("sink", lambda ag, w: feats.extend(e.value for e in w.events), events=("features",)))
    with bb:
        assert bb.wait(JOIN_S)
        last = bb.read("camera").index
        assert _wait_until(lambda: feats and feats[-1].frame_index == last)
    assert last == n_frames - 1
    idx = [f.frame_index for f in feats]
    assert idx == sorted(set(idx))  # strictly increasing: no frame processed twice or out of order
    assert len(calls) == len(feats) == per.processed
    assert 3 <= len(feats) < n_frames / 3  # F at ~50 frames/s against a camera at 400
    assert sum(f.dropped for f in feats) + len(feats) == last + 1
    assert per.dropped == sum(f.dropped for f in feats) > 0
    for f in feats:
        np.testing.assert_allclose(f.q, _coded_image(f.frame_index).reshape(-1, 3).mean(0))
        assert f.extract_s >= 0.015
    # Each frame taken was fresh: it waited at most about one extraction for F.
    latency = np.array([f.time - f.frame_time for f in feats])
    assert np.median(latency) < 0.2


# -- validation of priority and validity -----------------------------------------------------------

@pytest.mark.parametrize("field, bad", [
    ("priority", float("nan")), ("priority", "10"), ("priority", None), ("priority", True),
    ("priority", float("inf")), ("priority", -float("inf")), ("priority", np.float64("nan")),
    ("validity", float("nan")), ("validity", "1"), ("validity", -1), ("validity", float("inf")),
    ("validity", False),
])
def test_priority_and_validity_must_be_finite_real_numbers(field, bad):
    bb = Blackboard(clock=FakeClock())
    assert bb.write("cmd", "boss", priority=10)
    with pytest.raises(ValueError, match=f"blackboard write 'cmd': {field} must be a finite"):
        bb.write("cmd", "intruder", **{field: bad})
    e = bb.entry("cmd")
    assert (e.value, e.priority, e.version) == ("boss", 10, 1)  # a bad write changes nothing


def test_numpy_numbers_are_accepted_and_stored_as_floats():
    bb = Blackboard(clock=FakeClock())
    assert bb.write("a", 1, priority=np.int64(3), validity=np.float32(0.5))
    e = bb.entry("a")
    assert type(e.priority) is float and type(e.validity) is float and (e.priority, e.validity) == (3.0, 0.5)
    assert not bb.write("a", 2, priority=np.float32(2.5))


def test_stress_loses_no_event_of_any_writer():
    """The blackboard benchmark's check, small: 4 threads x 500 operations, 2 event listeners."""
    from scripts.bench_blackboard import stress

    r = stress(threads=4, ops=500, listeners=2, drain_timeout=JOIN_S)
    assert r["writes"] == r["accepted"] == 1000 and r["reads"] == 1000
    assert (r["lost"], r["duplicated"], r["out_of_order"]) == (0, 0, 0), r
    assert r["ops_per_s"] > 0
