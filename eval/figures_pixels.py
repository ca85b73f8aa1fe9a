"""Figures of ``oneshot gradients --pixels`` (PNG): saliency maps of the answered shoulder and elbow
angles for the paper's rule and the default, and the adversarial probe."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.figures import _plt
from oneshot import io

RULE_TITLES = {"paper": "paper: CLS keys, dot, d = n^(1/3)", "default": "default: {head}, {options}"}
VARIANT_TITLES = {"image": "whole image", "shirt": "shirt pixels only"}
_COLOURS = {("paper", "image"): "tab:red", ("paper", "shirt"): "tab:orange",
            ("default", "image"): "tab:blue", ("default", "shirt"): "tab:cyan"}


def _rule_title(name: str, rule: dict) -> str:
    return RULE_TITLES[name].format(head=rule["head"], options=rule["memory_options"])


def _outline(ax, mask: np.ndarray, colour: str) -> None:
    if mask.any():
        ax.contour(mask.astype(float), levels=[0.5], colors=[colour], linewidths=0.8)


def saliency_figure(images: list, maps: dict, results: dict, path: str | Path) -> Path:
    """One row per image: the image (the examiner outlined in green, the shirt in magenta), then per
    rule the saliency (its own 99.5th percentile as the top of the colour scale), titled with
    its share on the examiner's pixels against their share of the pixels F reads."""
    plt = _plt()
    rules = list(results["rules"])
    fig, axes = plt.subplots(len(images), 1 + len(rules), figsize=(4.2 * (1 + len(rules)), 3.9 * len(images) + 0.8),
                             squeeze=False, layout="constrained")
    for r, img in enumerate(images):
        ax = axes[r, 0]
        ax.imshow(img.image[..., ::-1])
        _outline(ax, img.body, "lime")
        _outline(ax, img.shirt, "magenta")
        ax.set_title(f"image {r + 1}: condition {img.condition}, pose {img.pose}\n(green: examiner, magenta: shirt)",
                     fontsize=10)
        for c, name in enumerate(rules, start=1):
            row = results["rules"][name]["images"][r]
            smap = maps[name]["saliency"][r]
            ax = axes[r, c]
            ax.imshow(smap, cmap="inferno", vmin=0.0, vmax=float(np.quantile(smap, 0.995)) or 1.0)
            _outline(ax, img.body, "lime")
            head = f"{_rule_title(name, results['rules'][name])}\n" if r == 0 else ""
            ax.set_title(f"{head}{name}: {100 * row['saliency_body_share']:.0f}% of the saliency on the examiner\n"
                         f"(examiner: {100 * row['body_area_share']:.0f}% of the pixels F reads)", fontsize=10)
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    summary = results["summary"]
    shares = ", ".join(f"{n} {100 * summary[n]['saliency_body_share_median']:.0f}%" for n in rules)
    fig.suptitle("|d(answered shoulder and elbow angles) / d(pixel)|, 8 joints and 3 channels combined\n"
                 f"median share on the examiner over N = {summary[rules[0]]['images']} images: {shares} (the examiner: "
                 f"{100 * summary[rules[0]]['body_area_share_median']:.0f}% of the pixels F reads)", fontsize=12)
    return io.save_figure(fig, path)


def _success_panel(ax, results: dict, cfg) -> None:
    eps = list(cfg.epsilons)
    for name, s in results["summary"].items():
        for v in VARIANT_TITLES:
            rate = [100 * s[v]["success_rate"][str(e)] for e in eps]
            wide = name == "paper"  # drawn under the default's, wider, so that equal curves both show
            band = [s[v].get("success_rate_interval", {}).get(str(e)) for e in eps]
            if all(b is not None for b in band):  # the conditions' 95% cluster interval
                ax.fill_between(eps, [100 * b["lo"] for b in band], [100 * b["hi"] for b in band],
                                color=_COLOURS[(name, v)], alpha=0.12, lw=0)
            ax.plot(eps, rate, "-" if v == "image" else "--", marker="o" if v == "image" else "s",
                    lw=4.5 if wide else 1.8, ms=9 if wide else 5, color=_COLOURS[(name, v)], zorder=1 if wide else 2,
                    label=f"{name}, {VARIANT_TITLES[v]}")
    ax.set_xscale("log", base=2)
    ax.set_xticks(eps)
    ax.set_xticklabels([f"{e}/255" for e in eps])
    ax.set_ylim(-3, 103)
    ax.set_xlabel("L-infinity budget eps")
    ax.set_ylabel(f"images fooled (%): answer moved >= {cfg.threshold_deg:g} deg")
    ax.set_title(f"projected gradient attack, {cfg.pgd_steps} steps per eps, N = {results['summary']['paper']['images']}"
                 "\nshaded: 95% cluster-bootstrap interval over the people x rooms", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=9, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))  # under the axes: hides no point


