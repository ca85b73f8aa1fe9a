"""``oneshot demo``: the main job — the imitation game end to end on the embedded defaults."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.benchmark import DemoSpec

    p = sub.add_parser("demo", help="play and measure the imitation game on the embedded defaults",
                       description="Builds what is missing (dataset, VAE, cut DINOv2, feature pools), "
                                   "chooses on selection conditions, plays held-out games and writes "
                                   "metrics and pictures: the benchmark on 8 held-out conditions.")
    p.add_argument("--out", default="runs/demo", help="output folder (default: %(default)s)")
    settings.add_quick(p, "3 held-out conditions on the coarse dataset (for tests)")
    settings.add_config(p, DemoSpec)
    settings.add_fields(p, DemoSpec)
    p.add_argument("--quiet", action="store_true", help="no progress bars (default: off)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.benchmark import DemoSpec
    from eval.demo import OUTPUT_FILES, check, run as run_demo
    from oneshot.io import check_output_dir
    from scripts.cmd_trials import check_devices

    cfg = check(settings.from_args(DemoSpec, args))
    check_output_dir(args.out, "--out", OUTPUT_FILES)
    check_devices(cfg.devices)
    run_demo(args.out, cfg, progress=not args.quiet)
    return 0
