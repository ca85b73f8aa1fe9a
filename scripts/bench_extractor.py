"""Benchmark of the feature extractor F on the CPU: images/s for batch sizes 1, 4, 16 against the
same model run image by image without batching (the paper's loop: blobFromImage, mean/std, one
session.run an image), all in one run so that the ratios share the machine's noise.

    python scripts/bench_extractor.py [--images 16] [--repeats 2] [--threads 2] [--out runs/bench_extractor.json]

Configurations are interleaved within each repeat and the best time of each is kept (the machines are
shared and noisy: compare the ratios). Prints a table and writes JSON.

With ``--jax`` it also times F's JAX twin (``oneshot.extractor.jax_vit``) on whatever JAX runs on
(a GPU where there is one, else the CPU), model only: preprocessed pixels on the device in, tokens
out, for each batch size of ``--jax-batch-sizes`` (default 64 ... 4096 on an accelerator, 1, 4, 16
on the CPU) in each of ``--dtypes`` (float32 only up to ``--float32-max-batch``: its full-precision
products run ~10x slower and each size compiles for ~40 s on an H100), each compiled once before
timing (the compile time is its own column). A timing is a run of back-to-back calls lasting about
``--target-s``, divided by the calls; the table gives the median of ``--repeats`` such runs, the
configurations interleaved. Beside it, in the same run: onnxruntime on the same pixels (model only,
on the CPU, batches up to ``--onnx-max-batch``), large matrix products (float32 at full precision;
bfloat16 with a float32 and with a bfloat16 result: "of matmul" is the ViT's FLOP rate over the
faster bfloat16 one, its FLOPs counted from its shapes, ``ViTSpec.flops``), and the JAX outputs'
distance from onnxruntime's on the workload's images (float32: max |diff| / max |token|; bfloat16:
the CLS token's cosine), run through the smallest batch's compiled function. ``XLA_FLAGS`` and the
attention chosen are recorded.

    python scripts/bench_extractor.py --jax [--jax-batch-sizes 64,256,1024,4096] [--dtypes float32,bfloat16]
        [--float32-max-batch 1024] [--attention auto] [--matmul-size 8192] [--target-s 0.25]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def workload(n: int, seed: int = 0) -> list[np.ndarray]:
    """n camera-sized (240x320) BGR images with some structure (content does not change the cost)."""
    import cv2

    rng = np.random.default_rng(seed)
    images = []
    for _ in range(n):
        img = np.full((240, 320, 3), rng.integers(60, 200, 3), np.uint8)
        for _ in range(12):
            p = rng.integers(0, [320, 240], size=(2, 2))
            cv2.rectangle(img, tuple(map(int, p[0])), tuple(map(int, p[1])), tuple(map(int, rng.integers(0, 256, 3))), -1)
        images.append(img)
    return images


def image_by_image(session, input_name: str, output_name: str, images, size: int) -> np.ndarray:
    """The paper's loop: one blobFromImage and one session.run an image; CLS token."""
    import cv2

    from oneshot.extractor import IMAGENET_MEAN, IMAGENET_STD

    mean = IMAGENET_MEAN[:, None, None]
    std = IMAGENET_STD[:, None, None]
    out = []
    for img in images:
        blob = cv2.dnn.blobFromImage(img, 1 / 255, (size, size), swapRB=True, crop=True)
        blob = (blob - mean) / std
        out.append(session.run([output_name], {input_name: blob.astype(np.float32)})[0][0, 0])
    return np.stack(out)



# -- the JAX twin ------------------------------------------------------------------------------------

def _time(run, *args, target_s: float) -> tuple[Callable, float]:
    """A timer of ``run(*args)``: how many back-to-back calls last about ``target_s`` (from one timed
    call after a warm-up), and ``timing()``, the mean seconds a call over that many."""
    import jax

    jax.block_until_ready(run(*args))
    t0 = time.perf_counter()
    jax.block_until_ready(run(*args))
    calls = max(1, int(np.ceil(target_s / (time.perf_counter() - t0))))

    def timing() -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            out = run(*args)
        jax.block_until_ready(out)
        return (time.perf_counter() - t0) / calls

    return timing, calls


