"""Benchmark of ``oneshot play --sim``: latency camera frame -> joint command, frames/s of each agent.

Runs the scripted session several times in one process: with the pixel stand-in F (the system's own
overhead), with the project's default (DINOv2-S/14 on the examiner's crop found against the empty
room, ``eval.defaults.HEAD`` and ``MEMORY``, its nuisance directions removed), the same with raw keys and with the whole image's default (``WHOLE_IMAGE_HEAD``
and ``WHOLE_IMAGE_MEMORY``: the same F on the whole eye image, the live default until version 6 of
the benchmark), so that the crop's cost is a ratio measured on the same machine at the same time.
``--rounds N`` plays the two DINOv2 sessions N times, interleaved, and reports each one's median
over rounds. ``--view`` adds a run of the default with the live view served (``eval.live_view``, on
a free port, its page open in headless Chromium where there is one, which polls it as a person's
browser does). Prints a table, writes JSON.

    python -m scripts.bench_play [--pairs 2] [--rounds 1] [--view] [--out runs/bench_play]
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
    p.add_argument("--rounds", type=int, default=1, help="sessions of each DINOv2 set-up, interleaved")
    p.add_argument("--view", action="store_true", help="also a run with the live view on")
    p.add_argument("--out", default="runs/bench_play")
    args = p.parse_args(argv)
    if args.rounds < 1:
        raise SystemExit(f"error: --rounds {args.rounds}: expected >= 1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from eval import defaults, session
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
    crop = session.load_perception(head=defaults.HEAD)  # with the default's nuisance directions removed
    raw = session.load_perception(head=defaults.HEAD, nuisance="none")
    whole = session.load_perception(head=defaults.WHOLE_IMAGE_HEAD)
    # (name, F, memory options, live view, the summary's group)
    runs = [("pixels (baseline)", pixel_features, defaults.MEMORY, False, None)]
    for r in range(args.rounds):
        tag = f" #{r + 1}" if args.rounds > 1 else ""
        runs += [(f"dinov2-s14{tag}", crop, defaults.MEMORY, False, "default (crop)"),
                 (f"dinov2-s14 crop raw keys{tag}", raw, defaults.MEMORY, False, "crop, raw keys"),
                 (f"dinov2-s14 whole image{tag}", whole, defaults.WHOLE_IMAGE_MEMORY, False, "whole image")]
    runs += [("dinov2-s14 + view", crop, defaults.MEMORY, True, None)] if args.view else []
    grouped = {"default (crop)": [], "crop, raw keys": [], "whole image": []}
    for name, ex, options, with_view, group in runs:
        view = None
        if with_view:
            from eval.live_view import ViewServer

            view = ViewServer(0)
            browser = _browser(view.url)
        try:
            with tempfile.TemporaryDirectory() as tmp:
                s = run_sim(spec, Path(tmp), g, extractor=ex, log=lambda *a: None, view=view, options=options)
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
                         "head": getattr(ex, "record", {}).get("head"), "options": options,
                         "nuisance": (getattr(ex, "record", {}).get("nuisance") or {}).get("name"), "view": with_view,
                         "browser_polling": view is not None and browser is not None, "cpu": cpu_model(),
                         "pairs": s["pairs"], "answers": s["answers"], "use_nmae8_mean": s.get("use_nmae8_mean")}
        if group is not None:
            grouped[group].append(results[name]["latency_median_ms"])
    agents = list(next(iter(results.values()))["steps_per_s"])
    print(f"{'F':<28}{'lat med ms':>11}{'lat p95 ms':>11}" + "".join(f"{a[:10]:>12}" for a in agents))
    for name, r in results.items():
        print(f"{name:<28}{r['latency_median_ms']:>11.1f}{r['latency_p95_ms']:>11.1f}"
              + "".join(f"{(r['steps_per_s'][a] or 0):>12.1f}" for a in agents))
    summary = {group: float(np.median(ms)) for group, ms in grouped.items()}
    summary["crop / whole image"] = summary["default (crop)"] / summary["whole image"]
    summary["nuisance removed / raw keys"] = summary["default (crop)"] / summary["crop, raw keys"]
    base = results["pixels (baseline)"]["latency_median_ms"]
    print(f"median over {args.rounds} round(s): the default (crop) {summary['default (crop)']:.1f} ms, the whole "
          f"image {summary['whole image']:.1f} ms: {summary['crop / whole image']:.2f}x; the crop with raw keys "
          f"{summary['crop, raw keys']:.1f} ms ({summary['nuisance removed / raw keys']:.2f}x); the pixel stand-in {base:.1f} ms "
          "(agent columns: steps per second; latency excludes the first, compiling, command)")
    write_json(Path(args.out) / "bench_play.json", {"spec": vars(args), "results": results, "summary": summary,
                                                       "run": run_info()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
