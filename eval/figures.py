"""Figures of the imitation game: the pair-count axis and the game side by side (PNG). The
benchmark's figures (per-condition scatter, learning curves with clustered bands) are
``eval.figures_benchmark``."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from oneshot import io


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pair_count_axis(ax, counts: Sequence[int]) -> None:
    """A log x axis of taught pairs whose ticks are the pair counts themselves, written as plain
    numbers (1, 2, 5, 10, ...; no 10^1, no unlabelled minor ticks)."""
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullLocator

    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator([float(c) for c in counts]))
    ax.xaxis.set_major_formatter(FixedFormatter([f"{int(c)}" for c in counts]))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel("taught pairs")


def game_sheet(seen_bgr: np.ndarray, answered_bgr: np.ndarray, true_bgr: np.ndarray,
               labels: Sequence[str], path: str | Path,
               titles: Sequence[str] = ("what the robot saw", "the pose it answered", "the true pose"),
               captions: Sequence[Sequence[str]] | None = None) -> Path:
    """Rows of (what the robot saw | the pose it answered | the true pose), one row per test pose.

    Args:
      seen_bgr, answered_bgr, true_bgr: (R, H, W, 3) uint8 BGR images (any sizes per column).
      labels: R row captions (e.g. the pose's NMAE8).
      titles: the three columns' titles.
      captions: (R, 3) text under each picture, or None.
    """
    return image_rows((seen_bgr, answered_bgr, true_bgr), titles, labels, path, captions)


def image_rows(columns: Sequence[np.ndarray], titles: Sequence[str], labels: Sequence[str], path: str | Path,
               captions: Sequence[Sequence[str]] | None = None, title: str | None = None) -> Path:
    """A grid of pictures: ``columns`` of (R, H, W, 3) uint8 BGR images (any sizes per column), one
    title a column, one label a row, optional (R, C) captions under each and a figure title."""
    plt = _plt()
    rows, cols = len(labels), len(columns)
    fig, axes = plt.subplots(rows, cols, figsize=(3 * cols, 2.4 * rows), squeeze=False)
    for r in range(rows):
        for c in range(cols):
            ax = axes[r, c]
            ax.imshow(columns[c][r][..., ::-1])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=10)
            if captions is not None and captions[r][c]:
                ax.set_xlabel(captions[r][c], fontsize=8)
        axes[r, 0].set_ylabel(labels[r], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return io.save_figure(fig, path)
