"""How often the crop view finds the examiner, judged against the simulator's true silhouette.

    python -m scripts.crop_quality [--conditions 24] [--poses 4] [--split train] [--camouflage]
        [--out runs/crop_quality.json] [--sheet runs/camouflage_sheet.png]

For each crop setting it renders ``--conditions`` base conditions of a split at every level of
change (``--poses`` random legal poses each), finds the examiner as the robot does
(``oneshot.person.person_mask``: the largest figure that differs from the empty room, with or
without its parts joined) and compares the chosen figure with the examiner's pixels in MuJoCo's
segmentation rendering (``World.examiner_masks``). It prints, per level, the share of images where
the figure holds less than half the examiner (*missed*), the mean recall (examiner's pixels found)
and the mean precision (the figure's pixels that are the examiner: a bystander touching them lowers
it), and writes JSON. Settings are chosen on ``--split train``; the test split is a check only.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

LEVELS = ("same", "mild", "strong", "stranger", "crowd")


VERSION_4 = "the front person's colours (0.1, half; the crop view's in version 4)"
VERSION_5 = "and the weak threshold 12 (the crop view's since version 5)"
"""The settings' names of the crop view in versions 4 and 5 (``--sheet`` draws the two)."""


def settings() -> dict:
    from oneshot.person import CropConfig

    version_5 = CropConfig(weak=12, colours=0.1, colour_share=0.5, colours_from="front")
    return {"largest figure (join 0)": CropConfig(join=0), "parts joined (join 21)": CropConfig(),
            "parts joined, people parted (split 0.25)": CropConfig(split=0.25),
            "parts joined, people parted (split 0.4)": CropConfig(split=0.4),
            VERSION_4: CropConfig(colours=0.1, colour_share=0.5, colours_from="front"),
            VERSION_5: version_5,
            **{f"and the front body parted ({d:g})": dataclasses.replace(version_5, split=d, split_front=True)
               for d in (0.3, 0.4)}}


def run(split: str, n_conditions: int, per_condition: int, seed: int, log=print, camouflage: bool = False) -> dict:
    from eval.crop_pictures import figure_quality
    from robots.examiner.conditions import camouflaged, perturb, sample_conditions
    from robots.icub import constants as C
    from robots.scene import World, WorldConfig

    configs = settings()
    bases = sample_conditions(split, n_conditions, seed=seed)
    bases = [camouflaged(b) for b in bases] if camouflage else bases
    rng = np.random.default_rng([seed, 1])
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    rows = {}
    with World(WorldConfig()) as world:
        for lv in LEVELS:
            t = time.perf_counter()
            conds = [b if lv == "same" else perturb(b, lv, np.random.default_rng([seed, 5, i]))
                     for i, b in enumerate(bases)]
            poses = rng.uniform(lo, hi, (len(conds) * per_condition, 10))
            got = figure_quality(world, poses, conds, configs, per_condition)
            rows[lv] = {name: {"missed": float(np.mean(q["recall"] < 0.5)), "recall": float(q["recall"].mean()),
                               "precision": float(q["precision"].mean()), "images": int(len(q["recall"]))}
                        for name, q in got.items()}
            log(f"{lv}: {len(poses)} images, {time.perf_counter() - t:.1f} s")
    return {"split": split, "conditions": n_conditions, "poses_per_condition": per_condition, "seed": seed,
            "camouflage": camouflage,
            "settings": {n: c.describe() for n, c in configs.items()}, "levels": rows}


def table(result: dict) -> str:
    names = list(result["settings"])
    lines = [f"{result['split']} split, {result['conditions']} conditions x {result['poses_per_condition']} poses "
             "per level: missed % / recall / precision",
             "| level | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for lv, row in result["levels"].items():
        cells = [f"{100 * row[n]['missed']:.1f} / {row[n]['recall']:.3f} / {row[n]['precision']:.3f}" for n in names]
        lines.append(f"| {lv} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> None:
    from oneshot import io

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("train", "test"), default="train")
    ap.add_argument("--conditions", type=int, default=24)
    ap.add_argument("--poses", type=int, default=4, help="poses per condition and level")
    ap.add_argument("--seed", type=int, default=123)
    ap.add_argument("--camouflage", action="store_true", help="each person's shirt in their wall's colour")
    ap.add_argument("--out", default="runs/crop_quality.json")
    ap.add_argument("--sheet", default=None, help="PNG: the crop view of versions 4 and 5 side by side")
    a = ap.parse_args(argv)
    out = io.check_output_file(a.out, "--out")
    result = run(a.split, a.conditions, a.poses, a.seed, camouflage=a.camouflage)
    print(table(result))
    io.write_json(out, result)
    print(f"wrote {out}")
    if a.sheet:
        print(f"wrote {sheet(a.split, a.seed, a.camouflage, a.sheet)}")


def sheet(split: str, seed: int, camouflage: bool, path: str):
    """The crop view of versions 4 (left) and 5 (right) in the first four conditions at ``same``, the
    examiner copying one pose, written as a PNG."""
    import numpy as np

    from eval.crop_pictures import crop_sheet
    from oneshot import io
    from robots.examiner.conditions import camouflaged, sample_conditions
    from robots.scene import World, WorldConfig

    bases = sample_conditions(split, 4, seed=seed)
    bases = [camouflaged(b) for b in bases] if camouflage else bases
    both = [settings()[VERSION_4], settings()[VERSION_5]]
    pose = np.array([-40.0, 40.0, 0.0, 30.0, 0.0, -40.0, 40.0, 0.0, 30.0, 0.0])
    with World(WorldConfig()) as world:
        halves = [crop_sheet(world, pose, bases, [f"{split} {i}: {label}" for i in range(len(bases))], crop)
                  for crop, label in zip(both, ("version 4", "version 5 (weak 12)"))]
    return io.write_png(path, np.concatenate(halves, axis=1))


if __name__ == "__main__":
    main()
