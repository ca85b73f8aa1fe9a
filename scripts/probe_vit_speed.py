"""Probe of a way to speed up F's bfloat16 ViT on a GPU (the DINOv2-S/14 weights): images/s at batches
1,024 and 4,096 (``BATCHES=...`` for others) of the network as it is (the baseline, in the same
process), of the tanh form of GELU (``ViTSpec.gelu``), and with ``--previous PATH`` of another copy of
``oneshot/extractor/jax_vit.py`` (e.g. ``git show HEAD~1:oneshot/extractor/jax_vit.py``), each
compiled apart (its own column), then timed interleaved: the median of 5 timings of back-to-back
calls lasting ~0.3 s each. Beside each, the worst CLS cosine against the float32 network on the same
16 pixel blobs. Under other XLA flags, one process each:

    OUT=runs python scripts/probe_vit_speed.py default
    XLA_FLAGS=--xla_gpu_enable_cublaslt=true OUT=runs python scripts/probe_vit_speed.py cublaslt

``--model PATH`` times another ONNX ViT (e.g. the DINOv2 graph with random weights, when the real one
cannot travel); ``VARIANTS=base,previous`` picks the variants. What was measured with it:
``docs/bench/vitspeed_h100_variants.txt`` (a profile and three ways not kept) and
``docs/bench/vitspeed_h100_fold.txt`` (q, k, v from three products with two biases left out and the
per-channel affines folded into the products, kept: 1.10x on an H100).

Prints a table and writes ``$OUT/vitspeed_<tag>.json`` (``XLA_FLAGS`` recorded).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

BATCHES = tuple(int(b) for b in os.environ.get("BATCHES", "1024,4096").split(","))


def _previous(path: str):
    """``tokens_fn`` of another copy of ``oneshot/extractor/jax_vit.py`` (the baseline ``previous``)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("oneshot.extractor._jax_vit_previous", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # flax's dataclasses look their module up there
    spec.loader.exec_module(module)
    return module.tokens_fn


def _cosine(a: np.ndarray, r: np.ndarray) -> float:
    """The worst row cosine of a against r."""
    return float(((a * r).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(r, axis=1)).min())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python scripts/probe_vit_speed.py", description=__doc__.splitlines()[0])
    p.add_argument("tag", nargs="?", default="default", help="names the JSON written (default: default)")
    p.add_argument("--model", default=None, help="another ONNX ViT to time (default: the DINOv2-S/14 cut)")
    p.add_argument("--dtype", default="bfloat16", choices=("bfloat16", "float32"), help="the network's dtype (default bfloat16)")
    p.add_argument("--previous", default=None, metavar="PATH",
                   help="another copy of oneshot/extractor/jax_vit.py (e.g. from git show) timed as the variant 'previous'")
    a = p.parse_args(argv)
    tag, model = a.tag, a.model

    import jax
    import jax.numpy as jnp

    from oneshot.extractor.jax_vit import tokens_fn
    from oneshot.extractor.onnx_vit import read_vit
    from oneshot.extractor.session import load_extractor
    from scripts.bench_extractor import _time

    if model is None:
        base = load_extractor("dinov2-s14")
        spec, params = read_vit(base.path, base.output_name)
    else:
        spec, params = read_vit(model, None)
    params = jax.device_put(params)
    x16 = np.random.default_rng(0).normal(size=(16, 3, 224, 224)).astype(np.float32)
    reference = np.asarray(tokens_fn(spec, "float32", "xla")(params, jnp.asarray(x16)))[:, 0].astype(np.float64)
    variants = {"base": spec, "tanh": dataclasses.replace(spec, gelu="tanh")}
    if a.previous:
        variants["previous"] = spec
        previous_fn = _previous(a.previous)
    variants = {n: v for n, v in variants.items() if n in os.environ.get("VARIANTS", ",".join(variants)).split(",")}
    runs = {}
    for b in BATCHES:
        x = jnp.asarray(np.tile(x16, (-(-b // 16), 1, 1, 1))[:b])
        for name, sp in variants.items():
            t0 = time.perf_counter()
            make = previous_fn if name == "previous" else tokens_fn
            compiled = make(sp, a.dtype, "auto").lower(params, x).compile()
            cls = np.asarray(compiled(params, x)[:16, 0], np.float64)
            timing, _ = _time(compiled, params, x, target_s=0.3)
            compile_s = time.perf_counter() - t0
            runs[(name, b)] = {"timing": timing, "times": [], "compile_s": compile_s,
                               "cls_cos_vs_f32": _cosine(cls, reference[: len(cls)])}
    for _ in range(5):
        for r in runs.values():
            r["times"].append(r["timing"]())
    rows = []
    print(f"{'tag':10s} {'variant':7s} {'batch':>5s} {'images/s':>9s} {'compile s':>9s} {'CLS cos':>9s}")
    for (name, b), r in runs.items():
        ips = b / float(np.median(r["times"]))
        rows.append({"variant": name, "batch": b, "images_per_s": ips, "compile_s": r["compile_s"],
                     "cls_cos_vs_f32": r["cls_cos_vs_f32"]})
        print(f"{tag:10s} {name:7s} {b:5d} {ips:9.1f} {r['compile_s']:9.1f} {r['cls_cos_vs_f32']:9.6f}")
    out = Path(os.environ.get("OUT", "runs"))
    out.mkdir(parents=True, exist_ok=True)
    result = {"tag": tag, "model": model or "dinov2-s14", "dtype": a.dtype, "xla_flags": os.environ.get("XLA_FLAGS", ""),
              "device": str(jax.devices()[0].device_kind), "rows": rows}
    (out / f"vitspeed_{tag}.json").write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
