"""The live system with and without its look at the room: scripted simulated sessions
(``eval.play.run_sim``) of F on the whole image (the project's default head) and on the examiner's
crop, on the same test-split conditions, the same latents shown and the same USE poses.

    python -m scripts.probe_live_crop [--sessions 5] [--pairs 16] [--poses 6] [--out runs/probe/live_crop.json]

Each session is one test condition (its seed): the examiner teaches ``--pairs`` pairs, then shows
``--poses`` new poses, either themself (``same``) or another person in the same room and light
steps in (``stranger``). A session's error is the mean NMAE8 of its answers to the new poses; the
interval is over conditions (one session each, the independent unit), the crop's difference paired
by condition. The reference that sees no image: each new pose answered with the mean of the poses
taught. Also the time F takes a frame in the session (the perception agent's mean step).
The sessions run in real time: answers depend on the frames the camera delivered, so two runs
agree within the interval, not to the bit. Prints a table and writes JSON.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

HEADS = ("pool4_relative", "crop_pool4_relative")
LEVELS = ("same", "stranger")


def session_error(out: Path, use_poses: np.ndarray) -> float:
    """Mean NMAE8 [%] of a session's answers to frames showing one of its USE poses."""
    lines = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    errs = [l["nmae8"] for l in lines if l["event"] == "use" and l.get("nmae8") is not None
            and np.min(np.abs(np.asarray(l["examiner_pose"]) - use_poses).max(-1)) < 1e-9]
    return 100.0 * float(np.mean(errs))


def mean_guess_error(generator, pairs: int, poses: int, seed: int) -> float:
    """NMAE8 [%] of answering every USE pose of a session with the mean of the poses it taught
    (G of the latents shown, as ``run_sim`` draws them): the guess that sees no image."""
    import jax
    import jax.numpy as jnp

    from eval.game import prior_latents
    from eval.play import pose_nmae

    g = jax.jit(generator.g)
    taught = np.asarray(g(jnp.asarray(prior_latents(pairs + 64, generator.latent_dim, seed)[:pairs])), np.float64)
    use = np.asarray(g(jnp.asarray(prior_latents(poses, generator.latent_dim, seed + 1))), np.float64)
    return 100.0 * float(np.mean([pose_nmae(taught.mean(0), p) for p in use]))


def main(argv=None) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless unless the user chose otherwise
    import jax
    import jax.numpy as jnp

    from eval import defaults, session
    from eval.game import ensure_dataset, ensure_generator, prior_latents
    from eval.play import PlaySpec, run_sim
    from eval.stats import cluster_bootstrap
    from oneshot import io
    from scripts.benchutil import counted_args, machine, print_table

    a, out = counted_args(argv, "python -m scripts.probe_live_crop", __doc__, "runs/probe/live_crop.json",
                          sessions=5, pairs=16, poses=6)
    generator, _ = ensure_generator(ensure_dataset(progress=False)[0], progress=False)
    fs = {h: session.load_perception("dino", h) for h in HEADS}
    err, step = np.zeros((len(HEADS), len(LEVELS), a.sessions)), np.zeros((len(HEADS), len(LEVELS), a.sessions))
    with tempfile.TemporaryDirectory() as tmp:
        for s in range(a.sessions):
            for i, h in enumerate(HEADS):
                for j, level in enumerate(LEVELS):
                    spec = PlaySpec(pairs=a.pairs, use_poses=a.poses, seed=s, gif_fps=0.0, use_level=level,
                                    seconds=600.0)
                    where = Path(tmp) / f"{s}-{h}-{level}"
                    summary = run_sim(spec, where, generator, fs[h], log=lambda *x: None, options=defaults.MEMORY)
                    use = np.asarray(jax.jit(generator.g)(jnp.asarray(
                        prior_latents(spec.use_poses, generator.latent_dim, spec.seed + 1))), np.float64)
                    err[i, j, s] = session_error(where, use)
                    step[i, j, s] = summary["agents"]["perception"]["mean_step_s"] * 1e3
                    print(f"session {s} {h} {level}: NMAE8 {err[i, j, s]:.2f}%, F {step[i, j, s]:.0f} ms a frame, "
                          f"{summary['pairs']} pairs, {summary['answers']} answers", flush=True)
    ids = np.arange(a.sessions)
    guess = np.array([mean_guess_error(generator, a.pairs, a.poses, s) for s in range(a.sessions)])
    rows, record = [], {"machine": machine(), "sessions": a.sessions, "pairs": a.pairs, "poses": a.poses,
                        "memory": defaults.MEMORY, "heads": list(HEADS), "levels": list(LEVELS),
                        "nmae8": err.tolist(), "f_ms": step.tolist(), "mean_guess": guess.tolist(), "summary": {}}
    ci = cluster_bootstrap(guess, ids)
    rows.append({"level": "any", "head": "mean of the taught poses", "NMAE8 %": f"{ci.mean:.2f} [{ci.lo:.2f}, {ci.hi:.2f}]"})
    record["summary"]["mean_guess"] = {"mean": ci.mean, "lo": ci.lo, "hi": ci.hi}
    for j, level in enumerate(LEVELS):
        for i, h in enumerate(HEADS):
            ci = cluster_bootstrap(err[i, j], ids)
            rows.append({"level": level, "head": h, "NMAE8 %": f"{ci.mean:.2f} [{ci.lo:.2f}, {ci.hi:.2f}]",
                         "F ms/frame": float(step[i, j].mean())})
            record["summary"][f"{level}/{h}"] = {"mean": ci.mean, "lo": ci.lo, "hi": ci.hi}
        d = cluster_bootstrap(err[1, j] - err[0, j], ids)
        rows.append({"level": level, "head": "crop - whole", "NMAE8 %": f"{d.mean:+.2f} [{d.lo:+.2f}, {d.hi:+.2f}]"})
        record["summary"][f"{level}/crop-whole"] = {"mean": d.mean, "lo": d.lo, "hi": d.hi}
    print_table(rows, ["level", "head", "NMAE8 %", "F ms/frame"])
    io.write_json(out, record)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
