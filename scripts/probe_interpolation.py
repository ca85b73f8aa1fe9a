"""Probe: does the memory's interpolation, not its keys, hold `same` above 3%? Kernel ridge USE
against the softmax, on selection and validation conditions only.

    python -m scripts.probe_interpolation [--role selection] [--pairs 40] [--out runs/probe_interpolation.json]

At `same` the default's error still falls steeply at 100 pairs (4.57% at 50, 3.70% at 100, shown
poses), and nearest neighbour is worse than the softmax: what is left looks like interpolation
between taught poses, not the key. The softmax answer sum_i w_i v_i (Nadaraya-Watson) is biased
towards the taught latents' local mean; kernel ridge regression on the same kernel,

    v(q) = vbar + k(q)^T (K + lam I)^-1 (V - vbar),   k(q)_i = exp((cos(q, k_i) - 1) / t),

interpolates the taught pairs (exactly as lam -> 0) and falls back to the taught mean vbar when the
query is far from every key. It is one step at USE (the solve is of the taught pairs alone, so
ACQUIRE could keep it up to date) and learns nothing per game.

This reads the benchmark's cached crop pools (the crop's 8x8 head, the default's) of ``--role``
(selection or validation; a test pool is never read), plays the benchmark's selection games
(``eval.selection.selection_games``: each teaches ``--pairs`` of the pool's candidates and tests 8
shown poses) and prints NMAE8 per level for the default (cosine t = 0.01) and a grid of kernel ridge
settings.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import time
import zipfile
from pathlib import Path

import numpy as np

KERNEL_T = (0.05, 0.1, 0.2, 0.5)
RIDGE = (1e-3, 1e-2)
LOCAL_T = (0.01, 0.02, 0.05)
LOCAL_RIDGE = (0.03, 0.1, 0.3)


def kernel_ridge(t: float, lam: float):
    """A method (keys (P, n), values (P, m), queries (..., n), valid (P,)) -> latents (..., m): kernel
    ridge regression on exp((cos - 1) / t) around the valid taught latents' mean (the solve
    ``oneshot.memory.local.spd_solve``'s, all value columns at once: LAPACK's batched kernels can
    deadlock on two cores, README, "Local linear answers")."""
    import jax.numpy as jnp

    from oneshot.memory.local import spd_solve

    def method(keys, values, queries, valid=None):
        valid = jnp.ones(keys.shape[0], bool) if valid is None else valid
        unit = lambda x: x / jnp.sqrt(jnp.sum(x * x, -1, keepdims=True) + 1e-12)  # noqa: E731
        kn, qn = unit(keys), unit(queries)
        w = valid.astype(values.dtype)
        mean = (w @ values) / jnp.sum(w)
        both = w[:, None] * w[None, :]
        gram = jnp.exp((kn @ kn.T - 1) / t) * both + jnp.diag(1 - w)  # invalid slots: the identity
        alpha = spd_solve(gram + lam * jnp.eye(keys.shape[0]), (values - mean) * w[:, None])
        kq = jnp.exp((qn @ kn.T - 1) / t) * w
        return mean + kq @ alpha

    method.__name__ = f"kernel_ridge_t{t:g}_lam{lam:g}"
    return method


def _pool_path(role: str, head: str, candidates: int) -> Path:
    """The newest cached benchmark pool of ``role`` holding ``head`` for ``candidates`` + 12 poses."""
    root = Path(os.environ.get("ONESHOT_CACHE", Path.home() / ".cache" / "oneshot")) / "pools"
    found = []
    for f in glob.glob(str(root / f"bench-{role}-*.npz")):
        with zipfile.ZipFile(f) as z:
            if f"features_{head}.npy" not in z.namelist():
                continue
        with np.load(f) as z:
            if z["latents"].shape[0] == candidates + 12:
                found.append(f)
    if not found:
        raise SystemExit(f"no cached {role} pool with {head} for {candidates} candidates under {root}: "
                         "run `oneshot benchmark` once")
    return Path(max(found, key=os.path.getmtime))


def read_crop_pool(role: str, head: str, spec):
    """(path, pool): the newest cached benchmark pool of ``role`` with the crop head ``head``, for
    ``spec``'s candidates, read as that head's feature pool."""
    from eval import benchmark as B
    from eval.views import CROP_HEADS

    path = _pool_path(role, head, spec.select_candidates)
    return path, B._read_pool(path, spec, role, {head: CROP_HEADS[head]})[0][head]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m scripts.probe_interpolation", description=__doc__.splitlines()[0])
    p.add_argument("--role", default="selection", choices=("selection", "validation"))
    p.add_argument("--pairs", type=int, default=40, help="pairs taught per game (the selection's 40 by default)")
    p.add_argument("--head", default="crop_pool8_relative")
    p.add_argument("--local-t", type=float, nargs="+", default=LOCAL_T, help="local linear: softmax temperatures")
    p.add_argument("--local-ridge", type=float, nargs="+", default=LOCAL_RIDGE, help="local linear: relative ridges")
    p.add_argument("--kernel-t", type=float, nargs="*", default=KERNEL_T, help="kernel ridge: temperatures (none: skip)")
    p.add_argument("--out", default="runs/probe_interpolation.json")
    a = p.parse_args(argv)

    import dataclasses

    from eval import benchmark as B
    from eval import selection, trials
    from eval.benchmark_run import models
    from oneshot.io import write_json

    spec = dataclasses.replace(B.BenchmarkSpec(), select_teach_poses=a.pairs, pose=False)
    path, pool = read_crop_pool(a.role, a.head, spec)
    generator, _, _ = models(spec, progress=False, log=lambda *_: None)
    _, default = selection.project_default()
    methods = {"default (softmax, cosine t = 0.01)": trials.memory_method(
        dataclasses.replace(default, key_dim=pool.features.shape[-1]))}
    methods.update({f"local linear t = {t:g}, lam = {lam:g}": trials.memory_method(dataclasses.replace(
        default, key_dim=pool.features.shape[-1], temperature=t, local_linear=lam))
        for t in a.local_t for lam in a.local_ridge})
    methods.update({f"kernel ridge t = {t:g}, lam = {lam:g}": kernel_ridge(t, lam) for t in a.kernel_t for lam in RIDGE})
    games = selection.selection_games(pool, spec)
    levels = pool.section("shown").levels
    tested = [pool.levels.index(lv) for lv in levels]
    print(f"{path.name}: {a.role}, {len(np.unique(games.condition))} conditions, {len(games.condition)} games, "
          f"{a.pairs} pairs; NMAE8 % per level")
    print(f"{'method':42s} " + " ".join(f"{lv:>8s}" for lv in levels) + f" {'mean':>8s}")
    rows = {}
    for name, method in methods.items():
        t0 = time.perf_counter()
        out = trials.evaluate(games, {name: method}, [a.pairs], generator, taught=False)
        nmae = np.asarray(out["novel"][name]["nmae8"])[0][tested]  # (levels, games)
        per_level = 100 * nmae.mean(1)
        rows[name] = {"per_level": dict(zip(levels, per_level.tolist())), "mean": float(per_level.mean()),
                      "seconds": time.perf_counter() - t0}
        print(f"{name:42s} " + " ".join(f"{v:8.2f}" for v in per_level) + f" {per_level.mean():8.2f}", flush=True)
    write_json(a.out, {"pool": path.name, "role": a.role, "pairs": a.pairs, "head": a.head,
                       "games": int(len(games.condition)), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
