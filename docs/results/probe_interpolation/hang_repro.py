"""Does the held-out games' layout with the local linear answer (LAPACK's solve, de09926) finish?
On the validation pool (no test data); prints timings only. Run as it was in the twenty-fifth
session: ``git worktree add /tmp/wt de09926``, then this file from /tmp/wt with the project's venv;
it hung within a minute (``hang_gdb_threads.txt``: the native stacks). On later code, where the solve
is XLA's own (``oneshot.memory.local.spd_solve``), the local linear candidate is not in
``candidate_configs`` and the lookup below fails: pass the config by hand there."""
import dataclasses, time, sys
import numpy as np
sys.path.insert(0, "/tmp/wt")
from eval import benchmark as B, trials
from eval.benchmark_run import models
from eval.views import CROP_HEADS
from scripts.probe_interpolation import _pool_path
spec = dataclasses.replace(B.BenchmarkSpec(), pose=False)
path = _pool_path("validation", "crop_pool8_relative", spec.select_candidates)
pool = B._read_pool(path, spec, "validation", {"crop_pool8_relative": CROP_HEADS["crop_pool8_relative"]})[0]["crop_pool8_relative"]
generator, _, _ = models(spec, progress=False, log=lambda *_: None)
cfg = dataclasses.replace(trials.candidate_configs()["local_linear_cosine_t0.02_r0.1"], key_dim=pool.features.shape[-1])
games = B.draw_games(pool, "shown", spec.teach_poses, spec.tests_per_game, spec.games_per_condition, spec.seed + 17)
print("games", len(games.condition), "counts", spec.counts, flush=True)
t0 = time.perf_counter()
res = trials.evaluate(games, {"ll": trials.memory_method(cfg)}, list(spec.counts), generator, taught=True, per_pose=("nmae8",))
print("finished in", round(time.perf_counter() - t0, 1), "s", flush=True)
