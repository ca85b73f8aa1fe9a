"""Figures of the imitation game: learning curves and the game side by side (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from eval.metrics import OPERATIONAL_NMAE, mean_ci
from eval.stats import cluster_bootstrap
from oneshot import io


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


METHOD_LABELS = {
    "default": "default (chosen under training conditions)",
    "paper": "paper (CLS, dot product, d = n^(1/3))",
    "nearest": "nearest neighbour (argmax, CLS)",
    "sqrt_n": "d = √n (CLS)",
    "cosine": "cosine, t = 0.05 (CLS)",
    "mlp": "MLP trained gradually (Adam, 300 steps, CLS)",
    "mean": "mean taught latent",
    "oracle": "oracle G(E(p*))",
}
"""How a figure names each method of ``eval.trials`` (the names of the README's results table); the
keys, which the JSON results keep, are the methods' names in code."""


def pair_count_axis(ax, counts: Sequence[int]) -> None:
    """A log x axis of taught pairs whose ticks are the pair counts themselves, written as plain
    numbers (1, 2, 5, 10, ...; no 10^1, no unlabelled minor ticks)."""
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator([float(c) for c in counts]))
    ax.xaxis.set_major_formatter(FixedFormatter([f"{int(c)}" for c in counts]))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel("taught pairs")


METRIC_LABELS = {"nmae8": "NMAE8 (8 moving joints)", "nmae10": "NMAE10 (all 10 joints)",
                 "elbow_mm": "elbow error", "wrist_mm": "wrist error", "operational": "operational poses"}
"""Axis names of the metrics of ``eval.metrics.pose_metrics``."""


def learning_curves(results: dict, counts: Sequence[int], levels: Sequence[str], path: str | Path,
                    metric: str = "nmae8", title: str = "", methods: Sequence[str] | None = None,
                    labels: Mapping[str, str] | None = None, clusters=None) -> Path:
    """NMAE8 (or another metric) on novel held-out poses against the number of taught pairs, one
    panel per condition level, with 95% intervals; one legend, right of the panels.

    Args:
      results: ``eval.trials.evaluate``'s result ({"novel": {method: {metric: (counts, L, G)}}}).
      metric: a scalar metric of ``eval.metrics.pose_metrics`` (default the headline NMAE8).
      labels: display names of methods, over ``METHOD_LABELS`` (a method without one shows its key).
      clusters: (G,) each game's base condition: the band is then the mean over conditions and
        its two-stage cluster-bootstrap interval (``eval.stats.cluster_bootstrap``; no band with a
        single condition). None: the mean over games and the normal interval that treats games
        as independent (``eval.metrics.mean_ci``).
    """
    plt = _plt()
    names = list(methods or results["novel"])
    shown = {**METHOD_LABELS, **(labels or {})}
    percent = metric.startswith("nmae") or metric == "operational"
    scale = 100.0 if percent else 1.0
    fig, axes = plt.subplots(1, len(levels), figsize=(5 * len(levels), 4), sharey=True, squeeze=False,
                             layout="constrained")
    for li, level in enumerate(levels):
        ax = axes[0, li]
        for name in names:
            mean, lo, hi = _band(results["novel"][name][metric][:, li], clusters)  # (counts, games)
            style = "--" if name in ("oracle", "mean") else "-"
            ax.plot(counts, mean * scale, style, marker="o", ms=3, label=shown.get(name, name))
            if lo is not None:
                ax.fill_between(counts, lo * scale, hi * scale, alpha=0.15)
        if metric == "nmae8":  # operational is defined on NMAE8
            ax.axhline(OPERATIONAL_NMAE * 100, color="k", lw=0.8, ls=":",
                       label=f"operational {OPERATIONAL_NMAE * 100:g}%")
        pair_count_axis(ax, counts)
        ax.set_title(f"{level}")
        ax.grid(alpha=0.3)
    unit = " [%]" if percent else " [mm]" if metric.endswith("_mm") else ""
    axes[0, 0].set_ylabel(f"{METRIC_LABELS.get(metric, metric)}{unit}")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside right upper", fontsize=8)
    fig.suptitle(title or f"{METRIC_LABELS.get(metric, metric)} on novel poses against taught pairs")
    return io.save_figure(fig, path)


def _band(v: np.ndarray, clusters) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(mean, lo, hi) over the last axis (games) of v (counts, games): clustered when ``clusters``."""
    if clusters is None:
        mean, half = mean_ci(v, axis=-1)
        return mean, mean - half, mean + half
    if len(np.unique(clusters)) < 2:
        return np.asarray(v, np.float64).mean(-1), None, None
    ci = cluster_bootstrap(v, clusters)
    return ci.mean, ci.lo, ci.hi


def game_sheet(seen_bgr: np.ndarray, answered_bgr: np.ndarray, true_bgr: np.ndarray,
               labels: Sequence[str], path: str | Path) -> Path:
    """Rows of (what the robot saw | the pose it answered | the true pose), one row per test pose.

    Args:
      seen_bgr, answered_bgr, true_bgr: (R, H, W, 3) uint8 BGR images (any sizes per column).
      labels: R row captions (e.g. the pose's NMAE8).
    """
    plt = _plt()
    rows = len(seen_bgr)
    fig, axes = plt.subplots(rows, 3, figsize=(9, 2.4 * rows), squeeze=False)
    titles = ("what the robot saw", "the pose it answered", "the true pose")
    for r in range(rows):
        for c, img in enumerate((seen_bgr[r], answered_bgr[r], true_bgr[r])):
            ax = axes[r, c]
            ax.imshow(img[..., ::-1])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=10)
        axes[r, 0].set_ylabel(labels[r], fontsize=8)
    fig.tight_layout()
    return io.save_figure(fig, path)
