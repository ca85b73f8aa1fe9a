"""``oneshot benchmark``: the one place held-out results come from (``eval.benchmark``)."""

from __future__ import annotations

import argparse

from scripts import settings


def add_parser(sub: argparse._SubParsersAction) -> None:
    from eval.benchmark import BenchmarkSpec

    p = sub.add_parser("benchmark", help="the frozen benchmark: choose on selection conditions, report on "
                                         "held-out test conditions with clustered intervals",
                       description="Builds (or reuses) the selection, validation and test pools, chooses the "
                                   "default on selection conditions and the MLP's settings on validation "
                                   "conditions, then reports every method on every feature head on held-out "
                                   "people x rooms: NMAE8 with 95% cluster-bootstrap intervals.")
    add_spec_options(p, "runs/benchmark")
    from eval.sharded import GAMES_DEVICES

    p.add_argument("--games-on", choices=GAMES_DEVICES, default="default",
                   help="where the games run: JAX's default device (the GPU where there is one), or the host's CPU "
                        "(on the 16-core GPU host it compiles the games 6x faster but runs them slower; README) "
                        "(default: %(default)s)")
    p.set_defaults(func=run)


def add_spec_options(p: argparse.ArgumentParser, out: str) -> None:
    """``--out``, ``--quick``, ``--config``, one option per ``BenchmarkSpec`` field and ``--quiet``:
    the options of a command that runs on the benchmark's spec (``benchmark``, ``pose-eval``)."""
    from eval.benchmark import BenchmarkSpec

    p.add_argument("--out", default=out, help="output folder (default: %(default)s)")
    settings.add_quick(p, "3 test conditions on the quick dataset (for tests)")
    settings.add_config(p, BenchmarkSpec)
    settings.add_fields(p, BenchmarkSpec)
    p.add_argument("--quiet", action="store_true", help="no progress bars (default: off)")


def run(args: argparse.Namespace) -> int:
    from eval.benchmark import BenchmarkSpec
    from eval.benchmark_run import OUTPUT_FILES, run as run_benchmark
    from oneshot.io import check_output_dir

    spec = settings.from_args(BenchmarkSpec, args).validate()
    check_output_dir(args.out, "--out", OUTPUT_FILES)
    run_benchmark(spec, args.out, progress=not args.quiet, games_device=args.games_on)
    return 0
