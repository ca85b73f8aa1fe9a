"""Do two runs of `oneshot demo` or `oneshot benchmark` agree? (e.g. the same code on two CPUs)

    python -m scripts.compare_runs A/metrics.json B/benchmark.json [--across-backends] [--out runs/compare.json]

Both must be runs of one spec; ``--across-backends`` allows F's implementation to differ (the
spec's ``backend``, ``dtype`` and ``quantize``: onnxruntime against the JAX port, or float32 against
int8, the comparison's subject), and ``--without-pose`` a run made with ``--no-pose`` (where the
pose detector's model is not at hand): the pose view's heads are then left out of the comparison
(they are never candidates for the default, and the other heads' games do not depend on them). It says whether they chose the same default, MLP settings and
nuisance ranks, and for every method x head x level of the held-out table at the largest pair
count, |Δ NMAE8| in points and as a share of A's 95% cluster interval's half-width. It prints a
line per kind of test pose and every cell beyond its half-width, and writes JSON. Cells whose
interval has no width (the mean guess) are compared in points only.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from oneshot.errors import InputError


def _load(path: str) -> dict:
    """A run's JSON, plain or gzipped (``.json.gz``: how the committed results are kept small)."""
    import gzip

    try:
        with (gzip.open(path, "rt") if str(path).endswith(".gz") else open(path)) as f:
            r = json.load(f)
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: cannot read a run's JSON ({e})") from None
    for key in ("benchmark", "default", "test"):
        if key not in r:
            raise InputError(f"{path}: field {key!r} missing; expected the metrics.json of `oneshot demo` "
                             "or the benchmark.json of `oneshot benchmark`")
    return r


BACKEND_FIELDS = ("backend", "dtype", "quantize")
"""The spec's fields of F's implementation, which ``--across-backends`` lets differ."""

POSE_FIELDS = ("pose",)
"""The spec's field of the pose view, which ``--without-pose`` lets differ."""


def compare(a: dict, b: dict, ignore: tuple[str, ...] = ()) -> dict:
    """The agreement of run b with run a (see the module docstring); the spec's fields in ``ignore``
    may differ."""
    differ = sorted(k for k in set(a["benchmark"]) | set(b["benchmark"])
                    if k not in ignore and a["benchmark"].get(k) != b["benchmark"].get(k))
    if differ:
        raise InputError(f"the two runs are of different specs (field 'benchmark' differs in {', '.join(differ)})")
    heads = [h for h in a["mlp"] if h in b["mlp"]]  # every head of both runs (without the pose view's, if one lacks it)
    choices = {"default": a["default"]["selection"]["chosen"] == b["default"]["selection"]["chosen"],
               "margins_pt": [100 * a["default"]["selection"]["margin"]["mean"],
                              100 * b["default"]["selection"]["margin"]["mean"]],
               "mlp": {h: a["mlp"][h]["settings"] == b["mlp"][h]["settings"] for h in heads},
               "nuisance_ranks": {h: [a["nuisance"][h]["rank"], b["nuisance"][h]["rank"]] for h in heads}}
    kinds = {}
    for kind, ta in a["test"].items():
        diff, ratio, beyond = [], [], []
        for h in heads:
            hv = ta["heads"][h]
            for method, r in hv["novel"].items():
                for level, cell in r["nmae8"].items():
                    other = b["test"][kind]["heads"][h]["novel"][method]["nmae8"][level]
                    d = other["mean"][-1] - cell["mean"][-1]
                    half = (cell["hi"][-1] - cell["lo"][-1]) / 2
                    diff.append(abs(d))
                    if half > 0:
                        ratio.append(abs(d) / half)
                        if ratio[-1] > 1:
                            beyond.append({"head": h, "method": method, "level": level, "delta_pt": 100 * d,
                                           "half_widths": ratio[-1]})
        kinds[kind] = {"cells": len(diff), "median_abs_pt": 100 * float(np.median(diff)),
                       "max_abs_pt": 100 * float(np.max(diff)), "median_half_widths": float(np.median(ratio)),
                       "max_half_widths": float(np.max(ratio)), "beyond_half_width": beyond}
    return {"choices": choices, "kinds": kinds, "heads": heads,
            "left_out": sorted((set(a["mlp"]) | set(b["mlp"])) - set(heads)),
            "devices": [a.get("run", {}).get("device"), b.get("run", {}).get("device")]}


def main(argv=None) -> None:
    from oneshot import io

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--across-backends", action="store_true",
                    help="allow F's backend, dtype and quantisation to differ (e.g. onnxruntime on a CPU against JAX "
                         "on a GPU, or float32 against int8)")
    ap.add_argument("--without-pose", action="store_true",
                    help="allow one run to be made with --no-pose; the pose view's heads are left out")
    ap.add_argument("--out", default="runs/compare.json")
    args = ap.parse_args(argv)
    ignore = (BACKEND_FIELDS if args.across_backends else ()) + (POSE_FIELDS if args.without_pose else ())
    try:
        out = compare(_load(args.a), _load(args.b), ignore)
    except InputError as e:
        raise SystemExit(f"error: {e}") from None
    c = out["choices"]
    if out["left_out"]:
        print(f"heads left out (in one run only): {', '.join(out['left_out'])}")
    print(f"same default: {c['default']} (margins {c['margins_pt'][0]:+.3f}, {c['margins_pt'][1]:+.3f} pt); "
          f"same MLP settings: {c['mlp']}; nuisance ranks: {c['nuisance_ranks']}")
    for kind, k in out["kinds"].items():
        print(f"{kind}: {k['cells']} cells, |d| median {k['median_abs_pt']:.3f} pt, max {k['max_abs_pt']:.2f} pt; "
              f"half-widths median {k['median_half_widths']:.3f}, max {k['max_half_widths']:.2f}; "
              f"{len(k['beyond_half_width'])} beyond")
        for cell in k["beyond_half_width"]:
            print(f"  {cell['head']} {cell['method']} {cell['level']}: {cell['delta_pt']:+.2f} pt "
                  f"({cell['half_widths']:.2f} half-widths)")
    io.write_json(args.out, out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
