"""The selection rule of the previous round against this round's, on one preset's cached pools.

    python -m scripts.compare_rules [--preset full|demo] [--out runs/compare_rules.json]

For each rule (a tie when the paired interval reaches 0; a tie when it lies within
+-``selection.EQUIVALENCE``) it chooses the default on the preset's selection conditions over the
whole image's heads, then plays that default's held-out games (shown poses, the largest pair count)
and prints NMAE8 per level with its 95% cluster interval. The test pool is only played, never chosen on.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np


def held_out(pool, spec, generator, config) -> dict:
    """{level: [mean, lo, hi]} NMAE8 % of ``config`` on the test pool's shown games."""
    from eval import benchmark as B
    from eval import trials
    from eval.stats import cluster_bootstrap

    games = B.draw_games(pool, "shown", spec.teach_poses, spec.tests_per_game, spec.games_per_condition,
                         spec.seed + 17)
    method = trials.memory_method(dataclasses.replace(config, key_dim=int(np.shape(pool.features)[-1])))
    n8 = np.asarray(trials.evaluate(games, {"d": method}, [spec.teach_poses], generator, taught=False)
                    ["novel"]["d"]["nmae8"])[0]
    out = {}
    for lv in pool.section("shown").levels:
        r = cluster_bootstrap(n8[pool.levels.index(lv)], games.condition, seed=spec.seed)
        out[lv] = [100 * r.mean, 100 * r.lo, 100 * r.hi]
    return out


def main(argv=None) -> None:
    from eval import benchmark as B
    from eval import selection as S
    from eval.benchmark_run import models
    from eval.game import HEADS
    from oneshot import io
    from robots.scene import World, WorldConfig

    p = argparse.ArgumentParser(prog="python -m scripts.compare_rules", description=__doc__.splitlines()[0])
    p.add_argument("--preset", choices=("full", "demo"), default="full")
    p.add_argument("--out", default="runs/compare_rules.json")
    a = p.parse_args(argv)
    out = io.check_output_file(a.out, "--out")
    spec = B.BenchmarkSpec.full() if a.preset == "full" else B.DemoSpec()
    generator, extractor, natural = models(spec, True, print)
    with World(WorldConfig()) as world:
        sel, _, _ = B.load_pool(spec, "selection", world, extractor, generator, natural, True, heads=HEADS)
        test, _, _ = B.load_pool(spec, "test", world, extractor, generator, natural, True, heads=HEADS)
    rows = {}
    for rule, eq in (("interval reaches 0", None), (f"within +-{100 * S.EQUIVALENCE:g} pt", S.EQUIVALENCE)):
        head, config, choice = S.select_default(sel, spec, generator, equivalence=eq)
        rows[rule] = {"chosen": choice.chosen, "ties": len(choice.ties),
                      "held_out_nmae8": held_out(test[head], spec, generator, config)}
        cells = " ".join(f"{lv} {m:.2f} [{lo:.2f}, {hi:.2f}]" for lv, (m, lo, hi) in rows[rule]["held_out_nmae8"].items())
        print(f"{rule}: {choice.chosen} ({len(choice.ties)} ties); held-out NMAE8 %: {cells}")
    io.write_json(out, {"preset": a.preset, "digest": spec.digest(), "rules": rows})


if __name__ == "__main__":
    main()
