"""Benchmark: compiling the games' programs side by side in threads (``oneshot.compilation.compile_together``,
what ``eval.trials.evaluate`` does with ``ONESHOT_COMPILE_THREADS`` above 1) against one at a time, in one
process, rounds interleaved.

The programs are those one head's held-out games compile (``eval.benchmark_run.head_methods`` with the
default's option set, and the MLP; methods that share a program counted once) on a synthetic pool of
``--key-dim`` features, 128 games of 100 pairs. Each round clears JAX's caches (``jax.clear_caches``),
lowers every program (timed apart: tracing and lowering hold Python's lock and stay sequential), then
compiles them one at a time (the baseline) or in ``--threads`` threads. The persistent compilation
cache is not used. Prints a table (median over rounds), writes JSON.

    python -m scripts.bench_compile_threads [--key-dim 6144] [--threads 8] [--rounds 3]
                                             [--json runs/bench/compile_threads.json]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time


def lowered_programs(key_dim: int) -> list:
    """The distinct ``answers`` programs of one head's held-out games, lowered (fresh caches)."""
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from eval import trials
    from eval.benchmark_run import head_methods
    from scripts.bench_trials import synthetic_pool

    pool, _ = synthetic_pool(240, key_dim=key_dim)
    games = trials.draw_games(pool, 128, 100, 12, seed=3)
    methods = {**head_methods(key_dim, trials.candidate_configs(key_dim)["cosine_t0.01"]),
               "mlp": trials.mlp_method(steps=100)}
    distinct = {trials._args(m, 1, True, key_dim)[0]: m for m in methods.values()}
    on_device = dataclasses.replace(pool, **{f: jnp.asarray(getattr(pool, f)) for f in ("features", "latents", "poses")})
    placed = trials.Games(on_device, *(jnp.asarray(np.asarray(a)) for a in (games.condition, games.teach, games.test)))
    return [trials.answers.lower(placed, *trials._args(m, 100, True, key_dim)) for m in distinct.values()]


def one_round(key_dim: int, threads: int) -> dict:
    import jax

    from oneshot.compilation import compile_together

    jax.clear_caches()
    t0 = time.perf_counter()
    lowered = lowered_programs(key_dim)
    lower_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    if threads == 1:
        for low in lowered:
            low.compile()
    else:
        compile_together(lowered, threads)
    return {"programs": len(lowered), "lower_s": lower_s, "compile_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scripts.bench_compile_threads", description=__doc__.splitlines()[0])
    ap.add_argument("--key-dim", type=int, default=6144)
    ap.add_argument("--threads", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default="runs/bench/compile_threads.json")
    a = ap.parse_args(argv)
    import os

    os.environ.setdefault("ONESHOT_COMPILATION_CACHE", "0")
    import jax

    from oneshot import io
    from scripts.benchutil import machine, print_table

    runs = {1: [], a.threads: []}
    for _ in range(a.rounds):
        for threads in runs:
            runs[threads].append(one_round(a.key_dim, threads))
    base = statistics.median(r["compile_s"] for r in runs[1])
    rows = [{"compile": "one at a time" if t == 1 else f"{t} threads", "programs": rs[0]["programs"],
             "lower_s": statistics.median(r["lower_s"] for r in rs),
             "compile_s": statistics.median(r["compile_s"] for r in rs),
             "rounds_s": " / ".join(f"{r['compile_s']:.2f}" for r in rs),
             "ratio": statistics.median(r["compile_s"] for r in rs) / base} for t, rs in runs.items()]
    print(f"device {jax.devices()[0]}, key size {a.key_dim}, {a.rounds} rounds interleaved (median)")
    print_table(rows, ["compile", "programs", "lower_s", "compile_s", "rounds_s", "ratio"])
    io.write_json(a.json, {"machine": machine(), "device": str(jax.devices()[0]), "key_dim": a.key_dim,
                           "rows": rows, "rounds": {str(t): rs for t, rs in runs.items()}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
