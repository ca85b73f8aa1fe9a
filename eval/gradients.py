"""Gradients through the memory: learned temperature, learned key space, per-pair influence.

The paper fixes every part of USE by hand (d = n^(1/3), raw DINO keys). Here the memory A, the
generator G and the forward kinematics are all JAX, so the imitation error of a game,

    L = mean over held-out test images q of  err(G(A(T(q), T(K), V)), p*)

(``err`` in joint space, NMAE-like, or Cartesian, elbow and wrist in mm) can be differentiated with
respect to the temperature log d, a key transform T, the stored keys and values and the query.

The study (``run``) uses the demo's embedded defaults and feature pools:

* training games come from a pool under TRAINING conditions (its own, larger than the demo's, so
  that the nuisance directions are seen under several rooms and persons); every learned part is
  fitted there, once, offline;
* evaluation games are exactly the demo's held-out games (TEST conditions, novel poses), so the
  numbers compare with the demo's table; ACQUIRE and USE stay one-shot at game time.

Parts:

1. Temperature: a sweep of held-out NMAE against d (dot) or t (cosine), and log d learned with
   Adam on training games, several initial values (seeds) vmapped under one ``jit``, the training
   loop in ``lax.scan``.
2. Key space: a linear map T(x) = x + (x A) B^T of rank q. The closed form removes the directions
   along which features of one pose move when only the conditions change (top eigenvectors of the
   within-pose scatter: A = -U_r, B = U_r, so T = I - U_r U_r^T), r chosen on training games
   leaving each training condition out. The learned map trains A and B through the memory (metric
   learning through attention) from the identity (or from the closed form: ``learn_from``), with
   a weak pull towards its start.
3. Influence: for each held-out game, dL/db_i for per-pair log-weights b (softmax(s/d + b); removing
   pair i is b_i -> -inf, so the pair with the largest dL/db_i is predicted the most harmful),
   dL/dk_i and dL/dv_i, and the Jacobian of the answered pose with respect to the query; checked
   by removing pairs for real.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array, lax

from eval import trials
from eval.metrics import POSE_RANGE_DEG, mean_ci, nmae
from oneshot import losses
from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.game import game_arrays, play, recall
from oneshot.provenance import run_info
from robots.icub.kinematics import pose_points

LOSSES = ("joint", "cartesian")


def icub_joint_error(pose: Array, target: Array, eps: float = 0.01) -> Array:
    """(...,) NMAE of iCub poses (..., 10) [deg], smooth within ``eps`` degrees of 0."""
    return losses.joint_error(pose, target, POSE_RANGE_DEG, eps)


def _elbow_wrist(pose: Array) -> Array:
    return pose_points(pose)[..., 1:3, :]  # (..., 2 arms, elbow + wrist, 3)


def icub_cartesian_error(pose: Array, target: Array, eps: float = 1e-5) -> Array:
    """(...,) mean elbow and wrist distance of both arms [mm], through the JAX kinematics."""
    return losses.point_error(_elbow_wrist, pose, target, eps=eps, unit=1000.0)


ERRORS: dict[str, Callable[[Array, Array], Array]] = {"joint": icub_joint_error, "cartesian": icub_cartesian_error}


def error_fn(name: str) -> Callable[[Array, Array], Array]:
    if name not in ERRORS:
        raise InputError(f"loss must be one of {LOSSES}, got {name!r}")
    return ERRORS[name]


# ---------------------------------------------------------------------------------------------
# the differentiable game


def transform(params: dict, x: Array) -> Array:
    """T(x) = x + (x A) B^T when ``params`` has "A" and "B" (n, q); x unchanged otherwise."""
    if "A" not in params:
        return x
    return x + (x @ params["A"]) @ params["B"].T


def answer_fn(config: M.MemoryConfig) -> Callable:
    """(params, keys (P, n), values (P, m), queries (..., n), valid (P,) | None) -> latents (..., m).

    ``params`` may hold "log_scale" (log d, or log t for cosine; the config's value otherwise) and
    "A", "B" (the key transform); ACQUIRE stores the transformed pairs, USE answers."""
    method = trials.MemoryMethod(config)

    def answer(params: dict, keys: Array, values: Array, queries: Array, valid: Array | None = None) -> Array:
        return method(transform(params, keys), values, transform(params, queries), valid,
                      log_scale=params.get("log_scale"))

    return answer


def game_loss(answer: Callable, generator: Callable, error: Callable) -> Callable:
    """(params, pool, cond, teach, test) -> () loss of one game (:func:`oneshot.game.play`)."""

    def loss(params, pool: trials.FeaturePool, cond, teach, test):
        latent = play(pool.features[cond], pool.latents, teach, test, functools.partial(answer, params))
        return jnp.mean(error(generator(latent), pool.poses[test][None]))

    return loss


def batch_loss(one: Callable) -> Callable:
    """(params, pool, conds (G,), teach (G, P), test (G, T)) -> () mean of ``one`` over games."""

    def loss(params, pool, cond, teach, test):
        per = jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, pool, cond, teach, test)
        return jnp.mean(per)

    return loss


def per_game_nmae(answer: Callable, generator: Callable) -> Callable:
    """Jittable (params, games) -> (L, G) NMAE per level and game (the metric, not smoothed)."""

    def one(params, pool, cond, teach, test):
        latent = play(pool.features[cond], pool.latents, teach, test, functools.partial(answer, params))
        return nmae(generator(latent), pool.poses[test][None]).mean(-1)  # (L,)

    def fn(params, g: trials.Games):
        per = jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, g.pool, g.condition, g.teach, g.test)
        return per.T

    return fn


def on_device(games: trials.Games) -> trials.Games:
    """The games and their pool as device arrays."""
    return jax.tree.map(jnp.asarray, games)


def fit(loss: Callable, params0: dict, draws: trials.Games, steps: int, batch: int,
        optimizer: optax.GradientTransformation, penalty: Callable | None = None,
        devices: int | None = None) -> dict:
    """Adam (or any Optax optimizer) on a game loss, one run per seed, all seeds vmapped under one
    ``jit`` and the steps in ``lax.scan``.

    Args:
      loss: the batch loss (see ``batch_loss``).
      params0: initial params with a leading seed axis S on every leaf.
      draws: S * steps * batch training games (seed-major) on the training pool, each step's batch
        disjoint in draw.
      steps, batch: optimisation steps and games per step.
      optimizer: the Optax transformation.
      penalty: params -> () added to the loss (e.g. a pull towards the start).
      devices: split the seeds over this many devices (a ``seeds`` mesh axis; S must be a multiple
        of it); the pool is replicated. None: the default device.

    Returns:
      {"params": final (S, ...), "loss": (S, steps) training loss per step (penalty excluded),
       "trajectory": params per step (S, steps, ...)}.
    """
    s = jax.tree.leaves(params0)[0].shape[0]
    shape = (s, steps, batch)
    data = jax.tree.map(jnp.asarray, draws.pool)
    cond = jnp.asarray(draws.condition).reshape(shape)
    teach = jnp.asarray(draws.teach).reshape(shape + (-1,))
    test = jnp.asarray(draws.test).reshape(shape + (-1,))

    def objective(p, d, c, te, ts):
        value = loss(p, d, c, te, ts)
        return value + (penalty(p) if penalty is not None else 0.0), value

    def one_seed(d, p0, conds, teaches, tests):
        def step(carry, xs):
            p, st = carry
            (_, value), g = jax.value_and_grad(objective, has_aux=True)(p, d, *xs)
            updates, st = optimizer.update(g, st, p)
            p = optax.apply_updates(p, updates)
            return (p, st), (value, p)

        (p, _), (values, traj) = lax.scan(step, (p0, optimizer.init(p0)), (conds, teaches, tests))
        return p, values, traj

    if devices is not None:
        from jax.sharding import NamedSharding, PartitionSpec

        from oneshot import sharding as S

        mesh = S.make_mesh(devices, axis="seeds")
        if s % mesh.size:
            raise InputError(f"{s} seeds cannot be split evenly over {mesh.size} devices")
        split, whole = NamedSharding(mesh, PartitionSpec("seeds")), NamedSharding(mesh, PartitionSpec())
        params0, cond, teach, test = jax.tree.map(lambda x: S.place(np.asarray(x), split), (params0, cond, teach, test))
        data = jax.tree.map(lambda x: S.place(np.asarray(x), whole), data)
    p, values, traj = jax.jit(jax.vmap(one_seed, in_axes=(None, 0, 0, 0, 0)))(data, params0, cond, teach, test)
    if devices is not None:
        p, values, traj = jax.tree.map(lambda x: jnp.asarray(S.gather(x)), (p, values, traj))
    return {"params": p, "loss": values, "trajectory": traj}


# ---------------------------------------------------------------------------------------------
# the key space


def within_pose_directions(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal directions of how features of one pose move when only the conditions change.

    Args:
      features: (B, L, K, n) a pool's features (K poses, each seen under B x L conditions).

    Returns:
      (U (n, R) orthonormal columns, variances (R,)), most variance first; R <= B L K.
    """
    f = np.asarray(features, np.float64)
    b, l, k, n = f.shape
    resid = (f - f.mean(axis=(0, 1), keepdims=True)).transpose(2, 0, 1, 3).reshape(k * b * l, n)
    _, sv, vt = np.linalg.svd(resid, full_matrices=False)
    return vt.T.astype(np.float32), (sv**2 / max(k * (b * l - 1), 1)).astype(np.float32)


def nuisance_params(u: np.ndarray, r: int, q: int, seed: int = 0, noise: float = 1e-3) -> dict:
    """A, B (n, q) with T = I - U_r U_r^T (the first r columns); in the other q - r columns A is
    ``noise`` small (a start for learning; 0 gives exactly I - U_r U_r^T)."""
    n = u.shape[0]
    q = max(q, r, 1)
    rng = np.random.default_rng(seed)
    basis = np.zeros((n, q), np.float32)
    m = min(q, u.shape[1])
    basis[:, :m] = u[:, :m]
    if m < q:
        basis[:, m:] = rng.normal(size=(n, q - m)).astype(np.float32) / math.sqrt(n)
    a = np.zeros((n, q), np.float32)
    a[:, :r] = -basis[:, :r]
    a[:, r:] = noise * rng.normal(size=(n, q - r)).astype(np.float32) / math.sqrt(n)
    return {"A": jnp.asarray(a), "B": jnp.asarray(basis)}


# ---------------------------------------------------------------------------------------------
# influence


def influence(config: M.MemoryConfig, generator: Callable, error: Callable, keys: Array, values: Array,
              queries: Array, targets: Array) -> dict:
    """Which stored pairs help and which hurt one game's held-out loss.

    Args:
      config: the memory config (capacity is set to the number of pairs).
      keys (P, n), values (P, m): the taught pairs; queries (..., n), targets (..., 10).

    Returns:
      {"loss": (), "bias": (P,) dL/db_i (> 0: weighting pair i down, or removing it, lowers L),
       "keys": (P, n) dL/dk_i, "values": (P, m) dL/dv_i,
       "removed": (P,) the loss with pair i really removed}.
    """
    p = keys.shape[0]

    def loss(bias, k, v):
        mem = M.of_pairs(config, k, v)
        return losses.imitation_loss(mem, generator, error, queries, targets, slot_bias=bias)

    value, (g_b, g_k, g_v) = jax.value_and_grad(loss, argnums=(0, 1, 2))(jnp.zeros(p, keys.dtype), keys, values)

    def without(i):
        j = jnp.arange(p - 1)
        idx = jnp.where(j < i, j, j + 1)
        mem = M.of_pairs(config, keys[idx], values[idx])
        return losses.imitation_loss(mem, generator, error, queries, targets)

    removed = jax.vmap(without)(jnp.arange(p)) if p > 1 else jnp.full((1,), jnp.nan)
    return {"loss": value, "bias": g_b, "keys": g_k, "values": g_v, "removed": removed}


def query_jacobian(config: M.MemoryConfig, generator: Callable, keys: Array, values: Array, query: Array) -> Array:
    """(10, n) d pose / d query of the answered pose G(A(q, K, V)) at one query (n,)."""
    mem = M.of_pairs(config, keys, values)
    return jax.jacrev(lambda q: generator(recall(mem, q)))(query)


def influence_check(config: M.MemoryConfig, generator: Callable, error: Callable, data: trials.Games,
                    chunk: int = 8) -> dict:
    """Over many games: does removing the pair with the most harmful gradient lower the held-out
    loss more often than removing a random pair?

    Games run ``chunk`` at a time (vmapped under one ``jit``), which bounds the memory the
    removals take (P memories of P - 1 pairs per game).

    Returns per-game arrays: "loss" (G,), "bias" (G, P), "removed" (G, P), "delta" (G, P) (the
    change of L when pair i is removed), and the summary.
    """

    pool = data.pool

    def one(cond, teach, test):
        keys, values, queries = game_arrays(pool.features[cond], pool.latents, teach, test)
        r = influence(config, generator, error, keys, values, queries, pool.poses[test][None])
        return {k: r[k] for k in ("loss", "bias", "removed")}

    fn = jax.jit(jax.vmap(one))
    g = int(data.condition.shape[0])
    parts = []
    for s in range(0, g, chunk):
        idx = np.minimum(np.arange(s, s + chunk), g - 1)  # the last chunk repeats a game (same shape)
        res = fn(data.condition[idx], data.teach[idx], data.test[idx])
        parts.append(jax.tree.map(lambda x: np.asarray(x)[: min(chunk, g - s)], res))
    out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    base = out["loss"][:, None]
    delta = out["removed"] - base  # (G, P) change of L when pair i is removed
    worst = np.argmax(out["bias"], axis=1)
    d_worst = delta[np.arange(len(worst)), worst]
    return out | {"delta": delta, "summary": _influence_summary(delta, d_worst, out["bias"])}


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(G,) Spearman correlation of each row of a with the same row of b (continuous values)."""
    ra = np.argsort(np.argsort(a, axis=1), axis=1).astype(float)
    rb = np.argsort(np.argsort(b, axis=1), axis=1).astype(float)
    ra -= ra.mean(1, keepdims=True)
    rb -= rb.mean(1, keepdims=True)
    den = np.sqrt((ra**2).sum(1) * (rb**2).sum(1))
    return np.where(den > 0, (ra * rb).sum(1) / np.where(den > 0, den, 1.0), np.nan)


def _influence_summary(delta: np.ndarray, d_worst: np.ndarray, bias: np.ndarray) -> dict:
    lower_worst = (d_worst < 0).astype(float)
    lower_random = (delta < 0).mean(axis=1)
    # first order, removing pair i changes L by about -dL/db_i (times a factor of order one)
    rho = _rank_correlation(-bias, delta)
    best = delta.min(axis=1)
    return {
        "games": int(len(delta)),
        "p_lower_removing_most_harmful": float(lower_worst.mean()),
        "p_lower_removing_random": float(lower_random.mean()),
        "mean_delta_most_harmful": mean_ci(d_worst)[0].item(), "ci95_delta_most_harmful": mean_ci(d_worst)[1].item(),
        "mean_delta_random": float(delta.mean()), "ci95_delta_random": mean_ci(delta.mean(axis=1))[1].item(),
        "mean_delta_best_single_removal": float(best.mean()),
        "spearman_predicted_vs_actual": float(np.nanmean(rho)),
    }


# ---------------------------------------------------------------------------------------------
# the study


@dataclasses.dataclass(frozen=True)
class GradientsConfig:
    """The gradient study's sizes. Evaluation games, generator and test pool are the demo's.

    Attributes:
      train_poses: poses in the study's own training-condition pool.
      train_conditions: base conditions of that pool.
      steps: Adam steps of each learned quantity.
      batch: training games per step.
      seeds: runs vmapped at once.
      lr_scale: Adam step size of the learned temperature (its log).
      lr_proj: Adam step size of the learned key transform.
      rank: q, the rank of the learned part of the key transform.
      ranks: ranks r of the closed-form nuisance map tried (chosen on training games).
      penalty: weight of ||A - A0||^2 + ||B - B0||^2.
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
    lr_scale: float = 0.05
    lr_proj: float = 2e-3
    rank: int = 16  # q, the rank of the learned part of the key transform
    ranks: tuple[int, ...] = (0, 1, 2, 4, 8, 16, 32, 64)  # r of the closed-form map, chosen on training games
    penalty: float = 1e-3  # weight of ||A - A0||^2 + ||B - B0||^2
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
                   sweep_points=5, influence_games=8, quick=True)


