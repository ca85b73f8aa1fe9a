"""Probe (selection conditions only): the memory option set chosen jointly with the nuisance directions.

The full benchmark chooses the default's option set on raw keys, then the number of nuisance
directions r for that option set. Here every candidate option set plays the same selection games
(the full spec's 4 selection conditions x 16 games, 40 pairs, the crop's 8x8 head) with r = 0, with
the run's r = 8 and with r = 16 (U from the validation conditions, as ``eval.selection.choose_nuisance`` has it), to
see whether another option set is better once the directions are removed; cosine at 0.003, 0.005 and
0.0075 too, below the grid's smallest temperature (0.01, the default's). No test condition is read.

    python docs/results/probe_joint_nuisance/probe.py   # writes probe.json beside itself
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))


def main() -> int:
    from eval import benchmark as B
    from eval import defaults, key_space, selection, trials
    from eval.benchmark_run import models
    from oneshot.io import write_json
    from scripts.probe_interpolation import read_crop_pool

    spec = dataclasses.replace(B.BenchmarkSpec(), pose=False)
    head = defaults.HEAD
    _, validation = read_crop_pool("validation", head, spec)
    _, pool = read_crop_pool("selection", head, spec)
    generator, _, _ = models(spec, progress=False, log=lambda *_: None)
    u, _ = key_space.within_pose_directions(key_space.shown_features(validation))
    n = int(pool.features.shape[-1])
    configs = trials.candidate_configs(n, 2)
    base = trials.paper_config(n, 2)  # and cosine below the grid's smallest temperature, 0.01
    configs.update({f"cosine_t{t:g}": dataclasses.replace(base, similarity="cosine", temperature=t)
                    for t in (0.003, 0.005, 0.0075)})
    methods = {name: trials.memory_method(c) for name, c in configs.items()}
    scores, clusters = {}, None
    for r in (0, 8, 16):
        per_game, clusters = selection._game_scores(key_space.without_directions(pool, u[:, :r]), methods, spec,
                                                    generator, None)
        scores.update({f"{name}/r{r}": v for name, v in per_game.items()})
    choice = selection.choose(scores, clusters, lambda s: (int(s.rsplit("/r", 1)[1]),), spec.seed)
    rows = {k: selection._interval(v, clusters, spec.seed) for k, v in scores.items()}
    for k in sorted(rows, key=lambda k: rows[k]["mean"]):
        print(f"{k:<40} {100 * rows[k]['mean']:6.2f} [{100 * rows[k]['lo']:5.2f}, {100 * rows[k]['hi']:5.2f}]")
    print(f"best {choice.best}; ties {list(choice.ties)}")
    write_json(Path(__file__).with_name("probe.json"), {"head": head, "scores": rows, "best": choice.best,
                                                          "ties": list(choice.ties), "games": int(len(clusters))})
    return 0


if __name__ == "__main__":
    sys.exit(main())
