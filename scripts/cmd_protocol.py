"""``oneshot protocol``: the paper's offline one-shot protocol (Fig. 8) on the simulated examiner,
once on each of several held-out base conditions (people x rooms), with clustered intervals."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.protocol import ProtocolConfig

    p = sub.add_parser("protocol", help="the paper's Fig. 8 protocol (teach one image at a time) on "
                                        "several held-out conditions")
    p.add_argument("--out", default="runs/protocol", help="output folder (default: %(default)s)")
    settings.add_config(p, ProtocolConfig)
    settings.add_fields(p, ProtocolConfig)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.protocol import FILES, ProtocolConfig, check_config, run as run_protocol
    from oneshot.io import check_output_dir

    cfg = settings.from_args(ProtocolConfig, args)
    check_config(cfg)
    check_output_dir(args.out, "--out", FILES)
    run_protocol(args.out, cfg)
    return 0