def run(out_dir: str | Path = "runs/gradients", cfg: GradientsConfig = GradientsConfig(), progress: bool = True,
        log=print) -> dict:
    """The study on the embedded defaults; writes ``gradients.json`` and PNG figures into ``out_dir``.

    Stages: the demo's defaults and pools; the paper's and the default's (head, memory) studies;
    the influence check on held-out games; the figures and the JSON."""
    from oneshot import io
    from robots.scene import World, WorldConfig

    error_fn(cfg.loss)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    with World(WorldConfig()) as world:
        data = _study_data(cfg, world, progress, log)
        data.timings["data_s"] = time.perf_counter() - t0
        log(f"pools ready ({data.timings['data_s']:.1f} s): training {data.train_spec}, evaluation "
            f"{data.test_spec}")
        results = _run_studies(cfg, data, log)
        check, held = _run_influence(cfg, data, results, log)
        figs = _figures(results, check, held, data, world, out_dir)
    results["timings"] = {**data.timings, "total_s": time.perf_counter() - t0}
    results["run"] = run_info(cfg)
    io.write_json(out_dir / "gradients.json", _jsonable(results))
    log(f"wrote {out_dir / 'gradients.json'}, " + ", ".join(str(f) for f in figs))
    return results


@dataclasses.dataclass
class _StudyData:
    """What the study works on: the demo's settings and G, pools, the studied (head, memory) pairs
    and the games drawn for training, selection and evaluation."""

    dcfg: object
    generator: object
    train_spec: object
    test_spec: object
    train_pools: dict
    test_pools: dict
    studies: dict
    draws: trials.Games  # training games (on the training pool's CLS head)
    sel_games: trials.Games  # selection games, training conditions
    eval_games: trials.Games  # the demo's held-out games
    timings: dict


