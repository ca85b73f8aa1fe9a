"""Benchmark: what the local linear answer (``MemoryConfig.local_linear``) costs at USE, against the
softmax's answer on the same memory in the same process.

    python -m scripts.bench_local [--key-dim 24576] [--capacities 64 100 400] [--batches 1 40]
                                  [--systems 4288]

Memories of random unit-ish keys (the crop's 8x8 head is 24,576 numbers), full; for each capacity
and query batch: the compile time of each (apart), then the median latency of back-to-back calls,
and the ratio. Then the solve alone (``oneshot.memory.local.spd_solve``) on ``--systems`` random SPD
systems a capacity up to 100 (4,288 is one held-out batch of the benchmark's 100-pair games; larger
sizes get the same number of matrix entries): the blocked factorisation
against the column-by-column one (``blocks=1``) and, for reference only, LAPACK's batched Cholesky
solve as one call (the kernels that can deadlock when two run at once on two cores), with the
largest error against float64 NumPy. Prints tables and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scripts.bench_local", description=__doc__.splitlines()[0])
    p.add_argument("--key-dim", type=int, default=24576)
    p.add_argument("--capacities", type=int, nargs="+", default=[64, 100, 400])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 40])
    p.add_argument("--temperature", type=float, default=0.02)
    p.add_argument("--ridge", type=float, default=0.1)
    p.add_argument("--systems", type=int, default=4288, help="SPD systems a capacity in the solve table")
    p.add_argument("--min-time", type=float, default=0.5, help="seconds of timed calls per case")
    p.add_argument("--out", default="runs/bench/local.json")
    a = p.parse_args(argv)

    import dataclasses

    import jax
    import jax.numpy as jnp

    from oneshot import memory as M
    from oneshot.io import write_json
    from scripts.bench_memory import time_calls

    use = jax.jit(M.use)
    rows = []
    print(f"USE, key dim {a.key_dim}, {jax.devices()[0].device_kind}; median of calls over {a.min_time} s")
    print(f"{'capacity':>8s} {'batch':>5s} {'softmax ms':>10s} {'local ms':>9s} {'ratio':>6s} "
          f"{'compile s (softmax / local)':>28s}")
    for c in a.capacities:
        rng = np.random.default_rng(c)
        keys = jnp.asarray((1.0 + rng.normal(size=(c, a.key_dim))).astype(np.float32))
        values = jnp.asarray(rng.normal(size=(c, 2)).astype(np.float32))
        plain = M.MemoryConfig(c, a.key_dim, 2, similarity="cosine", temperature=a.temperature)
        mems = {"softmax": M.of_pairs(plain, keys, values),
                "local": M.of_pairs(dataclasses.replace(plain, local_linear=a.ridge), keys, values)}
        for b in a.batches:
            q = jnp.asarray((1.0 + rng.normal(size=(b, a.key_dim))).astype(np.float32))
            row = {"capacity": c, "batch": b, "key_dim": a.key_dim}
            for name, mem in mems.items():
                t0 = time.perf_counter()
                use.lower(mem, q).compile()
                row[f"{name}_compile_s"] = time.perf_counter() - t0
                use(mem, q).block_until_ready()
                row[f"{name}_s"] = time_calls(lambda: use(mem, q).block_until_ready(), a.min_time)["median_s"]
            row["ratio"] = row["local_s"] / row["softmax_s"]
            rows.append(row)
            print(f"{c:8d} {b:5d} {1e3 * row['softmax_s']:10.3f} {1e3 * row['local_s']:9.3f} {row['ratio']:6.2f} "
                  f"{row['softmax_compile_s']:13.2f} / {row['local_compile_s']:.2f}", flush=True)
    solves = bench_solves(a.capacities, a.systems, a.min_time)
    write_json(a.out, {"device": str(jax.devices()[0].device_kind), "temperature": a.temperature,
                       "ridge": a.ridge, "rows": rows, "solves": solves})
    print(f"wrote {a.out}")
    return 0


def bench_solves(capacities, systems: int, min_time: float) -> list[dict]:
    """The solve's table: blocked, column by column and LAPACK's on the same random SPD systems."""
    import jax
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl

    from oneshot.memory.local import spd_solve
    from scripts.bench_memory import time_calls

    solvers = {"blocked": lambda a, b: spd_solve(a, b),
               "columns": lambda a, b: spd_solve(a, b, blocks=1),
               "lapack": lambda a, b: jsl.cho_solve(jsl.cho_factor(a, lower=True), b)}
    print(f"\nthe solve alone, {systems} systems a size up to 100; median of calls over {min_time} s")
    print(f"{'size':>5s} " + " ".join(f"{n + ' s':>10s}" for n in solvers) + f" {'columns/blocked':>16s}"
          f" {'blocked/lapack':>15s} {'max rel err (blocked / columns / lapack)':>42s}")
    rows = []
    for c in capacities:
        rng = np.random.default_rng(c)
        count = max(1, systems * min(c, 100) ** 2 // c**2)
        x = rng.normal(size=(count, c, 60)).astype(np.float32)
        a = np.einsum("bij,bkj->bik", x, x) / 60 + 1e-3 * np.eye(c, dtype=np.float32)
        b = rng.normal(size=(count, c)).astype(np.float32)
        ref = np.linalg.solve(a.astype(np.float64), b.astype(np.float64)[..., None])[..., 0]
        aj, bj = jnp.asarray(a), jnp.asarray(b)
        row = {"size": c, "systems": count}
        for name, solve in solvers.items():
            f = jax.jit(jax.vmap(solve))
            t0 = time.perf_counter()
            f.lower(aj, bj).compile()
            row[f"{name}_compile_s"] = time.perf_counter() - t0
            out = np.asarray(f(aj, bj))
            row[f"{name}_max_rel_err"] = float(np.max(np.abs(out - ref)) / np.max(np.abs(ref)))
            row[f"{name}_s"] = time_calls(lambda: f(aj, bj).block_until_ready(), min_time)["median_s"]
        rows.append(row)
        print(f"{c:5d} " + " ".join(f"{row[n + '_s']:10.3f}" for n in solvers)
              + f" {row['columns_s'] / row['blocked_s']:16.2f} {row['blocked_s'] / row['lapack_s']:15.2f}"
              + f" {row['blocked_max_rel_err']:14.1e} / {row['columns_max_rel_err']:.1e} / "
              + f"{row['lapack_max_rel_err']:.1e}", flush=True)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
