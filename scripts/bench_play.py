"""Benchmark of ``oneshot play --sim``: latency camera frame -> joint command, frames/s of each agent.

Runs the scripted session twice in one process: with the real ONNX F (DINOv2-S/14) and with the
pixel stand-in F as the baseline (the system's own overhead). ``--view`` adds a third run: DINOv2
with the live view served (``eval.live_view``, on a free port, nobody polling: the view agent's own
rendering and encoding is what it costs). Prints a table, writes JSON.

    python -m scripts.bench_play [--pairs 2] [--view] [--out runs/bench_play]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--pairs", type=int, default=2)
    p.add_argument("--use-poses", type=int, default=2)
    p.add_argument("--view", action="store_true", help="also a run with the live view on")
    p.add_argument("--out", default="runs/bench_play")
    args = p.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from eval.game import ensure_dataset, ensure_generator
    from eval.play import PlaySpec, pixel_features, run_sim
    from oneshot.io import write_json
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    path, _ = ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)
    g, _ = ensure_generator(path, progress=False)
    spec = PlaySpec(pairs=args.pairs, use_poses=args.use_poses, hold_s=1.5, seconds=90, gif_fps=0.0)
    results = {}
    runs = [("pixels (baseline)", pixel_features, False), ("dinov2-s14", None, False)]
    runs += [("dinov2-s14 + view", None, True)] if args.view else []
    for name, ex, with_view in runs:
        view = None
        if with_view:
            from eval.live_view import ViewServer

            view = ViewServer(0)
        try:
            with tempfile.TemporaryDirectory() as tmp:
                s = run_sim(spec, Path(tmp), g, extractor=ex, log=lambda *a: None, view=view)
        finally:
            if view is not None:
                view.close()
        lat = np.asarray(s["latency_s"][1:] or [np.nan])
        results[name] = {"latency_median_ms": float(np.median(lat) * 1e3),
                         "latency_p95_ms": float(np.percentile(lat, 95) * 1e3), "commands": len(lat),
                         "steps_per_s": {a: v["steps_per_s"] for a, v in s["agents"].items()},
                         "mean_step_ms": {a: (v["mean_step_s"] or 0) * 1e3 for a, v in s["agents"].items()},
                         "pairs": s["pairs"], "answers": s["answers"], "use_nmae8_mean": s.get("use_nmae8_mean")}
    agents = list(next(iter(results.values()))["steps_per_s"])
    print(f"{'F':<20}{'lat med ms':>11}{'lat p95 ms':>11}" + "".join(f"{a[:10]:>12}" for a in agents))
    for name, r in results.items():
        print(f"{name:<20}{r['latency_median_ms']:>11.1f}{r['latency_p95_ms']:>11.1f}"
              + "".join(f"{(r['steps_per_s'][a] or 0):>12.1f}" for a in agents))
    base, dino = results["pixels (baseline)"], results["dinov2-s14"]
    print(f"latency ratio dinov2/pixels: {dino['latency_median_ms'] / base['latency_median_ms']:.1f}x "
          "(agent columns: steps per second; latency excludes the first, compiling, command)")
    write_json(Path(args.out) / "bench_play.json", {"spec": vars(args), "results": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
