"""The live system on a blackboard, headless against the simulated examiner, or on a real set-up.

``run_sim`` plays a scripted session: the robot (MuJoCo iCub, ``robots.icub.sim``) shows G(v); the
simulated examiner copies the pose the robot has settled in and whistles (``SimulatedAudio``) once a
camera frame of that copy has been through F; after ``pairs`` pairs a long whistle switches to USE,
and the examiner shows ``use_poses`` new poses for ``hold_s`` each, while the robot answers every
frame. The camera renders the examiner through ``robots.scene.World`` in the pose the script sets.

Written to ``out``: ``log.jsonl`` (every stored pair and every USE answer, with its NMAE8 against the
pose the examiner was copying), ``play.gif`` (robot eye view | robot pose), ``memory.npz``
(``oneshot.memory.save``, also when a source dies; an earlier session's ``memory.npz`` there is
kept as ``memory.1.npz``, ``memory.2.npz``, ...), ``summary.json`` and, for a session that looked
at the empty room (a head on the examiner's crop, ``eval.look``), ``empty.png``. The memory holds at least
``pairs`` pairs (``PlaySpec.capacity``); a whistle that stores no pair is always said.

F and the memory's options come from ``eval.session``, by the names of ``eval.defaults`` unless the
caller names others; the log's first line (``"event": "setup"``) and the summary's ``setup`` say
which F, head and option set the session runs with, and the memory file records which F, options
and G made it (``meta``). A session may resume a saved memory (``eval.session.SavedMemory``): its
pairs come first and the new ones append; the log's next line (``"event": "resumed"``) and the
summary's ``resumed`` say from which file and with how many pairs. Its ACQUIRE shows the prior's
latents after the first N (N the pairs resumed), so a session resumed with the same seed shows new
poses.

One concept: a session of the live system (its agents, the scripted examiner, the records it writes).
It stays one file because ``run_sim`` and ``run_live`` build the same agents around different sources
(the simulated scene and examiner; a camera, audio and a robot) and share ``run_system`` and the recorder.
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from eval import defaults, session
from eval.judge import NOBODY, Judge, draw_arms
from oneshot import memory as M
from oneshot.agents import CameraAgent, PerceptionAgent, WhistleAgent
from oneshot.agents.action import ActionAgent
from oneshot.agents.base import Agent, StopAgent, Wake
from oneshot.agents.control import ACQUIRE, USE, ControlAgent
from oneshot.agents.whistle import SimulatedAudio, Whistle
from oneshot.blackboard import Blackboard
from oneshot.game import make_steps
from oneshot.errors import InputError
from oneshot.io import atomic_path, keep_previous, write_json
from oneshot.provenance import run_info

DEFAULT_CAPACITY = 64
"""Memory capacity of a session that does not ask for more (a simulated one sizes it to its pairs)."""

USE_LEVELS = ("same", "stranger")
"""Who a simulated session's USE shows (``PlaySpec.use_level``): levels that keep the room and light."""

OUTPUT_FILES = ("memory.npz", "log.jsonl", "play.gif", "summary.json", "empty.png")
"""What a session writes into its output folder."""


