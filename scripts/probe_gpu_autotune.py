"""Probe: what XLA's GPU autotuning costs in compile time and gives in run time, for F in JAX and for
the games, in one run (the two settings in two child processes, since XLA_FLAGS is read once a process).

Each child, with XLA's default autotuning or with ``--xla_gpu_autotune_level=0``: F in JAX (float32, as
the benchmark runs it) on a DINOv2-S/14-shaped ViT with random weights (written by
``tests.tiny_vit.write_tiny_vit``), its first batch of 16 (compile) and three more (run); then the
games of ``scripts.bench_trials.learning_curve_compiles``' layout over one pair count (compile, then
run). The parent prints a table of both, the ratios, and how far the two settings' features and
answers are apart, and writes JSON.

    python -m scripts.probe_gpu_autotune [--out runs/bench/gpu_autotune.json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETTINGS = {"default": "", "autotune 0": "--xla_gpu_autotune_level=0"}


def child(model: str, out: str) -> None:
    import jax
    import numpy as np

    from eval import trials
    from oneshot.compilation import CompileCounter
    from oneshot.extractor import load_extractor
    from scripts.bench_trials import synthetic_pool

    ex = load_extractor(model, backend="jax", dtype="float32", pool=8, relative=True)
    images = list(np.random.default_rng(0).integers(0, 256, (16, 224, 224, 3), dtype=np.uint8))
    with CompileCounter() as c:
        t0 = time.perf_counter()
        first = np.asarray(ex(images))
        f_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(3):
        np.asarray(ex(images))
    f_run = (time.perf_counter() - t0) / 3
    pool, generator = synthetic_pool(240, key_dim=6144)
    games = trials.draw_games(pool, 128, 100, 12, seed=3)
    methods = {"paper": trials.memory_method(trials.paper_config(6144)), **trials.baseline_methods(),
               "mlp": trials.mlp_method(steps=50)}
    with CompileCounter() as g:
        t0 = time.perf_counter()
        res = trials.evaluate(games, methods, [100], generator, taught=False)
        g_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    trials.evaluate(games, methods, [100], generator, taught=False)
    g_run = time.perf_counter() - t0
    np.savez(out + ".npz", features=first, **{m: np.asarray(v["nmae8"]) for m, v in res["novel"].items()})
    Path(out).write_text(json.dumps({
        "device": str(jax.devices()[0]), "F_first_batch_s": f_first, "F_compile_s": c.seconds, "F_run_s": f_run,
        "games_first_s": g_first, "games_compile_s": g.seconds, "games_programs": g.compiled, "games_run_s": g_run}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scripts.probe_gpu_autotune", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/bench/gpu_autotune.json")
    ap.add_argument("--child", nargs=2, metavar=("MODEL", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(*a.child)
        return 0
    import numpy as np

    from oneshot import io
    from scripts.benchutil import machine, print_table
    from tests.tiny_vit import write_tiny_vit

    tmp = Path(tempfile.mkdtemp())
    model = tmp / "vit-s14-random.onnx"
    write_tiny_vit(str(model), "dinov2", patch=14, width=384, depth=12, heads=6, mlp=1536, pos_grid=37)
    rows, arrays = [], {}
    for name, flags in SETTINGS.items():
        out = str(tmp / name.replace(" ", "_"))
        env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip(),
               "ONESHOT_COMPILATION_CACHE": "0"}
        subprocess.run([sys.executable, "-m", "scripts.probe_gpu_autotune", "--child", str(model), out], env=env,
                       check=True)
        rows.append({"setting": name, "xla_flags": flags, **json.loads(Path(out).read_text())})
        arrays[name] = dict(np.load(out + ".npz"))
    a0, a1 = arrays.values()
    scale = float(np.abs(a0["features"]).max())
    diff = {"features_rel": float(np.abs(a0["features"] - a1["features"]).max() / scale),
            **{f"nmae8_{m}": float(np.abs(a0[m] - a1[m]).max()) for m in a0 if m != "features"}}
    print_table(rows, ["setting", "F_first_batch_s", "F_compile_s", "F_run_s", "games_first_s", "games_compile_s",
                       "games_programs", "games_run_s"])
    print("apart:", json.dumps(diff))
    ratio = {k: rows[1][k] / rows[0][k] for k in ("F_first_batch_s", "F_run_s", "games_first_s", "games_run_s")}
    print("autotune 0 / default:", json.dumps({k: round(v, 3) for k, v in ratio.items()}))
    io.write_json(a.out, {"machine": machine(), "rows": rows, "apart": diff, "ratio": ratio})
    return 0


if __name__ == "__main__":
    sys.exit(main())
