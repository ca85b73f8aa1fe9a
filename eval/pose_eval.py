"""``oneshot pose-eval``: how well BlazePose (``oneshot.pose``) sees the examiner on the benchmark's
held-out test conditions, and how well it judges an imitation without ground truth.

The images are the benchmark's own: each test base condition (person x room) under every level of
change, the shown test poses of its test pool, rendered with the same takes and pose ids
(``eval.benchmark``), and the person's square found against the empty room.

- **Pixel error**: the detected shoulders, elbows and wrists against the examiner's true joint
  centres projected through the eye camera (``World.arm_pixels``), in pixels of the 320 x 240 image;
  per level the mean over base conditions of each condition's median, with a 95% cluster-bootstrap
  interval over base conditions, the share of found joints within 20 px, and the share of images
  where nobody was found.
- **Direction error**: the angle between each detected upper-arm and forearm direction (from the
  model's 3-D world landmarks) and the drawn examiner's true one (``World.arm_directions``), the
  mean of the 4 an image; per level the mean over base conditions of each condition's median.
- **The judge**: the mean angle between the detected arm directions and those the robot's answer
  asks of the examiner (``robots.examiner.retarget.judge_score_deg``), against the same angle from
  the directions the examiner really showed (the truth in simulation: their copy, imprecision
  included). Answers judged: the shown pose itself,
  the shown pose with every moving joint off by N(0, 10 deg) (clipped to the limits), the peer's
  retargeted answer, and another test pose. The judge's error is the mean |judge - truth| [deg].
- **Cost**: milliseconds an image on this CPU (the ROI and the landmark model).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from eval import benchmark as B
from eval.stats import level_table
from oneshot.errors import InputError

ANSWERS = ("shown", "noisy10", "peer", "other")


def _images(spec, world, generator, natural):
    """Yield (base index, level, images, empty room, true joint pixels (N, 2, 3, 2), poses (N, 10),
    the drawn examiner's true arm directions (N, 2, 2, 3))."""
    plan, levels = B.pool_plan(spec, "test"), B.pool_levels(spec)
    _, poses = B.pool_poses(spec, "test", generator, natural)
    ids = B.role_pose_ids(spec, "test", len(poses))
    shown = next(s for s in plan if s.name == "shown")
    p, i = poses[shown.start:shown.stop], ids[shown.start:shown.stop]
    for b, base in enumerate(B.base_conditions(spec, "test")):
        conds = B.level_conditions(spec, base, b)
        for lv in shown.levels:
            takes = np.full(len(p), levels.index(lv))
            yield (b, lv, world.render(p, conds[lv], takes=takes, ids=i), world.empty([conds[lv]])[0],
                   world.arm_pixels(p, conds[lv], takes=takes, ids=i)[..., :2], p,
                   world.arm_directions(p, takes=takes, ids=i))


def _answers(poses: np.ndarray, dirs: np.ndarray, rng) -> dict[str, np.ndarray]:
    from eval.metrics import MOVING_JOINTS
    from eval.peer import peer_poses
    from robots.icub import constants as C
    from robots.icub.pose import project_to_limits

    noisy = poses.copy()
    noisy[:, MOVING_JOINTS] += rng.normal(0.0, 10.0, (len(poses), len(MOVING_JOINTS)))
    noisy = np.clip(noisy, C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1])
    noisy = np.array([np.concatenate([project_to_limits(q[:5]), project_to_limits(q[5:])]) for q in noisy])
    return {"shown": poses, "noisy10": noisy, "peer": peer_poses(dirs.reshape(len(dirs), 12)),
            "other": np.roll(poses, 1, axis=0)}


def _judge(dirs: np.ndarray, true_dirs: np.ndarray, poses: np.ndarray, found: np.ndarray, rng) -> dict:
    """{answer: (judge (N,), truth (N,))} in degrees, NaN where nobody was found: the judge scores an
    answer against the detected directions, the truth against the directions the examiner really
    showed (their copy, imprecision included: ``World.arm_directions``)."""
    from robots.examiner.retarget import judge_score_deg

    out = {}
    safe = np.where(found[:, None, None, None], dirs, true_dirs)
    for name, answer in _answers(poses, safe, rng).items():
        judge = np.where(found, judge_score_deg(safe, answer), np.nan)
        out[name] = (judge, judge_score_deg(true_dirs, answer))
    return out