@dataclasses.dataclass(frozen=True)
class PlaySpec:
    """A scripted simulated session.

    Attributes:
      pairs: pairs to teach in ACQUIRE.
      use_poses: new poses the examiner shows in USE.
      hold_s: seconds each USE pose is held.
      seconds: the whole session ends after this long at most [s].
      camera_fps: frames a second of the simulated camera.
      speed_deg_s: the robot's joint speed limit [deg/s].
      gif_fps: frames a second of the animated GIF (0: none).
      capacity: memory capacity C; None (default): the larger of 64 and ``pairs``. A capacity
        below ``pairs`` is refused (``InputError``): the memory would reject the pairs beyond it
        and the session would never reach USE.
      seed: latents shown (ACQUIRE), new poses (USE), the condition.
      split: the condition split of the examiner.
      judge: score every USE answer with no ground truth (``eval.judge``: BlazePose against the empty
        room's picture, which the simulated set-up has): ``judge_deg`` in the log beside ``nmae8``,
        the detected arms and the score in the GIF, ``use_judge_deg_median`` in the summary.
      mirror: ACQUIRE at a mirror (``eval.play_mirror``): the robot sees itself, and each pair is
        stored once its encoders say it has settled, with no examiner and no whistle; then the
        examiner steps in for USE (what the robot taught itself, used on a person).
      use_level: who is in view in USE: "same" (the examiner who taught) or "stranger" (another
        person in the same room and light, ``robots.examiner.conditions.perturb``: a robot taught
        by one person, used by another; the empty room stays the one looked at).
    """

    pairs: int = 5
    use_poses: int = 4
    hold_s: float = 1.0
    seconds: float = 120.0
    camera_fps: float = 10.0
    speed_deg_s: float = 60.0
    gif_fps: float = 4.0
    capacity: int | None = None
    seed: int = 0
    split: str = "test"
    judge: bool = False
    mirror: bool = False
    use_level: str = "same"

    def __post_init__(self):
        if self.use_level not in USE_LEVELS:
            raise InputError(f"play: use level {self.use_level!r}; expected one of {', '.join(USE_LEVELS)}")
        if self.mirror and self.use_level != "same":
            raise InputError(f"play: use level {self.use_level!r} with the mirror; expected 'same' (the mirror's "
                             "session has its own examiner in USE)")
        if self.capacity is None:
            object.__setattr__(self, "capacity", max(DEFAULT_CAPACITY, int(self.pairs)))
        if self.capacity < self.pairs:
            raise InputError(f"play: memory capacity {self.capacity} < {self.pairs} pairs to teach; "
                             f"expected a capacity >= {self.pairs}")


def pixel_features(image: np.ndarray) -> np.ndarray:
    """A cheap deterministic stand-in for F: the image at 16x12, grey, standardised. (576,) float32."""
    import cv2

    small = cv2.resize(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (16, 12), interpolation=cv2.INTER_AREA)
    x = small.astype(np.float32).reshape(-1)
    return (x - x.mean()) / max(float(x.std()), 1e-6)


def pose_nmae(pose: np.ndarray, target: np.ndarray) -> float:
    """NMAE8 of one pose (10,) against a target (10,) [deg]: ``eval.metrics.nmae`` over the 8
    moving joints."""
    from eval.metrics import nmae

    return float(nmae(jnp.asarray(pose, jnp.float32), jnp.asarray(target, jnp.float32)))


class SimScene:
    """The examiner's pose as the script sets it, and the simulated camera that renders it.

    Calling the scene renders one robot-eye frame of the examiner copying the current pose; the
    pose of every frame is kept (``frame_pose``), so answers can be checked against it.
    """

    def __init__(self, world, condition, rest_pose: np.ndarray):
        self.world, self.condition = world, condition
        self._lock = threading.Lock()
        self._pose = np.asarray(rest_pose, np.float64)
        self._version = 0
        self._frames: list[tuple[np.ndarray, int]] = []
        self.alive = True

    def show(self, pose: np.ndarray) -> int:
        """The examiner takes this pose (10,) [deg]; returns the index of the first frame showing it."""
        with self._lock:
            self._pose = np.asarray(pose, np.float64).copy()
            self._version += 1
            return len(self._frames)

    def frame_pose(self, index: int) -> np.ndarray:
        with self._lock:
            return self._frames[index][0]

    def step_in(self, condition) -> None:
        """Another person (``condition``, the same room) is in view from the next frame on."""
        with self._lock:
            self.condition = condition

    def __call__(self) -> np.ndarray | None:
        with self._lock:
            if not self.alive:
                return None
            pose, condition = self._pose, self.condition
            self._frames.append((pose, self._version))
        return self.world.render(pose[None], condition)[0]


