"""Small helpers shared by the tests: the live system (agents on a blackboard), VAE checkpoints in
float64, and what the world's renderer gives the examiner."""

from __future__ import annotations

import contextlib
import threading
import time

import jax.numpy as jnp


def linear_g(latent):
    """A stand-in generator G: a 2-d latent -> 10 numbers, linear (its answers are easy to check)."""
    return jnp.concatenate([latent * 10.0] * 5, axis=-1)


def wait_until(pred, timeout: float = 30.0) -> None:
    """Poll ``pred`` until it holds; AssertionError after ``timeout`` seconds. A liveness wait, not a
    timing claim: the first step compiles its programs, which on a loaded 2-core machine took over
    10 s (seen with the suite on 2 workers beside a benchmark)."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.005)


def checkpoint_f64(folder):
    """A VAE checkpoint's model config, its parameters in float64 and the joint ranges' midpoints
    and half-widths (the decoder maps tanh onto them), for NumPy re-implementations in tests."""
    import json

    import numpy as np

    cfg = json.loads((folder / "config.json").read_text())["model"]
    with np.load(folder / "params.npz") as f:
        params = {k: np.asarray(f[k], np.float64) for k in f.files}
    lim = np.asarray(cfg["limits_deg"], np.float64)
    return cfg, params, lim.mean(1), (lim[:, 1] - lim[:, 0]) / 2


def examiner_joints(world, robot_poses_deg, takes=None):
    """The examiner's (B, 2, 5) hinge angles [deg] that ``world.render`` draws for these poses and
    takes (the same inputs checks and the same solve as ``render``)."""
    from robots.examiner.conditions import Condition

    poses, _, takes = world._inputs(robot_poses_deg, Condition(), takes)
    return world._examiner(poses, takes)


@contextlib.contextmanager
def recorded_examiner():
    """While open, every picture any ``World`` draws with the examiner in it appends (the hinge
    angles [deg] it posed the examiner with, the examiner's joint state ``qpos`` [rad] the renderer
    then drew) to the yielded list, from whichever render thread drew it (in no fixed order)."""
    import numpy as np

    from robots import scene

    record, lock, pose = [], threading.Lock(), scene.set_pose

    def recording(model, data, index, robot_arms_deg, examiner_deg):
        pose(model, data, index, robot_arms_deg, examiner_deg)
        if examiner_deg is not None:
            with lock:
                record.append((np.array(examiner_deg), data.qpos[index.ex_qpos].copy()))

    scene.set_pose = recording
    try:
        yield record
    finally:
        scene.set_pose = pose


def cli_error(capsys, argv) -> str:
    """Run the CLI on ``argv``: it must exit with code 2 and print exactly one line on stderr,
    which is returned."""
    from scripts.cli import main

    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, (argv, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def forbid_runs(monkeypatch, *modules) -> None:
    """Make each module's ``run`` fail: a command that starts its work before checking its input
    then fails the test."""

    def fail(*a, **k):
        raise AssertionError("the command started its work before checking its input")

    for m in modules:
        monkeypatch.setattr(m, "run", fail)


@contextlib.contextmanager
def private_cache(root):
    """``ONESHOT_CACHE`` pointed at ``root`` for the duration, then given back as it was."""
    import os

    old = os.environ.get("ONESHOT_CACHE")
    os.environ["ONESHOT_CACHE"] = str(root)
    try:
        yield root
    finally:
        if old is None:
            os.environ.pop("ONESHOT_CACHE", None)
        else:
            os.environ["ONESHOT_CACHE"] = old