def _context_panel(ax, results: dict, cfg) -> None:
    """Share of images moved >= threshold: natural level changes (no attack), random signs at the
    largest eps, and the attack at the largest eps, per rule."""
    rules = list(results["summary"])
    natural = results["natural_changes"]
    levels = [lv for lv in natural[rules[0]] if lv != "images"]
    labels = levels + [f"random +-{cfg.epsilons[-1]}/255", f"attack {cfg.epsilons[-1]}/255", f"shirt attack {cfg.epsilons[-1]}/255"]
    x = np.arange(len(labels))
    for i, name in enumerate(rules):
        s = results["summary"][name]
        vals = [natural[name][lv]["share_moved"] for lv in levels]
        vals += [s["image"]["random_control_share_moved"], s["image"]["success_rate"][str(cfg.epsilons[-1])],
                 s["shirt"]["success_rate"][str(cfg.epsilons[-1])]]
        bars = ax.bar(x + (i - 0.5) * 0.38, 100 * np.asarray(vals), 0.38, color=_COLOURS[(name, "image")], label=name)
        ax.bar_label(bars, fmt="%.0f", fontsize=8, padding=1)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, rotation=30, ha="right", fontsize=9)
    ax.set_ylabel(f"answers moved >= {cfg.threshold_deg:g} deg (%)")
    ax.set_title("natural changes of the scene (pools' images, vs level same) against the attack", fontsize=10)
    ax.set_ylim(0, 112)
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=9)


def adversarial_figure(results: dict, cfg, clean: np.ndarray, adversarial: dict, path: str | Path) -> Path:
    """Top: success rate against eps per rule and variant; the share of answers moved by natural
    changes, random noise and the attack. Bottom: the first image and its perturbations (the
    difference amplified to the full grey range), titled with what each did."""
    plt = _plt()
    cells = [(n, v) for n in adversarial for v in adversarial[n]]
    cols = max(3, 1 + len(cells))
    fig = plt.figure(figsize=(3.6 * cols, 8.4))
    gs = fig.add_gridspec(2, cols, height_ratios=[1.25, 1.0])
    half = cols // 2
    _success_panel(fig.add_subplot(gs[0, :half]), results, cfg)
    _context_panel(fig.add_subplot(gs[0, half:]), results, cfg)
    ax = fig.add_subplot(gs[1, 0])
    ax.imshow(clean[..., ::-1])
    ax.set_title("image 1, clean", fontsize=10)
    ax.set_axis_off()
    for c, (name, v) in enumerate(cells, start=1):
        a = results["rules"][name]["images"][0]["attack"][v]
        diff = adversarial[name][v].astype(np.float32) - clean
        scale = max(float(np.abs(diff).max()), 1.0)
        ax = fig.add_subplot(gs[1, c])
        ax.imshow(np.clip(128 + 127 * diff / scale, 0, 255).astype(np.uint8)[..., ::-1])
        got = max(a["change_deg"].values())
        said = f"moved {got:.1f} deg at {a['smallest_eps']}/255" if a["smallest_eps"] is not None \
            else f"not fooled: {got:.1f} deg at {cfg.epsilons[-1]}/255"
        ax.set_title(f"{name}, {VARIANT_TITLES[v]}\n{said}\n(perturbation x {127 / scale:.0f})", fontsize=10)
        ax.set_axis_off()
    fig.tight_layout()
    return io.save_figure(fig, path)