def _study_data(cfg: GradientsConfig, world, progress: bool, log) -> _StudyData:
    from eval import demo as D
    from eval.game import PoolSpec, ensure_dataset, ensure_generator
    from oneshot.extractor import load_extractor

    dcfg = D.DemoConfig.quick() if cfg.quick else D.DemoConfig()
    dataset_path, _ = ensure_dataset(progress, dcfg.dataset_step_mm, dcfg.dataset_samples)
    generator, _ = ensure_generator(dataset_path, progress, log=lambda s: None)
    extractor = load_extractor()
    train_spec = PoolSpec(cfg.train_poses, "train", cfg.train_conditions, seed=dcfg.seed)
    test_spec = PoolSpec(dcfg.test_poses, "test", dcfg.test_conditions, seed=dcfg.seed + 100)
    demo_train_spec = PoolSpec(dcfg.train_poses, "train", dcfg.train_conditions, seed=dcfg.seed)
    train_pools, _, _ = D.load_pools(train_spec, world, extractor, generator, progress, 0)
    test_pools, _, _ = D.load_pools(test_spec, world, extractor, generator, progress, dcfg.picture_poses)
    demo_train, _, _ = D.load_pools(demo_train_spec, world, extractor, generator, progress, 0)
    head, name, _ = D.choose_default(demo_train, dcfg, generator)
    n_default = test_pools[head].features.shape[-1]
    studies = {"paper": ("cls", trials.paper_config(test_pools["cls"].features.shape[-1])),
               "default": (head, trials.candidate_configs(n_default)[name])}
    log(f"studies: paper = cls keys, dot, d = n^(1/3); default = {head} keys, {name}")
    k, n_tests = dcfg.teach, dcfg.tests
    train_k = min(k, cfg.train_poses - n_tests)
    return _StudyData(
        dcfg, generator, train_spec, test_spec, train_pools, test_pools, studies,
        draws=trials.draw_games(train_pools["cls"], cfg.seeds * cfg.steps * cfg.batch, train_k, n_tests,
                                seed=dcfg.seed + 21),
        sel_games=trials.draw_games(train_pools["cls"], 48, train_k, n_tests, seed=dcfg.seed + 31),
        eval_games=trials.draw_games(test_pools["cls"], dcfg.test_games, k, n_tests, seed=dcfg.seed + 11),
        timings={})


