"""Choosing, sealed: the default memory and feature head on selection conditions, the gradual MLP's
settings on validation conditions, never anything on test conditions.

Every choice is made by code, by one rule, on games stratified over base conditions:

- the score of a candidate in a game is its NMAE8 on the game's novel shown poses, averaged over
  every level of change, after teaching all the game's pairs;
- the best candidate has the lowest mean score; a candidate *ties* with it when the 95% cluster
  bootstrap interval (over base conditions, then games) of their paired score difference lies
  within +-:data:`EQUIVALENCE` (shown to be as good, not merely not shown to be worse: with few
  conditions the interval is wide, and "reaches 0" made nearly every candidate a tie);
- a candidate whose mean score is within :data:`REPRODUCIBLE` of the best's ties with it too (no
  CPU reproduces a smaller difference);
- among the best and its ties the simplest is taken (:func:`complexity`: fewest departures from
  the paper's rule, then the lower mean score), and the margin to the best other candidate is
  reported with its interval.

The nuisance directions of the default's keys (:func:`choose_nuisance`) are estimated on validation
conditions and their number chosen on selection conditions, by the same rule.

Every entry point calls ``eval.trials.refuse_test``: a test pool raises InputError.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping

import numpy as np

from eval import benchmark as B
from eval import key_space, trials
from eval.stats import cluster_bootstrap
from eval.views import COLOUR_HEADS, POSE_HEADS
from oneshot import memory as M

EQUIVALENCE = 0.005
"""Half-width of the equivalence margin of a tie: 0.5 points of NMAE8 (a tenth of the 5% anchor).
Set in the sixth round after the full benchmark's selection, under the old rule (a tie when the
interval reaches 0), took CLS keys among 11 "ties" and was at chance on held-out conditions
(README, "The selection rule")."""

REPRODUCIBLE = 0.0005
"""Mean scores closer than this (0.05 points of NMAE8) are a tie too, whatever their interval: a
difference no larger than what two CPUs reproduce decides nothing. Measured: the full benchmark's
selection margin was +0.183 pt on an AMD EPYC and +0.179 pt on an Intel Xeon (README, "On two
CPUs"), a change of 0.004 pt; the 64-game selection scores of one candidate differ by as much
between the two. Set in version 2 of the benchmark, whose best two candidates differed by
0.0008 pt (README, "The selection rule")."""

MLP_GRID = tuple(trials.MLP(hidden=h, steps=s, lr=lr) for h in (32, 64) for s in (100, 300)
                 for lr in (1e-3, 1e-2))
"""The gradual MLP's candidate settings (8, a budget like the 14 memory option sets per head)."""


def complexity(head: str, config: M.MemoryConfig | None = None, mlp: trials.MLP | None = None) -> tuple:
    """How far a candidate departs from the simplest choice (smaller is simpler)."""
    if mlp is not None:
        return (mlp.steps, mlp.hidden)
    from eval.views import COLOUR_HEADS, CROP_HEADS

    paper = trials.paper_config(config.key_dim, config.value_dim)
    crop = {**CROP_HEADS, **COLOUR_HEADS}.get(head)
    view = 0 if crop is None else 1 + int(crop.masked) + int(crop.colours)  # the crop, its mask, its colours
    pooled = int(head not in ("cls", "crop_cls"))
    departures = (pooled + view + int(config.similarity != paper.similarity)
                  + int(config.center_keys) + int(config.center_queries) + int(config.local_linear is not None))
    return (departures,)


@dataclasses.dataclass(frozen=True)
class Choice:
    """What a selection chose, and the evidence.

    Attributes:
      chosen: the candidate's name.
      best: the lowest-scoring candidate's name (differs from ``chosen`` when a simpler one tied).
      ties: the candidates whose paired difference from the best has its 95% interval within
        +-``EQUIVALENCE``, or its mean within +-``REPRODUCIBLE``.
      scores: {name: {"mean", "lo", "hi"}} per candidate, NMAE8.
      margin: {"mean", "lo", "hi"} of (runner-up - chosen): the runner-up is the best candidate
        that is neither the chosen one nor a tie of it; NaN when every candidate tied.
      games: games per candidate; conditions: base conditions.
    """

    chosen: str
    best: str
    ties: tuple[str, ...]
    scores: dict
    margin: dict
    games: int
    conditions: int

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def selection_games(pool, spec: B.BenchmarkSpec, per_condition: int | None = None) -> trials.Games:
    """The games every choice on selection or validation conditions plays on ``pool``: each teaches
    ``select_teach_poses`` of the pool's ``select_candidates`` (each game its own) and tests
    ``tests_per_game`` shown poses; the first ``per_condition`` of each condition's (all when None)."""
    games = B.draw_games(pool, "shown", spec.select_teach_poses, spec.tests_per_game, spec.select_games_per_condition,
                         spec.seed + 5)
    if per_condition is not None:
        games = B.first_games(games, per_condition, spec.select_games_per_condition)
    return games


def _level_means(novel: Mapping, pool) -> dict:
    """{name: (G,) NMAE8 at the first count, averaged over ``pool``'s tested levels}: a game's score."""
    tested = [pool.levels.index(lv) for lv in pool.section("shown").levels]
    return {n: np.asarray(r["nmae8"])[0, tested].mean(0) for n, r in novel.items()}


def _game_scores(pool, methods: Mapping, spec: B.BenchmarkSpec, generator,
                 evaluate: Callable | None, per_condition: int | None = None) -> tuple[dict, np.ndarray]:
    """({name: (G,) per-game NMAE8 over the tested levels}, clusters (G,)) on ``pool``'s shown poses,
    in :func:`selection_games`."""
    games = selection_games(pool, spec, per_condition)
    out = (evaluate or trials.evaluate)(games, methods, [spec.select_teach_poses], generator, taught=False)
    return _level_means(out["novel"], pool), games.condition


def _interval(values: np.ndarray, clusters: np.ndarray, seed: int) -> dict:
    r = cluster_bootstrap(values, clusters, seed=seed)
    return {"mean": float(r.mean), "lo": float(r.lo), "hi": float(r.hi)}


def choose(scores: dict, clusters: np.ndarray, rank: Callable[[str], tuple], seed: int = 0,
           equivalence: float | None = EQUIVALENCE) -> Choice:
    """The rule of the module docstring on per-game scores {name: (G,)} of the same games
    (``equivalence=None``: the previous round's rule, a tie when the interval reaches 0)."""
    stats = {n: _interval(v, clusters, seed) for n, v in scores.items()}
    best = min(stats, key=lambda n: stats[n]["mean"])
    diff = {n: _interval(scores[n] - scores[best], clusters, seed) for n in scores if n != best}
    if equivalence is None:  # the previous round's rule, kept to measure the change: not shown worse
        ties = tuple(n for n, d in diff.items() if d["lo"] <= 0.0)
    else:
        ties = tuple(n for n, d in diff.items() if -equivalence <= d["lo"] and d["hi"] <= equivalence
                     or abs(d["mean"]) <= REPRODUCIBLE)
    chosen = min((best,) + ties, key=lambda n: (rank(n), stats[n]["mean"]))
    others = [n for n in scores if n != chosen and n not in ties and n != best]
    if others:
        runner = min(others, key=lambda n: stats[n]["mean"])
        margin = {"runner_up": runner, **_interval(scores[runner] - scores[chosen], clusters, seed)}
    else:
        margin = {"runner_up": None, "mean": float("nan"), "lo": float("nan"), "hi": float("nan")}
    return Choice(chosen, best, ties, stats, margin, int(len(clusters)), int(len(np.unique(clusters))))


def default_candidates(pools: Mapping[str, trials.FeaturePool], spec: B.BenchmarkSpec) -> dict:
    """The heads of ``pools`` that may become the default: every head of F the live system can run
    (the whole image; the crop, after its look at the empty room), the pose view's only with
    ``spec.pose_candidates`` and the colour crop's only with ``spec.colour_candidates`` (it needs a
    picture of the person alone too). Other heads a probe adds (joined keys) stay candidates."""
    return {h: p for h, p in pools.items()
            if (spec.pose_candidates or h not in POSE_HEADS) and (spec.colour_candidates or h not in COLOUR_HEADS)}


def select_default(pools: Mapping[str, trials.FeaturePool], spec: B.BenchmarkSpec, generator,
                   evaluate: Callable | None = None,
                   equivalence: float | None = EQUIVALENCE) -> tuple[str, M.MemoryConfig, Choice]:
    """The project's default (feature head, memory option set) on selection conditions.

    Args:
      pools: {head: pool} of selection (or validation) conditions; a test pool raises InputError.
      spec: the benchmark spec (games, pairs, seed).
      generator: G.
      evaluate: ``eval.trials.evaluate`` (None, looked up at the call) or a sharded version of it.
      equivalence: the tie margin of :func:`choose`.

    Returns:
      (head, its memory config, the :class:`Choice` over every head x option set).
    """
    return select_defaults(pools, spec, generator, evaluate, equivalence)[0]


def select_defaults(pools: Mapping[str, trials.FeaturePool], spec: B.BenchmarkSpec, generator,
                    evaluate: Callable | None = None, equivalence: float | None = EQUIVALENCE) -> tuple:
    """(:func:`select_default`'s (head, config, Choice), the same rule's choice among the whole image's
    heads (``eval.game.HEADS``) on the same games, or None where ``pools`` hold none): the default, and
    the default of what cannot look at the empty room (``teach``, ``answer``, gradients from pixels)."""
    from eval.game import HEADS

    for pool in pools.values():
        trials.refuse_test(pool, "select_default")
    scores, configs, clusters = {}, {}, None
    for head, pool in pools.items():
        cands = trials.candidate_configs(int(np.shape(pool.features)[-1]))
        per_game, clusters = _game_scores(pool, {n: trials.memory_method(c) for n, c in cands.items()},
                                          spec, generator, evaluate)
        for n, v in per_game.items():
            scores[f"{head}/{n}"], configs[f"{head}/{n}"] = v, (head, cands[n])

    def pick(names):
        choice = choose({n: scores[n] for n in names}, clusters, lambda n: complexity(*configs[n]), spec.seed,
                        equivalence)
        return (*configs[choice.chosen], choice)

    image = [n for n in scores if configs[n][0] in HEADS]
    return pick(list(scores)), (pick(image) if image else None)


def project_row(head: str, nuisance: Mapping | None = None) -> str:
    """The benchmark row of the project's default on ``head``: ``default_nuisance`` where
    :func:`choose_nuisance` ({head: (U, Choice)}) removed one or more directions from the head's keys,
    else ``default``. The project's default is the chosen head and option set with that rank's directions
    removed (``eval.defaults``: HEAD, MEMORY, NUISANCE), so this row is the one the live system plays."""
    return "default_nuisance" if nuisance and head in nuisance and np.shape(nuisance[head][0])[1] > 0 else "default"


def chosen_record(head: str, choice: Choice, nuisance: Mapping | None = None) -> dict:
    """What a run records of a chosen default: its head, memory option set and the selection; with
    ``nuisance`` ({head: (U, Choice)}) also the rank removed on the head and its row (:func:`project_row`)."""
    out = {"head": head, "memory": choice.chosen.split("/", 1)[1], "selection": choice.to_json()}
    if nuisance is not None:
        out.update(nuisance_rank=int(np.shape(nuisance[head][0])[1]) if head in nuisance else 0,
                   row=project_row(head, nuisance))
    return out


def validate_mlp(pools: Mapping[str, trials.FeaturePool], spec: B.BenchmarkSpec, generator,
                 grid=MLP_GRID, evaluate: Callable | None = None) -> dict[str, tuple[trials.MLP, Choice]]:
    """The gradual MLP's settings per head, chosen on validation conditions from ``grid``:
    {head: (MLP, Choice)}. A test pool raises InputError."""
    out = {}
    for head, pool in pools.items():
        trials.refuse_test(pool, "validate_mlp")
        named = {f"mlp_h{m.hidden}_s{m.steps}_lr{m.lr:g}": m for m in grid}
        scores, clusters = _game_scores(pool, named, spec, generator, evaluate,
                                        spec.mlp_games_per_condition)
        choice = choose(scores, clusters, lambda n: complexity("cls", mlp=named[n]), spec.seed)
        out[head] = (named[choice.chosen], choice)
    return out


NUISANCE_RANKS = (0, 2, 4, 8, 16)
"""Numbers r of nuisance directions the benchmark's ``default_nuisance`` row is chosen from (0: none
removed, the default itself). The gradient study chose 8 of (2, 4, 8, 16) on its training games."""


def choose_nuisance(directions: Mapping[str, trials.FeaturePool], rank_pools: Mapping[str, trials.FeaturePool],
                    spec: B.BenchmarkSpec, generator, config: M.MemoryConfig, ranks=NUISANCE_RANKS,
                    evaluate: Callable | None = None) -> dict[str, tuple[np.ndarray, Choice]]:
    """Per head, the nuisance directions removed from the default's keys and queries:
    {head: (U (n, r), Choice over r)}.

    U holds the top within-pose directions of the head's features on the ``directions`` pools
    (validation conditions: how one pose's features move when only the room, person or light
    change, ``eval.key_space.within_pose_directions`` of the shown poses); r is chosen from
    ``ranks`` on the ``rank_pools`` (selection conditions) by the module's rule, playing the default
    ``config`` on their games with the directions removed (fewer directions are simpler). A test
    pool raises InputError.
    """
    out = {}
    for head, pool in rank_pools.items():
        trials.refuse_test(pool, "choose_nuisance")
        trials.refuse_test(directions[head], "choose_nuisance")
        u, _ = key_space.within_pose_directions(key_space.shown_features(directions[head]))
        usable = [r for r in ranks if r <= u.shape[1]]
        method = {"default": trials.memory_method(dataclasses.replace(config, key_dim=int(np.shape(pool.features)[-1])))}
        scores, clusters = {}, None
        for r in usable:
            per_game, clusters = _game_scores(key_space.without_directions(pool, u[:, :r]), method, spec,
                                              generator, evaluate)
            scores[f"r{r}"] = per_game["default"]
        choice = choose(scores, clusters, lambda n: (int(n[1:]),), spec.seed)
        out[head] = (u[:, :int(choice.chosen[1:])], choice)
    return out


def choose_augment(pools: Mapping[str, trials.FeaturePool], copies: Mapping[str, list], spec: B.BenchmarkSpec,
                   generator, config: M.MemoryConfig, nuisance: Mapping | None = None,
                   evaluate: Callable | None = None) -> dict[str, Choice]:
    """Whether ACQUIRE with augmentation (each taught pair stored with its augmented copies' keys,
    ``oneshot.augment``) helps the default on selection conditions: per head of ``copies`` ({head:
    [its copies' selection pools]}), {head: Choice over "raw" and "augmented"}, and with ``nuisance``
    ({head: (U, Choice)}, :func:`choose_nuisance`) {head + "/nuisance": the same with U's directions
    removed from keys and queries}. The simpler is without copies. A test pool raises InputError."""
    from eval.pools import with_taught_copies

    out = {}
    for head, extra in copies.items():
        for pool in (pools[head], *extra):
            trials.refuse_test(pool, "choose_augment")
        method = {"default": trials.memory_method(dataclasses.replace(config, key_dim=int(np.shape(pools[head].features)[-1])))}
        variants = {head: None}
        if nuisance and head in nuisance:
            variants[f"{head}/nuisance"] = nuisance[head][0]
        for name, u in variants.items():
            pool, more = pools[head], list(extra)
            if u is not None:
                pool, more = key_space.without_directions(pool, u), [key_space.without_directions(c, u) for c in more]
            games, k = selection_games(pool, spec), spec.select_teach_poses
            scores = {}
            for label, g, count in (("raw", games, k), ("augmented", with_taught_copies(games, more, "augmented"),
                                                        (1 + len(more)) * k)):
                r = (evaluate or trials.evaluate)(g, method, [count], generator, taught=False)["novel"]
                scores[label] = _level_means(r, pool)["default"]
            out[name] = choose(scores, games.condition, lambda n: (int(n == "augmented"),), spec.seed)
    return out


def project_default(whole_image: bool = False) -> tuple[str, M.MemoryConfig]:
    """(head, memory option set) of the project's default, from ``eval.defaults``: the full
    benchmark's choice on its selection conditions, the one place every command takes it from (the
    live system); with ``whole_image`` the same rule's choice among the whole image's heads (the
    studies that reuse a default: gradients, protocol). Until the nineteenth session the studies
    took the demo's own choice, whose selection games then all taught the same pairs. The option
    set comes at the CLS size; callers set ``key_dim`` to their head's."""
    from eval import defaults

    if whole_image:
        return defaults.WHOLE_IMAGE_HEAD, trials.candidate_configs()[defaults.WHOLE_IMAGE_MEMORY]
    return defaults.HEAD, trials.candidate_configs()[defaults.MEMORY]
