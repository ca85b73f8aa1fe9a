"""``oneshot play``: the live system (camera, perception, whistle, control, action agents on a blackboard)."""

from __future__ import annotations

import argparse
import dataclasses
import inspect

from eval import defaults
from eval.game import HEADS
from eval.look import LOOK_DELAY_S, LOOK_FRAMES
from eval.views import CROP_HEADS
from eval.play import USE_LEVELS, PlaySpec, run_live
from eval.session import PERCEPTIONS, option_sets
from oneshot.extractor import QUANTIZE
from robots.icub.yarp import DEFAULT_RATE_HZ as YARP_RATE_HZ
from robots.icub.yarp import DEFAULT_SPEED_DEG_S as YARP_SPEED_DEG_S
from robots.icub.yarp import BACKENDS as YARP_BACKENDS
from robots.icub.yarp import PREFIX as YARP_PREFIX
from scripts import settings
from train.dataset import DatasetConfig

HEAD_HELP = (f"F's feature head, on the whole image (dino only): {', '.join(HEADS)} (eval.game.HEADS; "
             f"{defaults.WHOLE_IMAGE_HEAD}, the default on the whole image, was chosen by the full benchmark, "
             "eval/defaults.py)")
"""The help of ``--head`` (``teach``; ``play``'s adds the crop heads)."""

PLAY_HEAD_HELP = (HEAD_HELP + f"; or on the examiner's crop: {', '.join(CROP_HEADS)} (eval.views.CROP_HEADS: "
                  f"the session looks at the empty room first, or takes --empty IMAGE; {defaults.HEAD} is the "
                  "project's default)")
"""The help of ``play --head``."""

NUISANCE_HELP = (f"nuisance directions removed from every key and query (eval/nuisance.py): auto ({defaults.NUISANCE} "
                 f"with the default head {defaults.HEAD}, the project's default; none with another head), none, or a "
                 "name of eval.nuisance.NAMES; a resumed memory goes on with those it records")
OPTIONS_HELP = (f"the memory option set: {defaults.PAPER} (the paper's rule: dot product, d = n^(1/3)) or one of "
                f"eval.trials.candidate_configs: {', '.join(option_sets()[1:])} ({defaults.MEMORY}, the project's "
                "default, was chosen by the full benchmark, eval/defaults.py)")
"""The help of ``--memory-config`` (``play``, ``teach``)."""

LIVE_SECONDS = inspect.signature(run_live).parameters["seconds"].default
"""How long a live session lasts when ``--seconds`` is not given [s] (``eval.play.run_live``'s)."""


