"""Figures of the gradient study (PNG): temperature sweep and learning, key space, influence."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.figures import _plt
from eval.metrics import OPERATIONAL_NMAE
from oneshot import io
from robots.examiner.conditions import LEVELS

_LOSS_COLOURS = {"joint": "tab:green", "cartesian": "tab:orange"}


def _legend_right(ax) -> None:
    """The axes' legend outside it, to its right: it hides no line, star or bar."""
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def temperature_figure(results: dict, path: str | Path) -> Path:
    """Per study: held-out NMAE against d (or t) with the fixed and learned values marked, and the
    learning trajectories of the scale over the optimisation steps."""
    plt = _plt()
    studies = results["studies"]
    fig, axes = plt.subplots(2, len(studies), figsize=(6.2 * len(studies), 8.2), squeeze=False, layout="constrained")
    for col, (name, st) in enumerate(studies.items()):
        t = st["temperature"]
        cosine = st["memory"]["similarity"] == "cosine"
        sym = "t" if cosine else "d"
        ax = axes[0, col]
        grid = np.asarray(t["grid"])
        ax.semilogx(grid, 100 * np.asarray(t["held_out_sweep_nmae"]), "-o", ms=3, label="held-out games (test conditions)")
        ax.semilogx(grid, 100 * np.asarray(t["train_sweep_nmae"]), "--", color="0.5", label="training games")
        for (ref_name, v), c in zip(t["references"].items(), ("tab:red", "tab:purple", "tab:brown")):
            ax.axvline(v, color=c, ls=":", label=f"{ref_name} = {v:.3g}")
        for loss_name, lr in t["losses"].items():
            learned = np.asarray(lr["learned_scale"])
            ax.plot(learned, np.full_like(learned, 100 * lr["held_out"]["all"]["mean"]), "*", ms=12,
                    color=_LOSS_COLOURS[loss_name], label=f"learned ({loss_name} loss): {np.median(learned):.3g}")
        ax.set_xlabel(f"{sym} ({'cosine / t' if cosine else 'q.k / d'})")
        ax.set_ylabel("NMAE8 (%), mean of levels")
        ax.set_title(f"{name}: {st['head']} keys, {st['memory']['similarity']}")
        ax.grid(alpha=0.3)
        _legend_right(ax)
        ax = axes[1, col]
        for loss_name, lr in t["losses"].items():
            traj = np.asarray(lr["trajectory_scale"])  # (S, steps)
            for s in range(traj.shape[0]):
                ax.semilogy(traj[s], color=_LOSS_COLOURS[loss_name], alpha=0.8,
                            label=f"{loss_name} loss" if s == 0 else None)
        for (ref_name, v), c in zip(t["references"].items(), ("tab:red", "tab:purple", "tab:brown")):
            ax.axhline(v, color=c, ls=":", label=ref_name)
        ax.set_xlabel("Adam step (training games)")
        ax.set_ylabel(f"{sym}")
        ax.set_title("learning the scale, one line per seed (start)")
        ax.grid(alpha=0.3)
        _legend_right(ax)
    return io.save_figure(fig, path)


def projection_figure(results: dict, path: str | Path) -> Path:
    """Held-out NMAE per level with raw keys, the closed-form nuisance projection and the learned
    transform (95% CI over the evaluation games), and the training loss."""
    plt = _plt()
    studies = results["studies"]
    fig, axes = plt.subplots(2, len(studies), figsize=(6.2 * len(studies), 8), squeeze=False, layout="constrained")
    parts = (("raw", "raw keys"), ("nuisance", "I - U_r U_r^T"), ("learned", "learned T"))
    for col, (name, st) in enumerate(studies.items()):
        p = st["projection"]
        ax = axes[0, col]
        levels = [lvl for lvl in LEVELS if lvl in p["raw"]]
        x = np.arange(len(levels))
        for i, (key, label) in enumerate(parts):
            m = [100 * p[key][lvl]["mean"] for lvl in levels]
            # the 95% cluster-bootstrap interval, which need not be symmetric about the mean
            e = np.array([[100 * (p[key][lvl]["mean"] - p[key][lvl]["lo"]), 100 * (p[key][lvl]["hi"] - p[key][lvl]["mean"])]
                          for lvl in levels]).T
            if key == "nuisance":
                label = f"I - U_r U_r^T (r = {p['rank_chosen']})"
            ax.bar(x + (i - 1) * 0.27, m, 0.27, yerr=e, capsize=3, label=label)
        ax.set_xticks(x, levels)
        ax.axhline(100 * OPERATIONAL_NMAE, color="k", lw=0.8, ls=":", label=f"operational {100 * OPERATIONAL_NMAE:g}%")
        ax.set_ylabel("held-out NMAE8 (%)")
        ax.set_title(f"{name}: {st['head']} keys, {st['memory']['similarity']}")
        _legend_right(ax)
        ax = axes[1, col]
        loss = np.asarray(p["train_loss"])
        for s in range(loss.shape[0]):
            ax.plot(loss[s], alpha=0.8)
        ax.set_xlabel("Adam step (training games)")
        ax.set_ylabel("training loss")
        ax.set_title(f"learning the rank-{p['learned_rank']} key transform from {p.get('learned_from', 'identity')}, "
                     "one line per seed", fontsize=10)
        ax.grid(alpha=0.3)
    return io.save_figure(fig, path)


def influence_figure(images: np.ndarray, bias_grad: np.ndarray, delta: np.ndarray, summary: dict,
                     path: str | Path, show: int = 5) -> Path:
    """One held-out game: the taught pairs that help most and hurt most (what the robot saw when
    it was taught), with dL/db and the real change of L on removal; and predicted against real."""
    plt = _plt()
    order = np.argsort(bias_grad)  # most helpful (most negative dL/db) first
    show = min(show, len(order) // 2)
    picks = list(order[:show]) + list(order[::-1][:show])
    fig = plt.figure(figsize=(2.0 * max(2 * show, 4), 6.4))
    gs = fig.add_gridspec(2, max(2 * show, 4), height_ratios=[1, 1.25])
    for i, j in enumerate(picks):
        ax = fig.add_subplot(gs[0, i])
        ax.imshow(images[j][..., ::-1])
        ax.set_axis_off()
        kind = "helps" if i < show else "hurts"
        ax.set_title(f"pair {j} {kind}\ndL/db {bias_grad[j]:+.2e}\nremoved: {100 * delta[j]:+.3f} pt", fontsize=8)
    ax = fig.add_subplot(gs[1, :])
    ax.scatter(-bias_grad, 100 * delta, s=14)
    ax.axhline(0, color="k", lw=0.6)
    ax.axvline(0, color="k", lw=0.6)
    ax.set_xlabel("predicted: -dL/db_i (first order, removing pair i)")
    ax.set_ylabel("real change of held-out NMAE8 on removal (points)")
    ax.set_title(f"this game; over {summary['games']} games removing the most harmful pair lowers L in "
                 f"{100 * summary['p_lower_removing_most_harmful']:.0f}% of games, a random pair in "
                 f"{100 * summary['p_lower_removing_random']:.0f}%; rank corr. {summary['spearman_predicted_vs_actual']:.2f}",
                 fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return io.save_figure(fig, path)
