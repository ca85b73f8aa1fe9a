"""Probe: the local linear answer (``MemoryConfig.local_linear``) on the project's default head with its
nuisance directions removed, against the project's default (cosine t = 0.01, 8 directions removed).

Benchmark version 7 took a local linear candidate on selection conditions, and held out it was better
at ``same`` (3.07% against 3.70%) but worse under appearance change; that run removed no nuisance
directions from its keys. This probe asks whether the two together keep the gain at ``same`` without
the loss elsewhere, in two stages that are never mixed:

1. **Selection conditions only** (the full spec's 4 conditions x 16 games, 40 pairs): the default's
   option set and the nine local linear candidates of version 7 (cosine weights at t = 0.01, 0.02,
   0.05, relative ridge 0.03, 0.1, 0.3), each on raw keys and with the head's 8 nuisance directions
   removed (estimated on validation conditions, as ``eval.selection.choose_nuisance`` does), chosen by
   ``eval.selection.choose`` (the simpler of tied candidates: no local linear answer, then fewer
   directions). Per level and the mean over levels, with 95% cluster intervals.
2. ``--held-out``: the chosen candidate (or ``--candidate NAME``: a row reported, never a choice) and
   the project's default on the full benchmark's held-out test games (16 conditions x 8 games, 100
   pairs, shown and natural poses; the very games of ``oneshot benchmark``), with the paired
   difference. Run only after stage 1 has chosen.

Reads the full benchmark's cached pools (``oneshot benchmark`` builds them). Writes JSON.

    python -m scripts.probe_local_nuisance [--held-out] [--out runs/probe_local_nuisance.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np

LOCAL_T = (0.01, 0.02, 0.05)
LOCAL_RIDGES = (0.03, 0.1, 0.3)
RANKS = (0, 8)


def _local_name(t: float, lam: float) -> str:
    return f"local_linear_cosine_t{t:g}_r{lam:g}"


CANDIDATE_NAMES = tuple(f"{name}/r{r}" for r in RANKS for name in
                        ("cosine_t0.01", *(_local_name(t, lam) for t in LOCAL_T for lam in LOCAL_RIDGES)))
"""The names stage 1 scores (and ``--candidate`` may name): option set / number of directions removed."""


def candidates(n: int) -> dict:
    """{name: MemoryConfig} for keys of n numbers: the default's option set and the local linear grid."""
    from eval import trials

    base = trials.candidate_configs(n)["cosine_t0.01"]
    return {"cosine_t0.01": base} | {_local_name(t, lam): dataclasses.replace(base, temperature=t, local_linear=lam)
                                     for t in LOCAL_T for lam in LOCAL_RIDGES}


def _show(name: str, row: dict) -> str:
    return f"{name:<44} " + " ".join(f"{lv}: {100 * r['mean']:5.2f} [{100 * r['lo']:5.2f}, {100 * r['hi']:5.2f}]"
                                     for lv, r in row.items())


def selection_stage(pools: dict, spec, generator, head: str, log=print) -> tuple[dict, object, np.ndarray]:
    """({candidate/r: {level or "mean": interval}}, the Choice, U (n, max RANKS)) on selection games."""
    from eval import key_space, selection, trials

    sel, val = pools["selection"][head], pools["validation"][head]
    u, _ = key_space.within_pose_directions(key_space.shown_features(val))
    methods = {n: trials.memory_method(c) for n, c in candidates(int(np.shape(sel.features)[-1])).items()}
    tested = sel.section("shown").levels
    idx = [sel.levels.index(lv) for lv in tested]
    scores, rows, clusters = {}, {}, None
    for r in RANKS:
        games = selection.selection_games(key_space.without_directions(sel, u[:, :r]), spec)
        clusters = games.condition
        out = trials.evaluate(games, methods, [spec.select_teach_poses], generator, taught=False)["novel"]
        for n, res in out.items():
            per_level = np.asarray(res["nmae8"])[0, idx]  # (levels, G)
            scores[f"{n}/r{r}"] = per_level.mean(0)
            rows[f"{n}/r{r}"] = {**{lv: selection._interval(per_level[i], clusters, spec.seed)
                                    for i, lv in enumerate(tested)},
                                 "mean": selection._interval(per_level.mean(0), clusters, spec.seed)}
            log(_show(f"{n}/r{r}", rows[f"{n}/r{r}"]))
    choice = selection.choose(scores, clusters, lambda s: (int("local_linear" in s), int(s.rsplit("/r", 1)[1])),
                              spec.seed)
    return rows, choice, u


