"""``oneshot world``: a contact sheet of the robot's poses next to what it sees of the examiner copying."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "world", help="contact sheet: robot poses and the simulated examiner copying them",
        description="Render the robot's poses (from behind) next to what its left eye sees of the "
                    "simulated examiner copying them, under several random conditions.")
    p.add_argument("--poses", type=int, default=6, help="number of poses (rows; default 6)")
    p.add_argument("--conditions", type=int, default=3, help="number of conditions (columns; default 3)")
    p.add_argument("--split", default="train", choices=["train", "test"], help="condition split")
    p.add_argument("--seed", type=int, default=0, help="seed of the poses and conditions")
    p.add_argument("--mode", default="mirror", choices=["mirror", "anatomical"],
                   help="how the examiner copies (default mirror)")
    p.add_argument("--noise", type=float, default=None, help="examiner imprecision [deg] (default 3)")
    p.add_argument("--out", default="runs/world", help="output folder (default runs/world)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise

    from oneshot import io
    from oneshot.errors import InputError
    from robots.examiner.conditions import sample_conditions
    from robots.examiner.imitate import DEFAULT_NOISE_DEG, ImitationConfig
    from robots.scene import World, WorldConfig, contact_sheet, demo_poses

    if not 1 <= args.poses <= 64:
        raise InputError(f"--poses {args.poses}: expected 1..64")
    if not 1 <= args.conditions <= 8:
        raise InputError(f"--conditions {args.conditions}: expected 1..8")
    noise = DEFAULT_NOISE_DEG if args.noise is None else args.noise
    if not 0 <= noise <= 45:
        raise InputError(f"--noise {noise}: expected 0..45 degrees")
    out = io.check_output_dir(args.out, "--out", ("contact_sheet.png", "contact_sheet.json"))
    poses = demo_poses(args.poses, args.seed)
    conditions = sample_conditions(args.split, args.conditions, args.seed)
    config = WorldConfig(imitation=ImitationConfig(mode=args.mode, noise_deg=noise))
    with World(config) as world:
        sheet = contact_sheet(world, poses, conditions)
    png = io.write_png(out / "contact_sheet.png", sheet)
    meta = io.write_json(out / "contact_sheet.json", {
        "poses_deg": poses, "conditions": [c.to_dict() for c in conditions],
        "mode": args.mode, "noise_deg": noise, "seed": args.seed, "split": args.split,
        "columns": ["robot from behind"] + [f"left eye, condition {j}" for j in range(len(conditions))],
    })
    print(f"wrote {png} ({sheet.shape[1]}x{sheet.shape[0]}: {len(poses)} poses x "
          f"{len(conditions)} {args.split} conditions, {args.mode} copy, noise {noise:g} deg) and {meta}")
    return 0
