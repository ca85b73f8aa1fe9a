"""``oneshot benchmark``: build (or reuse) the three pools, choose on selection and validation
conditions, then report on the held-out test conditions with clustered intervals.

Stages: the natural-pose dataset, G and F; the pools of every role (``eval.benchmark``); the default memory
and head chosen on selection conditions, the MLP's settings on validation conditions, and the nuisance
directions removed in the ``default_nuisance`` row (estimated on validation conditions, their number chosen on
selection conditions; ``eval.selection``); then every method on every feature head on the same test games
(on JAX's default device, or the host's CPU if asked: ``eval.sharded.games_on``), for ``shown`` and
``natural`` test poses apart; the summary (NMAE8 with 95% cluster-bootstrap intervals over base conditions,
the spread between them, NMAE10 named, per-joint errors, elbow and wrist error in mm, the operational
fraction), the taught poses seen again on another take, and the figures.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Callable

import numpy as np

from eval import benchmark as B
from eval import trials
from eval.adapter import adapted_rows, curve_summary, fit_adapters, learn_adapters
from eval.benchmark_table import PAIRED, print_table
from eval.copy_rows import copy_rows, split_copies
from eval.key_space import without_directions
from eval.metrics import OPERATIONAL_NMAE
from eval.peer import PEER_HEAD, peer_results
from oneshot.errors import InputError
from eval.sharded import games_on
from eval.selection import (choose_augment, choose_nuisance, chosen_record, default_candidates, project_row,
                            select_defaults, validate_mlp)
from eval.stats import crossed_bootstrap, level_table, summarise as summarise_result
from oneshot import io
from oneshot.compilation import CompileCounter, compile_threads
from oneshot.provenance import run_info

OUTPUT_FILES = ("benchmark.json", "per_condition.png", "learning_curves.png", "adapter_curve.png")
"""What :func:`run` writes into its output folder."""

SCALAR_METRICS = ("nmae8", "nmae10", "elbow_mm", "wrist_mm", "operational")
CURVE_METHODS = ("paper", "default", "nearest", "sqrt_n", "cosine", "mean", "default_nuisance", "default_mirrored",
                 "default_augmented", "default_nuisance_augmented")
"""Methods run at every pair count; the MLP at the largest only (its Adam steps: most of a run's time)
and the oracle at none (it needs no pairs)."""


def models(spec: B.BenchmarkSpec, progress: bool, log):
    """G, F, and the natural-pose dataset's held-out poses (N, 10) [deg] (the natural test poses)."""
    from eval.game import ensure_dataset, ensure_generator
    from oneshot.extractor import load_extractor
    from train.dataset import DatasetConfig
    from train.poses import load_pose_dataset, split_dataset
    from train.vae import TrainConfig

    # first: a missing or bad model is said before any work
    extractor = load_extractor(spec.extractor, backend=spec.backend, dtype=spec.dtype, quantize=spec.quantize)
    if spec.pose:
        from oneshot.pose.model import check

        try:
            check()  # its files and runtime, or a one-line error with the hint
        except InputError as e:
            raise InputError(f"{e}; or --no-pose (no pose detector rows)") from None
    log(f"extractor: {spec.extractor} ({extractor.identity})")
    data = DatasetConfig.quick() if spec.dataset_quick else DatasetConfig()
    path, built = ensure_dataset(progress, data.step_mm, data.samples)
    log(f"dataset: {'built' if built else 'reused'} {path}")
    said = []
    generator, built = ensure_generator(path, progress, log=said.append)
    log(said[0] if said and not built else f"generator: {'trained' if built else 'reused'} {generator.folder}")
    tcfg = TrainConfig()
    _, held_out = split_dataset(load_pose_dataset(path), tcfg.test_fraction, tcfg.seed)
    return generator, extractor, natural_poses(generator, held_out.joints_deg, log)


def natural_poses(generator, local: np.ndarray, log) -> np.ndarray:
    """The natural test poses: the embedded generator's own held-out part (``eval.game.HELD_OUT_FILE``)
    where it ships one, else ``local`` (this machine's dataset's); says which, and whether this
    machine's held-out part is the same."""
    from eval.game import embedded_held_out

    embedded = embedded_held_out(generator)
    if embedded is None:
        log(f"natural test poses: this machine's dataset's held-out part ({len(local)} poses)")
        return local
    if embedded.shape == np.shape(local):
        n = int(np.sum(np.any(embedded != local, axis=-1)))
        same = "the same as this machine's" if n == 0 else f"this machine's differs in {n} of {len(local)} poses"
    else:
        same = f"this machine's has {len(local)} poses"
    log(f"natural test poses: the held-out part the generator was trained apart from ({len(embedded)} poses, "
        f"train/embedded; {same})")
    return embedded


def _pools(spec: B.BenchmarkSpec, extractor, generator, natural, progress: bool, log, keep: int = 0):
    """{role: {head: FeaturePool}}, the kept test images, seconds spent (``eval.render_pool``), and
    the test images' hands out of view (:func:`hands_out_of_view`)."""
    from eval.render_pool import render_workers
    from robots.scene import World, WorldConfig

    pools, images = {}, None
    seconds = {"render_s": 0.0, "features_s": 0.0, "pose_s": 0.0, "crop_s": 0.0, "wait_s": 0.0}
    workers = render_workers()
    with World(WorldConfig()) as world:
        hands = hands_out_of_view(spec, world, generator, natural)
        for role in ("selection", "validation", "test") + (("adapter",) if spec.adapter_conditions else ()):
            pools[role], kept, s = B.load_pool(spec, role, world, extractor, generator, natural, progress,
                                               keep if role == "test" else 0, log)
            images = kept if role == "test" else images
            for k in seconds:
                seconds[k] += s.get(k, 0.0)
            how = "reused" if s["cached"] else (
                f"built, rendering {s['render_s']:.1f} s " + (f"in {workers} worker processes" if workers else
                "in this process") + f", pose view {s.get('pose_s', 0.0):.1f} s, "
                + (f"crops found in the workers {s.get('crop_s', 0.0):.1f} s, " if workers else "")
                + f"F {s['features_s']:.1f} s, "
                f"waiting for images {s.get('wait_s', 0.0):.1f} s")
            log(f"pool {role}: {how} ({len(B.base_conditions(spec, role))} base conditions)")
    seconds["render_workers"] = workers
    return pools, images, seconds, hands


def hands_out_of_view(spec: B.BenchmarkSpec, world, generator, natural, role: str = "test") -> dict:
    """{kind of test pose: {level: share of the role's images with at least one of the examiner's
    hands out of the frame}}: the very images the pools hold (their poses, conditions, takes and
    pose ids), tested by projection (``World.hands_in_view``), not by rendering."""
    plan, levels = B.pool_plan(spec, role), B.pool_levels(spec)
    _, poses = B.pool_poses(spec, role, generator, natural)
    ids, bases = B.role_pose_ids(spec, role, len(poses)), B.base_conditions(spec, role)
    conds = [B.level_conditions(spec, base, b) for b, base in enumerate(bases)]
    out = {}
    for sec in (s for s in plan if s.name in ("shown", "natural")):
        p, i = poses[sec.start:sec.stop], ids[sec.start:sec.stop]
        for lv in sec.levels:
            take = np.full(len(p), levels.index(lv))
            seen = np.concatenate([world.hands_in_view(p, c[lv], take, i) for c in conds])
            out.setdefault(sec.name, {})[lv] = float(np.mean(~seen.all(axis=1)))
    return out


def head_methods(n: int, default_config) -> dict:
    """The methods played at every count for a head of n features (the MLP, at the largest count
    only, is :func:`_mlp_results`')."""
    base = trials.paper_config(n)
    curve = {
        "paper": trials.memory_method(base),
        "default": trials.memory_method(dataclasses.replace(default_config, key_dim=n)),
        "nearest": trials.nearest_neighbour,
        "sqrt_n": trials.memory_method(dataclasses.replace(base, scale="sqrt")),
        "cosine": trials.memory_method(dataclasses.replace(base, similarity="cosine", temperature=0.05)),
        "mean": trials.mean_latent,
    }
    return curve


def held_out_results(pools: dict, spec: B.BenchmarkSpec, generator, default_config, mlps: dict,
                 evaluate: Callable | None = None, nuisance: dict | None = None, mirrored: dict | None = None,
                 augmented: dict | None = None, adapters: dict | None = None, learned: dict | None = None) -> dict:
    """{kind: {"clusters": (G,), "heads": {head: {"novel"/"taught": {method: {metric: (C, L, G)}}}},
    "oracle": {metric: (1, L, G)}, "mlp_clusters": (G_mlp,)}} on the same test games for every head
    and method (the MLP on the first ``mlp_games_per_condition`` of each condition's games).
    ``nuisance`` ({head: (U, Choice)} of ``eval.selection.choose_nuisance``) adds the method
    ``default_nuisance``: the default on the head's features with U's directions removed.
    ``mirrored`` ({head: its mirrored twin pool}) adds ``default_mirrored``: the default taught each
    pair twice, as shown and mirrored (``eval.pools.with_mirrored``), at every count of pairs shown.
    ``augmented`` ({head: [its augmented copies' pools]}) adds ``default_augmented`` (and, with
    ``nuisance``, ``default_nuisance_augmented``): each taught pair stored with its copies' keys too
    (``eval.pools.with_taught_copies``), at every count of pairs shown. ``adapters`` ({head: {N: (U,
    Choice)}}, ``eval.adapter.fit_adapters``) adds ``default_adapted`` and its learning curve over
    training people, and ``learned`` ({head: ({"A", "B"}, record)}, ``eval.adapter.learn_adapters``)
    ``default_learned_adapter`` (``eval.adapter.adapted_rows``)."""
    evaluate = evaluate or trials.evaluate
    # made once per head: both kinds of test pose then share the pool (and its spans)
    removed = {h: without_directions(p, nuisance[h][0]) for h, p in pools.items()} if nuisance is not None else {}
    first = next(iter(pools.values()))
    drawn = {kind: B.draw_games(first, kind, spec.teach_poses, spec.tests_per_game, spec.games_per_condition,
                                spec.seed + 17) for kind in KINDS}
    top = _mlp_results(pools, drawn, spec, generator, mlps, evaluate)
    curves = {h: head_methods(int(np.shape(p.features)[-1]), default_config) for h, p in pools.items()}
    out = {}
    for kind, games in drawn.items():
        heads = {}
        for head, pool in pools.items():
            curve = curves[head]
            g = games.on(pool)
            # the taught poses seen again are measured in every game (one program for both kinds)
            res = evaluate(g, curve, list(spec.counts), generator, taught=True, per_pose=("nmae8",))
            res["novel"].update(top[kind][head])
            if head in removed:
                extra = evaluate(g.on(removed[head]), {"default_nuisance": curve["default"]}, list(spec.counts),
                                 generator, taught=True, per_pose=("nmae8",))
                for part in ("novel", "taught"):
                    res[part].update(extra[part])
            res["novel"].update(copy_rows(g, (mirrored or {}).get(head), (augmented or {}).get(head),
                                          removed.get(head), nuisance[head][0] if head in removed else None,
                                          curve["default"], spec.counts, generator, evaluate))
            if adapters and head in adapters:
                res["novel"].update(adapted_rows(g, adapters[head], curve["default"], spec.counts, generator, evaluate,
                                                 (learned or {}).get(head, (None,))[0]))
            heads[head] = res
        oracle = evaluate(games, {}, [spec.counts[-1]], generator, oracle=generator.oracle, taught=False)
        out[kind] = {"clusters": np.asarray(games.condition), "tests": np.asarray(games.test), "heads": heads,
                     "adapter_people": max((max(f) for f in (adapters or {}).values()), default=0),
                     "oracle": oracle["novel"]["oracle"],
                     "mlp_clusters": np.asarray(B.first_games(games, spec.mlp_games_per_condition,
                                                              spec.games_per_condition).condition)}
        if PEER_HEAD in pools:  # the detector retargeted, no memory: on the same games' test poses
            out[kind]["peer"] = peer_results(games.on(pools[PEER_HEAD]))
    return out


KINDS = ("shown", "natural")
"""The kinds of held-out test pose, each its own games (the same conditions and taught pairs)."""


def _mlp_results(pools: dict, drawn: dict, spec: B.BenchmarkSpec, generator, mlps: dict,
                 evaluate: Callable) -> dict:
    """{kind: {head: {"mlp": {metric: (1, L, G_mlp)}}}}: the MLP of each head at the largest count on
    the first ``mlp_games_per_condition`` games of each condition. The kinds' games teach the same
    pairs (``eval.pools.draw_games_of_kind`` draws the taught poses first), so each MLP is trained
    once and answers every kind's test poses; games that differ are played apart."""
    few = {kind: B.first_games(g, spec.mlp_games_per_condition, spec.games_per_condition) for kind, g in drawn.items()}
    lead, *rest = KINDS
    shared = all(np.array_equal(few[k].condition, few[lead].condition) and np.array_equal(few[k].teach, few[lead].teach)
                 for k in rest)
    out = {kind: {} for kind in KINDS}
    for head, pool in pools.items():
        top = {"mlp": mlps[head][0]}
        if shared:
            r = evaluate(few[lead].on(pool), top, [spec.counts[-1]], generator, taught=False,
                         extra_tests={k: few[k].test for k in rest})
            for kind in KINDS:
                out[kind][head] = r["novel" if kind == lead else kind]
        else:
            for kind in KINDS:
                out[kind][head] = evaluate(few[kind].on(pool), top, [spec.counts[-1]], generator, taught=False)["novel"]
    return out


def summarise_method(r: dict, clusters: np.ndarray, levels: tuple, tested: tuple, seed: int,
                     tests: np.ndarray | None = None) -> dict:
    """{metric: {level: {mean, lo, hi, between_sd} lists over counts}, "joint_err": {level: (10,)
    at the largest count}, "per_condition": {level: cluster means at the largest count}}. Where the
    result holds NMAE8 per test pose ("nmae8_poses") and ``tests`` (G, T) names the games' test
    poses, NMAE8's levels also get "lo_poses" and "hi_poses": the interval that resamples the test
    poses as well as the conditions (``eval.stats.crossed_bootstrap``)."""
    idx = [levels.index(lv) for lv in tested]
    out = summarise_result({m: np.asarray(r[m])[:, idx] for m in SCALAR_METRICS}, clusters, tested,
                           range(np.shape(r["nmae8"])[0]), seed=seed)
    if "nmae8_poses" in r and tests is not None and len(np.unique(clusters)) > 1:
        lo, hi = crossed_bootstrap(np.asarray(r["nmae8_poses"])[:, idx], tests, clusters, seed=seed)
        for i, lv in enumerate(tested):
            out["nmae8"][lv].update(lo_poses=lo[:, i].tolist(), hi_poses=hi[:, i].tolist())
    if "joint_err" in r:
        j = np.asarray(r["joint_err"])  # (C, L, J, G)
        out["joint_err"] = {lv: j[-1, levels.index(lv)].mean(-1).tolist() for lv in tested}
    n8 = np.asarray(r["nmae8"])[-1]
    out["per_condition"] = {lv: [float(n8[levels.index(lv), clusters == c].mean()) for c in np.unique(clusters)]
                            for lv in tested}
    return out


def summarise(results: dict, pools: dict, seed: int) -> dict:
    """The JSON-ready summary of :func:`held_out_results`."""
    first = next(iter(pools.values()))
    levels = first.levels
    out = {}
    for kind, res in results.items():
        tested = first.section(kind).levels
        c = res["clusters"]
        out[kind] = {"levels": list(tested), "conditions": int(len(np.unique(c))), "games": int(len(c)),
                     "oracle": summarise_method(res["oracle"], c, levels, tested, seed), "heads": {}}
        if "peer" in res:
            out[kind]["peer"] = summarise_method(res["peer"], c, levels, tested, seed)
        for head, r in res["heads"].items():
            novel = {m: summarise_method(v, res["mlp_clusters"] if m == "mlp" else c, levels, tested, seed,
                                         None if m == "mlp" else res.get("tests"))
                     for m, v in r["novel"].items()}
            taught = {m: summarise_method(v, c, levels, (B.RETAKE,), seed) for m, v in r["taught"].items()}
            out[kind]["heads"][head] = {"novel": novel, "taught_retake": taught}
            if res.get("adapter_people"):
                out[kind]["heads"][head]["adapter_curve"] = curve_summary(novel, res["adapter_people"], tested)
            for name, (row, baseline) in PAIRED.items():
                if row in r["novel"] and baseline in r["novel"]:
                    out[kind]["heads"][head][name] = paired_difference(
                        r["novel"][row]["nmae8"], r["novel"][baseline]["nmae8"], c, levels, tested, seed)
    return out


def paired_difference(a: np.ndarray, b: np.ndarray, clusters: np.ndarray, levels, tested, seed: int) -> dict:
    """{level: {mean, lo, hi, ci95}} of the per-game difference a - b of NMAE8 (C, L, G) at the
    largest count, on the same games, over the ``tested`` levels and "all" of them
    (``eval.stats.level_table``; negative: a is better)."""
    d = np.asarray(a)[-1] - np.asarray(b)[-1]  # (L, G)
    return level_table(d[[levels.index(lv) for lv in tested]], tested, clusters, seed)


@dataclasses.dataclass
class Measured:
    """What :func:`measure` found: the metrics (JSON-ready), the summary's head, the test pools, the kept test
    images, the default's memory config, G (for pictures of the game), the nuisance directions removed per head
    ({head: (U, Choice)}) and the project default's row on ``head`` (``eval.selection.project_row``)."""

    metrics: dict
    head: str
    pools: dict
    images: np.ndarray | None
    config: object
    generator: object
    nuisance: dict | None = None
    row: str = "default"


def measure(spec: B.BenchmarkSpec, progress: bool = True, log=print, evaluate: Callable | None = None,
            keep_images: int = 0, games_device: str = "default") -> Measured:
    """The benchmark's stages (module docstring), printing its table, the games on ``games_device``."""
    from eval.render_pool import render_workers

    spec.validate()
    render_workers(), games_on(games_device), compile_threads()  # bad variables or device: said before any work
    t0 = time.perf_counter()
    generator, extractor, natural = models(spec, progress, log)
    pools, images, seconds, hands = _pools(spec, extractor, generator, natural, progress, log, keep_images)
    log("test images with a hand out of view: " + "; ".join(
        f"{kind} " + ", ".join(f"{lv} {100 * v:.1f}%" for lv, v in lv_share.items()) for kind, lv_share in hands.items()))
    mirrored, augmented = split_copies(pools["test"])
    _, selection_copies = split_copies(pools["selection"])
    t = time.perf_counter()
    with games_on(games_device), CompileCounter() as compiles:
        candidates = default_candidates(pools["selection"], spec)
        (head, config, choice), image = select_defaults(candidates, spec, generator, evaluate)
        log(f"default chosen on {choice.conditions} selection conditions x {choice.games // choice.conditions} games: "
            f"{choice.chosen} (best {choice.best}; {len(choice.ties)} tie); whole image: {image and image[2].chosen}")
        mlps = validate_mlp(pools["validation"], spec, generator, evaluate=evaluate)
        log("MLP settings chosen on validation conditions: " + ", ".join(f"{h} {c.chosen}" for h, (_, c) in mlps.items()))
        nuisance = choose_nuisance(pools["validation"], pools["selection"], spec, generator, config, evaluate=evaluate)
        log("nuisance directions (from validation conditions) removed, chosen on selection conditions: "
            + ", ".join(f"{h} {c.chosen}" for h, (_, c) in nuisance.items()))
        augment = choose_augment(pools["selection"], selection_copies, spec, generator, config, nuisance, evaluate)
        if augment:
            log("augmented copies on selection conditions (raw or augmented, the default's option set): " + ", ".join(
                f"{h} {c.chosen} ({100 * c.scores['raw']['mean']:.2f} -> {100 * c.scores['augmented']['mean']:.2f}%)"
                for h, c in augment.items()))
        adapters = fit_adapters(pools["adapter"], pools["validation"], spec, generator, config, evaluate) \
            if "adapter" in pools else {}
        learned = learn_adapters(pools["adapter"], pools["validation"], adapters, spec, generator, config) \
            if adapters else {}
        if adapters:
            log(f"key adapter fitted on {spec.adapter_conditions} training people x rooms, its rank chosen on "
                "validation conditions: " + ", ".join(f"{h} r{f[max(f)][0].shape[1]}" for h, f in adapters.items())
                + "; trained through the memory, its step and pull chosen there: "
                + ", ".join(f"{h} {rec['chosen']}" for h, (_, rec) in learned.items()))
        results = held_out_results(pools["test"], spec, generator, config, mlps, evaluate, nuisance, mirrored,
                                   augmented, adapters, learned)
    games_s = time.perf_counter() - t
    log(f"games: {games_s:.1f} s on {games_device} ({compiles.describe()})")
    summary = summarise(results, pools["test"], spec.seed)
    print_table(summary, spec, head, log, {k: r["tests"] for k, r in results.items()}, row := project_row(head, nuisance))
    metrics = {
        "benchmark": spec.to_json(), "digest": spec.digest(),
        "default": chosen_record(head, choice, nuisance),
        **({"default_whole_image": chosen_record(image[0], image[2])} if image else {}),
        "mlp": {h: {"settings": dataclasses.asdict(m), "validation": c.to_json()} for h, (m, c) in mlps.items()},
        "nuisance": {h: {"rank": int(np.shape(u)[1]), "selection": c.to_json()} for h, (u, c) in nuisance.items()},
        **({"augment": {h: c.to_json() for h, c in augment.items()}} if augment else {}),
        **({"adapter": {h: {str(k): {"rank": int(np.shape(u)[1]), "selection": c.to_json()} for k, (u, c) in f.items()}
                        for h, f in adapters.items()},
            "learned_adapter": {h: rec for h, (_, rec) in learned.items()}} if adapters else {}),
        "operational_nmae8": OPERATIONAL_NMAE, "counts": list(spec.counts), "test": summary,
        "timings": {**seconds, "games_s": games_s, "games_device": games_device, "compiled": compiles.compiled, "total_s": time.perf_counter() - t0},
        "run": run_info(spec), "extractor": extractor.describe(), "hands_out_of_view": hands,
    }
    return Measured(metrics, head, pools["test"], images, config, generator, nuisance, row)


def write_figures(m: Measured, out_dir: Path) -> list[Path]:
    """The per-condition scatter and the learning curves of a measured benchmark, and the key
    adapter's curve over training people where it was fitted."""
    from eval.figures_benchmark import adapter_curve, learning_curves, per_condition

    summary, backbone = m.metrics["test"], m.metrics["benchmark"]["extractor"]
    out = [per_condition(summary, m.head, out_dir / "per_condition.png", backbone, m.row),
           learning_curves(summary, m.metrics["counts"], m.head, out_dir / "learning_curves.png", backbone, m.row)]
    if "adapter" in m.metrics:
        out.append(adapter_curve(summary, out_dir / "adapter_curve.png", backbone))
    return out


def run(spec: B.BenchmarkSpec, out_dir: str | Path = "runs/benchmark", progress: bool = True, log=print,
        evaluate: Callable | None = None, games_device: str = "default") -> dict:
    """The whole benchmark; writes ``OUTPUT_FILES`` into ``out_dir`` and returns the metrics."""
    out_dir = io.check_output_dir(out_dir, "--out", OUTPUT_FILES)  # before minutes of work (measure validates)
    figures = write_figures(m := measure(spec, progress, log, evaluate, games_device=games_device), out_dir)
    io.write_json(out_dir / "benchmark.json", m.metrics)
    log(f"wrote {out_dir / 'benchmark.json'}, " + ", ".join(str(f) for f in figures))
    return m.metrics
