"""``oneshot pose-eval``: BlazePose on the benchmark's held-out test images: pixel error per level,
the judge against the truth, the cost an image (``eval.pose_eval``)."""

from __future__ import annotations

import argparse

from scripts import settings

OUTPUT_FILES = ("pose_eval.json", "skeletons.png")


def add_parser(sub: argparse._SubParsersAction) -> None:
    from scripts.cmd_benchmark import add_spec_options

    p = sub.add_parser("pose-eval", help="the pose detector on the benchmark's held-out images: pixel error, "
                                         "the judge, the cost",
                       description="Runs BlazePose (oneshot.pose) on the shown test poses of every held-out test "
                                   "condition at every level: the detected arm joints against the true ones (px), "
                                   "the judge (the detected arm directions against an answer's) against the "
                                   "truth, and ms an image. Writes pose_eval.json and skeletons.png.")
    add_spec_options(p, "runs/pose_eval")
    p.add_argument("--roi", default="room", choices=("room", "detector"),
                   help="the person's square: from the difference with the empty room, or from BlazePose's own "
                        "detector (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eval.benchmark import BenchmarkSpec
    from eval.pose_eval import measure, print_summary, skeleton_sheet
    from oneshot import io
    from oneshot.pose.model import check

    spec = settings.from_args(BenchmarkSpec, args).validate()
    out = io.check_output_dir(args.out, "--out", OUTPUT_FILES)
    check()  # the model and its runtime, before any work (also with --no-pose)
    summary, shots = measure(spec, progress=not args.quiet, roi=args.roi)
    print_summary(summary)
    io.write_json(out / "pose_eval.json", summary)
    io.write_png(out / "skeletons.png", skeleton_sheet(shots))
    print(f"wrote {out / 'pose_eval.json'}, {out / 'skeletons.png'}")
    return 0
