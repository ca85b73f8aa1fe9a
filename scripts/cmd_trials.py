"""``oneshot trials``: many simulated games at once, learning curves over taught pairs."""

from __future__ import annotations

import argparse


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError("pair counts must be >= 1")
    return tuple(sorted(set(values)))


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trials", help="vectorised simulated games: metrics JSON and learning curves")
    p.add_argument("--games", type=int, default=48, help="held-out games")
    p.add_argument("--pairs", type=_ints, default=(1, 2, 5, 10, 20, 40), help="taught pairs, e.g. 1,5,20")
    p.add_argument("--tests", type=int, default=20, help="novel test poses per game")
    p.add_argument("--conditions", type=int, default=2, help="held-out base conditions")
    p.add_argument("--out", default="runs/trials")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--devices", type=int, default=None,
                   help="split the games over this many devices (all hosts' devices in a multi-host run)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oneshot.sharding import maybe_initialize_distributed

    maybe_initialize_distributed()
    from eval.demo import OUTPUT_FILES, DemoConfig, run as run_demo
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir

    if args.games < 1 or args.tests < 1 or args.conditions < 1:
        raise InputError("games, tests and conditions must be >= 1")
    check_output_dir(args.out, "--out", OUTPUT_FILES)
    if args.devices is not None:
        import jax

        if not 1 <= args.devices <= jax.device_count():
            raise InputError(f"--devices must be in 1..{jax.device_count()} (the devices JAX sees), got {args.devices}")
    teach = max(args.pairs)
    cfg = DemoConfig(test_poses=teach + args.tests + 4, test_conditions=args.conditions, teach=teach,
                     tests=args.tests, test_games=args.games, counts=args.pairs, seed=args.seed,
                     train_poses=max(48, min(teach, 40) + 8), devices=args.devices)
    run_demo(args.out, cfg)
    return 0
