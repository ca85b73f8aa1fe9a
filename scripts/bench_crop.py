"""Cost per image of each view of F: the whole eye image, the examiner's crop against the empty
room (finding the person, cropping, then F on the crop), and the keys ACQUIRE stores with
augmentation (the crop and its augmented copies, ``oneshot.augment``), in one run so that the
ratios share the machine's noise.

    python -m scripts.bench_crop [--images 32] [--repeats 3] [--out runs/bench/crop.json]

The images are the simulated world's eye images of the benchmark's poses under one training
condition (a bystander in half of them). Each configuration is timed over all images per repeat,
interleaved, and the best repeat is kept. There is nothing to compile (OpenCV and onnxruntime);
onnxruntime's first run is timed apart as its warm-up. Prints a table and writes JSON.
"""

from __future__ import annotations

import time

import numpy as np


def _images(n: int):
    """(images (n, 240, 320, 3), [(start, stop, empty room)] per condition): canonical poses under one
    training condition, then under the same with a bystander (``crowd``)."""
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.scene import CANONICAL_POSES, World, WorldConfig

    base = sample_conditions("train", 1, seed=0)[0]
    crowd = perturb(base, "crowd", np.random.default_rng(0))
    poses = np.resize(CANONICAL_POSES, (n, 10))
    half = n // 2
    with World(WorldConfig()) as world:
        images = np.concatenate([world.render(poses[:half], base), world.render(poses[half:], crowd)])
        parts = [(0, half, world.empty([base])[0]), (half, n, world.empty([crowd])[0])]
    return images, parts


def main(argv=None) -> None:
    from eval.views import CROP, CropHead, augmented_features, augmented_heads, crop_features
    from oneshot.augment import AugmentConfig, augmented_copies
    from oneshot import io
    from oneshot.extractor import load_extractor
    from oneshot.person import CropConfig, person_crop
    from scripts.benchutil import best_of, image_bench_args, machine, print_table

    a, out = image_bench_args(argv, "python -m scripts.bench_crop", __doc__, "runs/bench/crop.json")
    images, parts = _images(a.images)
    f = load_extractor()
    t = time.perf_counter()
    f.heads(list(images[:1]), [(4, True)])
    warm_up = time.perf_counter() - t
    head = {"crop_pool4_relative": CropHead(4, True)}
    plain = CropConfig()  # the crop view's crop before it kept its front person's colours
    config = AugmentConfig()  # ACQUIRE's copies of a taught crop (oneshot.augment)
    copies = augmented_heads(head, config)
    crops = [person_crop(im, bg, CROP) for i0, i1, bg in parts for im in images[i0:i1]]
    runs = {
        "F on the whole image (baseline)": lambda: f.heads(list(images), [(4, True)]),
        "find and crop the examiner": lambda: [person_crop(im, bg, CROP) for i0, i1, bg in parts
                                               for im in images[i0:i1]],
        "find and crop, without the front person's colours (before version 4)": lambda: [
            person_crop(im, bg, plain) for i0, i1, bg in parts for im in images[i0:i1]],
        "crop, then F on the crop": lambda: [crop_features(f, images[i0:i1], bg, head) for i0, i1, bg in parts],
        f"make the {config.copies} augmented copies of each crop": lambda: augmented_copies(crops, config),
        f"ACQUIRE's keys with augmentation: crop, F on the crop and on its {config.copies} copies": lambda: [
            (crop_features(f, images[i0:i1], bg, head), augmented_features(f, images[i0:i1], bg, copies))
            for i0, i1, bg in parts],
    }
    best = best_of(runs, a.repeats)
    base = best["F on the whole image (baseline)"]
    rows = [{"view": k, "ms per image": f"{1e3 * v / len(images):.2f}", "ratio to baseline": f"{v / base:.3f}"}
            for k, v in best.items()]
    print(f"{len(images)} eye images 320x240 (half with a bystander), best of {a.repeats}; "
          f"onnxruntime warm-up {warm_up:.2f} s")
    print_table(rows, ["view", "ms per image", "ratio to baseline"])
    io.write_json(out, {"machine": machine(), "images": len(images), "repeats": a.repeats, "warm_up_s": warm_up,
                        "seconds": best, "ms_per_image": {k: 1e3 * v / len(images) for k, v in best.items()}})


if __name__ == "__main__":
    main()
