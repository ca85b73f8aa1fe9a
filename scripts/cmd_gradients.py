"""``oneshot gradients``: the gradient study (learned temperature, learned key space, influence);
``--pixels``: gradients from pixels (saliency maps and the adversarial probe, ``eval.pixels_run``)."""

from __future__ import annotations

import argparse

from scripts import settings

OUTPUT_FILES = ("gradients.json", "temperature.png", "projection.png", "influence.png")
PIXEL_FILES = ("pixels.json", "saliency.png", "adversarial.png")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.gradients import GradientsConfig
    from eval.pixels_run import PixelsConfig

    p = sub.add_parser("gradients", help="study gradients through the memory: learned temperature and key "
                                         "space, per-pair influence (JSON + PNG figures); --pixels: from pixels",
                       description="Uses the demo's embedded defaults and cached feature pools (built if "
                                   "missing) plus a training-condition pool of its own. With --pixels: saliency "
                                   "maps and the adversarial probe on the demo's examiner images instead.")
    p.add_argument("--out", default="runs/gradients", help="output folder (default: %(default)s)")
    settings.add_quick(p, "a small study on the quick demo's pools (for tests)")
    settings.add_config(p, GradientsConfig, PixelsConfig)
    settings.add_fields(p, GradientsConfig)
    p.add_argument("--pixels", action="store_true",
                   help="gradients from pixels instead: saliency of the answered shoulder and elbow angles and "
                        "the L-infinity attack, paper's rule against the default; pixels.json, saliency.png, "
                        "adversarial.png (default: off)")
    settings.add_fields(p, PixelsConfig)
    p.add_argument("--quiet", action="store_true", help="no progress bars (default: off)")
    p.set_defaults(func=run)


def _run_pixels(args: argparse.Namespace) -> int:
    from eval.gradients import GradientsConfig
    from eval.pixels_run import PixelsConfig, run as run_pixels
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    given = getattr(args, settings.GIVEN, set())
    study = [settings.flag(f) for f in settings.cli_fields(GradientsConfig) if f.name in given]
    if study:
        raise InputError(f"{study[0]}: a setting of the gradient study, not of --pixels")
    cfg = settings.from_args(PixelsConfig, args).check()
    check_output_dir(args.out, "--out", PIXEL_FILES)
    run_pixels(args.out, cfg, progress=not args.quiet)
    return 0


def run(args: argparse.Namespace) -> int:
    from eval.pixels_run import PixelsConfig
    from oneshot.sharding import maybe_initialize_distributed

    if args.pixels:
        return _run_pixels(args)
    given = getattr(args, settings.GIVEN, set())
    pixel = [settings.flag(f) for f in settings.cli_fields(PixelsConfig) if f.name in given]
    from oneshot.errors import InputError

    if pixel:
        raise InputError(f"{pixel[0]}: a setting of --pixels; add --pixels")
    maybe_initialize_distributed()
    from eval.gradients import GradientsConfig, run as run_study
    from oneshot.io import check_output_dir
    from scripts.cmd_trials import check_devices

    cfg = settings.from_args(GradientsConfig, args)
    settings.require_positive(cfg, "train_poses", "train_conditions", "steps", "batch", "seeds", "rank",
                              "sweep_points", "influence_games", "devices")
    check_devices(cfg.devices)
    if cfg.devices is not None and cfg.seeds % cfg.devices:
        raise InputError(f"--seeds ({cfg.seeds}) must be a multiple of --devices ({cfg.devices})")
    check_output_dir(args.out, "--out", OUTPUT_FILES)
    run_study(args.out, cfg, progress=not args.quiet)
    return 0
