"""Benchmark of the attention memory: USE over stored-pair counts and query batches, and ACQUIRE.

Run from the repository root:  python -m scripts.bench_memory [--quick] [--out runs/bench/memory.json]

In the same run it measures the machine (a large float32 matrix product for FLOP/s, a large
reduction for read bandwidth) and a NumPy implementation of the same USE, so that the table can be
read as ratios on a noisy machine. Compilation is timed apart from execution. NumPy is skipped where
it would take longer than ``--numpy-seconds`` (it says so), and a JAX case is skipped where its
estimated time (FLOPs at the measured peak) is over ``--case-seconds``.

The roofline of a case is max(FLOPs / peak FLOP/s, bytes / bandwidth) with bytes the keys, values,
mask, queries and answers read or written once; "roofline %" is that time over the measured one.
For a batch of B queries the arithmetic intensity is about B/2 FLOP per byte, so single queries are
bound by bandwidth and large batches by the matrix units.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

FULL_COUNTS = [10, 100, 1_000, 10_000, 100_000, 1_000_000]
FULL_BATCHES = [1, 16, 256, 4096]
QUICK_COUNTS = [10, 1_000, 10_000, 100_000]
QUICK_BATCHES = [1, 64, 1024]
SIMILARITY_CONFIGS = {"dot": {}, "cosine-centred": {"similarity": "cosine", "temperature": 0.01, "center_keys": True}}


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m scripts.bench_memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small sizes and few repeats")
    p.add_argument("--out", default="runs/bench/memory.json", help="JSON result path (written atomically)")
    p.add_argument("--counts", type=int, nargs="+", help="stored-pair counts (default 10 ... 1,000,000)")
    p.add_argument("--batches", type=int, nargs="+", help="query batch sizes (default 1 ... 4,096)")
    p.add_argument("--key-dim", type=int, default=384, help="n, feature size")
    p.add_argument("--value-dim", type=int, default=2, help="m, latent size")
    p.add_argument("--similarity", nargs="+", default=["dot"], choices=list(SIMILARITY_CONFIGS),
                   help="memory configs: dot (the paper's rule) and/or cosine-centred (the demo's default)")
    p.add_argument("--stored-fraction", type=float, default=1.0,
                   help="memories of capacity = count hold this fraction of it (a memory filling up); default full")
    p.add_argument("--sync-dispatch", action="store_true",
                   help="run CPU computations inline in the calling thread (jax_cpu_enable_async_dispatch=False)")
    p.add_argument("--precision", nargs="+", default=["highest"], choices=["default", "high", "highest"],
                   help="matrix-product precision(s) of USE (GPUs: default = TF32)")
    p.add_argument("--max-logits", type=int, default=1 << 26, help="chunking threshold of USE (logits at once)")
    p.add_argument("--acquire-capacity", type=int, help="capacity for the ACQUIRE timing (default: largest count)")
    p.add_argument("--case-seconds", type=float, default=None,
                   help="skip a JAX case whose estimated time exceeds this (default 2 s on CPU, 30 s otherwise)")
    p.add_argument("--numpy-seconds", type=float, default=None,
                   help="skip NumPy where its estimated time exceeds this (default 1 s, 0.3 s with --quick)")
    p.add_argument("--min-time", type=float, default=None, help="seconds of timed calls per case (default 0.5, 0.15 quick)")
    return p.parse_args(argv)


# ---------------------------------------------------------------------------------------------
# timing helpers


def time_calls(fn, min_time: float, min_calls: int = 5, max_calls: int = 2000) -> dict:
    """Per-call wall time of ``fn()`` (which must block until done): median, min, calls."""
    times = []
    start = time.perf_counter()
    while len(times) < min_calls or (time.perf_counter() - start < min_time and len(times) < max_calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times = np.asarray(times)
    return {"median_s": float(np.median(times)), "min_s": float(times.min()), "calls": int(times.size)}


def measure_machine(jax, jnp, quick: bool, precisions: list[str]) -> dict:
    """Measured matmul FLOP/s (float32, per precision), device read bandwidth, NumPy matmul FLOP/s."""
    from jax import lax

    backend = jax.default_backend()
    gpu = backend not in ("cpu",)
    n = 8192 if gpu else (1024 if quick else 2048)
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (n, n), jnp.float32)
    b = jax.random.normal(jax.random.fold_in(key, 1), (n, n), jnp.float32)
    tmin = 0.3 if quick else 1.0
    out = {"matmul_n": n, "matmul_flops": {}, "note": "peaks are the best of repeated calls"}
    prec = {"default": lax.Precision.DEFAULT, "high": lax.Precision.HIGH, "highest": lax.Precision.HIGHEST}
    for p in sorted(set(precisions) | {"highest"}):
        f = jax.jit(lambda x, y, p=p: jnp.matmul(x, y, precision=prec[p]))
        f(a, b).block_until_ready()
        t = time_calls(lambda: f(a, b).block_until_ready(), tmin, min_calls=3)
        out["matmul_flops"][p] = 2 * n**3 / t["min_s"]
    size = (1 << 30) if gpu else ((64 << 20) if quick else (256 << 20))   # bytes
    x = jnp.ones((size // 4,), jnp.float32)
    probes = {}
    red = jax.jit(jnp.sum)
    red(x).block_until_ready()
    probes["xla_sum"] = size / time_calls(lambda: red(x).block_until_ready(), tmin, min_calls=3)["min_s"]
    mat = x.reshape(-1, 256)
    vec = jnp.ones((256,), jnp.float32)
    gemv = jax.jit(lambda a, v: jnp.matmul(a, v, precision=prec["highest"]))
    gemv(mat, vec).block_until_ready()
    probes["xla_gemv"] = size / time_calls(lambda: gemv(mat, vec).block_until_ready(), tmin, min_calls=3)["min_s"]
    cp = jax.jit(lambda v: v * 1.0001)
    cp(x).block_until_ready()
    probes["xla_copy_read_plus_write"] = 2 * size / time_calls(lambda: cp(x).block_until_ready(), tmin, min_calls=3)["min_s"]
    del x, mat
    xh = np.ones(size // 4, np.float32)
    probes["numpy_sum"] = size / time_calls(lambda: xh.sum(), tmin, min_calls=3)["min_s"]
    del xh
    out["bandwidth_probes"] = probes
    out["read_bandwidth"] = max(v for k, v in probes.items() if k != "xla_copy_read_plus_write")
    out["read_bytes"] = size
    m = 1024 if quick else 2048
    an = np.random.default_rng(0).standard_normal((m, m), dtype=np.float32)
    t = time_calls(lambda: an @ an, tmin, min_calls=3)
    out["numpy_matmul_flops"] = 2 * m**3 / t["min_s"]
    return out


# ---------------------------------------------------------------------------------------------
# workloads


def use_cost(count: int, batch: int, n: int, m: int) -> tuple[float, float]:
    """(FLOPs, bytes) of one USE call: logits and weighted sum; keys, values, mask, queries, answers."""
    flops = 2.0 * batch * count * (n + m) + 5.0 * batch * count
    nbytes = 4.0 * count * (n + m) + count + 4.0 * batch * (n + m)
    return flops, nbytes


def numpy_use(keys, values, valid, q, d, cosine_centred=False):
    if cosine_centred:  # keys centred on the mean of the valid keys, both sides normalised
        mu = keys[valid].mean(axis=0)
        keys = keys - mu
        keys = keys / np.sqrt((keys * keys).sum(axis=1, keepdims=True) + 1e-12)
        q = q - mu
        q = q / np.sqrt((q * q).sum(axis=1, keepdims=True) + 1e-12)
    logits = (q / np.float32(d)) @ keys.T
    logits = np.where(valid, logits, -np.inf)
    mx = logits.max(axis=1, keepdims=True)
    p = np.exp(logits - mx)
    return (p @ values) / p.sum(axis=1, keepdims=True)


def build_memory(jax, jnp, M, count: int, n: int, m: int, precision: str, max_logits: int, seed: int = 0,
                 similarity: str = "dot", stored: int | None = None):
    """A memory of capacity ``count`` holding ``stored`` (default ``count``) random DINO-like pairs
    (norm ~40), filled through acquire_many."""
    cfg = M.MemoryConfig(capacity=count, key_dim=n, value_dim=m, precision=precision, max_logits=max_logits,
                         **SIMILARITY_CONFIGS[similarity])
    key = jax.random.PRNGKey(seed)
    common = 33.0 * jax.random.normal(jax.random.fold_in(key, 0), (n,)) / math.sqrt(n)
    fill = jax.jit(lambda k: (common + 22.0 * jax.random.normal(k, (count, n)) / math.sqrt(n),
                              jax.random.uniform(jax.random.fold_in(k, 1), (count, m), minval=-1, maxval=1)))
    keys, values = fill(jax.random.fold_in(key, 1))
    if stored is not None and stored < count:
        keys, values = keys[:stored], values[:stored]
    mem = jax.jit(M.acquire_many, donate_argnums=0)(M.init(cfg), keys, values)
    del keys, values
    return jax.block_until_ready(mem)


def bench_use(jax, jnp, M, args, machine, counts, batches, precision, case_seconds, numpy_seconds, min_time,
              similarity="dot"):
    """USE rows. Where the fused CPU kernel serves a row, the XLA path is timed beside it, and so is
    the dispatch floor: a jitted function of the same (memory, queries) that computes nothing."""
    from oneshot import cpu_kernel

    rows = []
    xla_use = jax.jit(lambda mem, q: M.use(mem, q, implementation="xla"))
    floor = jax.jit(lambda mem, q: jnp.zeros((q.shape[0], m), q.dtype))
    n, m = args.key_dim, args.value_dim
    peak = machine["matmul_flops"][precision]
    bw = machine["read_bandwidth"]
    np_peak = machine["numpy_matmul_flops"]
    use = jax.jit(M.use)
    for count in counts:
        est_build = 4.0 * count * n * 3 / bw
        if est_build > case_seconds:
            for b in batches:
                rows.append({"pairs": count, "batch": b, "precision": precision, "skipped": "memory too large for --case-seconds"})
            continue
        stored = max(1, round(args.stored_fraction * count))
        mem = build_memory(jax, jnp, M, count, n, m, precision, args.max_logits, similarity=similarity, stored=stored)
        centre = jax.jit(M.key_mean)(mem)
        host = None
        for b in batches:
            flops, nbytes = use_cost(count, b, n, m)
            row = {"pairs": count, "stored": stored, "batch": b, "precision": precision, "similarity": similarity,
                   "flops": flops, "bytes": nbytes}
            if flops / peak > case_seconds:
                row["skipped"] = f"estimated {flops / peak:.1f} s > --case-seconds"
                rows.append(row)
                continue
            q = jax.random.normal(jax.random.PRNGKey(b), (b, n), jnp.float32) * 2.0 + centre
            t0 = time.perf_counter()
            use.lower(mem, q).compile()
            row["compile_s"] = time.perf_counter() - t0
            use(mem, q).block_until_ready()
            t = time_calls(lambda: use(mem, q).block_until_ready(), min_time)
            sec = t["median_s"]
            roof = max(flops / peak, nbytes / bw)
            row.update(latency_s=sec, min_s=t["min_s"], calls=t["calls"], queries_per_s=b / sec,
                       flops_per_s=flops / sec, flops_fraction=flops / sec / peak,
                       bytes_per_s=nbytes / sec, bandwidth_fraction=nbytes / sec / bw,
                       roofline_s=roof, roofline_fraction=roof / sec,
                       chunked=b * count > args.max_logits)
            kernel = cpu_kernel.TARGET in use.lower(mem, q).as_text()
            row["implementation"] = "cpu_kernel" if kernel else "xla"
            if kernel:
                xla_use(mem, q).block_until_ready()
                tx = time_calls(lambda: xla_use(mem, q).block_until_ready(), min_time)
                row.update(xla_latency_s=tx["median_s"], speedup_vs_xla=tx["median_s"] / sec)
                floor(mem, q).block_until_ready()
                row["dispatch_floor_s"] = time_calls(lambda: floor(mem, q).block_until_ready(), min_time)["median_s"]
            est_np = flops / np_peak * 1.5 + 2e-8 * b * count
            if est_np > numpy_seconds or b * count > (1 << 28):
                row["numpy"] = f"skipped (estimated {est_np:.2g} s > {numpy_seconds} s)"
            else:
                if host is None:
                    host = (np.asarray(mem.keys), np.asarray(mem.values), np.asarray(mem.valid), math.exp(float(mem.log_scale)))
                qh = np.asarray(q)
                cc = similarity == "cosine-centred"
                ref = numpy_use(host[0], host[1], host[2], qh, host[3], cc)
                got = np.asarray(use(mem, q))
                row["max_abs_diff_vs_numpy"] = float(np.max(np.abs(got - ref)))
                tn = time_calls(lambda: numpy_use(host[0], host[1], host[2], qh, host[3], cc), min_time, min_calls=2)
                row["numpy_latency_s"] = tn["median_s"]
                row["speedup_vs_numpy"] = tn["median_s"] / sec
            rows.append(row)
        del mem, host
    return rows


ACQUIRE_CONFIGS = {"reject": {}, "ring+centring": {"full": "ring", "center_keys": True}}


def bench_acquire(jax, jnp, M, args, capacity, min_time):
    """ACQUIRE latency against the stored count (donated, in place), plus a non-donated contrast."""
    rows = []
    for name, options in ACQUIRE_CONFIGS.items():
        rows += _bench_acquire(jax, jnp, M, args, capacity, min_time, name, options)
    return rows, _numpy_acquire(capacity, args.key_dim, args.value_dim, min_time)


def _bench_acquire(jax, jnp, M, args, capacity, min_time, name, options):
    n, m = args.key_dim, args.value_dim
    cfg = M.MemoryConfig(capacity=capacity, key_dim=n, value_dim=m, **options)
    levels = sorted({0, 10, 1000, capacity // 10, capacity // 2, capacity - 300} & set(range(0, capacity - 200)))
    rng = np.random.default_rng(0)
    kk = rng.standard_normal((256, n), dtype=np.float32)
    vv = rng.standard_normal((256, m), dtype=np.float32)
    keys = [jnp.asarray(k) for k in kk]
    values = [jnp.asarray(v) for v in vv]
    step = jax.jit(M.acquire, donate_argnums=0)
    copy_step = jax.jit(M.acquire)
    fill = jax.jit(M.acquire_many, donate_argnums=0)
    rows = []
    for level in levels:
        mem = M.init(cfg)
        if level:
            mem = fill(mem, jnp.zeros((level, n), jnp.float32) + 0.5, jnp.zeros((level, m), jnp.float32))
        jax.block_until_ready(mem)
        t0 = time.perf_counter()
        box = [jax.block_until_ready(step(mem, keys[0], values[0]))]
        first = time.perf_counter() - t0
        i = [1]

        def one():
            j = i[0] % 256
            box[0] = step(box[0], keys[j], values[j])
            jax.block_until_ready(box[0])
            i[0] += 1

        t = time_calls(one, min_time, max_calls=150)
        ok = int(box[0].count) == level + t["calls"] + 1
        row = {"config": name, "stored": level, "capacity": capacity, "latency_s": t["median_s"], "compile_s": max(first - t["median_s"], 0.0),
               "calls": t["calls"], "count_ok": ok}
        if level == levels[-1]:
            mem2 = box[0]
            jax.block_until_ready(copy_step(mem2, keys[0], values[0]))
            t2 = time_calls(lambda: jax.block_until_ready(copy_step(mem2, keys[1], values[1])), min_time, max_calls=50)
            row["latency_without_donation_s"] = t2["median_s"]
        rows.append(row)
        del box, mem
    return rows


def _numpy_acquire(capacity, n, m, min_time):
    rng = np.random.default_rng(0)
    kk = rng.standard_normal((256, n), dtype=np.float32)
    vv = rng.standard_normal((256, m), dtype=np.float32)
    kh = np.zeros((capacity, n), np.float32)
    vh = np.zeros((capacity, m), np.float32)
    valid = np.zeros(capacity, bool)
    ksum = np.zeros(n, np.float32)
    ctr = [0]

    def np_one():
        j = ctr[0] % 256
        s = ctr[0] % capacity
        ksum[:] += kk[j] - kh[s]
        kh[s] = kk[j]
        vh[s] = vv[j]
        valid[s] = True
        ctr[0] += 1

    tn = time_calls(np_one, min_time, max_calls=2000)
    return {"numpy_inplace_latency_s": tn["median_s"]}


# ---------------------------------------------------------------------------------------------
# report


def fmt_si(x, unit):
    for scale, pre in ((1e12, "T"), (1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(x) >= scale:
            return f"{x / scale:.3g} {pre}{unit}"
    return f"{x:.3g} {unit}"


def fmt_time(s):
    if s < 1e-3:
        return f"{s * 1e6:.1f} µs"
    if s < 1:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


def print_report(result: dict) -> None:
    mc = result["machine"]
    print(f"device: {result['device']}  backend: {result['backend']}  jax {result['jax']}  numpy {result['numpy']}")
    print("machine: matmul " + ", ".join(f"{p} {fmt_si(v, 'FLOP/s')}" for p, v in mc["matmul_flops"].items())
          + f"; read bandwidth {fmt_si(mc['read_bandwidth'], 'B/s')} (best of "
          + ", ".join(f"{k} {fmt_si(v, 'B/s')}" for k, v in mc["bandwidth_probes"].items())
          + f"); numpy matmul {fmt_si(mc['numpy_matmul_flops'], 'FLOP/s')}")
    print()
    head = (f"{'sim':>6} {'pairs':>9} {'batch':>5} {'prec':>7} {'impl':>6} {'compile':>8} {'latency':>10} {'queries/s':>11} "
            f"{'FLOP/s':>13} {'%peak':>6} {'B/s':>11} {'%bw':>6} {'%roof':>6} {'numpy':>10} {'x numpy':>8} "
            f"{'xla':>10} {'x xla':>6} {'floor':>9}")
    print("USE  (A(q, K, V) = softmax(q K^T / d) V, n = %d, m = %d; sim: dot = the paper's rule, cos = cosine on "
          "centred keys, t = 0.01)" % (result["key_dim"], result["value_dim"]))
    print("impl: kernel = the fused CPU kernel, timed beside the XLA path ('xla'); floor = a jitted call of the "
          "same (memory, queries) that computes nothing")
    if result.get("stored_fraction", 1.0) < 1.0:
        print(f"memories hold {result['stored_fraction']:g} of their capacity ('pairs' is the capacity; bytes and "
              "FLOPs count all slots)")
    print(f"dispatch: {'sync (inline)' if result.get('sync_dispatch') else 'async (JAX default)'}; "
          f"cpu kernel: {result.get('cpu_kernel')}")
    print(head)
    for r in result["use"]:
        sim = "dot" if r.get("similarity", "dot") == "dot" else "cos"
        if "skipped" in r:
            print(f"{sim:>6} {r['pairs']:>9} {r['batch']:>5} {r['precision']:>7}  skipped: {r['skipped']}")
            continue
        npy = fmt_time(r["numpy_latency_s"]) if "numpy_latency_s" in r else "skipped"
        sp = f"{r['speedup_vs_numpy']:.1f}" if "speedup_vs_numpy" in r else "-"
        impl = "kernel" if r.get("implementation") == "cpu_kernel" else "xla"
        xla = fmt_time(r["xla_latency_s"]) if "xla_latency_s" in r else "-"
        sx = f"{r['speedup_vs_xla']:.2f}" if "speedup_vs_xla" in r else "-"
        fl = fmt_time(r["dispatch_floor_s"]) if "dispatch_floor_s" in r else "-"
        print(f"{sim:>6} {r['pairs']:>9} {r['batch']:>5} {r['precision']:>7} {impl:>6} {r['compile_s']:>7.2f}s "
              f"{fmt_time(r['latency_s']):>10} "
              f"{r['queries_per_s']:>11.3g} {fmt_si(r['flops_per_s'], 'FLOP/s'):>13} {100 * r['flops_fraction']:>5.1f}% "
              f"{fmt_si(r['bytes_per_s'], 'B/s'):>11} {100 * r['bandwidth_fraction']:>5.1f}% {100 * r['roofline_fraction']:>5.1f}% "
              f"{npy:>10} {sp:>8} {xla:>10} {sx:>6} {fl:>9}")
    print()
    print(f"ACQUIRE (capacity {result['acquire'][0]['capacity']}, donated buffers; 'no donation' copies the memory)")
    print(f"{'config':>14} {'stored':>9} {'latency':>10} {'no donation':>12} {'compile':>8}")
    for r in result["acquire"]:
        nd = fmt_time(r["latency_without_donation_s"]) if "latency_without_donation_s" in r else ""
        print(f"{r['config']:>14} {r['stored']:>9} {fmt_time(r['latency_s']):>10} {nd:>12} {r['compile_s']:>7.2f}s")
    print(f"numpy in-place assignment: {fmt_time(result['acquire_numpy']['numpy_inplace_latency_s'])}")
    print()
    for name, g in result["goals"].items():
        print(f"goal {name}: {g}")


def goals(result: dict) -> dict:
    out = {}
    rows = [r for r in result["use"] if "latency_s" in r]
    one = [r for r in rows if r["pairs"] == 1000 and r["batch"] == 1 and r.get("stored", 1000) == 1000]
    if result["backend"] == "cpu" and one:
        for r in one:
            name = "cpu_single_query_1000_pairs_under_50us" + ("" if r.get("similarity", "dot") == "dot" else "_" + r["similarity"])
            g = {"latency_us": r["latency_s"] * 1e6, "implementation": r.get("implementation", "xla"),
                 "met": r["latency_s"] < 50e-6}
            if "xla_latency_s" in r:
                g.update(xla_latency_us=r["xla_latency_s"] * 1e6, dispatch_floor_us=r["dispatch_floor_s"] * 1e6,
                         compute_us=(r["latency_s"] - r["dispatch_floor_s"]) * 1e6)
            out[name] = g
    big = [r for r in rows if r["pairs"] == 1_000_000 and r["batch"] == 4096]
    if result["backend"] != "cpu" and big:
        r = max(big, key=lambda r: r["bandwidth_fraction"])
        out["gpu_4096_queries_1M_pairs_half_bandwidth_roofline"] = {
            "precision": r["precision"], "latency_s": r["latency_s"], "bandwidth_fraction": r["bandwidth_fraction"],
            "roofline_fraction": r["roofline_fraction"], "flops_fraction": r["flops_fraction"],
            "met": r["bandwidth_fraction"] >= 0.5,
            "note": "at batch 4096 the work is ~2,000 FLOP per byte: compute-bound; roofline_fraction uses max(compute, memory) time"}
    for name in ACQUIRE_CONFIGS:
        lat = [r["latency_s"] for r in result["acquire"] if r["config"] == name]
        if len(lat) >= 2:
            out[f"acquire_{name}_flat_in_count"] = {"max_over_min": max(lat) / min(lat), "met": max(lat) / min(lat) < 3.0}
    return out


def main(argv=None) -> int:
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    if args.sync_dispatch:  # before the first computation creates the CPU client
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    from oneshot import cpu_kernel
    from oneshot import memory as M
    from oneshot.io import write_json

    backend = jax.default_backend()
    counts = args.counts or (QUICK_COUNTS if args.quick else FULL_COUNTS)
    batches = args.batches or (QUICK_BATCHES if args.quick else FULL_BATCHES)
    case_seconds = args.case_seconds if args.case_seconds is not None else (2.0 if backend == "cpu" else 30.0)
    numpy_seconds = args.numpy_seconds if args.numpy_seconds is not None else (0.3 if args.quick else 1.0)
    min_time = args.min_time if args.min_time is not None else (0.15 if args.quick else 0.5)
    dev = jax.devices()[0]
    result = {
        "device": getattr(dev, "device_kind", str(dev)), "backend": backend, "jax": jax.__version__,
        "numpy": np.__version__, "python": platform.python_version(), "cpu_count": os.cpu_count(),
        "quick": args.quick, "key_dim": args.key_dim, "value_dim": args.value_dim, "max_logits": args.max_logits,
        "sync_dispatch": args.sync_dispatch, "stored_fraction": args.stored_fraction, "cpu_kernel": cpu_kernel.status() if backend == "cpu" else None,
    }
    t0 = time.perf_counter()
    result["machine"] = measure_machine(jax, jnp, args.quick, args.precision)
    result["use"] = []
    for sim in args.similarity:
        for p in args.precision:
            result["use"] += bench_use(jax, jnp, M, args, result["machine"], counts, batches, p, case_seconds,
                                       numpy_seconds, min_time, similarity=sim)
    capacity = args.acquire_capacity or max(c for c in counts if 4.0 * c * args.key_dim * 3 / result["machine"]["read_bandwidth"] <= case_seconds)
    result["acquire"], result["acquire_numpy"] = bench_acquire(jax, jnp, M, args, max(capacity, 1000), min_time)
    result["goals"] = goals(result)
    result["wall_s"] = time.perf_counter() - t0
    print_report(result)
    path = write_json(Path(args.out), result)
    print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
