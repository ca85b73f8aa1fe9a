"""The benchmark's figures, drawn from its summary (``eval.benchmark_run.summarise``): each test
condition's NMAE8 per level, and learning curves with 95% cluster-bootstrap bands."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from eval.metrics import OPERATIONAL_NMAE
from oneshot import io

ROWS = (("default", "default (chosen on selection conditions)"), ("paper", "paper's rule (dot, d = n^(1/3))"),
        ("mlp", "MLP (settings chosen on validation conditions)"), ("nearest", "nearest neighbour"),
        ("mean", "mean taught latent"),
        ("default_nuisance", "default, nuisance directions removed (from validation conditions)"),
        ("default_mirrored", "default, each pair also taught mirrored"),
        ("default_augmented", "default, each pair also taught as augmented copies"),
        ("default_nuisance_augmented", "default, augmented copies, nuisance directions removed"),
        ("default_adapted", "default, key adapter of many people"),
        ("default_learned_adapter", "default, key adapter trained through the memory"))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


PALETTE = ("C0", "C1", "C2", "C3", "C4", "C5", "C6", "C7", "C8", "C9",
           "#aec7e8", "#ffbb78", "#98df8a", "#ff9896", "#c5b0d5", "#c49c94")
"""Matplotlib's ten default colours, then the light ones of its tab20 (more methods than ten)."""

COLOURS = {name: PALETTE[i] for i, (name, _) in enumerate(ROWS + (("oracle", ""), ("peer", "")))}
"""One colour per method in every panel and figure."""


def _label(name: str, head: str, backbone: str = "", row: str = "default") -> str:
    """A method's legend label; the paper's rule names its backbone (this project runs the rule on F's
    features, by default DINOv2-S/14, not the paper's ViT-S/8); ``row`` (``eval.selection.project_row``)
    is labelled the project's default."""
    if name == "paper":
        return dict(ROWS)[name] + f", {backbone + ' ' if backbone else ''}cls keys"
    return ("* the project's default: " if name == row else "") + dict(ROWS)[name] + f", {head} keys"


def _rows(kind_summary: dict, head: str, backbone: str = "", row: str = "default") -> list[tuple[str, str, dict]]:
    """(method, label, method summary) of the default's head, the paper's rule on CLS keys, and the oracle."""
    heads = kind_summary["heads"]
    out = []
    for name, _ in ROWS:
        h = "cls" if name == "paper" else head
        if name in heads.get(h, {}).get("novel", {}):
            out.append((name, _label(name, head, backbone, row), heads[h]["novel"][name]))
    out.append(("oracle", "oracle G(E(p))", kind_summary["oracle"]))
    if "peer" in kind_summary:  # the pose detector retargeted (BenchmarkSpec.pose)
        out.append(("peer", "peer: pose detector retargeted", kind_summary["peer"]))
    return out


def per_condition(summary: dict, head: str, path: str | Path, backbone: str = "", row: str = "default") -> Path:
    """One dot per held-out test condition (person x room) per level and method, at the largest pair
    count, with the mean and its 95% cluster interval as a bar; one panel per kind of test pose.
    ``backbone`` (F's name) labels the paper's row and the title, ``row`` the project's default."""
    plt = _plt()
    kinds = list(summary)
    fig, axes = plt.subplots(1, len(kinds), figsize=(7 * len(kinds), 4.6), sharey=True, squeeze=False,
                             layout="constrained")
    for ax, kind in zip(axes[0], kinds):
        s = summary[kind]
        levels, rows = s["levels"], _rows(s, head, backbone, row)
        width = 0.8 / len(rows)
        for r, (name, label, m) in enumerate(rows):
            for li, lv in enumerate(levels):
                x = li - 0.4 + width * (r + 0.5)
                dots = 100 * np.asarray(m["per_condition"][lv])
                ax.scatter(np.full(len(dots), x), dots, s=22, alpha=0.9, color=COLOURS[name],
                           label=label if li == 0 else None)
                iv = m["nmae8"][lv]
                ax.errorbar(x, 100 * iv["mean"][-1], yerr=[[100 * (iv["mean"][-1] - iv["lo"][-1])],
                                                          [100 * (iv["hi"][-1] - iv["mean"][-1])]],
                            fmt="_", color="k", ms=10, capsize=2, lw=1)
        ax.axhline(100 * OPERATIONAL_NMAE, color="k", lw=0.8, ls=":")
        ax.set_xticks(range(len(levels)), levels)
        ax.set_title(f"{kind} test poses: {s['conditions']} held-out conditions")
        ax.grid(alpha=0.3, axis="y")
    axes[0, 0].set_ylabel("NMAE8 per test condition [%]")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(f"{_f(backbone)}Each dot: one held-out person x room; bars: mean and 95% cluster-bootstrap "
                 f"interval; dotted: operational {100 * OPERATIONAL_NMAE:g}%", fontsize=10)
    return io.save_figure(fig, path)


