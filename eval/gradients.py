"""Gradients through the memory: learned temperature, learned key space, per-pair influence.

The paper fixes every part of USE by hand (d = n^(1/3), raw DINO keys). Here the memory A, the
generator G and the forward kinematics are all JAX, so the imitation error of a game,

    L = mean over held-out test images q of  err(G(A(T(q), T(K), V)), p*)

(``err`` in joint space, NMAE8 smoothed, or Cartesian, elbow and wrist in mm) can be differentiated with
respect to the temperature log d, a key transform T, the stored keys and values and the query.

The study (``run``) uses the demo's embedded defaults and feature pools:

* training games come from a pool under TRAINING conditions (its own, larger than the demo's, so
  that the nuisance directions are seen under several rooms and persons); every learned part is
  fitted there, once, offline;
* evaluation games are exactly the demo's held-out games (``eval.benchmark.DemoSpec``: 8 held-out
  people x rooms, 8 games each, 30 taught pairs, the shown test poses at every level the benchmark
  reports), so the raw rows equal the demo's table; ACQUIRE and USE stay one-shot at game time.

Every interval is a 95% two-stage cluster bootstrap over the base conditions (``eval.stats``), paired
per game for differences: the games of one person and room are not independent.

Every NMAE it reports (the ``*_nmae`` fields of its JSON and the held-out level tables) is NMAE8,
the mean over the 8 moving joints (``eval.metrics.nmae``), and the "joint" loss is NMAE8 smoothed.

Parts:

1. Temperature: a sweep of held-out NMAE8 against d (dot) or t (cosine), and log d learned with
   Adam on training games, several initial values (seeds) vmapped under one ``jit``, the training
   loop in ``lax.scan``; Adam's step size chosen by code from ``lr_scales`` on the selection games
   (``eval.tuning``).
2. Key space: a linear map T(x) = x + (x A) B^T of rank q. The closed form removes the directions
   along which features of one pose move when only the conditions change (top eigenvectors of the
   within-pose scatter: A = -U_r, B = U_r, so T = I - U_r U_r^T), r chosen on training games
   leaving each training condition out. The learned map trains A and B through the memory (metric
   learning through attention) from the identity (or from the closed form: ``learn_from``), with
   a weak pull towards its start; its step size and the pull's weight chosen by code from
   ``lr_projs`` x ``penalties`` on the selection games (``eval.tuning``).
3. Influence: for each held-out game, dL/db_i for per-pair log-weights b (softmax(s/d + b); removing
   pair i is b_i -> -inf, so the pair with the largest dL/db_i is predicted the most harmful),
   dL/dk_i and dL/dv_i, and the Jacobian of the answered pose with respect to the query; checked
   by removing pairs for real.

One concept: the gradient study (its settings, driver and the two learning studies); the libraries it
uses live beside it and their names are importable from here too: ``eval.differentiable`` (the
game as a differentiable function, the errors, ``fit``), ``eval.key_space`` (T, its closed form,
the choice of r) and ``eval.influence`` (per-pair influence, its check, the query Jacobian).
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from eval import trials
from eval.differentiable import LOSSES, answer_fn, batch_loss, error_fn, fit, game_loss, on_device, per_game_nmae
from eval.differentiable import ERRORS, icub_cartesian_error, icub_joint_error  # noqa: F401 (re-exported)
from eval.influence import influence, query_jacobian  # noqa: F401 (re-exported)
# ``run`` looks the influence check and the Jacobian sizes up in this module (tests replace them here)
from eval.influence import influence_check
from eval.influence import query_jacobian_sizes as _jacobians
from eval.key_space import nuisance_params, select_rank, within_pose_directions
from eval.key_space import transform  # noqa: F401 (re-exported)
from eval.stats import level_table as _level_table  # one table for every study
from eval.tuning import check_grids, choose_setting, search_rows
from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.provenance import run_info


@dataclasses.dataclass(frozen=True)
class GradientsConfig:
    """The gradient study's sizes. Evaluation games, generator and test pool are the demo's.

    Attributes:
      train_poses: poses in the study's own training-condition pool.
      train_conditions: base conditions of that pool.
      steps: Adam steps of each learned quantity.
      batch: training games per step.
      seeds: runs vmapped at once.
      lr_scales: Adam step sizes of the learned temperature (its log) tried, one chosen per loss on
        the selection games (``eval.tuning``; one value: no search).
      lr_projs: Adam step sizes of the learned key transform tried (with each of ``penalties``).
      rank: q, the rank of the learned part of the key transform.
      ranks: ranks r of the closed-form nuisance map tried (chosen on training games).
      penalties: weights of ||A - A0||^2 + ||B - B0||^2 tried (with each of ``lr_projs``).
      search_seeds: seeds of each candidate's fit in the search (the full ``steps``; the final fit
        uses ``seeds``).
      learn_from: start of the learned transform: identity or nuisance (the closed form).
      devices: split the seeds over this many devices (the seed count must be a multiple of it;
        none: the default device).
      sweep_points: temperatures of the swept curve.
      influence_games: held-out games of the influence check.
      loss: the error the key transform is trained on (the temperature is learned on both).
      quick: use the quick demo's dataset and pools (set by the quick preset).
    """

    train_poses: int = 64
    train_conditions: int = 3
    steps: int = 150
    batch: int = 8  # training games per step
    seeds: int = 4
    lr_scales: tuple[float, ...] = dataclasses.field(default=(0.01, 0.05, 0.2), metadata={"metavar": "X"})
    lr_projs: tuple[float, ...] = dataclasses.field(default=(5e-4, 2e-3, 8e-3), metadata={"metavar": "X"})
    rank: int = 16  # q, the rank of the learned part of the key transform
    ranks: tuple[int, ...] = (0, 1, 2, 4, 8, 16, 32, 64)  # r of the closed-form map, chosen on training games
    penalties: tuple[float, ...] = dataclasses.field(default=(1e-4, 1e-3, 1e-2), metadata={"metavar": "X"})
    search_seeds: int = 2  # seeds of each candidate's fit in the search
    learn_from: str = dataclasses.field(default="identity", metadata={"choices": ("identity", "nuisance")})
    devices: int | None = None  # split the seeds over this many devices (None: the default device)
    sweep_points: int = 25
    influence_games: int = 200
    loss: str = dataclasses.field(default="joint", metadata={"choices": ("joint", "cartesian")})
    quick: bool = dataclasses.field(default=False, metadata={"cli": False})

    @classmethod
    def small(cls) -> "GradientsConfig":
        """The quick preset (``--quick``; named small because a field is named quick): a version
        that fits in a test (reuses the quick demo's pools)."""
        return cls(train_poses=16, train_conditions=1, steps=25, batch=4, seeds=2, ranks=(0, 2, 4), rank=4,
                   lr_scales=(0.05, 0.2), lr_projs=(2e-3, 8e-3), penalties=(1e-3,), search_seeds=1,
                   sweep_points=5, influence_games=8, quick=True)


def run(out_dir: str | Path = "runs/gradients", cfg: GradientsConfig = GradientsConfig(), progress: bool = True,
        log=print) -> dict:
    """The study on the embedded defaults; writes ``gradients.json`` and PNG figures into ``out_dir``.

    Stages: the demo's defaults and pools; the paper's and the default's (head, memory) studies;
    the influence check on held-out games; the figures and the JSON."""
    from oneshot import io
    from robots.scene import World, WorldConfig

    error_fn(cfg.loss)
    check_grids(cfg)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    with World(WorldConfig()) as world:
        data = _study_data(cfg, world, progress, log)
        data.timings["data_s"] = time.perf_counter() - t0
        log(f"pools ready ({data.timings['data_s']:.1f} s): training {data.train_spec}, evaluation "
            f"the {data.spec.name} benchmark's held-out games")
        results = _run_studies(cfg, data, log)
        check, held = _run_influence(cfg, data, results, log)
        figs = _figures(results, check, held, data, world, out_dir)
    results["timings"] = {**data.timings, "total_s": time.perf_counter() - t0}
    results["run"] = run_info(cfg)
    io.write_json(out_dir / "gradients.json", io.jsonable(results))
    log(f"wrote {out_dir / 'gradients.json'}, " + ", ".join(str(f) for f in figs))
    return results


@dataclasses.dataclass
class _StudyData:
    """What the study works on: the demo's settings and G, pools, the studied (head, memory) pairs
    and the games drawn for training, selection and evaluation."""

    spec: object  # the benchmark spec of the evaluation games (eval.benchmark.DemoSpec)
    generator: object
    train_spec: object
    train_pools: dict
    test_pools: dict
    studies: dict
    draws: trials.Games  # training games (on the training pool's CLS head)
    sel_games: trials.Games  # selection games, training conditions
    eval_games: trials.Games  # the demo's held-out games
    timings: dict


def _study_data(cfg: GradientsConfig, world, progress: bool, log) -> _StudyData:
    from eval import benchmark as B
    from eval.benchmark_run import models
    from eval.game import PoolSpec, load_pools
    from eval.selection import project_default

    spec = B.DemoSpec.quick() if cfg.quick else B.DemoSpec()
    generator, extractor, natural = models(spec, progress, lambda s: None)
    train_spec = PoolSpec(cfg.train_poses, "train", cfg.train_conditions, seed=spec.seed)
    head, default_config = project_default(whole_image=True)
    heads = {h: B.POOL_HEADS[h] for h in dict.fromkeys(("cls", head))}  # only the views the studies use
    train_pools, _, _ = load_pools(train_spec, world, extractor, generator, progress, 0, heads)
    test_pools = held_out_pools(spec, world, extractor, generator, natural, progress, heads)
    n_default = test_pools[head].features.shape[-1]
    studies = {"paper": ("cls", trials.paper_config(test_pools["cls"].features.shape[-1])),
               "default": (head, dataclasses.replace(default_config, key_dim=n_default))}
    log(f"studies: paper = cls keys, dot, d = n^(1/3); default = {head} keys, {default_config}")
    k, n_tests = spec.teach_poses, spec.tests_per_game
    train_k = min(k, cfg.train_poses - n_tests)
    return _StudyData(
        spec, generator, train_spec, train_pools, test_pools, studies,
        draws=trials.draw_games(train_pools["cls"], cfg.seeds * cfg.steps * cfg.batch, train_k, n_tests,
                                seed=spec.seed + 21),
        sel_games=trials.draw_games(train_pools["cls"], 48, train_k, n_tests, seed=spec.seed + 31),
        eval_games=held_out_games(spec, test_pools["cls"], spec.games_per_condition),
        timings={})


def held_out_pools(spec, world, extractor, generator, natural, progress: bool, heads: dict) -> dict:
    """The demo's test pool (shared with its cache) at the levels the benchmark reports (its
    ``retake`` level holds only the taught poses' other takes)."""
    from eval import benchmark as B
    from eval.pools import at_levels

    pools, _, _ = B.load_pool(spec, "test", world, extractor, generator, natural, progress, heads=heads)
    return {h: at_levels(p, tuple(spec.levels)) for h, p in pools.items()}


def held_out_games(spec, pool: trials.FeaturePool, per_condition: int, seed_offset: int = 17) -> trials.Games:
    """Shown-pose games of the demo's draw (its seed: the same games as its table when
    ``per_condition`` is the spec's)."""
    from eval import benchmark as B

    return B.draw_games(pool, "shown", spec.teach_poses, spec.tests_per_game, per_condition, spec.seed + seed_offset)


def _run_studies(cfg: GradientsConfig, data: _StudyData, log) -> dict:
    """The temperature and key-space studies of each (head, memory) pair."""
    results = {"config": dataclasses.asdict(cfg), "benchmark": data.spec.to_json(),
               "levels": list(data.test_pools["cls"].levels), "taught_pairs": data.spec.teach_poses,
               "train_taught_pairs": int(data.draws.teach.shape[1]), "studies": {}}
    error = error_fn(cfg.loss)
    for sname, (h, mcfg) in data.studies.items():
        t = time.perf_counter()
        train = on_device(data.draws.on(data.train_pools[h]))
        held = on_device(data.eval_games.on(data.test_pools[h]))
        sel = on_device(data.sel_games.on(data.train_pools[h]))
        r = {"head": h, "memory": mcfg.to_dict()}
        r["temperature"] = temperature_study(mcfg, data.generator, error, train, held, sel, cfg)
        r["projection"] = projection_study(mcfg, data.generator, error, train, held, sel, cfg,
                                           np.asarray(data.train_pools[h].features), log)
        results["studies"][sname] = r
        log(f"{sname}: {time.perf_counter() - t:.1f} s")
        _log_study(sname, r, log)
    return results


def _run_influence(cfg: GradientsConfig, data: _StudyData, results: dict, log):
    """Which taught pairs help and which hurt, on held-out games of the default."""
    t = time.perf_counter()
    h, mcfg = data.studies["default"]
    pool = data.test_pools[h]
    per = -(-cfg.influence_games // int(np.shape(pool.features)[0]))
    infl = held_out_games(data.spec, pool, per, seed_offset=41)
    infl = infl.rows(0, cfg.influence_games) if len(infl) > cfg.influence_games else infl
    held = on_device(infl)
    check = influence_check(mcfg, data.generator, error_fn(cfg.loss), held)
    results["influence"] = {"study": "default", **check["summary"]}
    results["query_jacobian"] = _jacobians(mcfg, data.generator, held, games=min(8, cfg.influence_games))
    log(f"influence over {cfg.influence_games} held-out games ({time.perf_counter() - t:.1f} s): "
        f"removing the most harmful pair lowers L in {100 * check['summary']['p_lower_removing_most_harmful']:.0f}% "
        f"of games, a random pair in {100 * check['summary']['p_lower_removing_random']:.0f}%")
    return check, infl


def _figures(results: dict, check: dict, infl: trials.Games, data: _StudyData, world, out_dir: Path) -> list:
    from eval import benchmark as B
    from eval import figures_gradients as F

    figs = [F.temperature_figure(results, out_dir / "temperature.png"),
            F.projection_figure(results, out_dir / "projection.png")]
    g = 0
    cond = B.base_conditions(data.spec, "test")[int(infl.condition[g])]
    teach = infl.teach[g]
    ids = B.role_pose_ids(data.spec, "test", len(infl.pool.poses))[teach]  # the pool's own copies
    images = world.render(infl.pool.poses[teach], cond, takes=np.zeros(len(teach), int), ids=ids)
    figs.append(F.influence_figure(images, check["bias"][g], check["delta"][g], check["summary"],
                                   out_dir / "influence.png"))
    return figs


def _scale_grid(mcfg: M.MemoryConfig, points: int) -> np.ndarray:
    if mcfg.similarity == "cosine":
        return np.geomspace(1e-3, 1.0, points)
    return np.geomspace(0.3, 300.0, points)


def _reference_scales(mcfg: M.MemoryConfig) -> dict[str, float]:
    """The fixed values the learned one is compared with: the option set's own d or t first, then
    (dot) the paper's n^(1/3) and sqrt(n) where they differ from it."""
    n = mcfg.key_dim
    if mcfg.similarity == "cosine":
        return {"fixed t (default)": float(mcfg.temperature)}
    own = float(mcfg.initial_scale)
    out = {"fixed d (this option set)": own}
    for name, d in (("n^(1/3) (paper)", n ** (1 / 3)), ("sqrt(n)", n**0.5)):
        if not math.isclose(d, own, rel_tol=1e-9):
            out[name] = d
    return out


def _starts(ref: float, seeds: int) -> np.ndarray:
    """Initial log d (or log t) of ``seeds`` runs, spread around the fixed value by a factor e^-1 .. e^1."""
    return math.log(ref) + np.linspace(-1.0, 1.0, seeds) if seeds > 1 else np.array([math.log(ref)])


def _paired(a: np.ndarray, b: np.ndarray, levels, clusters: np.ndarray) -> dict:
    """Per-game difference a - b (L, G) as a level table (negative: a is better)."""
    return _level_table(a - b, levels, clusters)


def temperature_study(mcfg, generator, error, train: trials.Games, held: trials.Games, sel: trials.Games,
                      cfg) -> dict:
    """The memory's scale learned by gradient descent on ``train`` games (Adam's step size chosen on
    ``sel`` per loss), against the fixed scales, reported on ``held``; ``train`` and ``sel`` may not
    be test games (InputError)."""
    for games, who in ((train, "temperature_study (train)"), (sel, "temperature_study (sel)")):
        trials.refuse_test(games, who)
    levels, clusters = held.pool.levels, np.asarray(held.condition)
    answer = answer_fn(mcfg)
    per_game = jax.jit(per_game_nmae(answer, generator))
    grid = _scale_grid(mcfg, cfg.sweep_points)
    sweep = jax.jit(jax.vmap(per_game_nmae(answer, generator), in_axes=({"log_scale": 0}, None)))
    held_sweep = np.asarray(sweep({"log_scale": jnp.log(jnp.asarray(grid, jnp.float32))}, held))  # (S, L, G)
    train_sweep = np.asarray(sweep({"log_scale": jnp.log(jnp.asarray(grid, jnp.float32))}, sel))
    refs = _reference_scales(mcfg)
    ref_name, ref = next(iter(refs.items()))
    out = {"grid": grid, "held_out_sweep_nmae": held_sweep.mean(axis=(1, 2)),
           "train_sweep_nmae": train_sweep.mean(axis=(1, 2)), "references": refs, "losses": {}}
    fixed = {nm: np.asarray(per_game({"log_scale": jnp.float32(math.log(v))}, held)) for nm, v in refs.items()}
    out["fixed"] = {nm: _level_table(v, levels, clusters) for nm, v in fixed.items()}
    for loss_name in LOSSES if not cfg.quick else (cfg.loss,):
        def fit_scale(lr, seeds, draws, one=game_loss(answer, generator, error_fn(loss_name))):
            return fit(batch_loss(one), {"log_scale": jnp.asarray(_starts(ref, seeds), jnp.float32)}, draws,
                       cfg.steps, cfg.batch, optax.adam(lr), devices=cfg.devices)

        lr, search = choose_setting(lambda v: fit_scale(v, cfg.search_seeds, search_rows(train, cfg))["params"],
                                    per_game, sel, {f"lr{v:g}": v for v in cfg.lr_scales}, lambda v: (v,),
                                    "temperature_study (search)")
        fitted = fit_scale(lr, cfg.seeds, train)
        learned = np.asarray(fitted["params"]["log_scale"])
        per_seed = np.stack([np.asarray(per_game({"log_scale": jnp.float32(v)}, held)) for v in learned])  # (S, L, G)
        avg = per_seed.mean(0)
        out["losses"][loss_name] = {
            "lr": lr, "lr_search": search,
            "start_scale": np.exp(_starts(ref, cfg.seeds)), "learned_scale": np.exp(learned),
            "trajectory_scale": np.exp(np.asarray(fitted["trajectory"]["log_scale"])),
            "train_loss": np.asarray(fitted["loss"]),
            "held_out": _level_table(avg, levels, clusters),
            "held_out_minus_fixed": _paired(avg, fixed[ref_name], levels, clusters),
            "seed_spread_nmae": float(np.std(per_seed.mean(axis=(1, 2)))),
        }
    return out


def projection_study(mcfg, generator, error, train: trials.Games, held: trials.Games, sel: trials.Games, cfg,
                     train_features: np.ndarray, log) -> dict:
    """A learned key map (nuisance directions removed, then fitted) on ``train`` games, its rank and
    Adam's step and pull chosen on ``sel``, reported on ``held``; ``train`` and ``sel`` may not be test games (InputError)."""
    for games, who in ((train, "projection_study (train)"), (sel, "projection_study (sel)")):
        trials.refuse_test(games, who)
    levels, clusters = held.pool.levels, np.asarray(held.condition)
    answer = answer_fn(mcfg)
    per_game = jax.jit(per_game_nmae(answer, generator))
    u, var = within_pose_directions(train_features)
    raw = np.asarray(per_game({}, held))
    sel_scores, how = select_rank(per_game, train_features, sel, cfg.ranks)
    r_best = min(sel_scores, key=sel_scores.get)
    nuis = np.asarray(per_game(nuisance_params(u, r_best, r_best, noise=0.0), held))
    if cfg.learn_from not in ("identity", "nuisance"):
        raise InputError(f"learn_from must be 'identity' or 'nuisance', got {cfg.learn_from!r}")
    r_start = r_best if cfg.learn_from == "nuisance" else 0
    one = game_loss(answer, generator, error)

    def fit_map(setting, seeds, draws):
        return _fit_transform(one, u, r_start, cfg, setting, seeds, draws)

    grid = {f"lr{a:g}_pen{b:g}": (a, b) for a in cfg.lr_projs for b in cfg.penalties}
    (lr, pen), search = choose_setting(lambda v: fit_map(v, cfg.search_seeds, search_rows(train, cfg))["params"],
                                       per_game, sel, grid, lambda v: (v[0], -v[1]), "projection_study (search)")
    fitted = fit_map((lr, pen), cfg.seeds, train)
    q = fitted["params"]["A"].shape[-1]
    per_seed = np.stack([np.asarray(per_game(jax.tree.map(lambda x: x[s], fitted["params"]), held))
                         for s in range(cfg.seeds)])
    learned = per_seed.mean(0)
    log(f"  key space: r = {r_best} nuisance directions removed (chosen from {sorted(sel_scores)} {how}); "
        f"learned rank-{q} correction from {cfg.learn_from}, step {lr:g}, pull {pen:g} (chosen from "
        f"{len(grid)} on the selection games)")
    return {
        "rank_chosen": r_best, "selection_train_nmae": sel_scores, "selection": how,
        "within_pose_variance": var[:64],
        "learned_rank": q, "learned_from": cfg.learn_from, "lr": lr, "penalty": pen, "search": search,
        "raw": _level_table(raw, levels, clusters),
        "nuisance": _level_table(nuis, levels, clusters), "nuisance_minus_raw": _paired(nuis, raw, levels, clusters),
        "learned": _level_table(learned, levels, clusters), "learned_minus_raw": _paired(learned, raw, levels, clusters),
        "learned_minus_nuisance": _paired(learned, nuis, levels, clusters),
        "train_loss": np.asarray(fitted["loss"]),
        "seed_spread_nmae": float(np.std(per_seed.mean(axis=(1, 2)))),
    }


def _fit_transform(one, u: np.ndarray, r_start: int, cfg, setting: tuple[float, float], seeds: int,
                   draws: trials.Games) -> dict:
    """T fitted from its start (r_start nuisance directions removed) with Adam step and pull
    ``setting`` = (lr, penalty), ``seeds`` runs: the same start up to small random columns, and
    different training game draws (``draws`` holds seeds x steps x batch games)."""
    lr, pen = setting
    p0 = nuisance_params(u, r_start, cfg.rank, seed=0)
    params0 = jax.tree.map(lambda *x: jnp.stack(x), *[nuisance_params(u, r_start, cfg.rank, seed=s)
                                                       for s in range(seeds)])

    def penalty_fn(p):  # a pull towards the closed-form start
        return pen * sum(jnp.sum((p[k] - p0[k]) ** 2) for k in ("A", "B"))

    return fit(batch_loss(one), params0, draws, cfg.steps, cfg.batch, optax.adam(lr), penalty_fn,
               devices=cfg.devices)


def _log_study(name: str, r: dict, log) -> None:
    t = r["temperature"]
    for loss_name, lr in t["losses"].items():
        d = lr["held_out_minus_fixed"]["all"]
        log(f"  temperature ({loss_name} loss, step {lr['lr']:g}): learned {', '.join(f'{v:.3g}' for v in lr['learned_scale'])} -> held-out NMAE8 "
            f"{100 * lr['held_out']['all']['mean']:.2f}% ({100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}] vs fixed)")
    p = r["projection"]
    for part in ("raw", "nuisance", "learned"):
        log(f"  keys {part:9s}: held-out NMAE8 " + ", ".join(
            f"{lvl} {100 * p[part][lvl]['mean']:.2f} [{100 * p[part][lvl]['lo']:.2f}, {100 * p[part][lvl]['hi']:.2f}]%"
            for lvl in p[part] if lvl != "all"))