class ExaminerAgent(Agent):
    """The scripted examiner: copies the robot when it has settled, whistles, then shows new poses."""

    def __init__(self, scene: SimScene, audio: SimulatedAudio, spec: PlaySpec, use_poses: np.ndarray):
        super().__init__("examiner", period=0.02, stops_system=True)
        self.scene, self.audio, self.spec, self.use_poses = scene, audio, spec, use_poses
        self.phase = "acquire"
        self._act_seen = -1
        self._first_frame: int | None = None
        self._whistled_at = 0
        self._use_i = -1
        self._use_until = 0.0

    def signal(self, kind: Whistle) -> None:
        """Tell the control agent to store a pair (short) or change the mode (long): a whistle."""
        self.audio.whistle(kind)

    def step(self, wake: Wake) -> None:
        status = self.read("status")
        pairs = status.pairs if status is not None else 0
        if self.phase == "acquire":
            if pairs >= self.spec.pairs:
                self.signal(Whistle.LONG)
                self.phase = "toggle"
                return
            act, robot = self.read("act"), self.read("robot")
            if act is None or robot is None or act.mode != ACQUIRE:
                return
            if act.index != self._act_seen:
                if robot.act_index == act.index and robot.settled:
                    self._act_seen = act.index
                    self._first_frame = self.scene.show(robot.pose)
                return
            feats = self.read("features")
            if self._first_frame is not None and feats is not None and feats.frame_index >= self._first_frame:
                self.signal(Whistle.SHORT)
                self._first_frame = None
        elif self.phase == "toggle":
            if self.read("mode") == USE:
                self.phase = "use"
                if self.spec.use_level != "same":  # another person steps in for USE
                    from robots.examiner.conditions import perturb

                    self.scene.step_in(perturb(self.scene.condition, self.spec.use_level, self.spec.seed + 2))
        elif self.phase == "use":
            now = time.monotonic()
            if now >= self._use_until:
                self._use_i += 1
                if self._use_i >= len(self.use_poses):
                    raise StopAgent("the script is done")
                self.scene.show(self.use_poses[self._use_i])
                self._use_until = now + self.spec.hold_s


