"""Cost per image of the pose detector (``oneshot.pose``) against F, in one run so that the ratios
share the machine's noise.

    python -m scripts.bench_pose [--images 32] [--repeats 3] [--out runs/bench/pose.json]

The images are the simulated world's eye images of the canonical poses under one training
condition (a bystander in half of them). Timed, interleaved, best repeat kept: BlazePose with the
person's square from the empty room (the landmark model once an image), BlazePose with the square
from its own detector (both models), the landmark keys of the benchmark's pose view
(``eval.views.pose_features``: the detection plus the keys) and, as the baseline, F (DINOv2-S/14,
onnxruntime) on the whole image. Making the interpreters (loading the model files) and each path's
first image are timed apart: they are the cost a session pays once. Prints a table and writes JSON.
"""

from __future__ import annotations

import time


def main(argv=None) -> None:
    from eval.views import POSE_HEADS, pose_features
    from oneshot import io
    from oneshot.extractor import load_extractor
    from oneshot.pose.blazepose import PoseDetector
    from scripts.bench_crop import _images
    from scripts.benchutil import best_of, image_bench_args, machine, print_table

    a, out = image_bench_args(argv, "python -m scripts.bench_pose", __doc__, "runs/bench/pose.json")
    images, parts = _images(a.images)
    t = time.perf_counter()
    det = PoseDetector()
    load_s = time.perf_counter() - t
    f = load_extractor()
    runs = {
        "F on the whole image (baseline)": lambda: f.heads(list(images), [(4, True)]),
        "BlazePose, square from the empty room": lambda: [det(im, bg) for i0, i1, bg in parts for im in images[i0:i1]],
        "BlazePose, square from its detector": lambda: [det(im) for im in images],
        "landmark keys (pose view, empty room)": lambda: [pose_features(images[i0:i1], bg, POSE_HEADS)
                                                          for i0, i1, bg in parts],
    }
    single = {  # each path on the first image alone, timed apart: the runtimes' warm-up
        "F on the whole image (baseline)": lambda: f.heads(list(images[:1]), [(4, True)]),
        "BlazePose, square from the empty room": lambda: det(images[0], parts[0][2]),
        "BlazePose, square from its detector": lambda: det(images[0]),
        "landmark keys (pose view, empty room)": lambda: pose_features(images[:1], parts[0][2], POSE_HEADS),
    }
    first = {}
    for k, fn in single.items():
        t = time.perf_counter()
        fn()
        first[k] = time.perf_counter() - t
    best = best_of(runs, a.repeats)
    base = best["F on the whole image (baseline)"]
    rows = [{"path": k, "first image [ms]": f"{1e3 * first[k]:.1f}", "ms per image": f"{1e3 * v / len(images):.2f}",
             "ratio to baseline": f"{v / base:.3f}"} for k, v in best.items()]
    print(f"{len(images)} eye images 320x240 (half with a bystander), best of {a.repeats}; "
          f"loading BlazePose's two models {load_s:.2f} s")
    print_table(rows, ["path", "first image [ms]", "ms per image", "ratio to baseline"])
    io.write_json(out, {"machine": machine(), "images": len(images), "repeats": a.repeats, "load_s": load_s,
                        "first_s": first, "seconds": best,
                        "ms_per_image": {k: 1e3 * v / len(images) for k, v in best.items()},
                        "ratio_to_baseline": {k: v / base for k, v in best.items()}})


if __name__ == "__main__":
    main()