def _f(backbone: str) -> str:
    return f"F = {backbone}. " if backbone else ""


def learning_curves(summary: dict, counts: Sequence[int], head: str, path: str | Path, backbone: str = "",
                    row: str = "default") -> Path:
    """NMAE8 on novel shown poses against taught pairs, one panel per level, 95% cluster bands; a
    last panel: taught poses seen again on another take of the same condition (never the taught image).
    ``row`` (``eval.selection.project_row``) is labelled the project's default."""
    from eval.figures import pair_count_axis

    plt = _plt()
    s = summary["shown"]
    levels = s["levels"]
    fig, axes = plt.subplots(1, len(levels) + 1, figsize=(3.6 * (len(levels) + 1), 3.8), sharey=True,
                             squeeze=False, layout="constrained")
    panels = [(lv, [(name, label, m["nmae8"][lv]) for name, label, m in _rows(s, head, backbone, row)
                    if len(m["nmae8"][lv]["mean"]) == len(counts)]) for lv in levels]
    taught = s["heads"][head]["taught_retake"]
    panels.append(("taught poses, another take", [(n, _label(n, head, row=row), taught[n]["nmae8"]["retake"])
                                                  for n in dict.fromkeys(("default", row, "nearest", "mean"))
                                                  if n in taught]))
    for ax, (title, lines) in zip(axes[0], panels):
        for name, label, iv in lines:
            c = COLOURS[name]
            ax.plot(counts, 100 * np.asarray(iv["mean"]), marker="o", ms=3, label=label, color=c)
            ax.fill_between(counts, 100 * np.asarray(iv["lo"]), 100 * np.asarray(iv["hi"]), alpha=0.15, color=c)
        ax.axhline(100 * OPERATIONAL_NMAE, color="k", lw=0.8, ls=":")
        pair_count_axis(ax, counts)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("NMAE8 [%]")
    handles = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=5, fontsize=8)
    fig.suptitle(f"{_f(backbone)}Held-out conditions ({s['conditions']}), shown poses: NMAE8 with 95% "
                 "cluster-bootstrap bands", fontsize=10)
    return io.save_figure(fig, path)


def adapter_curve(summary: dict, path: str | Path, backbone: str = "") -> Path:
    """The key adapter's learning curve: held-out NMAE8 on shown poses at the largest pair count
    against the number of training people x rooms it was fitted on, one panel per head that has one,
    a line per level with its 95% cluster band; dashed, the same head's default on raw keys and with
    the validation conditions' nuisance directions removed (averaged over the levels)."""
    plt = _plt()
    s = summary["shown"]
    heads = [h for h, hs in s["heads"].items() if hs.get("adapter_curve")]
    if not heads:
        raise ValueError("adapter curve: no head has one (the benchmark ran without adapter_conditions)")
    levels = s["levels"]
    fig, axes = plt.subplots(1, len(heads), figsize=(4.2 * len(heads), 3.9), sharey=True, squeeze=False,
                             layout="constrained")
    for ax, head in zip(axes[0], heads):
        curve, novel = s["heads"][head]["adapter_curve"], s["heads"][head]["novel"]
        people = sorted(int(k) for k in curve)
        for i, lv in enumerate(levels):
            pts = [curve[k if k in curve else str(k)][lv] for k in people]
            ax.plot(people, [100 * p["mean"] for p in pts], marker="o", ms=3, color=f"C{i}", label=lv)
            ax.fill_between(people, [100 * p["lo"] for p in pts], [100 * p["hi"] for p in pts], color=f"C{i}",
                            alpha=0.12)
        for name, style, label in (("default", "--", "raw keys, mean over levels"),
                                   ("default_nuisance", "-.", "validation's nuisance removed, mean")):
            if name in novel:
                ax.axhline(100 * np.mean([novel[name]["nmae8"][lv]["mean"][-1] for lv in levels]), color="0.3",
                           ls=style, lw=1, label=label)
        ax.axhline(100 * OPERATIONAL_NMAE, color="k", lw=0.8, ls=":")
        ax.set_xscale("log", base=2)
        ax.set_xticks(people, [str(k) for k in people])
        ax.set_xlabel("training people x rooms")
        ax.set_title(head, fontsize=10)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("held-out NMAE8 [%]")
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle(f"{_f(backbone)}Key adapter (nuisance directions of many people, rank chosen on validation "
                 f"conditions): {s['conditions']} held-out conditions, shown poses, 95% cluster bands", fontsize=10)
    return io.save_figure(fig, path)
