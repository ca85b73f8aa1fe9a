"""Figures of the imitation game: learning curves and the game side by side (PNG)."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from eval.metrics import OPERATIONAL_NMAE, mean_ci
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


def learning_curves(results: dict, counts: Sequence[int], levels: Sequence[str], path: str | Path,
                    metric: str = "nmae", title: str = "", methods: Sequence[str] | None = None,
                    labels: Mapping[str, str] | None = None) -> Path:
    """NMAE (or another metric) on novel held-out poses against the number of taught pairs, one
    panel per condition level, with 95% intervals over games; one legend, right of the panels.

    Args:
      labels: display names of methods, over ``METHOD_LABELS`` (a method without one shows its key).
    """
    plt = _plt()
    names = list(methods or results["novel"])
    shown = {**METHOD_LABELS, **(labels or {})}
    scale = 100.0 if metric.startswith("nmae") or metric == "operational" else 1.0
    fig, axes = plt.subplots(1, len(levels), figsize=(5 * len(levels), 4), sharey=True, squeeze=False,
                             layout="constrained")
    for li, level in enumerate(levels):
        ax = axes[0, li]
        for name in names:
            v = results["novel"][name][metric][:, li]  # (counts, games)
            mean, half = mean_ci(v, axis=1)
            style = "--" if name in ("oracle", "mean") else "-"
            ax.plot(counts, mean * scale, style, marker="o", ms=3, label=shown.get(name, name))
            ax.fill_between(counts, (mean - half) * scale, (mean + half) * scale, alpha=0.15)
        if metric == "nmae":
            ax.axhline(OPERATIONAL_NMAE * 100, color="k", lw=0.8, ls=":",
                       label=f"operational {OPERATIONAL_NMAE * 100:g}%")
        pair_count_axis(ax, counts)
        ax.set_title(f"{level}")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel(f"{metric} {'[%]' if metric.startswith('nmae') else ''}")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside right upper", fontsize=8)
    fig.suptitle(title or f"{metric} on novel poses against taught pairs")
    return io.save_figure(fig, path)


def game_sheet(seen_bgr: np.ndarray, answered_bgr: np.ndarray, true_bgr: np.ndarray,
               labels: Sequence[str], path: str | Path) -> Path:
    """Rows of (what the robot saw | the pose it answered | the true pose), one row per test pose.

    Args:
      seen_bgr, answered_bgr, true_bgr: (R, H, W, 3) uint8 BGR images (any sizes per column).
      labels: R row captions (e.g. the pose's NMAE).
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