@dataclasses.dataclass(frozen=True)
class PlayConfig:
    """The settings of ``oneshot play``: the session's source, its sizes and the dataset of G.

    Attributes:
      sim: scripted session in simulation (headless); give it or --camera.
      camera: webcam index, video file or folder of images (a real set-up); none: --sim.
      robot: yarp://HOST:PORT (iCubSim or an iCub) or 'sim' (MuJoCo).
      robot_prefix: the YARP robot's port prefix: /icubSim (the simulator), /icub (a real iCub).
      max_speed: the fastest a commanded joint moves over YARP [deg/s].
      rate: motion commands a second per arm over YARP, at most.
      yarp_backend: the YARP transport: text (the project's own client, no YARP install) or
        official (YARP's Python bindings, built by scripts/build_yarp.sh); the same limits either way.
      dry_run: connect to the YARP robot, print the first motion command of each arm (toward the
        rest pose, where every session starts) and exit without sending any.
      audio: whistles from 'mic', 'mic:DEVICE' or a WAV file (real set-up).
      pairs: pairs taught in the simulated session.
      use_poses: new poses shown in USE (simulated session).
      use_level: who shows them (simulated session): the examiner who taught (same) or another
        person in the same room and light (stranger).
      extractor: F: the ONNX DINOv2 (dino) or 'pixels', a downsampled image (fast smoke runs).
      memory: resume this saved memory (a memory.npz of play or teach): its pairs come first, new pairs
        append; it must hold features of this F and latents of this G, and the session takes the head
        and memory options it records (none: start empty).
      backend: what runs the DINOv2: onnx (onnxruntime on the CPU) or jax (the same ViT in JAX, on
        the GPU where JAX has one, else the CPU).
      quantize: none (the DINOv2 in float32) or int8: onnxruntime runs its dynamically quantised
        twin (the onnx backend only; the memory's record names it).
      seed: seeds the latents shown, the new poses and the condition.
      judge: score every USE answer with no ground truth (BlazePose: the person's detected arms
        against the answer's; needs the pose extra): judge_deg in the log, the median in the
        summary, the detected arms and the score in the simulated session's GIF.
      mirror: with --sim, ACQUIRE at a mirror: the robot sees itself and stores each pair once its
        encoders say it has settled (no examiner, no whistle); then the examiner steps in for USE.
        Without --head and --memory-config it takes the whole image's default (the mirror has no
        empty room to crop against).
      empty: a picture of the empty room taken earlier with this camera (real set-up); none: a
        session whose head is on the examiner's crop looks at the room first (everyone out of
        view for --look-delay seconds, then --look-frames frames, their median); the judge finds
        the person against the empty room wherever the session has its picture.
      look_frames: frames of the look at the empty room (their per-pixel median is its picture).
      look_delay: seconds to step out of view before the look at the empty room [s].
      view: show the session live in the browser: a page on 127.0.0.1 (eval.live_view).
      view_port: the live view's port (0: a free one; the URL is printed).
      dataset_step_mm: grid step of the natural-pose dataset G is trained on [mm].
      dataset_samples: poses in that dataset.
    """

    sim: bool = False
    camera: str | None = dataclasses.field(default=None, metadata={"metavar": "SOURCE"})
    robot: str = dataclasses.field(default="sim", metadata={"metavar": "yarp://HOST:PORT|sim"})
    robot_prefix: str = dataclasses.field(default=YARP_PREFIX, metadata={"metavar": "/icubSim|/icub"})
    max_speed: float = YARP_SPEED_DEG_S
    rate: float = YARP_RATE_HZ
    yarp_backend: str = dataclasses.field(default="text", metadata={"choices": YARP_BACKENDS})
    dry_run: bool = False
    audio: str = dataclasses.field(default="mic", metadata={"metavar": "mic|mic:DEVICE|FILE.wav"})
    seconds: float | None = dataclasses.field(default=None, metadata={"help": (
        f"end the session after this long [s] (none: {PlaySpec.seconds:g} simulated, {LIVE_SECONDS:g} live)")})
    pairs: int = PlaySpec.pairs
    use_poses: int = PlaySpec.use_poses
    use_level: str = dataclasses.field(default=PlaySpec.use_level, metadata={"choices": USE_LEVELS})
    extractor: str = dataclasses.field(default="dino", metadata={"choices": PERCEPTIONS})
    head: str = dataclasses.field(default=defaults.HEAD, metadata={"metavar": "NAME", "help": PLAY_HEAD_HELP})
    memory_config: str = dataclasses.field(default=defaults.MEMORY, metadata={"metavar": "NAME", "help": OPTIONS_HELP})
    memory: str | None = dataclasses.field(default=None, metadata={"metavar": "FILE.npz"})
    nuisance: str = dataclasses.field(default="auto", metadata={"metavar": "auto|none|NAME", "help": NUISANCE_HELP})
    backend: str = dataclasses.field(default="onnx", metadata={"choices": ("onnx", "jax")})
    quantize: str = dataclasses.field(default="none", metadata={"choices": QUANTIZE})
    seed: int = PlaySpec.seed
    judge: bool = False
    mirror: bool = False
    empty: str | None = dataclasses.field(default=None, metadata={"metavar": "IMAGE"})
    look_frames: int = LOOK_FRAMES
    look_delay: float = LOOK_DELAY_S
    view: bool = False
    view_port: int = 0
    dataset_step_mm: float = DatasetConfig.step_mm
    dataset_samples: int = DatasetConfig.samples

    @classmethod
    def quick(cls) -> "PlayConfig":
        """The quick dataset and its VAE (a fast first run)."""
        data = DatasetConfig.quick()
        return cls(dataset_step_mm=data.step_mm, dataset_samples=data.samples)


def add_parser(sub: argparse._SubParsersAction) -> None:
    settings.add_command(
        sub, "play", PlayConfig, run, help="the live system: teach poses by whistling, then the robot imitates",
        description="Run the live blackboard system. --sim plays a scripted headless session against the "
                    "simulated examiner (ACQUIRE N pairs, long whistle, USE on new poses) and writes a log, "
                    "an animated GIF and the memory; --camera/--robot drive a real set-up.",
        quick="the coarse dataset and its VAE (fast first run)", out="runs/play")


