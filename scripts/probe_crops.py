"""The probe that chose the crop view's settings, on validation conditions only (training palette).

    python -m scripts.probe_crops [--conditions 4] [--camouflage] [--out runs/probe_crops.json]

For each crop setting (``oneshot.person.CropConfig``) and head on the crop, it renders the
benchmark's validation conditions (30 taught poses at ``same``, 8 shown test poses at every level),
plays 8 games per condition with every cosine memory option set at 30 pairs, and prints the best
option set's NMAE8 per level next to the whole image's heads. With ``--camouflage`` each validation
person wears a shirt of their room's wall colour (its pattern kept), the case where the difference
with the empty room sees little of the body. Nothing here touches a test pool.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from oneshot.person import CropConfig

WEAK_12 = CropConfig(weak=12, colours=0.1, colour_share=0.5, colours_from="front")
"""The crop view's crop since version 5 (``eval.views.CROP``), spelled out here so that the probe's
settings named after it keep their meaning if the crop view moves on."""

SETTINGS = {
    "whole image": None,
    "box": CropConfig(),
    "box, people parted": CropConfig(split=0.4),
    "torso anchor, people parted": CropConfig(anchor="torso", split=0.4),
    "torso anchor, grey, parted": CropConfig(anchor="torso", split=0.4, gray=True),
    "box, examiner's colours": CropConfig(colours=0.05, colour_share=0.0),
    "box, examiner's colours, regrown 10 px": CropConfig(colours=0.05, regrow=10, colour_share=0.0),
    "box, examiner's colours where half the figure has them": CropConfig(colours=0.05),
    "box, examiner's colours where 0.6 of the figure has them": CropConfig(colours=0.05, colour_share=0.6),
    "box, examiner's colours where 0.7 of the figure has them": CropConfig(colours=0.05, colour_share=0.7),
    "box, examiner's colours (likelihood 0.1) where 0.6 of the figure has them": CropConfig(colours=0.1, colour_share=0.6),
    "box, examiner's colours (likelihood 0.1) where 0.5 of the figure has them": CropConfig(colours=0.1, colour_share=0.5),
    "box, examiner's colours (likelihood 0.1) where 0.4 of the figure has them": CropConfig(colours=0.1, colour_share=0.4),
    "box, examiner's colours and lightness (4 bins; 0.1, half)": CropConfig(colours=0.1, colour_share=0.5, value_bins=4),
    "box, examiner's colours and lightness (8 bins; 0.1, half)": CropConfig(colours=0.1, colour_share=0.5, value_bins=8),
    "box, the front person's colours (0.1, half)": CropConfig(colours=0.1, colour_share=0.5, colours_from="front"),
    "front colours, weak 12": WEAK_12,
    "front colours, weak 8": CropConfig(weak=8, colours=0.1, colour_share=0.5, colours_from="front"),
    **{f"weak 12, the front body parted ({d:g})": dataclasses.replace(WEAK_12, split=d, split_front=True)
       for d in (0.3, 0.4)},
    **{f"weak 12, both people's colour models ({start} start)": dataclasses.replace(WEAK_12, part_colours=start)
       for start in ("nearest", "figure")},
    "weak 12, a hidden bystander's shoes left out": dataclasses.replace(WEAK_12, floor_pieces=True),
    "weak 12, shoes left out and both colour models (figure start)": dataclasses.replace(
        WEAK_12, floor_pieces=True, part_colours="figure"),
}
"""The settings probed (``--only`` picks some). The examiner's colours come from a picture of them
alone: the base condition at ``same``, the robot (and the examiner) in the rest pose; the front
person's, from each image itself."""
TRUTH = "the true silhouette (the simulator's segmentation)"
SETTINGS[TRUTH] = WEAK_12
"""A bound, not a setting the robot can use: the crop view's crop cut from the examiner's true
silhouette (``World.examiner_masks``) instead of the figure it finds, so that the gap to the found
figure's row is what better finding of the person could still gain."""
HEADS = {"cls": (0, False, False), "pool4_relative": (4, True, False), "pool8_relative": (8, True, False),
         "mask4_relative": (4, True, True)}


def _features(extractor, images, empty, crop, colours, truth=None) -> dict:
    from eval.views import CropHead, crop_features, crop_heads
    from oneshot.person import crop_from_mask

    if crop is None:
        got = extractor.heads(list(images), [(0, False), (4, True)])
        return {"cls": got[(0, False)], "pool4_relative": got[(4, True)]}
    heads = {n: CropHead(g, rel, masked) for n, (g, rel, masked) in HEADS.items()}
    if truth is not None:  # the examiner's true silhouettes (TRUTH)
        return crop_heads(extractor, [crop_from_mask(im, m, crop) for im, m in zip(images, truth)], heads)
    return crop_features(extractor, images, empty, heads, crop, colours=colours)


