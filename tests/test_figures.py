"""What a reader of the figures sees: the README's method names, the pair counts as written numbers,
legends that hide no data, labels that do not lie on each other, colours that stay apart for a
colour-blind reader. Each figure is drawn from synthetic results and measured on its matplotlib
objects (``tests.figcheck``'s layout checks), which are first shown to find what they look for."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402

from eval import figures_gradients as FG  # noqa: E402
from eval import protocol as P  # noqa: E402
from eval.metrics import OPERATIONAL_NMAE  # noqa: E402
from tests import figcheck  # noqa: E402
from train import dataset as D  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COUNTS = [1, 2, 5, 10, 20, 40]
LEVELS = ["same", "mild", "strong"]
OPERATIONAL_LABEL = f"operational {100 * OPERATIONAL_NMAE:g}%"


def _legend_texts(fig) -> list[str]:
    return [t.get_text() for lg in figcheck.legends(fig) for t in lg.get_texts()]


# The checks themselves -------------------------------------------------------------------------

def test_layout_checks_find_a_hidden_line_overlapping_texts_and_power_tick_labels():
    fig, ax = plt.subplots(figsize=(4, 3))
    ax.plot([0, 1], [0.95, 0.95], label="under the legend")
    ax.plot([0, 1], [0.0, 0.05], label="clear")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper right")
    assert figcheck.hidden_by_legends(fig) == ["line 'under the legend' in ''"]
    ax.text(0.2, 0.5, "one")
    ax.text(0.2, 0.5, "two")
    assert ("one", "two") in figcheck.overlapping_texts(fig)
    ax.set_xscale("log")
    ax.set_xlim(1, 40)
    assert figcheck.tick_labels(ax) != [str(c) for c in COUNTS]  # matplotlib writes 10^0, 10^1
    plt.close(fig)


# The benchmark's figures --------------------------------------------------------------------

BENCH_LEVELS = ["same", "mild", "strong", "stranger", "crowd"]


def _summary(rng, conditions=4) -> dict:
    """A benchmark summary (``eval.benchmark_run.summarise``'s layout) with made-up numbers: some
    curves end high at the most pairs, where a legend in a panel's corner would lie over them."""
    def method(base, counts=len(COUNTS), rising=False):
        mean = base * (np.linspace(1.4, 0.6, counts) if not rising else np.linspace(0.6, 1.4, counts))
        iv = {"mean": mean.tolist(), "lo": (mean * 0.9).tolist(), "hi": (mean * 1.1).tolist(),
              "between_sd": (mean * 0.05).tolist()}
        return {"nmae8": {lv: iv for lv in BENCH_LEVELS + ["retake"]},
                "per_condition": {lv: (base * (1 + 0.2 * rng.standard_normal(conditions))).tolist() for lv in BENCH_LEVELS}}

    def kind():
        heads = {h: {"novel": {m: method(0.02 + 0.02 * i, rising=bool(i % 2)) for i, m in enumerate(
            ["default", "paper", "nearest", "mean", "default_nuisance", "default_mirrored",
             "default_augmented", "default_nuisance_augmented", "default_adapted", "default_learned_adapter"])} | {"mlp": method(0.05, counts=1)},
            "taught_retake": {m: method(0.03 + 0.01 * i, rising=True) for i, m in enumerate(["default", "nearest", "mean"])}}
            for h in ("cls", "pool4_relative")}
        return {"levels": BENCH_LEVELS, "conditions": conditions, "games": 4 * conditions, "heads": heads,
                "oracle": method(0.01, counts=1)}

    return {"shown": kind(), "natural": kind()}


def test_benchmark_learning_curves_count_pairs_plainly_draw_the_cluster_band_and_hide_no_line(tmp_path, monkeypatch):
    from eval import figures_benchmark as FB

    figs = figcheck.captured_figures(monkeypatch, write=False)
    s = _summary(np.random.default_rng(0))
    FB.learning_curves(s, COUNTS, "pool4_relative", tmp_path / "curves.png", "dinov2-s14")
    (fig,) = figs
    names = ["default", "paper", "nearest", "mean", "default_nuisance", "default_mirrored",
             "default_augmented", "default_nuisance_augmented", "default_adapted", "default_learned_adapter"]
    labels = _legend_texts(fig)
    assert labels == [FB._label(n, "pool4_relative", "dinov2-s14") for n in names]  # the MLP (1 count) has no curve
    assert "dinov2-s14 cls keys" in labels[1] and fig._suptitle.get_text().startswith("F = dinov2-s14.")
    for ax in fig.axes[:len(BENCH_LEVELS) + 1]:
        assert figcheck.tick_labels(ax) == [str(c) for c in COUNTS], ax.get_title()
    # the band of the default in the first panel is its interval's lo..hi
    band = fig.axes[0].collections[0].get_paths()[0].vertices
    iv = s["shown"]["heads"]["pool4_relative"]["novel"]["default"]["nmae8"]["same"]
    np.testing.assert_allclose([band[:, 1].min(), band[:, 1].max()], [100 * min(iv["lo"]), 100 * max(iv["hi"])],
                               rtol=0, atol=1e-12)
    assert [ax.get_title() for ax in fig.axes[:6]] == BENCH_LEVELS + ["taught poses, another take"]
    assert figcheck.hidden_by_legends(fig) == [] and figcheck.overlapping_texts(fig) == []


def test_benchmark_per_condition_shows_every_condition_and_hides_nothing(tmp_path, monkeypatch):
    from eval import figures_benchmark as FB

    figs = figcheck.captured_figures(monkeypatch, write=False)
    FB.per_condition(_summary(np.random.default_rng(1), conditions=5), "pool4_relative", tmp_path / "pc.png",
                     "dinov2-s14")
    (fig,) = figs
    ax = fig.axes[0]
    dots = [c for c in ax.collections if len(c.get_offsets()) == 5]  # one dot per held-out condition
    assert len(dots) == len(BENCH_LEVELS) * (len(FB.ROWS) + 1)  # every method and the oracle, every level
    assert len({tuple(np.round(to_rgb(c.get_facecolor()[0]), 3)) for c in dots}) == len(FB.ROWS) + 1
    assert figcheck.hidden_by_legends(fig) == [] and figcheck.overlapping_texts(fig) == []


# Figure 2: reachable coordinates ----------------------------------------------------------

def test_reachable_figure_has_no_label_over_another_and_its_legend_hides_no_point(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)

    def arm(sign):  # (N, 3 points: shoulder, elbow, wrist, 3) in metres over the real figure's extents
        n = 3000
        u = rng.uniform
        elbow = np.column_stack([u(-0.2, 0, n), sign * u(0.12, 0.28, n), u(0.02, 0.22, n)])
        wrist = np.column_stack([u(-0.6, 0, n), sign * u(0.0, 0.4, n), u(-0.1, 0.34, n)])
        return np.stack([np.zeros_like(elbow), elbow, wrist], axis=1)

    figs = figcheck.captured_figures(monkeypatch, write=False)
    D.figure_reachable({"reach_right_points_m": arm(1), "reach_left_points_m": arm(-1)}, tmp_path / D.FIGURE_FILE)
    (fig,) = figs
    assert figcheck.overlapping_texts(fig) == []
    assert figcheck.hidden_by_legends(fig) == []
    assert _legend_texts(fig) == ["right (3000)", "left (3000)"]


# The protocol matrix ------------------------------------------------------------------------

def _luminance(rgb) -> float:
    """WCAG relative luminance of an sRGB colour (0..1 channels)."""
    c = np.asarray(rgb, float)
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return float(lin @ [0.2126, 0.7152, 0.0722])


def _contrast(a, b) -> float:
    la, lb = sorted((_luminance(a), _luminance(b)), reverse=True)
    return (la + 0.05) / (lb + 0.05)


def test_protocol_matrix_colours_stay_apart_without_hue_and_its_numbers_are_readable(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    p = 10
    err = rng.uniform(0.0, 0.2, (p, p))
    ok = err <= OPERATIONAL_NMAE
    result = {"nmae8": err, "operational": ok, "operational_per_step": ok.sum(1), "forgotten_by_end": 1,
              "implicitly_learned": 2}
    figs = figcheck.captured_figures(monkeypatch, write=False)
    P.figure({"paper: CLS, dot, d = n^(1/3)": result, "default": result}, tmp_path / "protocol.png")
    (fig,) = figs
    ax = fig.axes[0]
    image = ax.images[0]
    cell = image.cmap(image.norm(ok.astype(int)))[..., :3]  # (p, p, 3) the colour of each cell
    ok_rgb, not_rgb = cell[ok][0], cell[~ok][0]
    # Told apart by lightness alone (what every kind of colour blindness keeps): the red-green ends
    # of RdYlGn that the matrix used before differ by a contrast of about 1.2.
    assert _contrast(ok_rgb, not_rgb) >= 2.0
    # each NMAE8 is written in a colour that reads on its cell (WCAG's 4.5:1 for text)
    for t in ax.texts:
        j, s = (round(v) for v in t.get_position())
        assert _contrast(to_rgb(t.get_color()), cell[s, j]) >= 4.5, (s, j, t.get_text())
    legend = _legend_texts(fig)
    assert legend[0] == f"operational (NMAE8 \u2264 {100 * OPERATIONAL_NMAE:g}%)" and "not operational" in legend
    assert figcheck.overlapping_texts(fig) == []


# The gradient study ---------------------------------------------------------------------------

def _study(rng, cosine: bool) -> dict:
    grid = np.geomspace(1e-3, 1.0, 25) if cosine else np.geomspace(0.3, 300, 25)
    bowl = 0.05 + 0.05 * (np.log(grid / grid[8]) / 4) ** 2  # high at both ends: lines in every corner
    losses = {name: {"learned_scale": grid[8] * (1 + 0.1 * rng.random(4)), "held_out": {"all": {"mean": 0.05}},
                     "trajectory_scale": grid[8] * np.exp(rng.standard_normal((4, 150)).cumsum(1) * 0.02)}
              for name in ("joint", "cartesian")}
    refs = {"fixed t (default)": 0.01} if cosine else {"n^(1/3) (paper)": 7.27, "sqrt(n)": 19.6}
    # as the study writes a level: the mean and its (cluster-bootstrap) interval, lo/hi and half-width
    part = {lvl: {"mean": 0.03 + 0.02 * i, "lo": 0.025 + 0.02 * i, "hi": 0.035 + 0.02 * i, "ci95": 0.005}
            for i, lvl in enumerate(LEVELS)}
    return {"head": "pool4_relative" if cosine else "cls", "memory": {"similarity": "cosine" if cosine else "dot"},
            "temperature": {"grid": grid, "held_out_sweep_nmae": bowl, "train_sweep_nmae": bowl + 0.01,
                            "references": refs, "losses": losses},
            "projection": {"raw": part, "nuisance": part, "learned": part, "rank_chosen": 2,
                           "train_loss": rng.random((4, 150)), "learned_rank": 16}}


def test_gradient_figures_legends_hide_nothing_and_name_the_operational_line(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    results = {"studies": {"paper": _study(rng, False), "default": _study(rng, True)}}
    figs = figcheck.captured_figures(monkeypatch, write=False)
    FG.temperature_figure(results, tmp_path / "temperature.png")
    FG.projection_figure(results, tmp_path / "projection.png")
    temperature, projection = figs
    for fig in figs:
        assert figcheck.hidden_by_legends(fig) == []
        assert figcheck.overlapping_texts(fig) == []
    for ax in projection.axes[:2]:
        assert OPERATIONAL_LABEL in [t.get_text() for t in ax.get_legend().get_texts()]


@pytest.fixture(autouse=True)
def _close_figures():
    yield
    plt.close("all")


def test_the_adapter_curve_has_a_line_per_level_on_a_people_axis_and_hides_nothing(tmp_path, monkeypatch):
    from eval import figures_benchmark as FB

    figs = figcheck.captured_figures(monkeypatch, write=False)
    s = _summary(np.random.default_rng(2))
    people = [4, 8, 16, 32, 64]
    for kind in s.values():
        kind["heads"]["pool4_relative"]["adapter_curve"] = {
            k: {lv: {"mean": 0.08 - 0.005 * i, "lo": 0.07 - 0.005 * i, "hi": 0.09 - 0.005 * i} for lv in BENCH_LEVELS}
            for i, k in enumerate(people)}
    FB.adapter_curve(s, tmp_path / "adapter.png", "dinov2-s14")
    (fig,) = figs
    assert len(fig.axes) == 1 and fig.axes[0].get_title() == "pool4_relative"  # only the head that has one
    lines = [ln for ln in fig.axes[0].get_lines() if len(ln.get_xdata()) == len(people)]
    assert len(lines) == len(BENCH_LEVELS)
    np.testing.assert_allclose(lines[0].get_ydata(), [8.0, 7.5, 7.0, 6.5, 6.0])
    assert figcheck.tick_labels(fig.axes[0]) == [str(k) for k in people]
    assert figcheck.hidden_by_legends(fig) == [] and figcheck.overlapping_texts(fig) == []
    del s["shown"]["heads"]["pool4_relative"]["adapter_curve"]
    with pytest.raises(ValueError, match="no head"):
        FB.adapter_curve(s, tmp_path / "none.png")
