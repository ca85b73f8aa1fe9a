"""``oneshot demo`` end to end on a small game: it plays, measures and writes its results."""

import json
import subprocess
import sys

import numpy as np

from tests import figcheck


def test_demo_quick_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run([sys.executable, "-m", "scripts.cli", "demo", "--quick", "--quiet", "--out", str(out)],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "held-out games" in proc.stdout and "paper" in proc.stdout and "oracle" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    novel = metrics["summary"]["novel"]
    for method in ("paper", "default", "nearest", "sqrt_n", "cosine", "mlp", "mean", "oracle"):
        assert method in novel
    last = {m: np.mean([novel[m]["nmae8"][lvl]["mean"][-1] for lvl in metrics["levels"]]) for m in novel}
    # The game is measured, not assumed: the oracle bounds every method from below, and the default,
    # chosen on training conditions, beats answering the mean pose on held-out conditions.
    assert all(last["oracle"] <= v + 1e-9 for v in last.values())
    assert last["default"] < last["mean"]
    # Learning: more taught pairs, lower error, for the default.
    curve = np.mean([novel["default"]["nmae8"][lvl]["mean"] for lvl in metrics["levels"]], axis=0)
    assert curve[-1] < curve[0]
    # The learning curve: one panel per level (figsize 15 x 4 in at 120 dpi), 8 methods in the
    # default colour cycle: at least blue, green, purple, pink and red/orange are distinct hues.
    figcheck.check_figure(out / "learning_curve.png", size=figcheck.expected_size((15.0, 4.0)), min_hues=5)
    # The game: a row per pictured pose and level (what the robot saw | the pose it answered | the
    # true pose), figsize 9 x 2.4 in per row.
    rows = metrics["config"]["picture_poses"] * len(metrics["levels"])
    img = figcheck.check_figure(out / "game.png", size=figcheck.expected_size((9.0, 2.4 * rows)), min_hues=3)
    panels = figcheck.picture_panels(img)
    figcheck.check_panels(panels, count=3 * rows, min_distinct=rows + metrics["config"]["picture_poses"],
                          name="game.png")
    seen, answered, true = panels[0::3], panels[1::3], panels[2::3]
    figcheck.check_panels(seen, name="what the robot saw")  # every pose and level its own picture
    for r in range(rows):  # the examiner's picture, then the robot's renders
        assert figcheck.differ(seen[r], answered[r]) and figcheck.differ(seen[r], true[r]), r
    # at least one different true pose per pictured pose (the same pose recurs at every level)
    assert figcheck.distinct_panels(true) >= metrics["config"]["picture_poses"]
