"""Benchmark: scaling over 1, 2, 4 (and 8) devices of (a) vectorised games split over a "games" axis
and (b) USE of one memory split over a "pairs" axis, as speed-up and efficiency against 1 device in
the same run. Prints a table and writes JSON.

Games: games/s of ``eval.sharded.evaluate`` (paper memory, P pairs per game) on a synthetic pool.
USE: queries/s of ``oneshot.sharding.use`` over one memory of C pairs (n = 384), and the bandwidth
it reaches against reading K, V and the mask once per call (``roofline_bytes``).

    python scripts/bench_sharding.py                       # GPUs: 100,000 games, 10,000,000 pairs
    XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
      python scripts/bench_sharding.py --games 64 --pairs 50 --capacity 20000 --queries 256  # CPU smoke
"""

from __future__ import annotations

import argparse
import time

from oneshot.sharding import maybe_initialize_distributed


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", default=None, help="device counts, e.g. 1,2,4,8 (default: powers of 2)")
    ap.add_argument("--games", type=int, default=100_000)
    ap.add_argument("--pairs", type=int, default=200, help="taught pairs per game")
    ap.add_argument("--tests", type=int, default=20)
    ap.add_argument("--batch-games", type=int, default=None, help="games per jitted call (all: None)")
    ap.add_argument("--capacity", type=int, default=10_000_000, help="pairs of the one large memory")
    ap.add_argument("--queries", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="runs/bench/sharding.json")
    args = ap.parse_args(argv)
    maybe_initialize_distributed()

    import jax
    import jax.numpy as jnp
    import numpy as np

    from eval import sharded, trials
    from oneshot import io, sharding as S
    from scripts.bench_trials import synthetic_pool
    from scripts.benchutil import machine, print_table

    total = jax.device_count()
    counts = ([int(x) for x in args.devices.split(",")] if args.devices
              else [d for d in (1, 2, 4, 8) if d <= total])
    pool, generator = synthetic_pool(args.pairs + args.tests + 30)
    games = trials.draw_games(pool, args.games, args.pairs, args.tests, seed=2)
    method = {"paper": trials.memory_method(trials.paper_config())}
    rows, results = [], {}
    for d in counts:
        run = lambda: sharded.evaluate(games, method, [args.pairs], generator, taught=False,
                                       batch_games=args.batch_games, devices=d)
        t0 = time.perf_counter()
        results[d] = run()["novel"]["paper"]["nmae8"]
        first = time.perf_counter() - t0
        best = min(_timed(run) for _ in range(args.repeats))
        rows.append({"what": "games", "devices": d, "size": args.games, "compile_s": max(first - best, 0.0),
                     "run_s": best, "rate": args.games / best})
    agree = max(float(np.max(np.abs(results[d] - results[counts[0]]))) for d in counts)

    n, m = 384, 2
    rng = np.random.default_rng(0)
    common = rng.normal(size=n).astype(np.float32)
    queries = jnp.asarray(common + rng.normal(size=(args.queries, n)).astype(np.float32))
    use = jax.jit(S.use, static_argnames=("mesh", "axis"))
    nbytes = S.roofline_bytes(args.capacity, n, m)
    answers = {}
    for d in counts:
        mesh = S.make_mesh(d)
        mem = _large_memory(args.capacity, n, m, mesh, seed=1)
        t0 = time.perf_counter()
        answers[d] = np.asarray(use(mem, queries, mesh))
        first = time.perf_counter() - t0
        best = min(_timed(lambda: use(mem, queries, mesh).block_until_ready()) for _ in range(args.repeats))
        rows.append({"what": "use", "devices": d, "size": args.capacity, "compile_s": max(first - best, 0.0),
                     "run_s": best, "rate": args.queries / best, "GB_per_s": nbytes / best / 1e9})
        del mem
    use_agree = max(float(np.max(np.abs(answers[d] - answers[counts[0]]))) for d in counts)
    for r in rows:
        base = next(b for b in rows if b["what"] == r["what"] and b["devices"] == counts[0])
        r["speedup"] = r["rate"] / base["rate"]
        r["efficiency"] = r["speedup"] / (r["devices"] / counts[0])
    info = machine()
    print(f"games: {args.games} games x {args.pairs} pairs x {args.tests} tests x 3 levels (rate = games/s); "
          f"use: one memory of {args.capacity} pairs, n = {n}, {args.queries} queries (rate = queries/s); "
          f"on {total} x {info['device']}")
    print_table(rows, ["what", "devices", "size", "compile_s", "run_s", "rate", "speedup", "efficiency"])
    print(f"max |NMAE8(D devices) - NMAE8(1)|: {agree:.2e}; max |USE(D) - USE(1)|: {use_agree:.2e}; "
          f"USE reads >= {nbytes / 1e9:.2f} GB per call")
    if jax.process_index() == 0:
        io.write_json(args.out, {"benchmark": "sharding", "machine": info, "device_count": total,
                                 "process_count": jax.process_count(), "rows": rows, "args": vars(args),
                                 "games_max_abs_diff": agree, "use_max_abs_diff": use_agree,
                                 "use_roofline_bytes": nbytes})
        print(f"wrote {args.out}")
    return 0


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _large_memory(capacity, n, m, mesh, seed):
    """A full memory of ``capacity`` random pairs made directly on the devices, each its own shard."""
    import dataclasses

    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding, PartitionSpec as P

    from oneshot import memory as M, sharding as S

    d = mesh.shape[S.PAIRS]
    cap = -(-capacity // d) * d
    cfg = M.MemoryConfig(capacity=cap, key_dim=n, value_dim=m)
    split, rep = NamedSharding(mesh, P(S.PAIRS)), NamedSharding(mesh, P())

    @jax.jit
    def make():
        k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
        common = jax.random.normal(jax.random.PRNGKey(0), (n,))
        keys = jax.lax.with_sharding_constraint(common + jax.random.normal(k1, (cap, n)), split)
        values = jax.lax.with_sharding_constraint(jax.random.normal(k2, (cap, m)), split)
        valid = jax.lax.with_sharding_constraint(jnp.arange(cap) < capacity, split)
        return keys, values, valid

    keys, values, valid = make()
    base = jax.device_put(M.init(dataclasses.replace(cfg, capacity=1)), rep)
    return dataclasses.replace(base, keys=keys, values=values, valid=valid, config=cfg,
                               count=jax.device_put(jnp.asarray(capacity, jnp.int32), rep))


if __name__ == "__main__":
    raise SystemExit(main())
