"""The probe behind ``PoseConfig.facing_camera``: does swapping the sides of a skeleton seen "from the
back" (its left shoulder on the image's left) back to a front view help, on training-split
conditions only?

    python -m scripts.probe_pose_facing [--conditions 12] [--poses 16] [--out runs/probe/pose_facing.json]

Each condition is rendered at ``same`` and ``strong`` with the benchmark's demo poses; BlazePose
(with the side swap off) finds the person against the empty room. For each found skeleton, the mean
angle between its 4 arm directions and the drawn examiner's (``World.arm_directions``): as found,
with the sides swapped where the shoulders are reversed, and swapped with the depth negated too.
Prints a table and writes JSON.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _variants(sk) -> dict:
    """The skeleton as found, swapped where reversed, and swapped with the depth negated."""
    from oneshot.pose.blazepose import SIDE_SWAP

    if not sk.xy[11, 0] < sk.xy[12, 0]:  # the left shoulder on the image's right: a front view
        return {"as found": sk, "sides swapped": sk, "swapped, depth negated": sk}
    swapped = dataclasses.replace(sk, xy=sk.xy[SIDE_SWAP], z=sk.z[SIDE_SWAP], visibility=sk.visibility[SIDE_SWAP],
                                  world=sk.world[SIDE_SWAP])
    world = swapped.world.copy()
    world[:, 2] *= -1.0
    return {"as found": sk, "sides swapped": swapped, "swapped, depth negated": dataclasses.replace(swapped, world=world)}


def main(argv=None) -> None:
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise
    from oneshot import io
    from oneshot.pose.blazepose import PoseConfig, PoseDetector, arm_directions
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.examiner.retarget import angles_deg
    from robots.scene import World, WorldConfig, demo_poses
    from scripts.benchutil import counted_args, print_table

    a, out = counted_args(argv, "python -m scripts.probe_pose_facing", __doc__, "runs/probe/pose_facing.json", conditions=12, poses=16)
    det = PoseDetector(PoseConfig(facing_camera=False))
    poses, rng = demo_poses(a.poses, seed=5), np.random.default_rng(0)
    errors, reversed_ = {}, 0
    with World(WorldConfig(threads=2)) as world:
        truth = world.arm_directions(poses)
        for c0 in sample_conditions("train", a.conditions, seed=3):
            for level in ("same", "strong"):
                c = c0 if level == "same" else perturb(c0, level, rng)
                empty = world.empty([c])[0]
                for image, true in zip(world.render(poses, c), truth):
                    sk = det(image, empty)
                    if not sk.found:
                        continue
                    found = _variants(sk)
                    reversed_ += found["as found"] is not found["sides swapped"]
                    for name, v in found.items():
                        errors.setdefault(name, []).append(float(angles_deg(arm_directions(v), true).mean()))
    n = len(errors["as found"])
    rows = [{"skeletons": name, "mean deg": float(np.mean(e)), "median deg": float(np.median(e)),
             "over 45 deg": f"{100 * np.mean(np.asarray(e) > 45):.1f}%"} for name, e in errors.items()]
    print(f"{n} skeletons found on {a.conditions} training conditions x (same, strong) x {a.poses} poses; "
          f"{reversed_} with the sides reversed")
    print_table(rows, ["skeletons", "mean deg", "median deg", "over 45 deg"])
    io.write_json(out, {"found": n, "reversed": reversed_, "rows": rows, "conditions": a.conditions, "poses": a.poses})


if __name__ == "__main__":
    main()
