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
    assert "NMAE8 (8 moving joints" in proc.stdout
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
    # The interval is over the base conditions the games were drawn under (the independent units).
    cfg = metrics["config"]
    for lvl in metrics["levels"]:
        cell = novel["default"]["nmae8"][lvl]
        assert 1 <= cell["n_clusters"] <= cfg["test_conditions"] and cell["n_games"] == cfg["test_games"]
        if cell["n_clusters"] > 1:  # float64 means of values < 1 in two summation orders
            assert all(lo - 1e-12 <= m <= hi + 1e-12 for lo, m, hi in zip(cell["lo"], cell["mean"], cell["hi"]))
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


def test_summary_is_the_clustered_interval_per_method_and_the_table_prints_it():
    from eval import demo
    from eval.stats import summarise

    rng = np.random.default_rng(0)
    counts, levels, g = [1, 5, 10], ("same", "mild", "strong"), 12
    clusters = np.array([0, 1] * 6)

    def result(base):
        shape = (len(counts), len(levels), g)
        return {"nmae8": base + 0.02 * rng.random(shape), "wrist_mm": 80 * rng.random(shape),
                "operational": rng.random(shape), "joint_err": rng.random((len(counts), len(levels), 10, g))}

    results = {"novel": {"default": result(0.04), "paper": result(0.08)}, "taught": {"default": result(0.0)}}
    s = demo._summary(results, counts, levels, clusters)
    for part, by_method in results.items():
        for method, r in by_method.items():
            assert s[part][method] == summarise(r, clusters, levels, counts)
    lines = []
    demo._print_table(s, counts[-1], levels, lines.append)
    text = "\n".join(lines)
    assert "NMAE8 (8 moving joints" in text and "2 base conditions x 12 games" in text
    row = next(line for line in lines if line.startswith("paper"))
    for lvl in levels:
        c = s["novel"]["paper"]["nmae8"][lvl]
        assert c["lo"][-1] < c["mean"][-1] < c["hi"][-1]
        assert f"{100 * c['mean'][-1]:5.2f} [{100 * c['lo'][-1]:5.2f}, {100 * c['hi'][-1]:5.2f}]" in row