def matmul_rate(dtype: str, n: int, repeats: int, target_s: float, out: str | None = None) -> float:
    """FLOP/s of an n x n by n x n product with operands in ``dtype`` and an ``out`` result (default:
    float32; float32 at full precision, bfloat16 accumulated in float32 whatever the result), the
    median of ``repeats`` timings of back-to-back calls."""
    import jax
    import jax.numpy as jnp

    from oneshot.extractor.jax_vit import DTYPES, _dot

    dt, out_dt = DTYPES[dtype], DTYPES[out or "float32"]
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (n, n), jnp.float32).astype(dt)
    b = jax.random.normal(jax.random.fold_in(key, 1), (n, n), jnp.float32).astype(dt)
    product = jax.jit(lambda x, y: _dot(x, y, dt, out_dt)).lower(a, b).compile()
    timing, _ = _time(product, a, b, target_s=target_s)
    return 2 * n**3 / float(np.median([timing() for _ in range(max(repeats, 3))]))


def _device_pixels(blob: np.ndarray, batch: int, device):
    """``batch`` preprocessed images on the device, the workload's images repeated (content does not
    change the cost)."""
    import jax

    return jax.device_put(blob[np.arange(batch) % blob.shape[0]], device)


def _accuracy(out, reference: np.ndarray, dtype: str) -> float:
    """float32: the worst max |diff| / max |token| over the images; bfloat16: the worst cosine of
    the CLS token (or the output vector) against onnxruntime's."""
    out = np.asarray(out, np.float64)[: reference.shape[0]]
    ref = np.asarray(reference, np.float64)
    axes = tuple(range(1, ref.ndim))
    if dtype == "float32":
        return float((np.abs(out - ref).max(axis=axes) / np.abs(ref).max(axis=axes)).max())
    a, b = (x[:, 0] if x.ndim == 3 else x for x in (out, ref))
    return float(((a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)).min())


def jax_rows(base, blob: np.ndarray, args) -> tuple[list[dict], dict]:
    """Rows of the JAX twin and of onnxruntime on the same pixels, and the run's facts."""
    import jax

    from oneshot.extractor.jax_vit import JaxViT, resolve_attention, tokens_fn

    started = time.perf_counter()
    vit = JaxViT(base.path, base.output_name)
    accelerated = vit.device.platform != "cpu"
    sizes = [int(b) for b in (args.jax_batch_sizes or ("64,256,1024,4096" if accelerated else "1,4,16")).split(",")]
    dtypes = args.dtypes.split(",")
    flops = vit.spec.flops(base.input_size)
    n = args.matmul_size or (8192 if accelerated else 1024)
    rates = {dt: matmul_rate(dt, n, args.repeats, args.target_s) for dt in ("float32", "bfloat16")}
    rates["bfloat16 (bfloat16 result)"] = matmul_rate("bfloat16", n, args.repeats, args.target_s, "bfloat16")
    best_rate = {"float32": rates["float32"], "bfloat16": max(rates["bfloat16"], rates["bfloat16 (bfloat16 result)"])}
    reference = base.run_blob(blob)
    configs, rows, attention = [], [], {}
    for dt in dtypes:
        attention[dt] = resolve_attention(args.attention, dt, vit.device)
        fn = tokens_fn(vit.spec, dt, attention[dt])
        first = None
        for b in sizes:
            if dt == "float32" and b > args.float32_max_batch:
                continue
            x = _device_pixels(blob, b, vit.device)
            t0 = time.perf_counter()
            compiled = fn.lower(vit.params, x).compile()
            compile_s = time.perf_counter() - t0
            timing, calls = _time(compiled, vit.params, x, target_s=args.target_s)
            c = {"dtype": dt, "batch": b, "timing": timing, "calls": calls, "compile_s": compile_s, "times": []}
            if first is None:  # the accuracy pass through the smallest batch's function: no compilation of its own
                first = c
                chunks = [blob[i : i + b] for i in range(0, blob.shape[0], b)]
                outs = [np.asarray(compiled(vit.params, _device_pixels(ch, b, vit.device)))[: len(ch)] for ch in chunks]
                c["accuracy"] = _accuracy(np.concatenate(outs), reference, dt)
            configs.append(c)
        for c in configs:
            c.setdefault("accuracy", first["accuracy"] if first else None)
    onnx = {b: {"times": [], "x": blob[np.arange(b) % blob.shape[0]]} for b in sizes if b <= args.onnx_max_batch}
    for _ in range(args.repeats):
        for c in configs:
            c["times"].append(c["timing"]())
        for b, o in onnx.items():
            t0 = time.perf_counter()
            base.session.run([base.output_name], {base.input_name: o["x"]})
            o["times"].append(time.perf_counter() - t0)
    for b, o in onnx.items():
        ips = b / float(np.median(o["times"]))
        o["ips"] = ips
        rows.append({"config": f"onnxruntime float32 (CPU, {base.threads} threads)", "dtype": "float32", "batch": b,
                     "images_per_s": ips, "images_per_s_best": b / min(o["times"]), "ms_per_image": 1e3 / ips,
                     "gflop_s": ips * flops / 1e9, "of_matmul": ips * flops / best_rate["float32"], "ratio": 1.0})
    for c in configs:
        ips = c["batch"] / float(np.median(c["times"]))
        base_ips = onnx[c["batch"]]["ips"] if c["batch"] in onnx else None
        rows.append({"config": f"jax {c['dtype']} {attention[c['dtype']]} ({vit.device.platform})", "dtype": c["dtype"],
                     "batch": c["batch"], "images_per_s": ips, "images_per_s_best": c["batch"] / min(c["times"]),
                     "ms_per_image": 1e3 / ips, "gflop_s": ips * flops / 1e9, "of_matmul": ips * flops / best_rate[c["dtype"]],
                     "compile_s": c["compile_s"], "calls_per_timing": c["calls"], "seconds_per_call": c["times"],
                     "ratio": ips / base_ips if base_ips else None, "accuracy": c["accuracy"]})
    facts = {"device": str(vit.device), "device_kind": getattr(vit.device, "device_kind", vit.device.platform),
             "platform": vit.device.platform, "jax": jax.__version__, "gflop_per_image": flops / 1e9,
             "matmul_size": n, "matmul_tflop_s": {k: v / 1e12 for k, v in rates.items()},
             "of_matmul_against_tflop_s": {k: v / 1e12 for k, v in best_rate.items()},
             "attention": attention, "attention_asked": args.attention, "xla_flags": os.environ.get("XLA_FLAGS", ""),
             "float32_max_batch": args.float32_max_batch, "target_s": args.target_s, "repeats": args.repeats,
             "accuracy_images": int(blob.shape[0]), "wall_s": time.perf_counter() - started,
             "spec": dataclasses.asdict(vit.spec)}
    return rows, facts