def _dry_run(cfg: PlayConfig) -> int:
    """Connect, read the encoders, print the first command each arm would get (toward the rest
    pose, at the speed and rate limits), send none."""
    import numpy as np

    from robots.icub import constants as C
    from robots.icub.sim import rest_pose
    from robots.icub.yarp import ICubSim

    with ICubSim(cfg.robot, prefix=cfg.robot_prefix, rate_hz=cfg.rate, max_speed_deg_s=cfg.max_speed,
                 dry_run=True, backend=cfg.yarp_backend) as robot:
        start = robot.read_pose()
        robot.send_pose(rest_pose())
        print(f"play --dry-run: {cfg.robot} {cfg.robot_prefix}: pose now {[round(float(x), 2) for x in start]} deg")
        n = C.N_POSE_PER_ARM
        ranges = {side: [[round(float(v), 2) for v in r] for r in arm.limits[:n]] for side, arm in robot.arms.items()}
        print(f"play --dry-run: joint ranges ({robot.limits_source}), joints 0-4 [deg]: {ranges}")
        for k, (side, arm) in enumerate(robot.arms.items()):
            if np.any(C.coupled_margins(start[n * k:n * (k + 1)]) < -1e-6):
                print(f"play --dry-run: the {side} arm starts outside iKin's coupled shoulder limits; its first "
                      "command moves it onto them at once")
            print(f"play --dry-run: would send to {arm.rpc.name}: {arm.withheld[0] if arm.withheld else '(nothing)'}")
    print("play --dry-run: nothing was sent")
    return 0


def _check(cfg: PlayConfig, given: set[str]) -> None:
    """Every option checked before any work: a bad one is one line (InputError)."""
    from eval import session
    from eval.nuisance import resolve
    from oneshot.errors import InputError
    from oneshot.extractor import ExtractorConfig

    if cfg.sim == (cfg.camera is not None):
        raise InputError("give one of --sim (a scripted simulated session) or --camera SOURCE (a real set-up)")
    if not 1 <= cfg.pairs <= 1000:
        raise InputError(f"--pairs {cfg.pairs}: expected 1..1000")
    if cfg.seconds is not None and not cfg.seconds > 0:
        raise InputError(f"--seconds {cfg.seconds}: expected > 0")
    if not cfg.sim and cfg.robot != "sim" and not cfg.robot.startswith("yarp://"):
        raise InputError(f"--robot {cfg.robot!r}: expected yarp://HOST:PORT or 'sim'")
    names = cfg.robot_prefix.split("/")[1:]  # "/icub" -> ["icub"]
    if not cfg.robot_prefix.startswith("/") or not all(p and p.isprintable() and " " not in p for p in names):
        raise InputError(f"--robot-prefix {cfg.robot_prefix!r}: expected a YARP port prefix such as /icubSim "
                         "(the simulator) or /icub (a real iCub)")
    if not (0 < cfg.max_speed <= 200) or not (0 < cfg.rate <= 100):
        raise InputError(f"--max-speed {cfg.max_speed:g}, --rate {cfg.rate:g}: expected 0 < speed <= 200 deg/s "
                         "and 0 < rate <= 100 commands/s")
    if cfg.use_level != "same" and (not cfg.sim or cfg.mirror):
        raise InputError(f"--use-level {cfg.use_level}: needs --sim without --mirror (a scripted session's USE)")
    if cfg.mirror and not cfg.sim:
        raise InputError("--mirror: needs --sim (the simulated robot at a simulated mirror)")
    if cfg.dry_run and (cfg.sim or not cfg.robot.startswith("yarp://")):
        raise InputError("--dry-run: give --camera SOURCE and --robot yarp://HOST:PORT (it prints a YARP robot's "
                         "first commands)")
    if cfg.yarp_backend == "official" and cfg.robot.startswith("yarp://"):
        from robots.icub.yarp_official import bindings

        bindings()  # importable before any long work
    session.check_setup(cfg.head, cfg.memory_config)
    resolve(cfg.head, cfg.nuisance)  # an unknown name, before any work
    session.check_pixels_head(cfg.extractor, "head" in given)
    if cfg.quantize != "none" and cfg.extractor != "dino":
        raise InputError(f"--quantize {cfg.quantize}: quantises the DINOv2; expected --extractor dino")
    ExtractorConfig(backend=cfg.backend, quantize=cfg.quantize)  # its one-line error for another backend
    if cfg.mirror and session.is_crop_head(cfg.head):
        raise InputError(f"--head {cfg.head}: a head on the examiner's crop needs the empty room, which the mirror's "
                         "session does not picture; expected a head on the whole image with --mirror")
    if not 1 <= cfg.look_frames <= 100 or not 0 <= cfg.look_delay <= 60:
        raise InputError(f"--look-frames {cfg.look_frames}, --look-delay {cfg.look_delay:g}: expected 1..100 frames "
                         "and 0..60 s")
    if cfg.empty is not None:
        if cfg.sim:
            raise InputError("--empty: the simulated session pictures its own empty room; expected --camera SOURCE "
                             "with --empty")
        from eval.look import read_empty

        read_empty(cfg.empty)  # a readable picture, before any work (its size and emptiness once the camera runs)


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise

    from eval.play import OUTPUT_FILES
    from oneshot.io import check_output_dir

    cfg = settings.from_args(PlayConfig, args)
    given = getattr(args, settings.GIVEN, set())
    if cfg.mirror:  # the mirror pictures no empty room: the whole image's default unless named
        cfg = dataclasses.replace(cfg, **{k: v for k, v in (("head", defaults.WHOLE_IMAGE_HEAD),
                                          ("memory_config", defaults.WHOLE_IMAGE_MEMORY)) if k not in given})
    _check(cfg, given)
    if cfg.dry_run:
        return _dry_run(cfg)
    out = check_output_dir(args.out, "--out", OUTPUT_FILES)
    view = _open_view(cfg)  # the port first: a taken one is said before any work
    try:
        return _run(cfg, given, out, view)
    finally:
        if view is not None:
            view.close()


