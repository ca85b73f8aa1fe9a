"""Diagnostic for the next hypothesis (the twenty-sixth session): how much of the query's offset from
the attended keys' weighted mean lies outside their weighted span, per level, on validation
conditions only (the benchmark's cached crop pool, 8x8 head; never a test pool).

    python docs/results/probe_interpolation/span_residual.py [--pairs 100] [--t 0.02]

For each validation condition, the first ``--pairs`` candidates at `same` are the taught keys and
the pool's 12 shown test poses at each level the queries. With cosine weights w at temperature t,
kbar = sum_i w_i k_i and Z = W^1/2 X_c (the weighted centred keys), rho = |(q - kbar) outside
span(Z)|^2 / |q - kbar|^2, from the dual form: |projection|^2 = b^T (Z Z^T)^+ b, b = Z (q - kbar), in
float64. The local linear answer corrects along the projected part only; a rho that grows with the
appearance change would be the signal to shrink its correction by. Prints the median and quartiles
per level and writes JSON beside this file.
"""

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--pairs", type=int, default=100)
    p.add_argument("--t", type=float, default=0.02)
    a = p.parse_args()
    from eval import benchmark as B
    from scripts.probe_interpolation import read_crop_pool

    spec = dataclasses.replace(B.BenchmarkSpec(), pose=False)
    path, pool = read_crop_pool("validation", "crop_pool8_relative", spec)
    f = np.asarray(pool.features, np.float64)  # (conditions, levels, poses, n)
    shown = pool.section("shown")
    unit = lambda x: x / np.linalg.norm(x, axis=-1, keepdims=True)
    out = {}
    for level in shown.levels:
        li = pool.levels.index(level)
        rhos = []
        for c in range(f.shape[0]):
            keys = unit(f[c, pool.levels.index("same"), : a.pairs])
            for q in unit(f[c, li, shown.start:shown.stop]):
                logits = keys @ q / a.t
                w = np.exp(logits - logits.max())
                w /= w.sum()
                kbar = w @ keys
                z = np.sqrt(w)[:, None] * (keys - kbar)
                d = q - kbar
                b = z @ d
                proj = b @ np.linalg.lstsq(z @ z.T, b, rcond=1e-12)[0]
                rhos.append(1.0 - proj / (d @ d))
        r = np.asarray(rhos)
        out[level] = {"median": float(np.median(r)), "q25": float(np.percentile(r, 25)),
                      "q75": float(np.percentile(r, 75)), "n": int(r.size)}
        print(f"{level:9s} rho median {out[level]['median']:.4f} [{out[level]['q25']:.4f}, {out[level]['q75']:.4f}] "
              f"over {r.size} queries", flush=True)
    dest = Path(__file__).with_name(f"span_residual_validation_{a.pairs}.json")
    dest.write_text(json.dumps({"pool": path.name, "pairs": a.pairs, "t": a.t, "levels": out}, indent=2))
    print(f"wrote {dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
