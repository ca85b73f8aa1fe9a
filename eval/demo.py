"""``oneshot demo``: the imitation game end to end on the embedded defaults, measured.

1. The natural-pose dataset and the VAE generator G (built once, then reused from the cache).
2. The offline DINOv2 extractor F and the simulated world (an examiner who copies the robot).
3. Feature pools: poses G(v), v from the prior, copied by the examiner and seen by the robot under
   base conditions and their `same` / `mild` / `strong` variants (cached by content).
4. The project's default (a memory option set and a feature head) is chosen on games under
   TRAINING conditions only, then frozen.
5. Held-out games under TEST conditions: ACQUIRE k pairs, USE on novel poses; the paper's rule, the
   default, the baselines and the oracle on the same pairs; learning curves over k.
Writes metrics JSON, the learning curve and a picture of the game into the output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import numpy as np

from eval import trials
from eval.game import PoolSpec, build_pools, ensure_dataset, ensure_generator, pool_cache_key
from eval.metrics import OPERATIONAL_NMAE
from eval.stats import summarise
from oneshot import io
from oneshot.compilation import CompileCounter
from oneshot.paths import build_lock, cache_dir
from oneshot.provenance import run_info
from train.dataset import DatasetConfig

OUTPUT_FILES = ("metrics.json", "learning_curve.png", "game.png")
"""What ``run`` writes into its output folder."""

HEADS = {"cls": 0, "pool4_relative": (4, True)}
"""Feature heads compared: the paper's CLS token, and patch tokens pooled on a 4x4 grid minus the
image's mean patch token (spatial, and less dominated by clothing and background colour)."""


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """The demo's games and the embedded default dataset it plays on.

    Attributes:
      train_poses: poses in the training-condition pool (the default is chosen on its games).
      test_poses: poses in the held-out pool (test conditions).
      train_conditions: base conditions of the training pool.
      test_conditions: held-out base conditions of the test pool.
      teach: pairs taught in a held-out game (the largest pair count).
      tests: novel test poses per game.
      train_games: games under training conditions that choose the default.
      test_games: held-out games measured.
      counts: taught-pair counts of the learning curve (those above teach are dropped).
      picture_poses: held-out poses pictured in game.png.
      seed: seeds pools, conditions and games.
      dataset_step_mm: grid step of the natural-pose dataset [mm].
      dataset_samples: poses in the natural-pose dataset.
      devices: split the games over this many devices (none: one device).
    """

    train_poses: int = 48
    test_poses: int = 64
    train_conditions: int = 1
    test_conditions: int = 2
    teach: int = 40
    tests: int = 20
    train_games: int = 16
    test_games: int = 48
    counts: tuple[int, ...] = (1, 2, 5, 10, 20, 40)
    picture_poses: int = 3
    seed: int = 0
    dataset_step_mm: float = DatasetConfig.step_mm
    dataset_samples: int = DatasetConfig.samples
    devices: int | None = None  # games split over this many devices (eval.sharded); None: one device

    @classmethod
    def quick(cls) -> "DemoConfig":
        """A small game on the quick dataset (about a minute and a half on 2 cores): for tests."""
        data = DatasetConfig.quick()
        return cls(train_poses=16, test_poses=20, teach=10, tests=6, train_games=4, test_games=6,
                   counts=(1, 5, 10), picture_poses=2, dataset_step_mm=data.step_mm, dataset_samples=data.samples)


def load_pools(spec, world, extractor, generator, progress, keep):
    """The feature pools of ``spec`` for every head in ``HEADS``, from the cache or built (then
    cached): ({head: FeaturePool}, kept images, {"render_s", "features_s", "cached"})."""
    key = pool_cache_key(spec, extractor.identity, generator.folder, world.config)
    path = cache_dir("pools") / f"pool-{key}.npz"
    with build_lock(path):
        return _load_or_build_pools(path, spec, world, extractor, generator, progress, keep)