def _open_view(cfg):
    if not cfg.view:
        return None
    from eval.live_view import ViewServer

    view = ViewServer(cfg.view_port)
    print(f"play: live view at {view.url} (127.0.0.1 only)", flush=True)
    return view


def _run(cfg, given, out, view) -> int:
    from eval import session
    from eval.nuisance import recorded
    from eval.game import ensure_dataset, ensure_generator
    from eval.play import run_sim
    from oneshot.provenance import stamp

    if cfg.judge:  # the pose model and its runtime, before any work
        from oneshot.pose.model import check

        check()
    spec = None
    if cfg.sim:  # the memory is sized to the pairs asked for (PlaySpec refuses less)
        spec = PlaySpec(pairs=cfg.pairs, use_poses=cfg.use_poses, seed=cfg.seed,
                        seconds=cfg.seconds or PlaySpec.seconds, judge=cfg.judge, mirror=cfg.mirror,
                        use_level=cfg.use_level)
    # the memory to resume and F first, so that a memory of another F or options is said at once
    resume = session.SavedMemory.open(cfg.memory) if cfg.memory is not None else None
    if (out / "memory.npz").is_file():
        print(f"play: {out / 'memory.npz'} from an earlier session will be kept (moved to memory.N.npz)")
    head, options, nuisance = cfg.head, cfg.memory_config, cfg.nuisance
    if resume is not None:  # a resumed memory goes on with the head, options and directions it records
        head, options = session.recorded_setup(resume.path, resume.memory, resume.meta,
                                               head if "head" in given else None,
                                               options if "memory_config" in given else None)
        nuisance = nuisance if "nuisance" in given else recorded(resume.meta)
        cfg = dataclasses.replace(cfg, head=head or cfg.head, memory_config=options)  # as the summary records them
    extractor = session.load_perception(cfg.extractor, head, backend=cfg.backend, quantize=cfg.quantize,
                                        nuisance=nuisance)
    if resume is not None:
        session.check_features(resume.path, resume.memory, resume.meta, extractor)
    dataset, _ = ensure_dataset(progress=False, step_mm=cfg.dataset_step_mm, samples=cfg.dataset_samples)
    generator, _ = ensure_generator(dataset, progress=False)
    if resume is not None:
        session.check_generator(resume.path, resume.memory, resume.meta, generator)
    meta = session.memory_meta(extractor, generator, cfg.dataset_step_mm, cfg.dataset_samples, options)
    more = {"resume": resume, "meta": meta, "options": options, "view": view}
    if spec is not None:
        summary = run_sim(spec, out, generator, extractor, **more)
    else:
        if cfg.robot == "sim":
            from robots.icub.sim import SimICub

            robot = SimICub()
        else:
            from robots.icub.yarp import ICubSim

            robot = ICubSim(cfg.robot, prefix=cfg.robot_prefix, rate_hz=cfg.rate, max_speed_deg_s=cfg.max_speed,
                            backend=cfg.yarp_backend)
        summary = run_live(cfg.camera, robot, generator, out, audio=cfg.audio, extractor=extractor,
                           seconds=cfg.seconds or LIVE_SECONDS, seed=cfg.seed, judge=cfg.judge, empty=cfg.empty,
                           look={"frames": cfg.look_frames, "delay_s": cfg.look_delay}, **more)
    if (out / "summary.json").is_file():  # the session's summary: its settings beside the provenance
        stamp(out / "summary.json", cfg)
    refused = f", {summary['refused']} whistles refused" if summary.get("refused") else ""
    resumed = f" after the {summary['resumed']['pairs']} resumed" if summary.get("resumed") else ""
    print(f"play: wrote {out} ({summary['pairs']} pairs{resumed}{refused}, {summary['answers']} answers)")
    if summary.get("previous_memory"):
        print(f"play: the previous memory.npz is kept as {summary['previous_memory']}")
    short = spec is not None and summary["pairs"] < spec.pairs
    if short:
        print(f"play: only {summary['pairs']} of the {spec.pairs} pairs asked for were stored")
    return 1 if summary["errors"] or short else 0
