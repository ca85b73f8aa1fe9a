"""``oneshot trials``: many simulated games at once, learning curves over taught pairs."""

from __future__ import annotations

import argparse
import dataclasses

from oneshot.extractor import QUANTIZE
from scripts import settings


@dataclasses.dataclass(frozen=True)
class TrialsConfig:
    """The sizes of ``oneshot trials``: the benchmark's machinery (``eval.benchmark.DemoSpec``) with
    other numbers of held-out conditions, games and taught pairs (``demo_config``).

    Attributes:
      games: held-out games, shared equally among the conditions (a multiple of ``conditions``).
      pairs: taught-pair counts of the learning curves, e.g. 1,5,20 (sorted, repeats dropped).
      tests: novel test poses per game (of each kind, shown and natural).
      conditions: held-out base conditions (people x rooms), at least 2.
      seed: seeds pools, conditions and games.
      devices: split the games over this many devices (all hosts' devices in a multi-host run;
        none: one device).
      backend: what runs F: onnx (onnxruntime on the CPU) or jax (the same ViT in JAX, on the GPU
        where JAX has one, else the CPU).
      dtype: F's matrix products under the jax backend: float32 or bfloat16.
      quantize: none (F in float32) or int8 (onnxruntime on the model's dynamically quantised twin).
    """

    games: int = 64
    pairs: tuple[int, ...] = dataclasses.field(default=(1, 2, 5, 10, 20, 30), metadata={"metavar": "K"})
    tests: int = 6
    conditions: int = 8
    seed: int = 0
    devices: int | None = None
    backend: str = dataclasses.field(default="onnx", metadata={"choices": ("onnx", "jax")})
    dtype: str = dataclasses.field(default="float32", metadata={"choices": ("float32", "bfloat16")})
    quantize: str = dataclasses.field(default="none", metadata={"choices": QUANTIZE})

    def __post_init__(self):
        object.__setattr__(self, "pairs", tuple(sorted(set(self.pairs))))
        settings.require_positive(self, "games", "pairs", "tests", "conditions", "devices")

    def demo_config(self):
        """The ``DemoSpec`` these trials play (the demo's other settings)."""
        from eval.benchmark import DemoSpec
        from oneshot.errors import InputError

        if self.games % self.conditions:
            raise InputError(f"--games ({self.games}) must be a multiple of --conditions ({self.conditions}): "
                             "every held-out condition plays as many games")
        return DemoSpec(test_conditions=self.conditions, teach_poses=max(self.pairs), counts=self.pairs,
                        tests_per_game=self.tests, shown_tests=max(6, self.tests), natural_tests=max(6, self.tests),
                        games_per_condition=self.games // self.conditions, seed=self.seed,
                        devices=self.devices, backend=self.backend, dtype=self.dtype,
                        quantize=self.quantize).validate()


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
    stamp(out / "metrics.json", cfg)  # beside the DemoSpec the demo's driver records
    return 0
