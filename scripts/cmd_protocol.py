"""``oneshot protocol``: the paper's offline one-shot protocol (Fig. 8) on the simulated examiner."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.protocol import ProtocolConfig

    p = sub.add_parser("protocol", help="the paper's Fig. 8 protocol (teach one image at a time)")
    p.add_argument("--out", default="runs/protocol", help="output folder (default: %(default)s)")
    settings.add_config(p, ProtocolConfig)
    settings.add_fields(p, ProtocolConfig)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.protocol import ProtocolConfig, run as run_protocol
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    cfg = settings.from_args(ProtocolConfig, args)
    if cfg.poses < 2 or cfg.images_per_pose < 2:
        raise InputError("the protocol needs at least 2 poses (--poses) and 2 images per pose (--images)")
    check_output_dir(args.out, "--out", ("protocol.png", "protocol.json"))
    run_protocol(args.out, cfg)
    return 0