class RecorderAgent(Agent):
    """Logs every stored pair and act (JSON lines) and takes GIF frames (eye view | robot pose);
    with ``judge`` (a callable making an ``eval.judge.Judge``, called in the agent's own thread) each
    USE answer is judged against the latest camera frame, and the GIF shows the detected arms."""

    def __init__(self, generator, frame_pose: Callable[[int], np.ndarray] | None, gif_fps: float,
                 pose_renderer: Callable | None, judge: Callable | None = None):
        super().__init__("recorder", events=("stored", "act"), period=1.0 / gif_fps if gif_fps else 3600.0,
                         drain=True)
        self.g = jax.jit(generator)
        self.frame_pose = frame_pose
        self.lines: list[dict] = []
        self.gif: list[np.ndarray] = []
        self.take_gif = gif_fps > 0
        self._make_renderer = pose_renderer
        self._renderer = None
        self._make_judge, self.judge = judge, None
        self._seen: tuple[int, object] | None = None  # (camera frame index, its skeleton)

    def setup(self) -> None:
        if self.take_gif and self._make_renderer is not None:
            self._renderer = self._make_renderer()
        if self._make_judge is not None:
            self.judge = self._make_judge()

    def step(self, wake: Wake) -> None:
        for e in wake.events:
            v = e.value
            if e.name == "stored":
                line = {"event": "stored", "time": e.time, "pair": v.count, "frame": v.frame_index,
                        "latent": v.latent.tolist(), "pose": np.asarray(self.g(jnp.asarray(v.latent))).tolist()}
            else:
                pose = None if v.pose is None and v.latent is None else (
                    np.asarray(v.pose) if v.pose is not None else np.asarray(self.g(jnp.asarray(v.latent))))
                line = {"event": "use" if v.mode == USE else "show", "time": e.time, "act": v.index,
                        "frame": v.frame_index, "latent": None if v.latent is None else v.latent.tolist(),
                        "pose": None if pose is None else pose.tolist(),
                        "latency_s": None if v.frame_time is None else e.time - v.frame_time}
            if self.frame_pose is not None and line["frame"] >= 0:
                target = self.frame_pose(line["frame"])
                line["examiner_pose"] = target.tolist()
                line["nmae8"] = None if line["pose"] is None else pose_nmae(np.asarray(line["pose"]), target)
            if self.judge is not None and line["event"] == "use" and line["pose"] is not None:
                frame = self.read("camera")
                score = NOBODY if frame is None else self.judge.score_skeleton(self._skeleton(frame),
                                                                               np.asarray(line["pose"]))
                line["judge_deg"] = float(score) if np.isfinite(score) else None
            self.lines.append(line)
        if wake.timer and self.take_gif:
            self._gif_frame()

    def _gif_frame(self) -> None:
        import cv2

        frame, robot = self.read("camera"), self.read("robot")
        if frame is None or robot is None:
            return
        eye = frame.image
        status = self.read("status")
        if self.judge is not None and status is not None and status.mode == USE:
            sk = self._skeleton(frame)
            eye = draw_arms(eye, sk, self.judge.score_skeleton(sk, robot.pose))
        h = eye.shape[0]
        if self._renderer is not None:
            body = self._renderer(robot.pose)
            body = cv2.resize(body, (int(body.shape[1] * h / body.shape[0]), h))
            eye = np.concatenate([eye, body], axis=1)
        if status is not None:
            cv2.putText(eye, f"{status.mode} pairs {status.pairs}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                        (0, 0, 255), 1, cv2.LINE_AA)
        self.gif.append(eye[:, :, ::-1].copy())

    def _skeleton(self, frame):
        """The judge's skeleton of a camera frame, found once a frame (several answers and a GIF
        frame may read the same one)."""
        if self._seen is None or self._seen[0] != frame.index:
            self._seen = (frame.index, self.judge.skeleton(frame.image))
        return self._seen[1]

    def teardown(self) -> None:
        if self._renderer is not None:
            self._renderer.close()


def write_gif(path: Path, frames_rgb: list[np.ndarray], fps: float) -> Path | None:
    """An animated GIF of RGB frames (Pillow), atomically; None when there are no frames."""
    from PIL import Image

    if not frames_rgb:
        return None
    images = [Image.fromarray(f) for f in frames_rgb]
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=int(round(1000 / fps)), loop=0)
    return path


def write_jsonl(path: Path, lines: list[dict]) -> Path:
    with atomic_path(path, suffix=".jsonl") as tmp:
        tmp.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def _save_memory(out: Path, memory, meta: dict | None = None) -> tuple[Path, Path | None]:
    """Save the session's memory as ``out/memory.npz``, an earlier one there kept as ``memory.N.npz``:
    (where the memory went, where the earlier one went or None). Should the earlier one not move,
    it stays and the new memory goes to the first free ``memory.N.npz`` instead: nothing is lost."""
    path = out / "memory.npz"
    try:
        previous = keep_previous(path)
    except InputError:
        n = 1
        while (out / f"memory.{n}.npz").exists():
            n += 1
        path, previous = out / f"memory.{n}.npz", None
    return M.save(path, memory, meta), previous