def _per_image(sks, truth: np.ndarray, true_dirs: np.ndarray) -> tuple:
    """Of one batch: found (N,), each image's median joint error [px] (inf where nobody was found),
    all found joints' errors [px], the detected directions (N, 2, 2, 3) (NaN where not found) and
    each image's mean direction error [deg] (NaN where not found)."""
    from oneshot.pose.blazepose import ARM, arm_directions
    from robots.examiner.retarget import angles_deg

    found = np.array([s.found for s in sks])
    err = np.stack([np.linalg.norm(s.xy[ARM] - t, axis=-1) for s, t in zip(sks, truth)])  # (N, 2, 3)
    image_px = np.where(found, np.median(err.reshape(len(sks), -1), axis=1), np.inf)
    dirs = np.stack([arm_directions(s) for s in sks])
    image_deg = np.where(found, angles_deg(np.nan_to_num(dirs), true_dirs).mean(axis=(1, 2)), np.nan)
    return found, image_px, err[found], dirs, image_deg


ROIS = ("room", "detector")
"""Where the person's square comes from: the difference with the empty room, or BlazePose's detector."""


def measure(spec, progress: bool = True, log=print, roi: str = "room") -> tuple[dict, list]:
    """Every image of the benchmark's shown test poses: pixel and direction errors, the judge and the
    cost (the module docstring). Returns the JSON-ready summary and the figure's shots: (label,
    image, skeleton, true joint pixels) for base condition 0's first image at every level, then the
    run's worst image with a skeleton (the largest median joint error) and, where there was one, an
    image where nobody was found. ``roi``: one of :data:`ROIS`."""
    from tqdm import tqdm

    from eval.benchmark_run import models
    from eval.views import detector
    from robots.scene import World

    if roi not in ROIS:
        raise InputError(f"--roi {roi}: expected one of {', '.join(ROIS)}")
    spec.validate()
    generator, _, natural = models(spec, progress, log)
    det, rng = detector(), np.random.default_rng(spec.seed + 29)
    keys = ("median", "within20", "missed", "direction", "cluster")
    rows = {lv: {k: [] for k in keys} for lv in spec.levels}
    judged = {lv: {a: [[], []] for a in ANSWERS} for lv in spec.levels}
    seconds, n_images, shots, worst, nobody = 0.0, 0, [], (-1.0, None), None
    with World() as world:
        batches = _images(spec, world, generator, natural)
        for b, lv, images, empty, truth, poses, true_dirs in tqdm(
                batches, total=spec.test_conditions * len(spec.levels), desc="pose detector",
                disable=not progress, leave=False):
            t0 = time.perf_counter()
            sks = [det(im, empty if roi == "room" else None) for im in images]
            seconds, n_images = seconds + time.perf_counter() - t0, n_images + len(images)
            found, image_px, err, dirs, image_deg = _per_image(sks, truth, true_dirs)
            r = rows[lv]
            r["median"].append(float(np.median(err)) if len(err) else np.nan)
            r["within20"].append(float(np.mean(err <= 20.0)) if len(err) else np.nan)
            r["missed"].append(float(1.0 - found.mean()))
            r["direction"].append(float(np.nanmedian(image_deg)) if found.any() else np.nan)
            r["cluster"].append(b)
            if b == 0:
                shots.append((lv, images[0], sks[0], truth[0]))
            k = int(np.argmax(np.where(found, image_px, -1.0)))
            if found[k] and image_px[k] > worst[0]:
                worst = (image_px[k], (f"worst: {lv}, condition {b}", images[k], sks[k], truth[k]))
            if nobody is None and not found.all():
                k = int(np.argmin(found))
                nobody = (f"{lv}, condition {b}", images[k], sks[k], truth[k])
            for a, (j, t) in _judge(dirs, true_dirs, poses, found, rng).items():
                judged[lv][a][0].append(j)
                judged[lv][a][1].append(t)
    return {**_summary(spec, rows, judged, seconds, n_images), "roi": roi}, shots + [worst[1]] + ([nobody] if nobody else [])


def _draw(image: np.ndarray, sk, truth: np.ndarray, label: str) -> np.ndarray:
    """The eye image at 2x: the true joints (green dots), the detected arms (the person's right in
    red, left in blue; "nobody found" written where none)."""
    import cv2

    from eval.judge import draw_skeleton_arms
    from robots.scene import label_tile

    im = cv2.resize(image, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    for p in truth.reshape(-1, 2):
        cv2.circle(im, (int(round(2 * p[0])), int(round(2 * p[1]))), 5, (0, 220, 0), -1)
    draw_skeleton_arms(im, sk, scale=2.0, width=3, joints=True)
    return label_tile(im, label + ("" if sk.found else ": nobody found"), 0.8)


def skeleton_sheet(shots: list, per_row: int = 4) -> np.ndarray:
    """The shots of :func:`measure` (label, image, skeleton, true joint pixels) drawn, ``per_row`` a
    row, blank tiles after the last."""
    tiles = [_draw(im, sk, t, label) for label, im, sk, t in shots]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % per_row)
    return np.concatenate([np.concatenate(tiles[r:r + per_row], axis=1) for r in range(0, len(tiles), per_row)], axis=0)


