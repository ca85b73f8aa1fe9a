"""Benchmark: games/s of the jitted, vmapped ACQUIRE/USE over a ready feature bank, 1 … 10,000 games,
against a Python loop over the same games (one jitted game at a time), in one run.

The bank is synthetic here (DINO-like features: a large common component plus pose-dependent parts),
since the memory's cost does not depend on what the features show; the generator is a fixed
random decoder-shaped network. Prints a table and writes JSON.

    python scripts/bench_trials.py [--games 1,10,100,1000,10000] [--pairs 200] [--loop-games 100]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import trials
from oneshot import io
from robots.icub import constants as C
from scripts.benchutil import machine, print_table


def synthetic_pool(n_poses: int, n_conditions: int = 4, key_dim: int = 384, seed: int = 0):
    rng = np.random.default_rng(seed)
    latents = rng.normal(size=(n_poses, 2)).astype(np.float32)
    common = rng.normal(size=key_dim) * 2.0
    w = rng.normal(size=(2, key_dim)) * 0.5
    cond = rng.normal(size=(n_conditions, 1, 1, key_dim)) * 0.5
    feats = common + np.tanh(latents @ w)[None, None] + cond + rng.normal(
        size=(n_conditions, 3, n_poses, key_dim)) * 0.2
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    gw = rng.normal(size=(2, 10)).astype(np.float32)

    def generator(v):
        return jnp.asarray(lo, v.dtype) + (jnp.tanh(v @ gw) + 1) / 2 * jnp.asarray(hi - lo, v.dtype)

    poses = np.asarray(generator(jnp.asarray(latents)))
    return trials.FeaturePool(feats.astype(np.float32), latents, poses), generator


def learning_curve_compiles(pool, generator, args) -> list[dict]:
    """Compile time of ``trials.evaluate`` over 1 pair count and over 10, each from empty caches
    (``jax.clear_caches``), with the programs counted: the ratio is compile(10 counts) / compile(1)."""
    from oneshot.compilation import CompileCounter

    games = trials.draw_games(pool, args.curve_games, args.pairs, args.tests, seed=3)
    methods = {"paper": trials.memory_method(trials.paper_config()), **trials.baseline_methods()}
    methods["mlp"] = trials.mlp_method(steps=50)  # its compile, not 300 steps of running, is measured
    counts = sorted({max(1, round(args.pairs * f)) for f in np.linspace(0.1, 1.0, 10)})
    rows = []
    for what, cs in (("1 count", [args.pairs]), (f"{len(counts)} counts", counts)):
        jax.clear_caches()
        with CompileCounter() as c:
            t0 = time.perf_counter()
            trials.evaluate(games, methods, cs, generator, taught=False)
            first = time.perf_counter() - t0
        t0 = time.perf_counter()
        trials.evaluate(games, methods, cs, generator, taught=False)
        run = time.perf_counter() - t0
        rows.append({"what": what, "counts": cs, "methods": len(methods), "programs_compiled": c.compiled,
                     "compile_s": c.seconds, "first_call_s": first, "run_s": run})
    for r in rows:
        r["ratio"] = r["compile_s"] / rows[0]["compile_s"]
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--games", default="1,10,100,1000,10000")
    ap.add_argument("--pairs", type=int, default=200)
    ap.add_argument("--tests", type=int, default=20)
    ap.add_argument("--loop-games", type=int, default=50)
    ap.add_argument("--batch-games", type=int, default=2000, help="games per jitted call")
    ap.add_argument("--curve-games", type=int, default=100, help="games of the learning-curve compile rows")
    ap.add_argument("--out", default="runs/bench/trials.json")
    args = ap.parse_args(argv)
    games_list = [int(g) for g in args.games.split(",")]
    pool, generator = synthetic_pool(args.pairs + args.tests + 30)
    method = trials.memory_method(trials.paper_config())
    rows = []

    loop_games = trials.draw_games(pool, args.loop_games, args.pairs, args.tests, seed=1)
    first = loop_games.rows(0, 1)
    config = trials.paper_config()
    trials.play_stepwise(first, config, args.pairs, generator)
    t0 = time.perf_counter()
    step_ref = trials.play_stepwise(loop_games, config, args.pairs, generator)
    loop_rate = args.loop_games / (time.perf_counter() - t0)
    rows.append({"method": "loop over games, jitted ACQUIRE/USE per pair and image", "games":
                 args.loop_games, "compile_s": 0.0, "run_s": args.loop_games / loop_rate,
                 "games_per_s": loop_rate, "ratio": 1.0})
    trials.evaluate_one_by_one(first, method, args.pairs, generator)
    t0 = time.perf_counter()
    ref = trials.evaluate_one_by_one(loop_games, method, args.pairs, generator)
    game_rate = args.loop_games / (time.perf_counter() - t0)
    rows.append({"method": "loop over games, one jitted game per call", "games": args.loop_games,
                 "compile_s": 0.0, "run_s": args.loop_games / game_rate, "games_per_s": game_rate,
                 "ratio": game_rate / loop_rate})

    for n in games_list:
        g = trials.draw_games(pool, n, args.pairs, args.tests, seed=2)
        batch = min(n, args.batch_games)
        t0 = time.perf_counter()
        trials.evaluate(g.rows(0, batch), {"paper": method}, [args.pairs], generator, batch_games=batch,
                        taught=False)  # the same program as the timed run's
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        trials.evaluate(g, {"paper": method}, [args.pairs], generator, batch_games=batch,
                        taught=False)
        run = time.perf_counter() - t0
        rows.append({"method": f"jit+vmap ({batch} games per call)", "games": n,
                     "compile_s": max(first - run * batch / n, 0.0), "run_s": run,
                     "games_per_s": n / run, "ratio": n / run / loop_rate})
    # The vectorised games equal the loop's.
    vec = trials.evaluate(loop_games, {"paper": method}, [args.pairs], generator, taught=False)
    diff = float(max(np.max(np.abs(vec["novel"]["paper"]["nmae8"][0] - ref["nmae8"])),
                     np.max(np.abs(vec["novel"]["paper"]["nmae8"][0] - step_ref["nmae8"]))))
    print(f"{args.pairs} pairs per game, {args.tests} test poses x 3 levels, n = 384, on "
          f"{machine()['device']}")
    print_table(rows, ["method", "games", "compile_s", "run_s", "games_per_s", "ratio"])
    print(f"max |NMAE8(vectorised) - NMAE8(loops)| over {args.loop_games} games: {diff:.2e}")
    curve = learning_curve_compiles(pool, generator, args)
    print(f"\nlearning curves: compilation of {args.curve_games} games x {args.pairs} pairs, one count against "
          f"{len(curve[1]['counts'])} counts (one program per method: the count is traced data)")
    print_table(curve, ["what", "methods", "programs_compiled", "compile_s", "run_s", "ratio"])
    io.write_json(args.out, {"benchmark": "trials", "machine": machine(), "rows": rows,
                             "learning_curve_rows": curve,
                             "pairs": args.pairs, "tests": args.tests, "max_abs_diff": diff})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