def _log_session_end(board: Blackboard, control: ControlAgent, previous, capacity: int, log) -> None:
    """Say why the session stopped, its errors, where the previous memory went, refused whistles."""
    for r in board.stop_reasons:
        log(f"play: stopped: {r}")
    for e in board.errors:
        log(f"play: error in {e.agent} ({e.where}): {e.error}")
    if previous is not None:
        log(f"play: kept the previous session's memory as {previous} (not overwritten)")
    full = int(control.memory.count) >= capacity
    if control.refused:
        log(f"play: {control.refused} short whistle(s) stored no pair (the memory holds "
            f"{int(control.memory.count)} of {capacity} pairs{', full' if full else ''}; a whistle is also "
            "refused before the first features, on features that are not finite, or for a pair not novel enough)")


def _start_memory(capacity: int, key_dim: int, value_dim: int, resume, room: int, log,
                  options: str = defaults.MEMORY):
    """The session's memory (``eval.session.memory_config`` of the option set ``options``), or the
    resumed one with ``room`` for more pairs: (memory, what the log records of the resumption or None)."""
    if resume is None:
        return M.init(session.memory_config(capacity, key_dim, value_dim, options)), None
    cfg = resume.memory.config
    if (cfg.key_dim, cfg.value_dim) != (key_dim, value_dim):
        raise InputError(f"{resume.path}: memory config fields 'key_dim', 'value_dim' are {cfg.key_dim}, "
                         f"{cfg.value_dim}; expected {key_dim}, {value_dim} (this session's features and latents)")
    memory = resume.start(capacity, room)
    resumed = resume.record(memory)
    log(f"play: resumed from {resume.path}: {resumed['pairs']} pairs, capacity {resumed['capacity']}")
    return memory, resumed


def _first_lines(recorder: RecorderAgent, extractor, options: str, resumed: dict | None, log,
                 empty: str | None = None) -> dict:
    """The log's first lines: what the session runs with (``"event": "setup"``; ``empty``: where the
    empty room's picture came from, for a session that has one), then the resumption when there is
    one; returns the setup (``eval.session.setup_record``), which is also said."""
    setup = session.setup_record(extractor, options)
    if empty:
        setup["empty"] = empty
    recorder.lines.append({"event": "setup", **setup})
    if resumed:
        recorder.lines.append({"event": "resumed", **resumed})
    head = f", head {setup['head']}" if setup["head"] else ""
    removed = f", nuisance directions {setup['nuisance']} removed" if setup.get("nuisance") else ""
    log(f"play: F {setup['extractor'] or 'given by the caller'}{head}, memory options {options}{removed}")
    return setup


