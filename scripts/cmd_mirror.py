"""``oneshot mirror``: the robot at the mirror, self-supervised pairs without an examiner
(``eval.mirror``): self-imitation per mirror level, transfer to a person, and the mixed learning
curve against examiner-only teaching."""

from __future__ import annotations

import argparse

from eval.mirror import MirrorSpec
from scripts import settings

OUTPUT_FILES = ("mirror.json", "mirror_game.png", "mirror_curves.png")


def add_parser(sub: argparse._SubParsersAction) -> None:
    settings.add_command(
        sub, "mirror", MirrorSpec, run, help="the robot teaches itself at a mirror: self-imitation, transfer to a person",
        description="The simulated iCub shows G(v) to a plane mirror, waits for its encoders to settle and stores "
                    "(F(its reflection), v); then self-imitation on new mirror images per mirror level, the "
                    "mirror-taught memory on the benchmark's held-out people, and mirror pairs plus k examiner "
                    "pairs against examiner pairs alone. Writes mirror.json, mirror_game.png and mirror_curves.png.",
        quick="2 base conditions, 24 poses, the pixel stand-in for F (seconds)", out="runs/mirror")


def run(args: argparse.Namespace) -> int:
    from eval.mirror import measure, print_summary
    from eval.mirror_figures import curves_figure, game_figure
    from oneshot import io
    from oneshot.provenance import run_info, stamp

    spec = settings.from_args(MirrorSpec, args).validate()
    out = io.check_output_dir(args.out, "--out", OUTPUT_FILES)
    log = (lambda *a: None) if getattr(args, "quiet", False) else print
    summary, data = measure(spec, log=log)
    print_summary(summary)
    io.write_json(out / "mirror.json", {**summary, "run": run_info()})
    stamp(out / "mirror.json", spec)
    game_figure(spec, summary, data, out / "mirror_game.png")
    curves_figure(summary, out / "mirror_curves.png")
    print(f"wrote {out / 'mirror.json'}, {out / 'mirror_game.png'}, {out / 'mirror_curves.png'}")
    return 0
