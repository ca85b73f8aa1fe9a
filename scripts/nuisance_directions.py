"""Write the nuisance directions a live session removes from its keys (``eval.nuisance``), from the
full benchmark's cached validation pool, exactly as the benchmark's ``default_nuisance`` row has them.

The head and the rank are the committed full run's (``eval.defaults.RECORD``: its ``nuisance`` field,
the rank chosen on selection conditions). U is ``eval.selection.choose_nuisance``'s own, from the
validation conditions' shown poses; the script plays the selection games once more with U removed
and checks that their score is the one the run recorded (so the cached pools are that run's), then
writes the file atomically:

    python -m scripts.nuisance_directions            # train/embedded/nuisance-<head>-r<rank>.npz
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import sys


def main(argv=None) -> int:
    from eval import defaults
    from eval.nuisance import EMBEDDED, write

    p = argparse.ArgumentParser(prog="python -m scripts.nuisance_directions", description=__doc__.splitlines()[0])
    p.add_argument("--head", default=defaults.HEAD)
    p.add_argument("--out", default=None, help="the file (default: train/embedded/nuisance-<head>-r<rank>.npz)")
    a = p.parse_args(argv)

    from eval import benchmark as B
    from eval import selection, trials
    from eval.benchmark_run import models
    from scripts.probe_interpolation import read_crop_pool

    with gzip.open(defaults.RECORD, "rt") as f:
        run = json.load(f)
    rank = int(run["nuisance"][a.head]["rank"])
    recorded = run["nuisance"][a.head]["selection"]["scores"][f"r{rank}"]["mean"]
    spec = dataclasses.replace(B.BenchmarkSpec(), pose=False)
    if B.BenchmarkSpec().digest() != run["digest"]:  # the spec of the recorded run (pose=False reads its pools alike)
        print(f"the full spec's digest {B.BenchmarkSpec().digest()} is not the record's {run['digest']}", file=sys.stderr)
        return 1
    v_path, validation = read_crop_pool("validation", a.head, spec)
    s_path, selection_pool = read_crop_pool("selection", a.head, spec)
    generator, _, _ = models(spec, progress=False, log=lambda *_: None)
    n, m = int(validation.features.shape[-1]), int(generator.latent_dim)
    config = trials.candidate_configs(n, m)[run["default"]["memory"]]
    (u, choice), = selection.choose_nuisance({a.head: validation}, {a.head: selection_pool}, spec, generator, config,
                                             ranks=(rank,)).values()
    score = choice.scores[f"r{rank}"]["mean"]
    # the same games on the same pools: the score agrees to float32 rounding of a mean of NMAE8s
    print(f"{a.head}: U {u.shape} from {v_path.name}; selection score with r = {rank}: {score:.8f} "
          f"(recorded {recorded:.8f}, selection pool {s_path.name})")
    if abs(score - recorded) > 1e-5:
        print("the cached pools do not give the recorded score: not the recorded run's pools", file=sys.stderr)
        return 1
    out = a.out or EMBEDDED / f"nuisance-{a.head}-r{rank}.npz"
    write(out, u, a.head, benchmark_digest=run["digest"], validation_pool=v_path.name,
          selection_score=float(score), chosen_from=run["nuisance"][a.head]["selection"]["chosen"])
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