def run_system(agents: list[Agent], control: ControlAgent, recorder: RecorderAgent | None, out: Path,
               seconds: float, log=print, pairs_requested: int | None = None, meta: dict | None = None,
               resumed: dict | None = None, setup: dict | None = None) -> dict:
    """Run agents on a blackboard until one asks to stop or ``seconds`` pass; save everything.

    A ``memory.npz`` already in ``out`` (an earlier session's) is kept as ``memory.N.npz`` (the
    first free N) and said; short whistles that stored no pair (memory full, no features yet) are
    counted and said, and so is a session that stored fewer than ``pairs_requested`` pairs. The
    memory is saved with ``meta`` (``eval.session.memory_meta``); ``setup`` (``eval.session.setup_record``:
    F, its head, the memory option set) and ``resumed`` (``SavedMemory.record``) go into the summary.

    Returns:
      The summary (also in ``out/summary.json``): stop reasons, errors, agent stats, pairs (stored,
      refused, requested), memory capacity, where the previous memory went, answers, latencies
      frame -> joint command [s].
    """
    out.mkdir(parents=True, exist_ok=True)
    board = Blackboard()
    for a in agents:
        board.add(a)
    t0 = time.monotonic()
    try:
        board.start()
        if not board.wait(seconds):
            board.request_stop(f"session: {seconds:g} s elapsed")
    finally:
        stuck = board.stop(timeout=10.0)
        wall = time.monotonic() - t0
        memory_path, previous = _save_memory(out, control.memory, meta)
    reasons = board.stop_reasons
    capacity = int(control.memory.config.capacity)
    _log_session_end(board, control, previous, capacity, log)
    action = next((a for a in agents if isinstance(a, ActionAgent)), None)
    summary = {
        "wall_s": wall, "stop_reasons": reasons, "errors": [e.error for e in board.errors], "stuck": stuck,
        "pairs": control.pairs, "refused": control.refused, "capacity": capacity,
        "pairs_requested": pairs_requested, "previous_memory": None if previous is None else str(previous),
        "answers": control.answers, "short_whistles": control.short_whistles,
        "long_whistles": control.long_whistles, "mode": control.mode, "memory": str(memory_path),
        "latency_s": list(action.latencies) if action else [], "agents": board.stats(), "setup": setup,
        "resumed": resumed,
    }
    if recorder is not None:
        write_jsonl(out / "log.jsonl", recorder.lines)
        gif = write_gif(out / "play.gif", recorder.gif, 1.0 / recorder.period if recorder.take_gif else 1.0)
        summary["gif"] = None if gif is None else str(gif)
        uses = [l["nmae8"] for l in recorder.lines if l["event"] == "use" and l.get("nmae8") is not None]
        summary["use_nmae8_mean"] = float(np.mean(uses)) if uses else None
        if recorder.judge is not None:
            judged = [l["judge_deg"] for l in recorder.lines if l.get("judge_deg") is not None]
            summary["use_judge_deg_median"] = float(np.median(judged)) if judged else None
            summary["use_judged"] = len(judged)
    summary["run"] = run_info()  # settings: the command adds its own (scripts/cmd_play.py)
    write_json(out / "summary.json", summary)
    log(f"play: {control.pairs} pairs stored, {control.answers} USE answers; memory saved to {memory_path}")
    if pairs_requested is not None and control.pairs < pairs_requested:
        log(f"play: only {control.pairs} of the {pairs_requested} pairs asked for were stored; the session "
            f"{'never reached' if control.mode != USE else 'reached'} USE")
    return summary


def _pose_renderer():
    from robots.icub.model import PoseRenderer

    return PoseRenderer("front", 240, 240)


def _view_agents(view, capacity: int) -> list:
    """The live view's agent where a server is given (``eval.live_view``), else none."""
    if view is None:
        return []
    from eval.live_view import ViewAgent

    return [ViewAgent(view.state, capacity, _pose_renderer)]


def _scene(spec: PlaySpec, world, condition, robot) -> tuple:
    """(the simulated camera, the agent class of the script): the examiner's, or at the mirror."""
    from robots.icub.sim import rest_pose

    if spec.mirror:
        from eval.play_mirror import MirrorScene, MirrorTeacher

        return MirrorScene(world, condition, rest_pose(), robot, spec.seed), MirrorTeacher
    return SimScene(world, condition, rest_pose()), ExaminerAgent


def _looking_at(extractor, empty: np.ndarray, frame: np.ndarray, out: Path, where: str, log):
    """F of a session that has the empty room's picture (``eval.look``): the picture checked
    against a frame of the session (its size, nobody in it) and kept as ``out/empty.png``."""
    from eval.look import check_empty, save_empty

    check_empty(empty, frame, where)
    log(f"play: the empty room ({where}) kept as {save_empty(out, empty)}")
    return extractor.looking_at(empty) if hasattr(extractor, "looking_at") else extractor


def _empty_of(empty, source, extractor, look: dict | None, log) -> tuple[np.ndarray | None, str]:
    """(the empty room's picture or None, what it is called in messages): the file or picture
    given, else, where F needs one, the robot's look at the room (``eval.look.look_first``)."""
    from eval.look import look_first, read_empty

    if isinstance(empty, (str, Path)):
        return read_empty(empty), f"--empty {empty}"
    if empty is not None:
        return empty, "--empty"
    if getattr(extractor, "needs_empty", False):
        return look_first(source, log=log, **(look or {})), "the look at the empty room"
    return None, ""