def _run_studies(cfg: GradientsConfig, data: _StudyData, log) -> dict:
    """The temperature and key-space studies of each (head, memory) pair."""
    results = {"config": dataclasses.asdict(cfg), "demo_config": dataclasses.asdict(data.dcfg),
               "levels": list(data.test_pools["cls"].levels), "taught_pairs": data.dcfg.teach,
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
    dcfg = data.dcfg
    infl = trials.draw_games(data.test_pools[h], cfg.influence_games, dcfg.teach, dcfg.tests, seed=dcfg.seed + 41)
    held = on_device(infl)
    check = influence_check(mcfg, data.generator, error_fn(cfg.loss), held)
    results["influence"] = {"study": "default", **check["summary"]}
    results["query_jacobian"] = _jacobians(mcfg, data.generator, held, games=min(8, cfg.influence_games))
    log(f"influence over {cfg.influence_games} held-out games ({time.perf_counter() - t:.1f} s): "
        f"removing the most harmful pair lowers L in {100 * check['summary']['p_lower_removing_most_harmful']:.0f}% "
        f"of games, a random pair in {100 * check['summary']['p_lower_removing_random']:.0f}%")
    return check, infl


def _figures(results: dict, check: dict, infl: trials.Games, data: _StudyData, world, out_dir: Path) -> list:
    from eval import figures_gradients as F
    from eval.game import pool_conditions

    figs = [F.temperature_figure(results, out_dir / "temperature.png"),
            F.projection_figure(results, out_dir / "projection.png")]
    g = 0
    cond = pool_conditions(data.test_spec)[int(infl.condition[g])][0]
    teach = infl.teach[g]
    images = world.render(infl.pool.poses[teach], cond, takes=np.zeros(len(teach), int))
    figs.append(F.influence_figure(images, check["bias"][g], check["delta"][g], check["summary"],
                                   out_dir / "influence.png"))
    return figs


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _scale_grid(mcfg: M.MemoryConfig, points: int) -> np.ndarray:
    if mcfg.similarity == "cosine":
        return np.geomspace(1e-3, 1.0, points)
    return np.geomspace(0.3, 300.0, points)


def _reference_scales(mcfg: M.MemoryConfig) -> dict[str, float]:
    n = mcfg.key_dim
    if mcfg.similarity == "cosine":
        return {"fixed t (default)": float(mcfg.temperature)}
    return {"n^(1/3) (paper)": n ** (1 / 3), "sqrt(n)": n**0.5}


def _level_table(per_game: np.ndarray, levels) -> dict:
    """(L, G) -> {level: {mean, ci95}} and "all" (mean over levels per game)."""
    out = {}
    for li, lvl in enumerate(levels):
        m, h = mean_ci(per_game[li])
        out[lvl] = {"mean": float(m), "ci95": float(h)}
    m, h = mean_ci(per_game.mean(0))
    out["all"] = {"mean": float(m), "ci95": float(h)}
    return out


def _paired(a: np.ndarray, b: np.ndarray, levels) -> dict:
    """Per-game difference a - b (L, G) as a level table (negative: a is better)."""
    return _level_table(a - b, levels)


def temperature_study(mcfg, generator, error, train: trials.Games, held: trials.Games, sel: trials.Games,
                      cfg) -> dict:
    levels = held.pool.levels
    answer = answer_fn(mcfg)
    per_game = jax.jit(per_game_nmae(answer, generator))
    grid = _scale_grid(mcfg, cfg.sweep_points)
    sweep = jax.jit(jax.vmap(per_game_nmae(answer, generator), in_axes=({"log_scale": 0}, None)))
    held_sweep = np.asarray(sweep({"log_scale": jnp.log(jnp.asarray(grid, jnp.float32))}, held))  # (S, L, G)
    train_sweep = np.asarray(sweep({"log_scale": jnp.log(jnp.asarray(grid, jnp.float32))}, sel))
    refs = _reference_scales(mcfg)
    ref_name, ref = next(iter(refs.items()))
    # seeds start spread around the fixed value, a factor e^-1 .. e^1
    starts = math.log(ref) + np.linspace(-1.0, 1.0, cfg.seeds) if cfg.seeds > 1 else np.array([math.log(ref)])
    out = {"grid": grid, "held_out_sweep_nmae": held_sweep.mean(axis=(1, 2)),
           "train_sweep_nmae": train_sweep.mean(axis=(1, 2)), "references": refs, "losses": {}}
    fixed = {nm: np.asarray(per_game({"log_scale": jnp.float32(math.log(v))}, held)) for nm, v in refs.items()}
    out["fixed"] = {nm: _level_table(v, levels) for nm, v in fixed.items()}
    for loss_name in LOSSES if not cfg.quick else (cfg.loss,):
        one = game_loss(answer, generator, error_fn(loss_name))
        fitted = fit(batch_loss(one), {"log_scale": jnp.asarray(starts, jnp.float32)}, train, cfg.steps,
                     cfg.batch, optax.adam(cfg.lr_scale), devices=cfg.devices)
        learned = np.asarray(fitted["params"]["log_scale"])
        per_seed = np.stack([np.asarray(per_game({"log_scale": jnp.float32(v)}, held)) for v in learned])  # (S, L, G)
        avg = per_seed.mean(0)
        out["losses"][loss_name] = {
            "start_scale": np.exp(starts), "learned_scale": np.exp(learned),
            "trajectory_scale": np.exp(np.asarray(fitted["trajectory"]["log_scale"])),
            "train_loss": np.asarray(fitted["loss"]),
            "held_out": _level_table(avg, levels),
            "held_out_minus_fixed": _paired(avg, fixed[ref_name], levels),
            "seed_spread_nmae": float(np.std(per_seed.mean(axis=(1, 2)))),
        }
    return out


def projection_study(mcfg, generator, error, train: trials.Games, held: trials.Games, sel: trials.Games, cfg,
                     train_features: np.ndarray, log) -> dict:
    levels = held.pool.levels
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
    p0 = nuisance_params(u, r_start, cfg.rank, seed=0)
    # seeds: the same start up to small random columns, and different training game draws
    starts = [nuisance_params(u, r_start, cfg.rank, seed=s) for s in range(cfg.seeds)]
    params0 = jax.tree.map(lambda *x: jnp.stack(x), *starts)
    q = params0["A"].shape[-1]

    def penalty_fn(p):  # a pull towards the closed-form start
        return cfg.penalty * sum(jnp.sum((p[k] - p0[k]) ** 2) for k in ("A", "B"))

    one = game_loss(answer, generator, error)
    fitted = fit(batch_loss(one), params0, train, cfg.steps, cfg.batch, optax.adam(cfg.lr_proj), penalty_fn,
                 devices=cfg.devices)
    per_seed = np.stack([np.asarray(per_game(jax.tree.map(lambda x: x[s], fitted["params"]), held))
                         for s in range(cfg.seeds)])
    learned = per_seed.mean(0)
    log(f"  key space: r = {r_best} nuisance directions removed (chosen from {sorted(sel_scores)} {how}); "
        f"learned rank-{q} correction from {cfg.learn_from}")
    return {
        "rank_chosen": r_best, "selection_train_nmae": sel_scores, "selection": how,
        "within_pose_variance": var[:64],
        "learned_rank": q, "learned_from": cfg.learn_from,
        "raw": _level_table(raw, levels),
        "nuisance": _level_table(nuis, levels), "nuisance_minus_raw": _paired(nuis, raw, levels),
        "learned": _level_table(learned, levels), "learned_minus_raw": _paired(learned, raw, levels),
        "learned_minus_nuisance": _paired(learned, nuis, levels),
        "train_loss": np.asarray(fitted["loss"]),
        "seed_spread_nmae": float(np.std(per_seed.mean(axis=(1, 2)))),
    }


def select_rank(per_game: Callable, features: np.ndarray, sel: trials.Games, ranks) -> tuple[dict, str]:
    """Mean NMAE of games under training conditions for each number r of removed directions.

    With several training conditions the directions are estimated without the condition a game is
    played in (leave one condition out), so the choice is not fitted to its own games; with one
    condition they come from the same condition (said in the returned text)."""
    b = features.shape[0]
    q = max(ranks)
    conds = np.asarray(sel.condition)
    folds = range(b) if b > 1 else [None]
    per_r = {r: np.zeros(len(conds)) for r in ranks}
    for c in folds:
        u, _ = within_pose_directions(features if c is None else np.delete(features, c, axis=0))
        mask = np.ones(len(conds), bool) if c is None else conds == c
        for r in ranks:
            if r > u.shape[1]:
                continue
            scores = np.asarray(per_game(nuisance_params(u, r, q, noise=0.0), sel)).mean(0)  # (G,)
            per_r[r][mask] = scores[mask]
    scores = {r: float(v.mean()) for r, v in per_r.items() if np.all(v > 0)}
    how = "leaving each training condition out" if b > 1 else "on the one training condition (in sample)"
    return scores, how


def _jacobians(mcfg, generator, held: trials.Games, games: int) -> dict:
    """Size of d pose / d query at the held-out queries of a few games (level `same`)."""
    norms, tops, rel = [], [], []
    fn = jax.jit(functools.partial(query_jacobian, mcfg, generator))
    for g in range(games):
        keys, vals, queries = game_arrays(held.pool.features[held.condition[g]], held.pool.latents,
                                          held.teach[g], held.test[g][:4])
        for q in queries[0]:
            jac = np.asarray(fn(keys, vals, q))
            sv = np.linalg.svd(jac, compute_uv=False)
            norms.append(np.linalg.norm(jac))
            tops.append(sv[:3])
            # degrees the pose moves for a feature change of 1% of the query's norm, along the worst direction
            rel.append(sv[0] * 0.01 * float(np.linalg.norm(q)))
    return {"frobenius_deg_per_unit": float(np.mean(norms)), "top_singular_values": np.mean(tops, 0),
            "deg_per_1pct_query_change_worst_direction": float(np.mean(rel)), "queries": len(norms)}


def _log_study(name: str, r: dict, log) -> None:
    t = r["temperature"]
    for loss_name, lr in t["losses"].items():
        d = lr["held_out_minus_fixed"]["all"]
        log(f"  temperature ({loss_name} loss): learned {', '.join(f'{v:.3g}' for v in lr['learned_scale'])} -> held-out NMAE "
            f"{100 * lr['held_out']['all']['mean']:.2f}% ({100 * d['mean']:+.2f} ± {100 * d['ci95']:.2f} vs fixed)")
    p = r["projection"]
    for part in ("raw", "nuisance", "learned"):
        log(f"  keys {part:9s}: held-out NMAE " + ", ".join(
            f"{lvl} {100 * p[part][lvl]['mean']:.2f} ± {100 * p[part][lvl]['ci95']:.2f}%" for lvl in ("same", "mild", "strong")
            if lvl in p[part]))
