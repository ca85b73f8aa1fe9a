"""Benchmark: one value-and-grad step of the Cartesian imitation loss against its forward pass.

    python -m scripts.bench_gradients [--quick] [--pairs 100 1000 ...] [--batches 1 32 1024]
                                      [--out runs/bench/gradients.json]

The loss is the whole chain the gradient study differentiates: queries -> A(q, K, V) (the memory,
n = 384, m = 2, the paper's dot product with d = n^(1/3)) -> G (the VAE decoder) -> forward
kinematics -> mean elbow and wrist distance [mm]. The step differentiates it with respect to the
queries, the stored keys and values and log d at once. Both are jitted and compiled apart from the
timed calls; the forward pass is the baseline measured in the same run, and the figure of merit is
the ratio (reverse mode should cost a small constant multiple of the forward pass). Cases whose
estimated time (FLOPs at the measured matmul rate) is over ``--case-seconds`` are skipped and said.
On a GPU the default pair counts extend to 1,000,000.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CPU_PAIRS = [100, 1_000, 10_000, 100_000]
GPU_PAIRS = CPU_PAIRS + [1_000_000]
BATCHES = [1, 32, 1024]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m scripts.bench_gradients", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes, few repeats")
    p.add_argument("--pairs", type=int, nargs="+", help="stored pairs (default 100 ... 100,000; GPU to 1,000,000)")
    p.add_argument("--batches", type=int, nargs="+", help="query batches (default 1, 32, 1024)")
    p.add_argument("--key-dim", type=int, default=384)
    p.add_argument("--repeats", type=int, default=None, help="timed calls per case (default 7, 3 quick)")
    p.add_argument("--case-seconds", type=float, default=None,
                   help="skip a case whose estimated step time exceeds this (default 3 s CPU, 30 s GPU)")
    p.add_argument("--out", default="runs/bench/gradients.json", help="JSON result path (written atomically)")
    return p.parse_args(argv)


def matmul_rate(jax, jnp, n: int) -> float:
    from scripts.benchutil import time_compiled

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: jnp.matmul(x, x, precision="highest"))
    _, t = time_compiled(f, a, repeats=3)
    return 2 * n**3 / t


def make_case(jax, jnp, pairs: int, batch: int, n: int, generator):
    from eval.gradients import icub_cartesian_error
    from oneshot import losses
    from oneshot import memory as M

    key = jax.random.PRNGKey(pairs * 7 + batch)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    # DINO-like magnitudes: norms around 40, a shared component
    common = 1.7 * jax.random.normal(k1, (n,))
    keys = common + 0.9 * jax.random.normal(k2, (pairs, n))
    values = jax.random.normal(k3, (pairs, 2))
    cfg = M.MemoryConfig(capacity=pairs, key_dim=n, value_dim=2)
    mem = M.acquire_many(M.init(cfg), keys, values)
    queries = common + 0.9 * jax.random.normal(k4, (batch, n))
    targets = generator(jax.random.normal(jax.random.fold_in(key, 9), (batch, 2)))

    def loss(q, k, v, log_scale):
        m = dataclasses.replace(mem, keys=k, values=v)
        return losses.imitation_loss(m, generator, icub_cartesian_error, q, targets, log_scale=log_scale)

    args = (queries, mem.keys, mem.values, mem.log_scale)
    forward = jax.jit(loss)
    step = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2, 3)))
    return forward, step, args


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    from oneshot import io, vae
    from scripts.benchutil import block, machine, print_table
    from train import vae as T

    gpu = jax.default_backend() != "cpu"
    pairs = args.pairs or ([100, 1_000, 10_000] if args.quick else (GPU_PAIRS if gpu else CPU_PAIRS))
    batches = args.batches or ([1, 32] if args.quick else BATCHES)
    repeats = args.repeats or (3 if args.quick else 7)
    budget = args.case_seconds or (30.0 if gpu else 3.0)
    n = args.key_dim
    cfg = T.default_model_config()
    generator = vae.make_generator(cfg, vae.init_params(cfg, jax.random.key(0)))
    rate = matmul_rate(jax, jnp, 4096 if gpu else 1024)
    info = machine()
    print(f"device: {info['device']} ({info['platform']}), jax {info['jax']}; measured matmul {rate / 1e9:.3g} GFLOP/s")
    rows = []
    for p in pairs:
        for b in batches:
            flops_fwd = 2.0 * p * b * (n + 2)  # q.K and the weighted sum of values (G and the FK are small)
            est = 4 * flops_fwd / rate
            row = {"pairs": p, "batch": b}
            if est > budget:
                row["skipped"] = f"estimated {est:.2g} s > {budget:g} s"
                rows.append(row)
                print(f"skip pairs={p} batch={b}: {row['skipped']}")
                continue
            forward, step, a = make_case(jax, jnp, p, b, n, generator)
            t0 = time.perf_counter()
            block(forward(*a))
            c_fwd = time.perf_counter() - t0
            t0 = time.perf_counter()
            value, grads = step(*a)
            block(grads)
            c_step = time.perf_counter() - t0
            ok = bool(np.isfinite(float(value)) and all(np.all(np.isfinite(np.asarray(g))) for g in grads))
            tf, ts = [], []
            for _ in range(repeats):  # interleaved, so that load changes hit both alike
                t0 = time.perf_counter()
                block(forward(*a))
                tf.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                block(step(*a))
                ts.append(time.perf_counter() - t0)
            f_s, s_s = float(np.median(tf)), float(np.median(ts))
            row.update(forward_s=f_s, value_and_grad_s=s_s, ratio=s_s / f_s, compile_forward_s=c_fwd,
                       compile_step_s=c_step, forward_gflops=flops_fwd / f_s / 1e9,
                       forward_of_matmul_rate=flops_fwd / f_s / rate, finite=ok)
            rows.append(row)
            print(f"pairs={p:>9,} batch={b:>5}: forward {1e3 * f_s:9.3f} ms, value+grad {1e3 * s_s:9.3f} ms, "
                  f"ratio {s_s / f_s:5.2f} (compile {c_fwd:.2f} s / {c_step:.2f} s)", flush=True)
    print()
    print_table([r for r in rows if "ratio" in r],
                ["pairs", "batch", "forward_s", "value_and_grad_s", "ratio", "forward_gflops", "forward_of_matmul_rate",
                 "compile_step_s"])
    done = [r["ratio"] for r in rows if "ratio" in r]
    summary = {"median_ratio": float(np.median(done)) if done else None,
               "max_ratio": float(np.max(done)) if done else None}
    print(f"\nvalue-and-grad / forward: median {summary['median_ratio']:.2f}, max {summary['max_ratio']:.2f}")
    io.write_json(args.out, {"machine": info, "matmul_flops": rate, "key_dim": n, "rows": rows, "summary": summary,
                             "loss": "Cartesian (elbow + wrist mm) of G(A(q, K, V)); grads w.r.t. q, K, V, log d"})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
