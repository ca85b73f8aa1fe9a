"""Benchmark of ``oneshot play --sim``: latency camera frame -> joint command, frames/s of each agent.

Runs the scripted session twice in one process: with the real ONNX F (DINOv2-S/14) and with the
pixel stand-in F as the baseline (the system's own overhead). ``--view`` adds a third run: DINOv2
with the live view served (``eval.live_view``, on a free port, its page open in headless Chromium
where there is one, which polls it as a person's browser does). Prints a table, writes JSON.

    python -m scripts.bench_play [--pairs 2] [--view] [--out runs/bench_play]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np


def _browser(url: str):
    """Headless Chromium keeping the live view's page open (it polls four times a second), or None
    where there is no chromium (the view then serves nobody)."""
    import shutil
    import subprocess

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        return None
    return subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--disable-gpu", "--remote-debugging-port=0", url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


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
    from oneshot.provenance import cpu_model, run_info
    from train.dataset import DatasetConfig

    quick = DatasetConfig.quick()
    path, _ = ensure_dataset(progress=False, step_mm=quick.step_mm, samples=quick.samples)
    g, _ = ensure_generator(path, progress=False)
    spec = PlaySpec(pairs=args.pairs, use_poses=args.use_poses, hold_s=1.5, seconds=90, gif_fps=0.0)
    results = {}
    browser = None
    runs = [("pixels (baseline)", pixel_features, False), ("dinov2-s14", None, False)]
    runs += [("dinov2-s14 + view", None, True)] if args.view else []
    for name, ex, with_view in runs:
        view = None
        if with_view:
            from eval.live_view import ViewServer

            view = ViewServer(0)
            browser = _browser(view.url)
        try:
            with tempfile.TemporaryDirectory() as tmp:
                s = run_sim(spec, Path(tmp), g, extractor=ex, log=lambda *a: None, view=view)
        finally:
            if view is not None:
                view.close()
                if browser is not None:
                    browser.kill()
                    browser.wait()
        lat = np.asarray(s["latency_s"][1:] or [np.nan])
        results[name] = {"latency_median_ms": float(np.median(lat) * 1e3),
                         "latency_p95_ms": float(np.percentile(lat, 95) * 1e3), "commands": len(lat),
                         "steps_per_s": {a: v["steps_per_s"] for a, v in s["agents"].items()},
                         "mean_step_ms": {a: (v["mean_step_s"] or 0) * 1e3 for a, v in s["agents"].items()},
                         "view": with_view,
                         "browser_polling": view is not None and browser is not None, "cpu": cpu_model(),
                         "pairs": s["pairs"], "answers": s["answers"], "use_nmae8_mean": s.get("use_nmae8_mean")}
    agents = list(next(iter(results.values()))["steps_per_s"])
    print(f"{'F':<20}{'lat med ms':>11}{'lat p95 ms':>11}" + "".join(f"{a[:10]:>12}" for a in agents))
    for name, r in results.items():
        print(f"{name:<20}{r['latency_median_ms']:>11.1f}{r['latency_p95_ms']:>11.1f}"
              + "".join(f"{(r['steps_per_s'][a] or 0):>12.1f}" for a in agents))
    base, dino = results["pixels (baseline)"], results["dinov2-s14"]
    print(f"latency ratio dinov2/pixels: {dino['latency_median_ms'] / base['latency_median_ms']:.1f}x "
          "(agent columns: steps per second; latency excludes the first, compiling, command)")
    write_json(Path(args.out) / "bench_play.json", {"spec": vars(args), "results": results, "run": run_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
