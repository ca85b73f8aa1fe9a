"""``oneshot play``: the live system (camera, perception, whistle, control, action agents on a blackboard)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "play", help="the live system: teach poses by whistling, then the robot imitates",
        description="Run the live blackboard system. --sim plays a scripted headless session against the "
                    "simulated examiner (ACQUIRE N pairs, long whistle, USE on new poses) and writes a log, "
                    "an animated GIF and the memory; --camera/--robot drive a real set-up.")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sim", action="store_true", help="scripted session in simulation (headless)")
    src.add_argument("--camera", help="webcam index, video file or folder of images")
    p.add_argument("--robot", default="sim", help="yarp://HOST:PORT (iCubSim or an iCub) or 'sim' (MuJoCo; default)")
    p.add_argument("--audio", default="mic", help="whistles from 'mic', 'mic:DEVICE' or a WAV file (real set-up)")
    p.add_argument("--seconds", type=float, default=None, help="end the session after this long (default: sim 120, live 600)")
    p.add_argument("--pairs", type=int, default=5, help="pairs taught in the simulated session (default 5)")
    p.add_argument("--use-poses", type=int, default=4, help="new poses shown in USE (simulated; default 4)")
    p.add_argument("--extractor", default="dino", choices=["dino", "pixels"],
                   help="F: the ONNX DINOv2 (default) or 'pixels', a downsampled image (fast smoke runs)")
    p.add_argument("--quick", action="store_true", help="the coarse dataset and VAE (fast first run)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/play", help="output folder (default runs/play)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")

    from eval.game import ensure_dataset, ensure_generator
    from eval.play import OUTPUT_FILES, PlaySpec, pixel_features, run_live, run_sim
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    if not 1 <= args.pairs <= 1000:
        raise InputError(f"--pairs {args.pairs}: expected 1..1000")
    if args.seconds is not None and not args.seconds > 0:
        raise InputError(f"--seconds {args.seconds}: expected > 0")
    if not args.sim and args.robot != "sim" and not args.robot.startswith("yarp://"):
        raise InputError(f"--robot {args.robot!r}: expected yarp://HOST:PORT or 'sim'")
    out = check_output_dir(args.out, "--out", OUTPUT_FILES)
    spec = None
    if args.sim:  # the memory is sized to the pairs asked for (PlaySpec refuses less)
        spec = PlaySpec(pairs=args.pairs, use_poses=args.use_poses, seed=args.seed, seconds=args.seconds or 120.0)
    if (out / "memory.npz").is_file():
        print(f"play: {out / 'memory.npz'} from an earlier session will be kept (moved to memory.N.npz)")
    step, samples = (30.0, 6000) if args.quick else (10.0, 60_000)
    dataset, _ = ensure_dataset(progress=False, step_mm=step, samples=samples)
    generator, _ = ensure_generator(dataset, progress=False)
    extractor = pixel_features if args.extractor == "pixels" else None
    if spec is not None:
        summary = run_sim(spec, out, generator, extractor)
    else:
        if args.robot == "sim":
            from robots.icub.sim import SimICub

            robot = SimICub()
        else:
            from robots.icub.yarp import ICubSim

            robot = ICubSim(args.robot)
        summary = run_live(args.camera, robot, generator, out, audio=args.audio, extractor=extractor,
                           seconds=args.seconds or 600.0, seed=args.seed)
    refused = f", {summary['refused']} whistles refused" if summary.get("refused") else ""
    print(f"play: wrote {out} ({summary['pairs']} pairs{refused}, {summary['answers']} answers)")
    if summary.get("previous_memory"):
        print(f"play: the previous memory.npz is kept as {summary['previous_memory']}")
    short = spec is not None and summary["pairs"] < spec.pairs
    if short:
        print(f"play: only {summary['pairs']} of the {spec.pairs} pairs asked for were stored")
    return 1 if summary["errors"] or short else 0