def _table(values: np.ndarray, levels, clusters: np.ndarray, seed: int) -> dict:
    """``eval.stats.level_table`` of (L, B) per-condition values; where some condition has none
    (NaN: nobody found in any of its images), each level over the conditions that have one, and no
    "all" row."""
    if not np.isnan(values).any():
        return level_table(values, levels, clusters, seed)
    out = {}
    for i, lv in enumerate(levels):
        ok = np.isfinite(values[i])
        nan = {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "ci95": float("nan")}
        out[lv] = level_table(values[i:i + 1, ok], [lv], clusters[ok], seed)[lv] if ok.any() else nan
    return out


def _summary(spec, rows: dict, judged: dict, seconds: float, n_images: int) -> dict:
    levels = tuple(rows)
    clusters = np.asarray(rows[levels[0]]["cluster"])
    med = np.array([rows[lv]["median"] for lv in levels])  # (L, B), NaN: nobody found in any image
    from oneshot.pose.blazepose import PoseConfig
    from oneshot.provenance import run_info

    out = {"spec": spec.to_json(), "run": run_info(spec), "pose_config": dataclasses.asdict(PoseConfig()),
           "images": n_images, "ms_per_image": 1e3 * seconds / max(n_images, 1),
           "pixel_median": _table(med, levels, clusters, spec.seed),
           "direction_deg": _table(np.array([rows[lv]["direction"] for lv in levels]), levels, clusters, spec.seed),
           "within20": {lv: float(np.nanmean(rows[lv]["within20"])) for lv in levels},
           "conditions_nobody": {lv: int(np.isnan(rows[lv]["median"]).sum()) for lv in levels},
           "missed": {lv: float(np.mean(rows[lv]["missed"])) for lv in levels}, "judge": {}}
    for a in ANSWERS:
        per = {}
        for lv in levels:
            j, t = (np.concatenate(x) for x in judged[lv][a])
            ok = np.isfinite(j)
            per[lv] = {"judge_deg": float(j[ok].mean()), "truth_deg": float(t[ok].mean()),
                       "abs_error_deg": float(np.abs(j - t)[ok].mean()),
                       "correlation": float(np.corrcoef(j[ok], t[ok])[0, 1]) if ok.sum() > 2 else float("nan")}
        out["judge"][a] = per
    return out


def print_summary(s: dict, log=print) -> None:
    """The tables of :func:`measure`'s summary."""
    levels = [lv for lv in s["within20"]]
    log(f"\npose detector on {s['images']} held-out images (the person's square from the {s['roi']}), "
        f"{s['ms_per_image']:.1f} ms an image")
    log(f"{'':24s}" + "".join(f"{lv:>22s}" for lv in levels))
    pm = s["pixel_median"]
    log(f"{'median px [95% CI]':24s}" + "".join(f"{pm[lv]['mean']:8.1f} [{pm[lv]['lo']:5.1f}, {pm[lv]['hi']:5.1f}]"
                                              for lv in levels))
    dd = s["direction_deg"]
    log(f"{'direction deg [95% CI]':24s}" + "".join(f"{dd[lv]['mean']:8.1f} [{dd[lv]['lo']:5.1f}, {dd[lv]['hi']:5.1f}]"
                                                  for lv in levels))
    log(f"{'within 20 px':24s}" + "".join(f"{100 * s['within20'][lv]:21.1f}%" for lv in levels))
    if any(s["conditions_nobody"].values()):
        log(f"{'conditions, nobody':24s}" + "".join(f"{s['conditions_nobody'][lv]:22d}" for lv in levels))
    log(f"{'nobody found':24s}" + "".join(f"{100 * s['missed'][lv]:21.1f}%" for lv in levels))
    log("judge: mean angle [deg] judged / true, |judge - truth|")
    for a, per in s["judge"].items():
        log(f"{'  ' + a:24s}" + "".join(f"{per[lv]['judge_deg']:7.1f} /{per[lv]['truth_deg']:6.1f}, {per[lv]['abs_error_deg']:5.1f}"
                                        for lv in levels))