def held_out_stage(pools: dict, spec, generator, head: str, chosen: str, u: np.ndarray, log=print) -> dict:
    """{kind: {row: {level: interval}, "played - default": {level: paired interval}}} on the benchmark's
    held-out games (``eval.benchmark_run.held_out_results`` draws the same), 100 pairs."""
    from eval import benchmark as B
    from eval import key_space, trials
    from eval.benchmark_run import KINDS, paired_difference, summarise_method

    test = pools["test"][head]
    first = next(iter(pools["test"].values()))
    name, r = chosen.rsplit("/r", 1)
    configs = candidates(int(np.shape(test.features)[-1]))
    rows = {"default_nuisance": (configs["cosine_t0.01"], 8), chosen: (configs[name], int(r))}
    out = {}
    for kind in KINDS:
        games = B.draw_games(first, kind, spec.teach_poses, spec.tests_per_game, spec.games_per_condition,
                             spec.seed + 17).on(test)
        res = {}
        for row, (cfg, rank) in rows.items():
            g = games.on(key_space.without_directions(test, u[:, :rank]))
            res[row] = trials.evaluate(g, {row: trials.memory_method(cfg)}, [spec.counts[-1]], generator,
                                       taught=False)["novel"][row]
        tested = first.section(kind).levels
        summary = {row: summarise_method(v, games.condition, test.levels, tested, spec.seed)["nmae8"]
                   for row, v in res.items()}
        out[kind] = {row: {lv: {q: s[lv][q][-1] for q in ("mean", "lo", "hi")} for lv in tested}
                     for row, s in summary.items()}
        out[kind]["played - default"] = paired_difference(res[chosen]["nmae8"], res["default_nuisance"]["nmae8"],
                                                          games.condition, test.levels, tested, spec.seed)
        log(f"{kind} test poses, 100 pairs, held out:")
        for row, v in out[kind].items():
            log(_show(row, {lv: v[lv] for lv in tested}))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scripts.probe_local_nuisance", description=__doc__.splitlines()[0])
    p.add_argument("--held-out", action="store_true", help="stage 2: the chosen candidate on the held-out test games")
    p.add_argument("--candidate", help="stage 2 plays this candidate (NAME/rR) instead of the chosen one: a row "
                                       "measured and reported, never a choice (the choice is stage 1's)")
    p.add_argument("--select-pairs", type=int, default=None,
                   help="pairs taught in the selection games (default: the spec's select_teach_poses, 40)")
    p.add_argument("--out", default="runs/probe_local_nuisance.json")
    a = p.parse_args(argv)
    if a.candidate and a.candidate not in CANDIDATE_NAMES:  # said before minutes of loading and games
        p.error(f"--candidate {a.candidate}: expected one of {', '.join(CANDIDATE_NAMES)}")
    from eval import benchmark as B
    from eval import defaults
    from eval.benchmark_run import models
    from oneshot import io
    from robots.scene import World, WorldConfig
    from scripts.benchutil import machine

    spec, head = B.BenchmarkSpec(), defaults.HEAD
    if a.select_pairs is not None and not 1 <= a.select_pairs <= spec.select_candidates:
        p.error(f"--select-pairs {a.select_pairs}: expected 1..{spec.select_candidates}")
    generator, extractor, natural = models(spec, progress=False, log=lambda *_: None)
    with World(WorldConfig()) as world:  # the cached pools (a missing one is built, as the benchmark would)
        pools = {role: B.load_pool(spec, role, world, extractor, generator, natural, False, 0, print)[0]
                 for role in ("selection", "validation") + (("test",) if a.held_out else ())}
    if a.select_pairs is not None:  # the pools (and their identity) are the spec's; the games teach fewer
        spec = dataclasses.replace(spec, select_teach_poses=a.select_pairs)
    print(f"selection conditions ({spec.selection_conditions} x {spec.select_games_per_condition} games, "
          f"{spec.select_teach_poses} pairs), head {head}, NMAE8 % [95% cluster interval]:")
    rows, choice, u = selection_stage(pools, spec, generator, head)
    print(f"chosen on selection conditions: {choice.chosen} (best {choice.best}; ties {list(choice.ties)}; "
          f"margin to {choice.margin['runner_up']}: {100 * choice.margin['mean']:+.2f} pt "
          f"[{100 * choice.margin['lo']:+.2f}, {100 * choice.margin['hi']:+.2f}])")
    result = {"machine": machine(), "head": head, "selection": rows, "choice": choice.to_json()}
    if a.held_out:
        played = a.candidate or choice.chosen
        print(f"held out: {played}" + (" (named, not chosen: measured, not adopted)" if a.candidate else " (chosen)"))
        result["held_out"] = {"played": played, "chosen": played == choice.chosen,
                              **held_out_stage(pools, spec, generator, head, played, u)}
    io.write_json(a.out, result)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
