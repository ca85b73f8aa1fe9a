"""How far the key of the crop the robot finds lies from the key of the examiner's true crop.

    python -m scripts.crop_keys [--conditions 48] [--poses 4] [--levels crowd same] [--split train]
        [--only SETTING ...] [--out runs/crop_keys.json] [--sheet runs/crop_keys.png]

For each crop setting it renders ``--conditions`` base conditions of a split at the levels asked
(``--poses`` random legal poses each), finds and crops the examiner as the robot does
(``oneshot.person.person_crop``), and compares the key F gives that crop (the default's head,
``eval.defaults.HEAD``) with the key of the crop cut from the examiner's true silhouette
(``World.examiner_masks``: the same framing and blanking, ``oneshot.person.crop_from_mask``). The
cosine between the two is 1 where finding the person lost nothing that F sees; a bystander's limb
or shoe in the crop, or a box stretched by them, lowers it even where it costs few pixels (which
``scripts.crop_quality``'s precision counts). It prints quantiles of the cosine per level and
setting, writes JSON, and with ``--sheet`` a PNG of the images where the first setting's key lies
farthest from the truth's: the eye image, the true crop, then each setting's crop, with the
cosines. Settings are chosen on ``--split train``; nothing here reads a test pool.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

QUANTILES = (0.02, 0.05, 0.1, 0.25, 0.5)


def settings() -> dict:
    """{name: CropConfig}; a name's part before the colon labels the sheet's tiles."""
    from eval.views import CROP

    return {"v6: the crop view (version 6)": CROP,
            **{f"front {d:g}: the front body parted ({d:g})": dataclasses.replace(CROP, split=d, split_front=True)
               for d in (0.3, 0.4)},
            **{f"colours {start}: both people's colour models, GrabCut from the {start} start": dataclasses.replace(
                CROP, part_colours=start) for start in ("nearest", "figure")},
            "floor: a hidden bystander's shoes left out": dataclasses.replace(CROP, floor_pieces=True),
            "both: shoes left out, colour models from the figure start": dataclasses.replace(
                CROP, floor_pieces=True, part_colours="figure")}


def run(split: str, n_conditions: int, per_condition: int, seed: int, levels, configs: dict, log=print) -> dict:
    """{"levels": {level: {setting: {"cosine": (N,), ...}}}, "images": {level: the renders}}."""
    from eval import defaults
    from eval.session import extractor_config
    from eval.views import CROP_HEADS, crop_heads
    from oneshot.errors import InputError
    from oneshot.extractor import load_extractor
    from oneshot.person import crop_from_mask, person_crop
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.icub import constants as C
    from robots.scene import World, WorldConfig

    extractor = load_extractor(extractor_config(defaults.HEAD))
    heads = {defaults.HEAD: CROP_HEADS[defaults.HEAD]}
    bases = sample_conditions(split, n_conditions, seed=seed)
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    out, kept = {}, {}
    with World(WorldConfig()) as world:
        for lv in levels:
            t = time.perf_counter()
            conds = [b if lv == "same" else perturb(b, lv, np.random.default_rng([seed, 5, i])) for i, b in enumerate(bases)]
            poses = np.random.default_rng([seed, 1]).uniform(lo, hi, (len(conds) * per_condition, 10))
            each = [c for c in conds for _ in range(per_condition)]
            eyes, truth, empties = world.render(poses, each), world.examiner_masks(poses, each), world.empty(conds)
            true_crops = [crop_from_mask(e, m, configs[next(iter(configs))]) for e, m in zip(eyes, truth)]
            ref = crop_heads(extractor, true_crops, heads)[defaults.HEAD]
            row, crops = {}, {}
            for name, cfg in configs.items():
                found = []
                for i, e in enumerate(eyes):
                    try:
                        found.append(person_crop(e, empties[i // per_condition], cfg, f"{lv} image {i}"))
                    except InputError:  # nobody found: the key is as far as it can be
                        found.append(None)
                ok = [c is not None for c in found]
                keys = np.zeros_like(ref)
                if any(ok):
                    keys[ok] = crop_heads(extractor, [c for c in found if c is not None], heads)[defaults.HEAD]
                norms = np.linalg.norm(keys, axis=1) * np.linalg.norm(ref, axis=1)
                cos = np.where(norms > 0, (keys * ref).sum(1) / np.maximum(norms, 1e-30), -1.0)
                row[name], crops[name] = cos, found
            out[lv] = row
            kept[lv] = (eyes, true_crops, crops)
            log(f"{lv}: {len(eyes)} images, {time.perf_counter() - t:.1f} s")
    return {"levels": out, "images": kept}


def summary(result: dict, configs: dict, head: str, split: str, n_conditions: int, per_condition: int, seed: int) -> dict:
    levels = {lv: {name: {"quantiles": dict(zip(map(str, QUANTILES), np.quantile(c, QUANTILES).tolist())),
                          "mean": float(c.mean()), "below_0.95": float(np.mean(c < 0.95)),
                          "below_0.8": float(np.mean(c < 0.8)), "images": int(len(c))}
                   for name, c in row.items()}
              for lv, row in result["levels"].items()}
    return {"split": split, "conditions": n_conditions, "poses_per_condition": per_condition, "seed": seed,
            "head": head, "settings": {n: c.describe() for n, c in configs.items()}, "levels": levels}


def sheet(result: dict, level: str, rows: int, path: str):
    """The ``rows`` images of ``level`` where the first setting's key lies farthest from the truth's."""
    import cv2

    from oneshot import io
    from robots.scene import label_tile

    eyes, true_crops, crops = result["images"][level]
    cos = result["levels"][level]
    first = next(iter(cos))
    size = true_crops[0].image.shape[0]
    blank = np.zeros((size, size, 3), np.uint8)
    lines = []
    for i in np.argsort(cos[first])[:rows]:
        eye = cv2.resize(eyes[i], (round(eyes[i].shape[1] * size / eyes[i].shape[0]), size))
        tiles = [label_tile(eye, f"{level} {i}"), label_tile(true_crops[i].image.copy(), "true mask")]
        tiles += [label_tile((c[i].image if c[i] is not None else blank).copy(), f"{n.split(':')[0]}: cos {cos[n][i]:.3f}")
                  for n, c in crops.items()]
        lines.append(np.concatenate(tiles, axis=1))
    return io.write_png(path, np.concatenate(lines, axis=0))


def main(argv=None) -> None:
    from eval import defaults
    from oneshot import io

    names = list(settings())
    ap = argparse.ArgumentParser(prog="python -m scripts.crop_keys", description=__doc__.splitlines()[0])
    ap.add_argument("--split", choices=("train", "test"), default="train")
    ap.add_argument("--conditions", type=int, default=48)
    ap.add_argument("--poses", type=int, default=4, help="poses per condition and level")
    ap.add_argument("--seed", type=int, default=321)
    ap.add_argument("--levels", nargs="+", default=["crowd", "same"],
                    choices=("same", "mild", "strong", "stranger", "crowd"))
    ap.add_argument("--only", nargs="+", choices=names, default=names, metavar="SETTING",
                    help="the settings compared (default: all; the first is the sheet's)")
    ap.add_argument("--rows", type=int, default=8, help="rows of the sheet")
    ap.add_argument("--out", default="runs/crop_keys.json")
    ap.add_argument("--sheet", default=None, help="PNG: the images of the first level whose key lies farthest")
    a = ap.parse_args(argv)
    if a.conditions < 1 or a.poses < 1 or a.rows < 1:
        raise SystemExit(f"error: --conditions {a.conditions}, --poses {a.poses}, --rows {a.rows}: expected >= 1")
    out = io.check_output_file(a.out, "--out")  # before minutes of rendering
    configs = {n: settings()[n] for n in a.only}
    result = run(a.split, a.conditions, a.poses, a.seed, a.levels, configs)
    s = summary(result, configs, defaults.HEAD, a.split, a.conditions, a.poses, a.seed)
    print(f"{a.split} split, {a.conditions} conditions x {a.poses} poses, head {defaults.HEAD}: cosine of the "
          "found crop's key to the true crop's, quantiles " + " / ".join(f"{q:g}" for q in QUANTILES))
    for lv, row in s["levels"].items():
        for name, r in row.items():
            print(f"{lv:9s} {name:34s} " + " / ".join(f"{v:.3f}" for v in r["quantiles"].values())
                  + f"   mean {r['mean']:.3f}, below 0.95 {100 * r['below_0.95']:.1f}%, below 0.8 {100 * r['below_0.8']:.1f}%")
    io.write_json(out, s)
    print(f"wrote {out}")
    if a.sheet:
        print(f"wrote {sheet(result, a.levels[0], a.rows, a.sheet)}")


if __name__ == "__main__":
    main()