def _load_or_build_pools(path, spec, world, extractor, generator, progress, keep):
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                pools = {name: trials.FeaturePool(f[f"features_{name}"], f["latents"], f["poses"],
                                                  spec.levels) for name in HEADS}
                return pools, f["images"], {"render_s": 0.0, "features_s": 0.0, "cached": True}
        except Exception as e:  # a corrupt cache file is said and rebuilt, never trusted
            print(f"feature pool cache {path} is unreadable ({type(e).__name__}); rebuilding it")
            path.unlink(missing_ok=True)
    pools, images, _, seconds = build_pools(spec, world, extractor, generator, HEADS, progress, keep)
    first = next(iter(pools.values()))
    io.write_npz(path, latents=first.latents, poses=first.poses, images=images,
                 **{f"features_{n}": p.features for n, p in pools.items()})
    return pools, images, {**seconds, "cached": False}


def _evaluate(cfg: DemoConfig):
    """trials.evaluate, or its version sharded over ``cfg.devices`` devices."""
    if cfg.devices is None:
        return trials.evaluate
    from eval import sharded

    return functools.partial(sharded.evaluate, devices=cfg.devices)


def choose_default(pools: dict, cfg: DemoConfig, generator) -> tuple[str, str, dict]:
    """The project's default (feature head, memory option set), chosen on TRAINING-condition games:
    (head, config name in ``trials.candidate_configs``, {head/name: mean NMAE8})."""
    scores = {}
    for head, pool in pools.items():
        n = pool.features.shape[-1]
        teach = min(cfg.teach, pool.features.shape[2] - cfg.tests)
        games = trials.draw_games(pool, cfg.train_games, teach, cfg.tests, seed=cfg.seed + 7)
        methods = {name: trials.memory_method(c) for name, c in trials.candidate_configs(n).items()}
        out = _evaluate(cfg)(games, methods, [teach], generator, taught=False)
        for name, r in out["novel"].items():
            scores[f"{head}/{name}"] = float(np.mean(r["nmae8"]))
    best = min(scores, key=scores.get)
    head, name = best.split("/")
    return head, name, scores


def run(out_dir: str | Path = "runs/demo", cfg: DemoConfig = DemoConfig(), progress: bool = True,
        log=print) -> dict:
    """The demo's stages: G and F, the feature pools, the default chosen on training conditions,
    the held-out games, then the table, the figures and the metrics JSON."""
    out_dir = io.check_output_dir(out_dir, "output folder", OUTPUT_FILES)  # before minutes of work
    t0 = time.perf_counter()
    timings = {}
    generator, extractor = _models(cfg, progress, timings, log)
    (train_pools, test_pools, images) = _pools(cfg, extractor, generator, progress, timings, log)
    t = time.perf_counter()
    with CompileCounter() as compiles:
        head, name, scores = choose_default(train_pools, cfg, generator)
        default_cfg = trials.candidate_configs(test_pools[head].features.shape[-1])[name]
        log(f"default chosen on training conditions: {head} keys, {name}")
        results, counts, clusters = _held_out_games(cfg, test_pools, head, default_cfg, generator)
    timings["memory_games_s"] = time.perf_counter() - t
    timings["memory_games_compilations"] = {"requested": compiles.requested, "compiled": compiles.compiled,
                                            "cache_hits": compiles.cache_hits, "seconds": compiles.seconds}
    log(f"games: {timings['memory_games_s']:.1f} s (selection on training conditions, then "
        f"{cfg.test_games} held-out games x {len(counts)} pair counts x 8 methods; "
        f"{compiles.describe()})")
    levels = test_pools["cls"].levels
    summary = _summary(results, counts, levels, clusters)
    _print_table(summary, counts[-1], levels, log)
    figures = _figures(results, counts, levels, clusters, images, test_pools, head, default_cfg, generator, cfg,
                       out_dir)
    metrics = {
        "config": dataclasses.asdict(cfg), "default": {"head": head, "memory": name,
                                                       "train_scores_nmae8": scores},
        "operational_nmae": OPERATIONAL_NMAE, "levels": list(levels), "counts": counts,
        "summary": summary, "timings": {**timings, "total_s": time.perf_counter() - t0},
    }
    metrics["run"] = run_info(cfg)
    io.write_json(out_dir / "metrics.json", metrics)
    log(f"wrote {out_dir / 'metrics.json'}, " + ", ".join(str(f) for f in figures))
    return metrics


