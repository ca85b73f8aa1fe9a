"""``oneshot demo`` end to end on a small game: it plays, measures and writes its results (the
benchmark's machinery on the quick preset: 2 selection, 2 validation and 3 held-out conditions)."""

import json
import subprocess
import sys

import numpy as np

from tests import figcheck

METHODS = ("paper", "default", "nearest", "sqrt_n", "cosine", "mean", "mlp", "default_nuisance")


def test_demo_quick_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "scripts.cli", "demo", "--quick", "--quiet", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for text in ("shown test poses", "natural test poses", "cls/paper", "oracle G(E(p))", "default chosen on 2 selection",
                 "MLP settings chosen on validation conditions", "NMAE8 % mean [95% cluster-bootstrap interval]"):
        assert text in proc.stdout, text
    metrics = json.loads((out / "metrics.json").read_text())
    spec, head = metrics["benchmark"], metrics["default"]["head"]
    assert metrics["default"]["selection"]["conditions"] == spec["selection_conditions"] == 2
    for kind in ("shown", "natural"):
        s = metrics["test"][kind]
        assert s["levels"] == ["same", "mild", "strong", "stranger", "crowd"] and s["conditions"] == 3
        for h in ("cls", "pool4_relative"):
            assert set(s["heads"][h]["novel"]) == set(METHODS)
        novel = s["heads"][head]["novel"]
        for lvl in s["levels"]:
            cell = novel["default"]["nmae8"][lvl]
            assert len(cell["mean"]) == len(spec["counts"]) and len(novel["default"]["per_condition"][lvl]) == 3
            # float64 means of values < 1 in two summation orders
            assert all(lo - 1e-12 <= m <= hi + 1e-12 for lo, m, hi in zip(cell["lo"], cell["mean"], cell["hi"]))
            assert len(novel["default"]["joint_err"][lvl]) == 10
    # Measured, not assumed: on shown poses the oracle G(E(p)) bounds every method from below and the
    # default, at its most pairs, beats its own first pair where nothing but the pose changes (under
    # strong changes it need not: the quick preset's default is chosen on 2 conditions x 4 games).
    shown = metrics["test"]["shown"]
    levels = shown["levels"]

    def last(r):
        return np.mean([r["nmae8"][lvl]["mean"][-1] for lvl in levels])

    oracle = last(shown["oracle"])
    assert all(oracle <= last(r) for h in shown["heads"].values() for r in h["novel"].values())
    curve = shown["heads"][head]["novel"]["default"]["nmae8"]["same"]["mean"]
    assert curve[-1] < curve[0]
    # One dot per held-out condition, level and method; two panels (shown, natural); 6 method
    # colours, of which orange (the paper's rule) and brown (the oracle) share a hue bin.
    figcheck.check_figure(out / "per_condition.png", size=figcheck.expected_size((14.0, 4.6)), min_hues=4)
    figcheck.check_figure(out / "learning_curves.png", size=figcheck.expected_size((3.6 * 6, 3.8)), min_hues=4)
    # The game: a row per pictured pose and tested level (what the robot saw | the pose it answered |
    # the true pose), figsize 9 x 2.4 in per row.
    rows = metrics["benchmark"]["picture_poses"] * len(levels)
    img = figcheck.check_figure(out / "game.png", size=figcheck.expected_size((9.0, 2.4 * rows)), min_hues=3)
    panels = figcheck.picture_panels(img)
    figcheck.check_panels(panels, count=3 * rows, min_distinct=rows + metrics["benchmark"]["picture_poses"],
                          name="game.png")
    seen, answered, true = panels[0::3], panels[1::3], panels[2::3]
    figcheck.check_panels(seen, name="what the robot saw")  # every pose and level its own picture
    for r in range(rows):  # the examiner's picture, then the robot's renders
        assert figcheck.differ(seen[r], answered[r]) and figcheck.differ(seen[r], true[r]), r
    assert figcheck.distinct_panels(true) >= metrics["benchmark"]["picture_poses"]
    # The taught poses most attended, with raw keys and with the nuisance directions removed: a row
    # per pictured pose at strong and stranger, each taught pose as the examiner showed it (a
    # picture other than the test image; the quick preset removes r = 0 directions, so the two
    # taught columns may agree).
    rows = metrics["benchmark"]["picture_poses"] * 2
    img = figcheck.check_figure(out / "nearest_keys.png", size=figcheck.expected_size((9.0, 2.4 * rows)), min_hues=3)
    panels = figcheck.picture_panels(img)
    figcheck.check_panels(panels, count=3 * rows, min_distinct=rows, name="nearest_keys.png")
    for r in range(rows):
        assert figcheck.differ(panels[3 * r], panels[3 * r + 1]) and figcheck.differ(panels[3 * r], panels[3 * r + 2]), r
