"""``oneshot gradients``: the gradient study (learned temperature, learned key space, influence)."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gradients", help="study gradients through the memory: learned temperature and key "
                                         "space, per-pair influence (JSON + PNG figures)",
                       description="Uses the demo's embedded defaults and cached feature pools (built if "
                                   "missing) plus a training-condition pool of its own.")
    p.add_argument("--out", default="runs/gradients", help="output folder (default runs/gradients)")
    p.add_argument("--quick", action="store_true", help="a small study on the quick demo's pools (for tests)")
    p.add_argument("--loss", choices=["joint", "cartesian"], default="joint",
                   help="the error the key transform is trained on (the temperature is learned on both)")
    p.add_argument("--steps", type=int, help="Adam steps (default 150, 25 with --quick)")
    p.add_argument("--seeds", type=int, help="runs vmapped at once (default 4, 2 with --quick)")
    p.add_argument("--devices", type=int, default=None,
                   help="split the seeds over this many devices (the seed count must be a multiple of it)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from oneshot.sharding import maybe_initialize_distributed

    maybe_initialize_distributed()
    from eval.gradients import GradientsConfig, run as run_study
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    cfg = GradientsConfig.small() if args.quick else GradientsConfig()
    changes = {"loss": args.loss}
    for name in ("steps", "seeds", "devices"):
        v = getattr(args, name)
        if v is not None:
            if v < 1:
                raise InputError(f"--{name} must be >= 1, got {v}")
            changes[name] = v
    cfg = dataclasses.replace(cfg, **changes)
    if cfg.devices is not None:
        import jax

        if cfg.devices > jax.device_count():
            raise InputError(f"--devices must be in 1..{jax.device_count()} (the devices JAX sees), got {cfg.devices}")
        if cfg.seeds % cfg.devices:
            raise InputError(f"--seeds ({cfg.seeds}) must be a multiple of --devices ({cfg.devices})")
    check_output_dir(args.out, "--out", ("gradients.json", "temperature.png", "projection.png", "influence.png"))
    run_study(args.out, cfg, progress=not args.quiet)
    return 0
