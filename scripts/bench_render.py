"""Benchmark: frames/s of the robot's eye view (320x240, software EGL on the CPU), sequential vs batched.

Rows, all in one run on the same random poses and conditions:
  - MuJoCo's defaults (4x MSAA, 1280x960 offscreen buffer, 28x16 tessellation, robot drawn), one
    thread: what a first attempt gets;
  - ``World.render`` with 1 render thread (the baseline of the ratios) and with 2 and 4 threads
    (one model copy, MjData and GL context per thread; MuJoCo's render calls release the GIL);
  - the imitation solve alone (JAX, 64 poses a call), to show rendering is the bound.
Prints a table and writes JSON.

    MUJOCO_GL=egl python scripts/bench_render.py [--frames 256] [--out runs/bench/render.json]
"""

from __future__ import annotations

import argparse
import copy
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from oneshot import io  # noqa: E402
from robots import scene  # noqa: E402
from robots.examiner.conditions import Condition, sample_conditions  # noqa: E402
from robots.icub import constants as C  # noqa: E402
from scripts.benchutil import machine, print_table  # noqa: E402


def defaults_fps(conditions, examiner, frames: int) -> float:
    """Sequential frames/s with MuJoCo's default offscreen settings (shadows and reflections off)."""
    model = copy.copy(scene.world_model())
    model.vis.global_.offwidth, model.vis.global_.offheight = 1280, 960
    model.vis.quality.offsamples = 4
    model.vis.quality.numslices, model.vis.quality.numstacks = 28, 16
    index = scene._Index.of(model)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height=C.CAMERA_HEIGHT, width=C.CAMERA_WIDTH)
    rest = np.broadcast_to(C.REST_DEG, (2, C.N_ARM))

    def one(b):
        scene.apply_condition(model, index, conditions[b % len(conditions)])
        scene.set_pose(model, data, index, rest, examiner[b % len(examiner)])
        renderer.update_scene(data, camera="left_eye")
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        renderer.render()

    for b in range(4):
        one(b)
    t0 = time.perf_counter()
    for b in range(frames):
        one(b)
    fps = frames / (time.perf_counter() - t0)
    renderer.close()
    return fps


def world_fps(threads: int, poses, conditions, batch: int, frames: int) -> float:
    with scene.World(scene.WorldConfig(threads=threads)) as world:
        world.render(poses[:batch], conditions[:batch])  # warm up: GL contexts, jit
        t0 = time.perf_counter()
        done = 0
        while done < frames:
            k = done % len(poses)
            world.render(poses[k:k + batch], conditions[k:k + batch])
            done += batch
        return done / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=256, help="frames timed per row")
    ap.add_argument("--batch", type=int, default=64, help="images per World.render call")
    ap.add_argument("--out", default="runs/bench/render.json")
    args = ap.parse_args(argv)

    poses = scene.demo_poses(args.batch * 2, seed=0)
    conditions = sample_conditions("train", args.batch * 2, seed=0)
    with scene.World(scene.WorldConfig(threads=1)) as w:
        checked, _, takes = w._inputs(poses, Condition(), None)  # the examiner's solve alone, as render runs it
        examiner = w._examiner(checked, takes)
        w._examiner(checked, takes)
        t0 = time.perf_counter()
        reps = 20
        for _ in range(reps):
            w._examiner(checked, takes)
        solve_fps = reps * len(poses) / (time.perf_counter() - t0)

    rows = [{"method": "MuJoCo defaults (MSAA 4, 1280x960 buffer, 28x16 tessellation)", "threads": 1,
             "fps": defaults_fps(conditions, examiner, args.frames)}]
    base = None
    for threads in (1, 2, 4):
        fps = world_fps(threads, poses, conditions, args.batch, args.frames)
        base = base or fps
        rows.append({"method": f"World.render, batches of {args.batch}", "threads": threads, "fps": fps})
    for r in rows:
        r["frames"] = args.frames
        r["ratio"] = r["fps"] / base
    rows.append({"method": "imitation solve only (JAX, 64 poses a call)", "threads": 1,
                 "frames": 20 * len(poses), "fps": solve_fps, "ratio": solve_fps / base})

    m = machine()
    print(f"Robot-eye view {C.CAMERA_WIDTH}x{C.CAMERA_HEIGHT}, MUJOCO_GL={os.environ['MUJOCO_GL']}, "
          f"{m['cpu_count']} CPUs; ratios against World.render with 1 thread")
    print_table(rows, ["method", "threads", "frames", "fps", "ratio"])
    io.write_json(args.out, {"benchmark": "render", "machine": m, "width": C.CAMERA_WIDTH,
                             "height": C.CAMERA_HEIGHT, "mujoco": mujoco.__version__,
                             "load_average": os.getloadavg(), "rows": rows})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