def _models(cfg: DemoConfig, progress: bool, timings: dict, log):
    """The embedded dataset and G (built once, then cached) and the offline F."""
    from oneshot.extractor import load_extractor

    t0 = time.perf_counter()
    dataset_path, built = ensure_dataset(progress, cfg.dataset_step_mm, cfg.dataset_samples)
    timings["dataset_s"] = time.perf_counter() - t0
    log(f"dataset: {'built' if built else 'reused'} {dataset_path}")
    t = time.perf_counter()
    generator, built = ensure_generator(dataset_path, progress, log=lambda s: None)
    timings["generator_s"] = time.perf_counter() - t
    log(f"generator: {'trained' if built else 'reused'} {generator.folder}")
    extractor = load_extractor()
    log(f"extractor: {extractor.describe().get('name', 'dinov2-s14')} ({extractor.identity[:12]})")
    return generator, extractor


def _pools(cfg: DemoConfig, extractor, generator, progress: bool, timings: dict, log):
    """The training-condition and test-condition feature pools of every head (cached by content)."""
    from robots.scene import World, WorldConfig

    t = time.perf_counter()
    with World(WorldConfig()) as world:
        train_spec = PoolSpec(cfg.train_poses, "train", cfg.train_conditions, seed=cfg.seed)
        test_spec = PoolSpec(cfg.test_poses, "test", cfg.test_conditions, seed=cfg.seed + 100)
        train_pools, _, ta = load_pools(train_spec, world, extractor, generator, progress, 0)
        test_pools, images, tb = load_pools(test_spec, world, extractor, generator, progress,
                                             cfg.picture_poses)
    timings["render_and_features_s"] = time.perf_counter() - t
    timings["render_s"] = ta["render_s"] + tb["render_s"]
    timings["features_s"] = ta["features_s"] + tb["features_s"]
    log(f"feature pools: {'reused from the cache' if ta['cached'] and tb['cached'] else 'built'} "
        f"({timings['render_and_features_s']:.1f} s: render {timings['render_s']:.1f} s, "
        f"F {timings['features_s']:.1f} s)")
    return train_pools, test_pools, images


def _held_out_games(cfg: DemoConfig, test_pools: dict, head: str, default_cfg, generator):
    """The paper's rule, the baselines and the oracle on CLS keys, and the default on its head,
    all on the same held-out games, at every pair count: (results, counts, each game's base
    condition (G,), the cluster of its interval)."""
    cls = test_pools["cls"]
    games = trials.draw_games(cls, cfg.test_games, cfg.teach, cfg.tests, seed=cfg.seed + 11)
    counts = [k for k in cfg.counts if k <= cfg.teach]
    evaluate = _evaluate(cfg)
    results = evaluate(games, {"paper": trials.memory_method(trials.paper_config()),
                               **trials.baseline_methods()}, counts, generator, oracle=generator.oracle)
    chosen = evaluate(games.on(test_pools[head]), {"default": trials.memory_method(default_cfg)},
                      counts, generator)
    for part in ("novel", "taught"):
        results[part] = {"default": chosen[part]["default"], **results[part]}
    return results, counts, np.asarray(games.condition)


def _figures(results, counts, levels, clusters, images, test_pools, head, default_cfg, generator, cfg, out_dir):
    from eval.figures import learning_curves

    out_dir.mkdir(parents=True, exist_ok=True)
    curve = learning_curves(results, counts, levels, out_dir / "learning_curve.png", clusters=clusters,
                            title="NMAE8 on novel held-out poses, held-out conditions "
                                  "(95% cluster-bootstrap interval over base conditions)",
                            methods=["paper", "default", "nearest", "sqrt_n", "cosine", "mlp", "mean", "oracle"])
    sheet = _picture(images, test_pools, head, default_cfg, generator, cfg, out_dir / "game.png")
    return [curve, sheet]


