"""Benchmark: what the local linear answer (``MemoryConfig.local_linear``) costs at USE, against the
softmax's answer on the same memory in the same process.

    python -m scripts.bench_local [--key-dim 24576] [--capacities 64 100 400] [--batches 1 40]

Memories of random unit-ish keys (the crop's 8x8 head is 24,576 numbers), full; for each capacity
and query batch: the compile time of each (apart), then the median latency of back-to-back calls,
and the ratio. Prints a table and writes JSON (``--out``).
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
    write_json(a.out, {"device": str(jax.devices()[0].device_kind), "temperature": a.temperature,
                       "ridge": a.ridge, "rows": rows})
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
