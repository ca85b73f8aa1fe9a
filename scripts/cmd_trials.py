"""``oneshot trials``: many simulated games at once, learning curves over taught pairs."""

from __future__ import annotations

import argparse
import dataclasses

from scripts import settings


@dataclasses.dataclass(frozen=True)
class TrialsConfig:
    """The sizes of ``oneshot trials``, played by the demo's driver (``demo_config``).

    Attributes:
      games: held-out games.
      pairs: taught-pair counts of the learning curves, e.g. 1,5,20 (sorted, repeats dropped).
      tests: novel test poses per game.
      conditions: held-out base conditions.
      seed: seeds pools, conditions and games.
      devices: split the games over this many devices (all hosts' devices in a multi-host run;
        none: one device).
    """

    games: int = 48
    pairs: tuple[int, ...] = dataclasses.field(default=(1, 2, 5, 10, 20, 40), metadata={"metavar": "K"})
    tests: int = 20
    conditions: int = 2
    seed: int = 0
    devices: int | None = None

    def __post_init__(self):
        object.__setattr__(self, "pairs", tuple(sorted(set(self.pairs))))
        settings.require_positive(self, "games", "pairs", "tests", "conditions", "devices")

    def demo_config(self):
        """The ``DemoConfig`` these trials play: a held-out pool large enough for every game, a
        training pool of at least 48 poses."""
        from eval.demo import DemoConfig

        teach = max(self.pairs)
        return DemoConfig(test_poses=teach + self.tests + 4, test_conditions=self.conditions, teach=teach,
                          tests=self.tests, test_games=self.games, counts=self.pairs, seed=self.seed,
                          train_poses=max(48, min(teach, 40) + 8), devices=self.devices)


def check_devices(devices: int | None) -> None:
    """``--devices`` within the devices JAX sees (InputError otherwise)."""
    if devices is not None:
        import jax

        from oneshot.errors import InputError

        if not 1 <= devices <= jax.device_count():
            raise InputError(f"--devices must be in 1..{jax.device_count()} (the devices JAX sees), got {devices}")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trials", help="vectorised simulated games: metrics JSON and learning curves")
    settings.add_config(p, TrialsConfig)
    settings.add_fields(p, TrialsConfig)
    p.add_argument("--out", default="runs/trials", help="output folder (default: %(default)s)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from oneshot.sharding import maybe_initialize_distributed

    maybe_initialize_distributed()
    from eval.demo import OUTPUT_FILES, run as run_demo
    from oneshot.io import check_output_dir
    from oneshot.provenance import stamp

    cfg = settings.from_args(TrialsConfig, args)
    out = check_output_dir(args.out, "--out", OUTPUT_FILES)
    check_devices(cfg.devices)
    run_demo(out, cfg.demo_config())
    stamp(out / "metrics.json", cfg)  # beside the DemoConfig the demo's driver records
    return 0