def print_jax(rows: list[dict], facts: dict) -> None:
    rates = ", ".join(f"{k} {v:.3g}" for k, v in facts["matmul_tflop_s"].items())
    print(f"\nmodel only (preprocessed pixels in, tokens out); JAX {facts['jax']} on {facts['device_kind']} "
          f"({facts['device']}); ViT {facts['gflop_per_image']:.2f} GFLOP an image; measured "
          f"{facts['matmul_size']}^2 matmul TFLOP/s: {rates}; XLA_FLAGS {facts['xla_flags'] or '(none)'}; "
          f"median of {facts['repeats']} timings of ~{facts['target_s']} s; JAX part {facts['wall_s']:.0f} s")
    print(f"{'configuration':37s} {'batch':>6s} {'images/s':>10s} {'ms/image':>9s} {'GFLOP/s':>9s} "
          f"{'of matmul':>9s} {'compile s':>9s} {'vs onnx':>8s} {'accuracy':>10s}")
    for r in rows:
        def cell(key, fmt, width):
            return format(r[key], fmt).rjust(width) if r.get(key) is not None else "".rjust(width)
        accuracy = cell("accuracy", ".2e" if r["dtype"] == "float32" else ".6f", 10)
        print(f"{r['config']:37s} {r['batch']:6d} {cell('images_per_s', '.1f', 10)} {cell('ms_per_image', '.2f', 9)} "
              f"{cell('gflop_s', '.1f', 9)} {cell('of_matmul', '.1%', 9)} {cell('compile_s', '.2f', 9)} "
              f"{cell('ratio', '.2f', 7)}{'x' if r.get('ratio') is not None else ' '} {accuracy}")
    print(f"of matmul: against float32 {facts['of_matmul_against_tflop_s']['float32']:.3g}, bfloat16 "
          f"{facts['of_matmul_against_tflop_s']['bfloat16']:.3g} TFLOP/s; accuracy over {facts['accuracy_images']} images: "
          "float32, worst max|diff| / max|token| against onnxruntime; bfloat16, worst CLS cosine")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="dinov2-s14", help="registry name or ONNX path")
    parser.add_argument("--images", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--batch-sizes", default="1,4,16")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    parser.add_argument("--out", default="runs/bench_extractor.json")
    parser.add_argument("--jax", action="store_true", help="also time F's JAX twin (model only)")
    parser.add_argument("--jax-batch-sizes", default=None,
                        help="batch sizes of the JAX twin (default: 64,256,1024,4096 on an accelerator, else 1,4,16)")
    parser.add_argument("--dtypes", default="float32,bfloat16", help="the JAX twin's dtypes")
    parser.add_argument("--float32-max-batch", type=int, default=1024,
                        help="largest batch the JAX twin runs in float32 (slow products, ~40 s to compile a size on a GPU)")
    parser.add_argument("--attention", default="auto", choices=("auto", "xla", "cudnn"),
                        help="the JAX twin's attention (auto: cuDNN's for bfloat16 on an NVIDIA GPU, else XLA's)")
    parser.add_argument("--target-s", type=float, default=0.25,
                        help="seconds of back-to-back calls that one JAX timing lasts (about)")
    parser.add_argument("--matmul-size", type=int, default=None,
                        help="side of the matmul whose rate is measured (default: 8192 on an accelerator, else 1024)")
    parser.add_argument("--onnx-max-batch", type=int, default=64,
                        help="largest batch onnxruntime runs beside the JAX twin (CPU time grows with it)")
    args = parser.parse_args(argv)

    import onnxruntime as ort

    from oneshot.extractor import Extractor, load_extractor, preprocess
    from oneshot.io import write_json
    from oneshot.provenance import cpu_model

    t0 = time.perf_counter()
    base = load_extractor(args.model, threads=args.threads)
    load_s = time.perf_counter() - t0
    images = workload(args.images)
    sizes = [int(b) for b in args.batch_sizes.split(",")]

    t0 = time.perf_counter()
    for img in images:
        preprocess(img, base.input_size)
    preprocess_ms = 1e3 * (time.perf_counter() - t0) / len(images)

    extractors = {}
    for b in sizes:
        ex = Extractor(base.path, dataclasses.replace(base.config, batch_size=b), base.spec, base.sha256)
        ex(images[: min(b, len(images))])  # warm-up
        extractors[b] = ex
    image_by_image(base.session, base.input_name, base.output_name, images[:1], base.input_size)

    best = {"image-by-image": np.inf, **{b: np.inf for b in sizes}}
    reference = None
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        reference = image_by_image(base.session, base.input_name, base.output_name, images, base.input_size)
        best["image-by-image"] = min(best["image-by-image"], time.perf_counter() - t0)
        for b, ex in extractors.items():
            t0 = time.perf_counter()
            feats = ex(images)
            best[b] = min(best[b], time.perf_counter() - t0)
            np.testing.assert_allclose(feats, reference, rtol=0, atol=1e-4)

    baseline = len(images) / best["image-by-image"]
    rows = [{"config": "image by image (paper loop)", "batch": 1, "images_per_s": baseline,
             "s_per_image": 1 / baseline, "ratio": 1.0}]
    for b in sizes:
        ips = len(images) / best[b]
        rows.append({"config": f"Extractor batch {b}", "batch": b, "images_per_s": ips, "s_per_image": 1 / ips,
                     "ratio": ips / baseline})

    info = {
        "model": args.model,
        "model_sha256": base.sha256,
        "onnxruntime": ort.__version__,
        "providers": base.session.get_providers(),
        "threads": base.threads,
        "cpu": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "images": len(images),
        "image_shape": list(images[0].shape),
        "repeats": args.repeats,
        "load_s": load_s,
        "preprocess_ms_per_image": preprocess_ms,
    }
    print(f"feature extractor {args.model} on CPU, onnxruntime {ort.__version__}, {base.threads} threads, "
          f"{len(images)} images {images[0].shape[1]}x{images[0].shape[0]}, best of {args.repeats} "
          f"(load avg {info['load_avg_1min']:.1f})")
    print(f"load (cut cached or made, hash, session) {load_s:.2f} s; preprocessing {preprocess_ms:.2f} ms/image")
    print(f"{'configuration':30s} {'images/s':>9s} {'s/image':>8s} {'vs loop':>8s}")
    for r in rows:
        print(f"{r['config']:30s} {r['images_per_s']:9.2f} {r['s_per_image']:8.3f} {r['ratio']:7.2f}x")
    result = {"info": info, "rows": rows}
    if args.jax:
        blob = np.stack([preprocess(img, base.input_size) for img in images])
        result["jax_rows"], result["jax"] = jax_rows(base, blob, args)
        print_jax(result["jax_rows"], result["jax"])
    write_json(args.out, result)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
