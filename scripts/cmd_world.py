"""``oneshot world``: a contact sheet of the robot's poses next to what it sees of the examiner copying."""

from __future__ import annotations

import argparse
import dataclasses

from robots.examiner.imitate import MODES, ImitationConfig
from scripts import settings


@dataclasses.dataclass(frozen=True)
class ContactSheetConfig:
    """The sheet ``oneshot world`` draws.

    Attributes:
      poses: number of poses (rows), 1..64.
      conditions: number of conditions (columns), 1..8.
      split: the condition split.
      seed: seeds the poses and the conditions.
      mode: how the examiner copies.
      noise: examiner imprecision, the standard deviation of each joint [deg], 0..45.
    """

    poses: int = 6
    conditions: int = 3
    split: str = dataclasses.field(default="train", metadata={"choices": ("train", "test")})
    seed: int = 0
    mode: str = dataclasses.field(default=ImitationConfig.mode, metadata={"choices": MODES})
    noise: float = ImitationConfig.noise_deg


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "world", help="contact sheet: robot poses and the simulated examiner copying them",
        description="Render the robot's poses (from behind) next to what its left eye sees of the "
                    "simulated examiner copying them, under several random conditions.")
    settings.add_config(p, ContactSheetConfig)
    settings.add_fields(p, ContactSheetConfig)
    p.add_argument("--out", default="runs/world", help="output folder (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise

    from oneshot import io
    from oneshot.errors import InputError
    from oneshot.provenance import run_info
    from robots.examiner.conditions import sample_conditions
    from robots.scene import World, WorldConfig, contact_sheet, demo_poses

    cfg = settings.from_args(ContactSheetConfig, args)
    if not 1 <= cfg.poses <= 64:
        raise InputError(f"--poses {cfg.poses}: expected 1..64")
    if not 1 <= cfg.conditions <= 8:
        raise InputError(f"--conditions {cfg.conditions}: expected 1..8")
    if not 0 <= cfg.noise <= 45:
        raise InputError(f"--noise {cfg.noise}: expected 0..45 degrees")
    out = io.check_output_dir(args.out, "--out", ("contact_sheet.png", "contact_sheet.json"))
    poses = demo_poses(cfg.poses, cfg.seed)
    conditions = sample_conditions(cfg.split, cfg.conditions, cfg.seed)
    config = WorldConfig(imitation=ImitationConfig(mode=cfg.mode, noise_deg=cfg.noise))
    with World(config) as world:
        sheet = contact_sheet(world, poses, conditions)
    png = io.write_png(out / "contact_sheet.png", sheet)
    meta = io.write_json(out / "contact_sheet.json", {
        "poses_deg": poses, "conditions": [c.to_dict() for c in conditions],
        "mode": cfg.mode, "noise_deg": cfg.noise, "seed": cfg.seed, "split": cfg.split,
        "columns": ["robot from behind"] + [f"left eye, condition {j}" for j in range(len(conditions))],
        "run": run_info(cfg),
    })
    print(f"wrote {png} ({sheet.shape[1]}x{sheet.shape[0]}: {len(poses)} poses x "
          f"{len(conditions)} {cfg.split} conditions, {cfg.mode} copy, noise {cfg.noise:g} deg) and {meta}")
    return 0
