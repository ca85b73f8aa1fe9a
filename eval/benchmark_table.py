"""The benchmark's printed table: NMAE8 mean [95% cluster interval] of every head and method per
level at the largest count, the default's intervals that resample the test poses too, the paired
differences of the rows reported against another (:data:`PAIRED`), and the key adapter's learning
curve over training people."""

from __future__ import annotations

import numpy as np

from eval.adapter import is_curve_row
from eval.metrics import OPERATIONAL_NMAE

PAIRED = {"nuisance_minus_default": ("default_nuisance", "default"),
          "mirrored_minus_default": ("default_mirrored", "default"),
          "augmented_minus_default": ("default_augmented", "default"),
          "adapted_minus_default": ("default_adapted", "default"),
          "adapted_minus_nuisance": ("default_adapted", "default_nuisance"),
          "learned_adapter_minus_adapted": ("default_learned_adapter", "default_adapted"),
          "nuisance_augmented_minus_nuisance": ("default_nuisance_augmented", "default_nuisance")}
"""Rows reported with their paired difference from another row on the same games: {name: (row, baseline)}."""


def _point(r: dict) -> str:
    return f"{100 * r['mean']:5.2f} [{100 * r['lo']:5.2f}, {100 * r['hi']:5.2f}]"


def _cell(s: dict, level: str, i: int = -1) -> str:
    return _point({q: s[level][q][i] for q in ("mean", "lo", "hi")})


def print_table(summary: dict, spec, head: str, log, tests: dict | None = None, row: str = "default") -> None:
    """NMAE8 mean [95% cluster interval] per level at the largest count, per kind of test pose; with
    ``tests`` ({kind: (G, T) test poses}) the default's interval resampling the poses too. The row
    ``head/row`` (``eval.selection.project_row``) is marked * as the project's default."""
    for kind, s in summary.items():
        levels = s["levels"]
        log(f"\n{kind} test poses, F = {spec.extractor}: {s['conditions']} held-out base conditions, {s['games']} games, "
            f"{spec.counts[-1]} taught pairs (MLP: {spec.counts[-1]}); NMAE8 % mean [95% cluster-bootstrap "
            f"interval]; operational = NMAE8 <= {100 * OPERATIONAL_NMAE:g}%")
        header = f"{'method':28s} " + " ".join(f"{lv:>22s}" for lv in levels) + f" {'operational':>11s}"
        log(header)
        log("-" * len(header))
        # the paper's rule runs on F's features (named: not the paper's ViT-S/8 unless F is it)
        rows = [(f"{h}/{m}" + (f" [{spec.extractor}]" if m == "paper" else ""), r)
                for h, hs in s["heads"].items() for m, r in hs["novel"].items() if not is_curve_row(m)]
        rows.append(("oracle G(E(p))", s["oracle"]))
        rows += [("peer (pose detector)", s["peer"])] if "peer" in s else []
        for name, r in rows:
            op = np.mean([r["operational"][lv]["mean"][-1] for lv in levels])
            mark = " *" if name == f"{head}/{row}" else "  "
            log(f"{name + mark:28s} " + " ".join(f"{_cell(r['nmae8'], lv):>22s}" for lv in levels)
                + f" {100 * op:10.1f}%")
        novel = s["heads"].get(head, {}).get("novel", {})
        crossed = [(m, novel[m]["nmae8"]) for m in ("default", "default_nuisance")
                   if "lo_poses" in novel.get(m, {}).get("nmae8", {}).get(levels[0], {})]
        if crossed and tests is not None:
            log(f"the {len(np.unique(tests[kind]))} {kind} test poses are shared by every condition; resampled "
                "as well, the intervals of the default's rows are:")
        for m, iv in crossed:
            log(f"{head + '/' + m + (' *' if m == row else '  '):28s} " + " ".join(
                f"{_cell({lv: {'mean': iv[lv]['mean'], 'lo': iv[lv]['lo_poses'], 'hi': iv[lv]['hi_poses']}}, lv):>22s}"
                for lv in levels))
        log(f"* the project's default: {head}/{row}" + (" (the default's option set, its head's chosen nuisance "
                                                         "directions removed)" if row != "default" else ""))
        for h, hs in s["heads"].items():
            for name, d in ((n, hs[n]) for n in PAIRED if n in hs):
                log(f"{h + ' ' + name.replace('_minus_', ' - ').replace('_', ' '):28s} " + " ".join(
                    f"{100 * d[lv]['mean']:+5.2f} [{100 * d[lv]['lo']:+5.2f}, {100 * d[lv]['hi']:+5.2f}]" for lv in levels)
                    + f"  all {100 * d['all']['mean']:+.2f} [{100 * d['all']['lo']:+.2f}, {100 * d['all']['hi']:+.2f}]")
        for h, hs in s["heads"].items():
            if hs.get("adapter_curve"):
                log(f"{h}: the key adapter fitted on N training people x rooms (its rank chosen on validation "
                    "conditions), NMAE8 % at the largest count")
                for k, point in hs["adapter_curve"].items():
                    log(f"{'  N = ' + str(k):28s} " + " ".join(f"{_point(point[lv]):>22s}" for lv in levels))
