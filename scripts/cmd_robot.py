"""``oneshot robot``: render the iCub in a given arm pose to a PNG (headless)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot", help="render the iCub in an arm pose to a PNG",
                       description="Render the iCub (MuJoCo, headless) in an arm pose.")
    p.add_argument("--pose", default="",
                   help="e.g. 'right=-40,60,20,70,0 left=-40,60,20,70,0' or 'right_elbow=90' "
                        "(degrees; joints not given stay at the rest pose)")
    p.add_argument("--out", default="robot.png", help="output PNG path (default robot.png)")
    p.add_argument("--camera", default="third_person",
                   choices=["third_person", "front", "left_eye", "right_eye"])
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT in pixels (max 1280x960)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oneshot import io
    from oneshot.errors import InputError
    from robots.icub import constants as C
    from robots.icub.model import render_pose
    from robots.icub.pose import parse_pose

    arms = parse_pose(args.pose) if args.pose.strip() else {s: C.REST_DEG for s in C.SIDES}
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size {args.size!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= width <= 1280 and 16 <= height <= 960):
        raise InputError(f"--size {args.size}: width must be in [16, 1280] and height in [16, 960]")
    io.check_output_file(args.out, "--out")
    image = render_pose(arms["right"], arms["left"], camera=args.camera, width=width, height=height)
    path = io.write_png(args.out, image)
    print(f"wrote {path} ({width}x{height}, camera {args.camera})")
    for side in C.SIDES:
        print(f"  {side:5s}: " + ", ".join(f"{n}={v:g}" for n, v in zip(C.ARM_JOINTS, arms[side])))
    return 0