def _sim_perception(extractor, empty: np.ndarray, first: np.ndarray, out: Path, log):
    """(F, where its empty room came from or None, the key size) of a simulated session: an F that
    needs the empty room looks at the simulated one before the examiner steps in."""
    looked = None
    if getattr(extractor, "needs_empty", False):
        looked = "the simulated empty room"
        extractor = _looking_at(extractor, empty, first, out, looked, log)
    return extractor, looked, int(np.asarray(extractor(first)).size)


def run_sim(spec: PlaySpec, out: str | Path, generator, extractor: Callable | None = None,
            camera_fn: Callable | None = None, log=print, resume=None, meta: dict | None = None,
            options: str = defaults.MEMORY, view=None) -> dict:
    """The scripted headless session (module docstring).

    Args:
      spec: the session's settings.
      out: output folder.
      generator: ``eval.game.VAEGenerator`` (``.g`` is G, ``.latent_dim`` m).
      extractor: F for one image (default: ``eval.session.load_perception()``, the default head).
      camera_fn: wraps the scene's frame callable (tests make a source that dies).
      resume: an ``eval.session.SavedMemory``: continue its memory (room is made for ``spec.pairs`` more).
      meta: saved with the memory (``eval.session.memory_meta``).
      options: the memory option set of a new memory (``eval.session.memory_config``); a resumed
        one keeps its own, which the caller names here (``eval.session.recorded_setup``).
      view: an ``eval.live_view.ViewServer`` to show the session on (None: no live view).

    Returns:
      The summary of ``run_system``.
    """
    from eval.game import prior_latents
    from robots.examiner.conditions import sample_conditions
    from robots.icub.model import PoseRenderer
    from robots.icub.sim import SimICub, rest_pose
    from robots.scene import World, WorldConfig

    out = Path(out)
    if extractor is None:
        extractor = session.load_perception()
    g = generator.g
    skip = 0 if resume is None else int(resume.memory.count)  # a resumed session shows the next latents
    latents = prior_latents(skip + spec.pairs + 64, generator.latent_dim, spec.seed)[skip:]
    use_poses = np.asarray(jax.jit(g)(jnp.asarray(prior_latents(spec.use_poses, generator.latent_dim, spec.seed + 1))),
                           np.float64)
    condition = sample_conditions(spec.split, 1, seed=spec.seed)[0]
    robot = SimICub(spec.speed_deg_s)
    with World(WorldConfig(threads=1)) as world:
        scene, teacher = _scene(spec, world, condition, robot)
        empty = world.empty([condition])[0]
        extractor, looked, key_dim = _sim_perception(extractor, empty, world.render(rest_pose()[None], condition)[0],
                                                     out, log)
        memory, resumed = _start_memory(spec.capacity, key_dim, generator.latent_dim, resume, spec.pairs, log,
                                        options)
        control = ControlAgent(make_steps(g), memory, latents)
        audio = SimulatedAudio(level=0.01, seed=spec.seed)
        recorder = RecorderAgent(g, scene.frame_pose, spec.gif_fps,
                                 (lambda: PoseRenderer("front", 240, 240)) if spec.gif_fps else None,
                                 (lambda: Judge(empty)) if spec.judge else None)
        setup = _first_lines(recorder, extractor, options, resumed, log, looked)
        agents = [
            CameraAgent(camera_fn(scene) if camera_fn else scene, fps=spec.camera_fps),
            PerceptionAgent(extractor),
            WhistleAgent(audio),
            control,
            ActionAgent(g, robot, rest_pose=rest_pose(), settle_deg=1.0),
            teacher(scene, audio, spec, use_poses),
            recorder,
        ] + _view_agents(view, int(memory.config.capacity))
        return run_system(agents, control, recorder, out, spec.seconds, log, pairs_requested=spec.pairs, meta=meta,
                          resumed=resumed, setup=setup)


