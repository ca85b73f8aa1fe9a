"""``oneshot demo``: the main job — the imitation game end to end on the embedded defaults."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.demo import DemoConfig

    p = sub.add_parser("demo", help="play and measure the imitation game on the embedded defaults",
                       description="Builds what is missing (dataset, VAE, cut DINOv2, feature pools), "
                                   "plays held-out games and writes metrics and pictures.")
    p.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    settings.add_quick(p, "a small game on the coarse dataset (for tests)")
    settings.add_config(p, DemoConfig)
    settings.add_fields(p, DemoConfig)
    p.add_argument("--quiet", action="store_true", help="no progress bars (default: off)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.demo import OUTPUT_FILES, DemoConfig, run as run_demo
    from oneshot.io import check_output_dir

    from oneshot.errors import InputError
    from scripts.cmd_trials import check_devices

    cfg = settings.from_args(DemoConfig, args)
    check_output_dir(args.out, "--out", OUTPUT_FILES)
    settings.require_positive(cfg, "train_poses", "test_poses", "train_conditions", "test_conditions", "teach",
                              "tests", "train_games", "test_games", "counts", "picture_poses", "dataset_samples",
                              "devices")
    if cfg.test_poses < cfg.teach + cfg.tests or cfg.train_poses <= cfg.tests:
        raise InputError(f"--test-poses ({cfg.test_poses}) must be >= --teach + --tests ({cfg.teach} + "
                         f"{cfg.tests}) and --train-poses ({cfg.train_poses}) > --tests")
    check_devices(cfg.devices)
    run_demo(args.out, cfg, progress=not args.quiet)
    return 0