def _summary(results: dict, counts, levels, clusters) -> dict:
    """{part: {method: {metric: {level: {"mean", "lo", "hi", "between_sd" (lists over counts),
    "n_clusters", "n_games"}}}}}: the mean over base conditions of each condition's mean over its
    games, and its 95% two-stage cluster-bootstrap interval (``eval.stats.summarise``; the
    conditions, person x room, are the independent units, so the interval is wide with few)."""
    return {part: {method: summarise(m, clusters, levels, counts) for method, m in by_method.items()}
            for part, by_method in results.items()}


def _cell(c: dict, i: int = -1) -> str:
    """'mean [lo, hi]' in percent, at count index i."""
    interval = "[n/a]" if c["lo"] is None else f"[{100 * c['lo'][i]:5.2f}, {100 * c['hi'][i]:5.2f}]"
    return f"{100 * c['mean'][i]:5.2f} {interval}"


def _print_table(summary: dict, k: int, levels, log) -> None:
    """The held-out table at k taught pairs: NMAE8 mean [95% interval] per level, wrist error and
    operational poses."""
    first = next(iter(summary["novel"].values()))["nmae8"][levels[0]]
    head = f"{'method':10s} " + " ".join(f"{'NMAE8 % ' + lvl:>20s}" for lvl in levels) + \
        f" {'wrist mm (' + levels[-1] + ')':>18s} {'operational':>12s}"
    c = first["n_clusters"]
    how = "two-stage cluster bootstrap" if c > 1 else "no interval with one condition"
    log(f"\nheld-out games, {k} taught pairs; NMAE8 (8 moving joints; anchor 5.0%), mean [95% interval] over "
        f"{c} base condition{'s' if c != 1 else ''} x {first['n_games']} games ({how})")
    log(head)
    log("-" * len(head))
    for method, m in summary["novel"].items():
        cells = [_cell(m["nmae8"][lvl]) for lvl in levels]
        wrist = m["wrist_mm"][levels[-1]]["mean"][-1]
        op = np.mean([m["operational"][lvl]["mean"][-1] for lvl in levels])
        log(f"{method:10s} " + " ".join(f"{c:>20s}" for c in cells) + f" {wrist:18.1f} {100 * op:11.1f}%")
    taught = summary["taught"].get("default")
    if taught:
        log("taught poses seen again (default): NMAE8 " + ", ".join(
            f"{lvl} {100 * taught['nmae8'][lvl]['mean'][-1]:.2f}%" for lvl in levels))


def _picture(images, pools, head, default_cfg, generator, cfg, path):
    """What the robot saw | the pose it answered | the true pose, for a few held-out poses taught
    nothing about: a game that teaches the poses after the pictured ones."""
    import jax.numpy as jnp

    from eval.metrics import nmae
    from robots.icub.model import PoseRenderer

    from oneshot.game import play

    pool = pools[head]
    n_pic = cfg.picture_poses
    teach = np.arange(n_pic, n_pic + cfg.teach)
    seen, answered, true, labels = [], [], [], []
    robot = PoseRenderer(camera="front", width=320, height=240)
    latents = play(jnp.asarray(pool.features[0]), jnp.asarray(pool.latents), teach, np.arange(n_pic),
                   trials.memory_method(default_cfg))  # (L, n_pic, m)
    for li, level in enumerate(pool.levels):
        poses = np.asarray(generator(latents[li]))
        for j in range(n_pic):
            seen.append(images[0, li, j])
            answered.append(robot(poses[j]))
            true.append(robot(pool.poses[j]))
            err = float(nmae(jnp.asarray(poses[j]), jnp.asarray(pool.poses[j])))
            labels.append(f"{level}: NMAE8 {100 * err:.1f}%")
    robot.close()
    from eval.figures import game_sheet

    return game_sheet(np.stack(seen), np.stack(answered), np.stack(true), labels, path)
