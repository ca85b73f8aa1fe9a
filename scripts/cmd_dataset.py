"""``oneshot dataset``: build (or reuse) the natural-pose dataset and its Figure 2."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from train.dataset import DatasetConfig

    p = sub.add_parser("dataset", help="build the natural-pose dataset (IK over the reachable grid)",
                       description="IK over the paper's grid, collision filters, N samples of four "
                                   "kinds; reuses an existing file made with the same settings.")
    p.add_argument("--out", default=None,
                   help="output .npz (default: in the cache folder, named after the settings)")
    p.add_argument("--figures", default=None, help="folder for the Figure 2 PNG (default: none, no figure)")
    settings.add_quick(p, "the coarse dataset of quick runs and tests")
    settings.add_config(p, DatasetConfig)
    settings.add_fields(p, DatasetConfig)
    p.add_argument("--force", action="store_true",
                   help="rebuild even if the file exists (default: off, reuse a file with equal settings)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from oneshot.io import check_output_dir, check_output_file
    from train.dataset import FIGURE_FILE, DatasetConfig, ensure, figure_reachable, meta

    if args.out is not None:
        check_output_file(args.out, "--out")
    if args.figures:
        check_output_dir(args.figures, "--figures", (FIGURE_FILE,))
    config = settings.from_args(DatasetConfig, args).validate()
    path, data, built = ensure(config, args.out, force=args.force)
    info = meta(data)
    print(f"{'built' if built else 'reused'} {path}: {len(data['joints_deg'])} samples")
    for side, c in info["counts"].items():
        print(f"  {side:5s} arm: grid {c['grid']}, in reach shell {c['in_reach_shell']}, IK within "
              f"{config.tol_mm:g} mm {c['ik_within_tol']}, touching the body "
              f"{c.get('collide_with_body', 0)}, reachable {c['reachable']} (IK {c['ik_seconds']:.1f} s)")
    print(f"  redrawn for arm-arm contact: {info['redrawn_arm_arm_collisions']}")
    if args.figures:
        fig = figure_reachable(data, Path(args.figures) / FIGURE_FILE)
        print(f"wrote {fig}")
    return 0