def run_live(camera, robot, generator, out: str | Path, *, audio="mic", extractor: Callable | None = None,
             seconds: float = 600.0, capacity: int = 64, camera_fps: float | None = None, seed: int = 0,
             log=print, resume=None, meta: dict | None = None, options: str = defaults.MEMORY,
             judge: bool = False, view=None, empty=None, look: dict | None = None) -> dict:
    """The live system on a real set-up: a camera, whistles from ``audio``, a robot backend.

    Args:
      camera: what ``oneshot.agents.camera.open_source`` accepts (webcam index, video, folder).
      robot: a backend (``robots.icub.yarp.ICubSim``, ``robots.icub.sim.SimICub``); closed at the end.
      generator: ``eval.game.VAEGenerator``.
      out: output folder (``memory.npz``, ``log.jsonl``, ``summary.json``).
      audio: what ``oneshot.agents.whistle.open_audio`` accepts (``"mic"``, a WAV file, an AudioSource).
      extractor: F for one image (default ``eval.session.load_perception()``, the default head).
      seconds: the session ends after this long at most [s].
      resume: an ``eval.session.SavedMemory``: continue its memory (with room for ``capacity`` more pairs).
      meta: saved with the memory (``eval.session.memory_meta``).
      options: the memory option set, as for :func:`run_sim`.
      judge: judge every USE answer (``eval.judge``): ``judge_deg`` in the log; the person is found
        from the difference with the empty room where the session has its picture, else by
        BlazePose's detector.
      view: an ``eval.live_view.ViewServer`` to show the session on (None: no live view).
      empty: a picture of the empty room taken earlier with this camera: (H, W, 3) uint8, or the
        path of an image file (``eval.look.read_empty``).
        Where F needs one (a head on the examiner's crop) and none is given, the robot looks at the
        room first (``eval.look.look_first``, with the keywords of ``look``). Either is checked
        (``eval.look.check_empty``) and kept as ``out/empty.png``.
      look: keywords of ``eval.look.look_first`` (``frames``, ``delay_s``).

    Returns:
      The summary of ``run_system``; the memory is saved whatever ended the session.
    """
    from eval.game import prior_latents
    from oneshot.agents.camera import open_source
    from robots.icub.sim import rest_pose

    out = Path(out)
    try:
        source = open_source(camera, camera_fps)
        if extractor is None:
            extractor = session.load_perception()
        empty, where = _empty_of(empty, source, extractor, look, log)
        if (first := source.read()) is None:
            raise StopAgent(f"{source.description}: gave no frame")
        if empty is not None:
            extractor = _looking_at(extractor, empty, first, out, where, log)
        key_dim = int(getattr(extractor, "size", 0) or np.asarray(extractor(first)).size)
        memory, resumed = _start_memory(capacity, key_dim, generator.latent_dim, resume, capacity, log, options)
        skip = 0 if resume is None else int(resume.memory.count)  # a resumed session shows the next latents
        control = ControlAgent(make_steps(generator.g), memory, prior_latents(skip + 256, generator.latent_dim, seed)[skip:])
        recorder = RecorderAgent(generator.g, None, PlaySpec.gif_fps, _pose_renderer,
                                 (lambda: Judge(empty)) if judge else None)
        setup = _first_lines(recorder, extractor, options, resumed, log, where)
        if getattr(robot, "limits_source", None):  # a YARP robot: where its joint ranges come from
            setup = {**setup, "robot_limits": robot.limits_source}
            log(f"play: joint ranges: {robot.limits_source}")
        agents = [CameraAgent(source), PerceptionAgent(extractor), WhistleAgent(audio), control,
                  ActionAgent(generator.g, robot, rest_pose=rest_pose()), recorder] + _view_agents(view, int(memory.config.capacity))
        return run_system(agents, control, recorder, out, seconds, log, meta=meta, resumed=resumed, setup=setup)
    finally:
        robot.close()