def render_pools(spec, generator, extractor, natural, progress=print, settings=SETTINGS,
                 camouflage: bool = False) -> dict:
    """{(setting, head): FeaturePool} on the spec's validation conditions (each shirt in its wall's
    colour with ``camouflage``: ``robots.examiner.conditions.camouflaged``)."""

    from eval import benchmark as B
    from eval.pools import FeaturePool
    from eval.views import reference_colours
    from robots.examiner.conditions import camouflaged
    from robots.scene import World, WorldConfig

    role = "validation"
    plan, levels = B.pool_plan(spec, role), B.pool_levels(spec)
    latents, poses = B.pool_poses(spec, role, generator, natural)
    bases = B.base_conditions(spec, role)
    if camouflage:
        bases = [camouflaged(b) for b in bases]
    feats, t0 = {}, time.perf_counter()
    with World(WorldConfig()) as world:
        for b, base in enumerate(bases):
            conds = B.level_conditions(spec, base, b)
            # the examiner's colours, for the colour settings (each with its histogram's axes)
            colours = {n: reference_colours(world, conds["same"], c) for n, c in settings.items()
                       if c and c.colours and c.colours_from == "picture"}
            for sec in plan:
                for lv in sec.levels:
                    li = levels.index(lv)
                    args = (poses[sec.start:sec.stop], conds[lv])
                    takes = np.full(sec.stop - sec.start, li)
                    images = world.render(*args, takes=takes)
                    truth = world.examiner_masks(*args, takes=takes) if TRUTH in settings else None
                    empty = world.empty([conds[lv]])[0]
                    for setting, crop in settings.items():
                        for h, f in _features(extractor, images, empty, crop, colours.get(setting),
                                              truth if setting == TRUTH else None).items():
                            arr = feats.setdefault((setting, h), np.full((len(bases), len(levels), len(poses),
                                                                          f.shape[-1]), np.nan, np.float32))
                            arr[b, li, sec.start:sec.stop] = f
            progress(f"validation condition {b + 1}/{len(bases)} rendered ({time.perf_counter() - t0:.0f} s)")
    return {k: FeaturePool(f, latents, poses, levels, tuple(plan), role) for k, f in feats.items()}


def score(pools: dict, spec, generator) -> dict:
    """{(setting, head): (best option set, NMAE8 per tested level)} at 30 pairs."""
    from eval import benchmark as B
    from eval import trials

    out = {}
    for key, pool in pools.items():
        trials.refuse_test(pool, "probe_crops")
        games = B.draw_games(pool, "shown", spec.select_teach_poses, spec.tests_per_game, 8, spec.seed + 5)
        cands = {n: c for n, c in trials.candidate_configs(int(np.shape(pool.features)[-1])).items() if "cosine" in n}
        res = trials.evaluate(games, {n: trials.memory_method(c) for n, c in cands.items()},
                              [spec.select_teach_poses], generator, taught=False)
        tested = [pool.levels.index(lv) for lv in pool.section("shown").levels]
        per = {n: np.asarray(r["nmae8"])[0][tested].mean(-1) for n, r in res["novel"].items()}
        best = min(per, key=lambda n: per[n].mean())
        out[key] = (best, per[best])
    return out


def main(argv=None) -> None:
    from eval import benchmark as B
    from eval.benchmark_run import models
    from oneshot import io

    p = argparse.ArgumentParser(prog="python -m scripts.probe_crops", description=__doc__.splitlines()[0])
    p.add_argument("--conditions", type=int, default=4, help="validation conditions (default 4)")
    p.add_argument("--out", default="runs/probe_crops.json", help="JSON of the table (default runs/probe_crops.json)")
    p.add_argument("--only", nargs="+", metavar="SETTING", choices=list(SETTINGS), default=list(SETTINGS),
                   help="the settings to probe (default: all)")
    p.add_argument("--camouflage", action="store_true", help="each person's shirt in their wall's colour")
    a = p.parse_args(argv)
    out = io.check_output_file(a.out, "--out")  # before minutes of rendering
    spec = B.BenchmarkSpec(name="probe", validation_conditions=a.conditions, select_teach_poses=30, shown_tests=8,
                           tests_per_game=8, select_games_per_condition=8).validate()
    generator, extractor, natural = models(spec, False, print)
    table = score(render_pools(spec, generator, extractor, natural, settings={n: SETTINGS[n] for n in a.only},
                               camouflage=a.camouflage), spec, generator)
    levels = [lv for lv in B.pool_levels(spec) if lv != B.RETAKE]
    print(f"\nNMAE8 % at 30 pairs, {a.conditions} validation conditions x 8 games, best cosine option set per row")
    print(f"{'setting / head':46s} {'memory':22s} " + " ".join(f"{lv:>8s}" for lv in levels) + "     mean")
    for (setting, h), (best, v) in table.items():
        print(f"{setting + ' / ' + h:46s} {best:22s} " + " ".join(f"{100 * x:8.2f}" for x in v) + f" {100 * v.mean():8.2f}")
    io.write_json(out, {"levels": levels, "conditions": a.conditions, "camouflage": a.camouflage,
                        "rows": [{"setting": s, "head": h, "memory": b, "nmae8": v.tolist()}
                                 for (s, h), (b, v) in table.items()]})


if __name__ == "__main__":
    main()
