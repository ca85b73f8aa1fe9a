"""The probe behind ``PoseConfig.pick``: with the person's square from BlazePose's own detector, which
of the anchors that find someone gives the examiner, the best-scoring one or the largest? On
training-split conditions only.

    python -m scripts.probe_pose_pick [--conditions 10] [--poses 12] [--out runs/probe/pose_pick.json]

Each condition is rendered at ``same`` and with a bystander (``crowd``); per image the median
distance of the detected shoulders, elbows and wrists from the examiner's true joints
(``World.arm_pixels``). Prints a table and writes JSON.
"""

from __future__ import annotations

import os

import numpy as np


def main(argv=None) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise
    from oneshot import io
    from oneshot.pose.blazepose import ARM, PoseConfig, PoseDetector
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.scene import World, WorldConfig, demo_poses
    from scripts.benchutil import counted_args, print_table

    a, out = counted_args(argv, "python -m scripts.probe_pose_pick", __doc__, "runs/probe/pose_pick.json", conditions=10, poses=12)
    detectors = {pick: PoseDetector(PoseConfig(pick=pick)) for pick in ("score", "largest")}
    poses, rng, errors = demo_poses(a.poses, seed=7), np.random.default_rng(1), {}
    with World(WorldConfig(threads=2)) as world:
        for c0 in sample_conditions("train", a.conditions, seed=11):
            for level in ("same", "crowd"):
                c = c0 if level == "same" else perturb(c0, "crowd", rng)
                images, truth = world.render(poses, c), world.arm_pixels(poses, c)[..., :2]
                for pick, det in detectors.items():
                    for image, true in zip(images, truth):
                        sk = det(image)
                        e = np.median(np.linalg.norm(sk.xy[ARM] - true, axis=-1)) if sk.found else np.nan
                        errors.setdefault((level, pick), []).append(float(e))
    rows = []
    for (level, pick), e in errors.items():
        e = np.asarray(e)
        rows.append({"level": level, "pick": pick, "found": f"{100 * np.isfinite(e).mean():.1f}%",
                     "median px": float(np.nanmedian(e)), "mean px": float(np.nanmean(e)),
                     "over 20 px": f"{100 * np.nanmean(e > 20):.1f}%"})
    print_table(rows, ["level", "pick", "found", "median px", "mean px", "over 20 px"])
    io.write_json(out, {"rows": rows, "conditions": a.conditions, "poses": a.poses})


if __name__ == "__main__":
    main()
