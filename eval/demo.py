"""``oneshot demo``: the imitation game end to end on the embedded defaults, measured.

It is the benchmark (``eval.benchmark``, ``eval.benchmark_run``) on fewer conditions, with a
picture of the game:

1. The natural-pose dataset and the VAE generator G (built once, then reused from the cache).
2. The offline DINOv2 extractor F and the simulated world (an examiner who copies the robot).
3. Feature pools of three disjoint sets of people x rooms: selection and validation conditions
   (training palette) and held-out test conditions, each base condition under every level of
   change (cached by content).
4. The project's default (a memory option set and a feature head) is chosen on selection
   conditions, the gradual MLP's settings on validation conditions; both are then frozen.
5. Held-out games under test conditions: ACQUIRE k pairs, USE on novel poses, ``shown`` (G(v)) and
   ``natural`` (held-out dataset poses) apart; the paper's rule, the default, the baselines and the
   oracle on the same pairs; NMAE8 with 95% cluster-bootstrap intervals over the test conditions.
Writes ``metrics.json``, the per-condition scatter, the learning curves, a picture of the game and
one of the taught poses the default attends to most, with raw keys and with the nuisance directions
removed.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import numpy as np

from eval import benchmark_run, trials
from eval.benchmark import DemoSpec
from oneshot import io
from oneshot.errors import InputError

OUTPUT_FILES = ("metrics.json", "per_condition.png", "learning_curves.png", "game.png", "nearest_keys.png")
"""What ``run`` writes into its output folder."""


def _evaluate(cfg: DemoSpec):
    """trials.evaluate, or its version sharded over ``cfg.devices`` devices."""
    if cfg.devices is None:
        return trials.evaluate
    from eval import sharded

    return functools.partial(sharded.evaluate, devices=cfg.devices)


def check(cfg: DemoSpec) -> DemoSpec:
    """The benchmark spec's checks, and the demo's own (InputError naming the field)."""
    cfg.validate()
    if not 1 <= cfg.picture_poses <= cfg.shown_tests:
        raise InputError(f"demo: picture_poses = {cfg.picture_poses}, expected 1..shown_tests ({cfg.shown_tests})")
    if cfg.devices is not None and cfg.devices < 1:
        raise InputError(f"demo: devices = {cfg.devices}, expected >= 1 or none")
    return cfg


def run(out_dir: str | Path = "runs/demo", cfg: DemoSpec = DemoSpec(), progress: bool = True, log=print) -> dict:
    """The demo (module docstring): measure, then write the metrics JSON and the figures."""
    out_dir = io.check_output_dir(out_dir, "output folder", OUTPUT_FILES)  # before minutes of work
    m = benchmark_run.measure(check(cfg), progress, log, _evaluate(cfg), keep_images=cfg.picture_poses)
    figures = benchmark_run.write_figures(m, out_dir)
    figures.append(_picture(m, cfg, out_dir / "game.png"))
    figures.append(_nearest_keys(m, cfg, out_dir / "nearest_keys.png"))
    io.write_json(out_dir / "metrics.json", m.metrics)
    log(f"wrote {out_dir / 'metrics.json'}, " + ", ".join(str(f) for f in figures))
    return m.metrics


def _picture(m: "benchmark_run.Measured", cfg: DemoSpec, path: Path) -> Path:
    """What the robot saw | the pose it answered | the true pose, for a few held-out shown poses of
    the first test condition, after teaching every teach candidate, at every tested level."""
    import jax.numpy as jnp

    from eval.figures import game_sheet
    from eval.metrics import nmae
    from oneshot.game import play
    from robots.icub.model import PoseRenderer

    pool = m.pools[m.head]
    shown = pool.section("shown")
    tests = shown.indices[:cfg.picture_poses]
    latents = play(jnp.asarray(pool.features[0]), jnp.asarray(pool.latents), pool.section("teach").indices,
                   tests, trials.memory_method(m.config))  # (L, n_pic, m)
    seen, answered, true, labels = [], [], [], []
    robot = PoseRenderer(camera="front", width=320, height=240)
    try:
        for level in shown.levels:
            li = pool.levels.index(level)
            poses = np.asarray(m.generator(latents[li]))
            for j, k in enumerate(tests):
                seen.append(m.images[li, j])
                answered.append(robot(poses[j]))
                true.append(robot(pool.poses[k]))
                err = float(nmae(jnp.asarray(poses[j]), jnp.asarray(pool.poses[k])))
                labels.append(f"{level}: NMAE8 {100 * err:.1f}%")
    finally:
        robot.close()
    return game_sheet(np.stack(seen), np.stack(answered), np.stack(true), labels, path)


NEAREST_LEVELS = ("strong", "stranger")
"""The levels pictured in nearest_keys.png: a new wardrobe and room, another person."""


def _nearest_keys(m: "benchmark_run.Measured", cfg: DemoSpec, path: Path) -> Path:
    """For the pictured shown poses of the first test condition at :data:`NEAREST_LEVELS`: what the
    robot saw, and the taught pose of largest attention weight (the default's option set, every
    teach candidate taught; :func:`oneshot.game.use_step`, so a memory that centres queries first
    observes the level's pictured poses) with the head's raw keys and with its nuisance directions
    removed, each as the examiner showed it when taught (level ``same``) and its NMAE8 from the true
    pose."""
    import jax.numpy as jnp

    from eval import benchmark as B
    from eval.figures import game_sheet
    from eval.key_space import without_directions
    from eval.metrics import nmae
    from oneshot import memory as M
    from oneshot.game import use_step
    from robots.scene import World, WorldConfig

    pool = m.pools[m.head]
    teach, shown = pool.section("teach").indices, pool.section("shown")
    tests, levels = shown.indices[:cfg.picture_poses], [lv for lv in NEAREST_LEVELS if lv in shown.levels]
    config = dataclasses.replace(m.config, key_dim=int(np.shape(pool.features)[-1]))

    def most_attended(features: np.ndarray) -> dict:
        mem = M.of_pairs(config, jnp.asarray(features[0, 0, teach]), jnp.asarray(pool.latents[teach]))
        # each level a session, as in the game and game.png (its pictured poses), through USE itself
        return {lv: np.asarray(jnp.argmax(use_step(mem, jnp.asarray(features[0, pool.levels.index(lv), tests]),
                                                   m.generator.g).weights, -1)) for lv in levels}

    raw, removed = most_attended(pool.features), most_attended(without_directions(pool, m.nuisance[m.head][0]).features)
    picked = sorted({int(i) for d in (raw, removed) for v in d.values() for i in v})
    taught = B.level_conditions(cfg, B.base_conditions(cfg, "test")[0], 0)["same"]
    with World(WorldConfig()) as world:
        ids = B.role_pose_ids(cfg, "test", len(pool.poses))[teach[picked]]  # the pool's own copies
        images = dict(zip(picked, world.render(pool.poses[teach[picked]], taught, ids=ids)))
    seen, by_raw, by_removed, labels, captions = [], [], [], [], []
    for lv in levels:
        for j, k in enumerate(tests):
            seen.append(m.images[pool.levels.index(lv), j])
            row = [f"test pose {k}"]
            for out, found in ((by_raw, raw), (by_removed, removed)):
                i = int(found[lv][j])
                out.append(images[i])
                err = float(nmae(jnp.asarray(pool.poses[teach[i]]), jnp.asarray(pool.poses[k])))
                row.append(f"taught pose {teach[i]}: NMAE8 {100 * err:.1f}% from the truth")
            labels.append(lv)
            captions.append(row)
    rank = int(np.shape(m.nuisance[m.head][0])[1])
    return game_sheet(np.stack(seen), np.stack(by_raw), np.stack(by_removed), labels, path,
                      titles=("what the robot saw", "most attended: raw keys",
                              f"most attended: {rank} directions removed"), captions=captions)
