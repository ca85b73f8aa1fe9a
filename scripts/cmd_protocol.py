"""``oneshot protocol``: the paper's offline one-shot protocol (Fig. 8) on the simulated examiner."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("protocol", help="the paper's Fig. 8 protocol (teach one image at a time)")
    p.add_argument("--out", default="runs/protocol")
    p.add_argument("--poses", type=int, default=10)
    p.add_argument("--images", type=int, default=4, help="images per pose (the first is taught)")
    p.add_argument("--seed", type=int, default=5)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.protocol import ProtocolConfig, run as run_protocol
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    if args.poses < 2 or args.images < 2:
        raise InputError("the protocol needs at least 2 poses and 2 images per pose")
    check_output_dir(args.out, "--out", ("protocol.png", "protocol.json"))
    run_protocol(args.out, ProtocolConfig(poses=args.poses, images_per_pose=args.images, seed=args.seed))
    return 0
