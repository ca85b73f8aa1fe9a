"""``oneshot robot``: render the iCub in a given arm pose to a PNG (headless)."""

from __future__ import annotations

import argparse
import dataclasses

from scripts import settings

CAMERAS = ("third_person", "front", "left_eye", "right_eye")


@dataclasses.dataclass(frozen=True)
class RobotRenderConfig:
    """The picture ``oneshot robot`` renders.

    Attributes:
      pose: e.g. 'right=-40,60,20,70,0 left=-40,60,20,70,0' or 'right_elbow=90' (degrees; joints not
        given stay at the rest pose; empty: the rest pose).
      camera: the MuJoCo camera.
      size: WIDTHxHEIGHT in pixels (max 1280x960).
    """

    pose: str = dataclasses.field(default="", metadata={"metavar": "'SIDE=A,B,C,D,E ...'"})
    camera: str = dataclasses.field(default="third_person", metadata={"choices": CAMERAS})
    size: str = dataclasses.field(default="640x480", metadata={"metavar": "WIDTHxHEIGHT"})


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot", help="render the iCub in an arm pose to a PNG",
                       description="Render the iCub (MuJoCo, headless) in an arm pose.")
    settings.add_config(p, RobotRenderConfig)
    settings.add_fields(p, RobotRenderConfig)
    p.add_argument("--out", default="robot.png", help="output PNG path (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise (before mujoco loads)

    from oneshot import io
    from oneshot.errors import InputError
    from robots.icub import constants as C
    from robots.icub.model import render_pose
    from robots.icub.pose import parse_pose

    cfg = settings.from_args(RobotRenderConfig, args)
    arms = parse_pose(cfg.pose) if cfg.pose.strip() else {s: C.REST_DEG for s in C.SIDES}
    try:
        width, height = (int(v) for v in cfg.size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size {cfg.size!r}: expected WIDTHxHEIGHT, e.g. 640x480") from None
    if not (16 <= width <= 1280 and 16 <= height <= 960):
        raise InputError(f"--size {cfg.size}: width must be in [16, 1280] and height in [16, 960]")
    io.check_output_file(args.out, "--out")
    image = render_pose(arms["right"], arms["left"], camera=cfg.camera, width=width, height=height)
    path = io.write_png(args.out, image)
    print(f"wrote {path} ({width}x{height}, camera {cfg.camera})")
    for side in C.SIDES:
        print(f"  {side:5s}: " + ", ".join(f"{n}={v:g}" for n, v in zip(C.ARM_JOINTS, arms[side])))
    return 0
