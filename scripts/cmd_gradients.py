"""``oneshot gradients``: the gradient study (learned temperature, learned key space, influence)."""

from __future__ import annotations

import argparse

from scripts import settings

OUTPUT_FILES = ("gradients.json", "temperature.png", "projection.png", "influence.png")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.gradients import GradientsConfig

    p = sub.add_parser("gradients", help="study gradients through the memory: learned temperature and key "
                                         "space, per-pair influence (JSON + PNG figures)",
                       description="Uses the demo's embedded defaults and cached feature pools (built if "
                                   "missing) plus a training-condition pool of its own.")
    p.add_argument("--out", default="runs/gradients", help="output folder (default: %(default)s)")
    settings.add_quick(p, "a small study on the quick demo's pools (for tests)")
    settings.add_config(p, GradientsConfig)
    settings.add_fields(p, GradientsConfig)
    p.add_argument("--quiet", action="store_true", help="no progress bars (default: off)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oneshot.sharding import maybe_initialize_distributed

    maybe_initialize_distributed()
    from eval.gradients import GradientsConfig, run as run_study
    from oneshot.errors import InputError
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
