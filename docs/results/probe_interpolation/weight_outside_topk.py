"""How much of the softmax's weight (cosine, t = 0.02, the crop's 8x8 head) lies outside the k most
attended of 100 taught pairs: the selection games' layout at 100 pairs on the validation pool.

    python docs/results/probe_interpolation/weight_outside_topk.py

Printed in the twenty-fifth session: top 8 median 2.92e-01 (max 5.67e-01); top 16 9.32e-02 (3.07e-01);
top 32 6.95e-03 (8.61e-02); top 64 2.89e-05 (3.46e-03)."""
import dataclasses

import numpy as np

from eval import benchmark as B, selection
from scripts.probe_interpolation import read_crop_pool

spec = dataclasses.replace(B.BenchmarkSpec(), select_teach_poses=100, pose=False)
path, pool = read_crop_pool("validation", "crop_pool8_relative", spec)
games = selection.selection_games(pool, spec)
f = np.asarray(pool.features, np.float64)
levels = [pool.levels.index(lv) for lv in pool.section("shown").levels]
out = {k: [] for k in (8, 16, 32, 64)}
for g in range(len(games.condition)):
    c = games.condition[g]
    K = f[c, 0, games.teach[g]]
    K /= np.linalg.norm(K, axis=1, keepdims=True)
    Q = f[c][levels][:, games.test[g]].reshape(-1, f.shape[-1])
    Q /= np.linalg.norm(Q, axis=1, keepdims=True)
    lg = Q @ K.T / 0.02
    w = np.exp(lg - lg.max(1, keepdims=True))
    w /= w.sum(1, keepdims=True)
    ws = -np.sort(-w, axis=1)
    for k in out:
        out[k].append(1 - ws[:, :k].sum(1))
for k, v in out.items():
    v = np.concatenate(v)
    print(f"top {k}: weight outside median {np.median(v):.2e}, 99th pct {np.percentile(v, 99):.2e}, max {v.max():.2e}")
