"""Probe: what XLA's GPU autotuning and compiling the games' programs side by side
(``oneshot.compilation.compile_together``) cost and give, for F in JAX and for the games, in one run.

Each setting runs in a child process of its own (``XLA_FLAGS`` is read once a process, and a process
compiles each program once): XLA's default autotuning or ``--xla_gpu_autotune_level=0``, times
``ONESHOT_COMPILE_THREADS`` 1 (one program at a time) or ``--threads`` (default 8). A child times F in
JAX (float32, as the benchmark runs it) on a DINOv2-S/14-shaped ViT with random weights (written by
``tests.tiny_vit.write_tiny_vit``): its first batch of 16 (compile) and three more (run); F's time does
not depend on the threads, so only the one-thread children run it. Then the games the benchmark's
held-out stage plays on one head (``eval.benchmark_run.head_methods`` with the default's option set,
and the MLP), on synthetic pools of the two key sizes of the benchmark's heads (6,144: the 4x4 grid;
24,576: the 8x8 grid), 128 games of 100 pairs at 2 counts: the first call (compile and run) and a second
(run). The parent prints a table, the ratios to the default setting, and how far the settings' features
and answers are apart, and writes JSON.

    python -m scripts.probe_gpu_autotune [--threads 8] [--key-sizes 6144 24576] [--out runs/bench/gpu_autotune.json]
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

AUTOTUNE = {"default": "", "autotune 0": "--xla_gpu_autotune_level=0"}
KEY_SIZES = (6144, 24576)


def child(model: str, out: str, with_f: bool, key_sizes=KEY_SIZES) -> None:
    import jax
    import numpy as np

    from eval import trials
    from eval.benchmark_run import head_methods
    from oneshot.compilation import CompileCounter
    from scripts.bench_trials import synthetic_pool

    row, arrays = {"device": str(jax.devices()[0])}, {}
    if with_f:
        from oneshot.extractor import load_extractor

        ex = load_extractor(model, backend="jax", dtype="float32", pool=8, relative=True)
        images = list(np.random.default_rng(0).integers(0, 256, (16, 224, 224, 3), dtype=np.uint8))
        with CompileCounter() as c:
            t0 = time.perf_counter()
            arrays["features"] = np.asarray(ex(images))
            row.update(F_first_batch_s=time.perf_counter() - t0, F_compile_s=c.seconds)
        t0 = time.perf_counter()
        for _ in range(3):
            np.asarray(ex(images))
        row["F_run_s"] = (time.perf_counter() - t0) / 3
    first = run = compile_s = 0.0
    programs = 0
    for n in key_sizes:
        pool, generator = synthetic_pool(240, key_dim=n)
        games = trials.draw_games(pool, 128, 100, 12, seed=3)
        methods = {**head_methods(n, trials.candidate_configs(n)["cosine_t0.01"]), "mlp": trials.mlp_method(steps=100)}
        with CompileCounter() as g:
            t0 = time.perf_counter()
            res = trials.evaluate(games, methods, [10, 100], generator, taught=True)
            first += time.perf_counter() - t0
        compile_s, programs = compile_s + g.seconds, programs + g.compiled
        t0 = time.perf_counter()
        trials.evaluate(games, methods, [10, 100], generator, taught=True)
        run += time.perf_counter() - t0
        arrays.update({f"{n}/{m}": np.asarray(v["nmae8"]) for m, v in res["novel"].items()})
    np.savez(out + ".npz", **arrays)
    row.update(games_first_s=first, games_compile_s=compile_s, games_programs=programs, games_run_s=run)
    Path(out).write_text(json.dumps(row))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scripts.probe_gpu_autotune", description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=8, help="compile threads of the side-by-side settings")
    ap.add_argument("--out", default="runs/bench/gpu_autotune.json")
    ap.add_argument("--key-sizes", type=int, nargs="+", default=list(KEY_SIZES), help="feature sizes of the games' pools")
    ap.add_argument("--child", nargs=3, metavar=("MODEL", "OUT", "WITH_F"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(a.child[0], a.child[1], a.child[2] == "1", a.key_sizes)
        return 0
    import numpy as np

    from oneshot import io
    from scripts.benchutil import machine, print_table
    from tests.tiny_vit import write_tiny_vit

    tmp = Path(tempfile.mkdtemp())
    model = tmp / "vit-s14-random.onnx"
    write_tiny_vit(str(model), "dinov2", patch=14, width=384, depth=12, heads=6, mlp=1536, pos_grid=37)
    rows, arrays = [], {}
    for name, flags in AUTOTUNE.items():
        for threads in (1, a.threads):
            setting = f"{name}, {threads} thread{'s' * (threads > 1)}"
            out = str(tmp / f"{len(rows)}")
            env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip(),
                   "ONESHOT_COMPILATION_CACHE": "0", "ONESHOT_COMPILE_THREADS": str(threads)}
            subprocess.run([sys.executable, "-m", "scripts.probe_gpu_autotune", "--child", str(model), out,
                            str(int(threads == 1)), "--key-sizes", *map(str, a.key_sizes)], env=env, check=True)
            rows.append({"setting": setting, "xla_flags": flags, "threads": threads, **json.loads(Path(out).read_text())})
            arrays[setting] = dict(np.load(out + ".npz"))
            print(json.dumps(rows[-1]), flush=True)
    base = arrays[rows[0]["setting"]]
    apart = {}
    for r in rows[1:]:
        other = arrays[r["setting"]]
        apart[r["setting"]] = {k: float(np.abs(base[k] - other[k]).max() / (np.abs(base[k]).max() if k == "features" else 1))
                               for k in base if k in other}
    print_table(rows, ["setting", "F_first_batch_s", "F_compile_s", "F_run_s", "games_first_s", "games_compile_s",
                       "games_programs", "games_run_s"])
    print("largest difference from the default setting (features: relative to the largest; NMAE8: absolute):")
    print(json.dumps({s: max(d.values()) for s, d in apart.items()}))
    ratio = {r["setting"]: {k: r[k] / rows[0][k] for k in ("F_first_batch_s", "F_run_s", "games_first_s", "games_run_s")
                            if k in r and k in rows[0]} for r in rows[1:]}
    print("ratio to the default setting:", json.dumps({s: {k: round(v, 3) for k, v in d.items()} for s, d in ratio.items()}))
    io.write_json(a.out, {"machine": machine(), "rows": rows, "apart": apart, "ratio": ratio})
    return 0


if __name__ == "__main__":
    sys.exit(main())
