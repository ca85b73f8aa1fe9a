"""``oneshot world``: a contact sheet of the robot's poses next to what it sees of the examiner copying,
and a sheet of every level of change (``robots.examiner.conditions.LEVELS``) of a few base conditions."""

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
      level_rows: base conditions (rows) of the levels sheet, 1..8, each shown under every level
        (columns), the examiner copying the pose "both arms out sideways".
    """

    poses: int = 6
    conditions: int = 3
    split: str = dataclasses.field(default="train", metadata={"choices": ("train", "test")})
    seed: int = 0
    mode: str = dataclasses.field(default=ImitationConfig.mode, metadata={"choices": MODES})
    noise: float = ImitationConfig.noise_deg
    level_rows: int = 2


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "world", help="contact sheet: robot poses and the simulated examiner copying them",
        description="Render the robot's poses (from behind) next to what its left eye sees of the "
                    "simulated examiner copying them, under several random conditions; and a sheet of "
                    "a few base conditions (rows) under every level of change (columns).")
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
    from robots.examiner.conditions import LEVELS, sample_conditions
    from robots.scene import CANONICAL_POSES, World, WorldConfig, condition_sheet, contact_sheet, demo_poses
    from eval.crop_pictures import augment_sheet, crop_sheet

    cfg = settings.from_args(ContactSheetConfig, args)
    if not 1 <= cfg.poses <= 64:
        raise InputError(f"--poses {cfg.poses}: expected 1..64")
    if not 1 <= cfg.conditions <= 8:
        raise InputError(f"--conditions {cfg.conditions}: expected 1..8")
    if not 0 <= cfg.noise <= 45:
        raise InputError(f"--noise {cfg.noise}: expected 0..45 degrees")
    if not 1 <= cfg.level_rows <= 8:
        raise InputError(f"--level-rows {cfg.level_rows}: expected 1..8")
    out = io.check_output_dir(args.out, "--out", ("contact_sheet.png", "contact_sheet.json", "levels_sheet.png",
                                                  "crop_sheet.png", "augment_sheet.png"))
    poses = demo_poses(cfg.poses, cfg.seed)
    conditions = sample_conditions(cfg.split, cfg.conditions, cfg.seed)
    config = WorldConfig(imitation=ImitationConfig(mode=cfg.mode, noise_deg=cfg.noise))
    rows, labels = level_rows(cfg)
    with World(config) as world:
        sheet = contact_sheet(world, poses, conditions)
        levels = condition_sheet(world, CANONICAL_POSES[1], rows, labels)
        crops = crop_sheet(world, CANONICAL_POSES[1], rows[0], labels[0])
        copies = augment_sheet(world, CANONICAL_POSES[1], rows, labels)
    png = io.write_png(out / "contact_sheet.png", sheet)
    levels_png = io.write_png(out / "levels_sheet.png", levels)
    crops_png = io.write_png(out / "crop_sheet.png", crops)
    copies_png = io.write_png(out / "augment_sheet.png", copies)
    meta = io.write_json(out / "contact_sheet.json", {
        "poses_deg": poses, "conditions": [c.to_dict() for c in conditions],
        "mode": cfg.mode, "noise_deg": cfg.noise, "seed": cfg.seed, "split": cfg.split,
        "columns": ["robot from behind"] + [f"left eye, condition {j}" for j in range(len(conditions))],
        "levels_sheet": {"pose_deg": CANONICAL_POSES[1], "levels": list(LEVELS),
                         "conditions": [[c.to_dict() for c in row] for row in rows]},
        "run": run_info(cfg),
    })
    print(f"wrote {png} ({sheet.shape[1]}x{sheet.shape[0]}: {len(poses)} poses x "
          f"{len(conditions)} {cfg.split} conditions, {cfg.mode} copy, noise {cfg.noise:g} deg), "
          f"{levels_png} ({levels.shape[1]}x{levels.shape[0]}: {len(rows)} {cfg.split} conditions x "
          f"{len(LEVELS)} levels), {crops_png} (what the crop view sees of the first, at every level), "
          f"{copies_png} (the augmented copies of each taught crop, beside the crops of its other levels) and {meta}")
    return 0


def level_rows(cfg: ContactSheetConfig) -> tuple[list[list], list[list[str]]]:
    """The levels sheet's conditions and labels: ``cfg.level_rows`` base conditions of the split
    (the contact sheet's first ones), each followed by its variants of every other level, drawn as
    ``eval.game.pool_conditions`` draws a pool's (one generator seeded ``seed + 1``).

    Returns:
      (rows of conditions, rows of labels), a row per base condition, a column per level.
    """
    import numpy as np

    from robots.examiner.conditions import LEVELS, perturb, sample_conditions

    base = sample_conditions(cfg.split, cfg.level_rows, cfg.seed)
    rng = np.random.default_rng(cfg.seed + 1)
    rows = [[c] + [perturb(c, level, rng) for level in LEVELS[1:]] for c in base]
    labels = [[f"{cfg.split} {i}: {level}" for level in LEVELS] for i in range(len(base))]
    return rows, labels
