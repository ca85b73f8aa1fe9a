"""``oneshot demo``: the main job — the imitation game end to end on the embedded defaults."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="play and measure the imitation game on the embedded defaults",
                       description="Builds what is missing (dataset, VAE, cut DINOv2, feature pools), "
                                   "plays held-out games and writes metrics and pictures.")
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--quick", action="store_true", help="a small game (for tests)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from eval.demo import OUTPUT_FILES, DemoConfig, run as run_demo
    from oneshot.io import check_output_dir

    check_output_dir(args.out, "--out", OUTPUT_FILES)
    cfg = DemoConfig.quick() if args.quick else DemoConfig()
    run_demo(args.out, dataclasses.replace(cfg, seed=args.seed), progress=not args.quiet)
    return 0
