"""The mirror game's figures (PNG): the game at the mirror, and its learning curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eval.figures import _plt, image_rows, pair_count_axis
from oneshot import io


def game_figure(spec, summary: dict, data: dict, path: str | Path, rows: int = 3) -> Path:
    """Rows of (the robot facing its mirror, from the side | what the robot sees | the pose it
    answered | the true pose): base condition 0 at level ``same``, the first test poses, the main
    head's memory of every mirror pair."""
    from eval.mirror import mirror_conditions
    from robots.icub.model import PoseRenderer
    from robots.mirror import MirrorWorld

    cond = mirror_conditions(spec)[0]["same"]
    t = spec.teach
    answered, nmae8 = data["answers"], data["answer_nmae8"]
    draw = PoseRenderer("front", 240, 240)
    columns: list[list[np.ndarray]] = [[], [], [], []]
    try:
        with MirrorWorld() as world:
            for r in range(rows):
                arms = data["arms"][t + r]
                for c, img in enumerate((world.side_view(arms, cond), world.render(arms, cond), draw(answered[r]),
                                         draw(data["shown"][t + r]))):
                    columns[c].append(img)
    finally:
        draw.close()
    head = next(iter(summary["heads"]))
    return image_rows(columns, ("the robot at its mirror (side)", "what the robot sees (the mirror)",
                                "the pose it answered (front)", "the true pose (front)"),
                      [f"test pose {r + 1}" for r in range(rows)], path,
                      captions=[["", "", f"NMAE8 {100 * nmae8[r]:.1f}%", ""] for r in range(rows)],
                      title=f"Self-imitation at the mirror: {t} mirror pairs, head {head}, a test mirror room")


def _band(ax, x, block: dict, i=None, **kw):
    pick = (lambda v: np.asarray(v, float)) if i is None else (lambda v: np.asarray(v, float)[:, i])
    m, lo, hi = pick(block["mean"]), pick(block["lo"]), pick(block["hi"])
    line, = ax.plot(x, m, marker="o", ms=3, **kw)
    ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.15, lw=0)


def curves_figure(summary: dict, path: str | Path) -> Path:
    """Per head: self-imitation NMAE8 against mirror pairs at each mirror level (left), and on the
    person at level ``same`` the mirror pairs plus k examiner pairs against k examiner pairs alone
    (right), with 95% cluster intervals as bands."""
    plt = _plt()
    heads = summary["heads"]
    fig, axes = plt.subplots(len(heads), 2, figsize=(11, 3.8 * len(heads)), squeeze=False)
    for row, (h, r) in enumerate(heads.items()):
        ax = axes[row, 0]
        s = r["self"]
        for i, lv in enumerate(s["levels"]):
            _band(ax, s["counts"], s, i, label=lv)
        pair_count_axis(ax, s["counts"])
        ax.set_xlabel("mirror pairs taught")
        ax.set_ylabel("NMAE8 on new mirror images [%]")
        ax.set_title(f"self-imitation ({h})", fontsize=10)
        ax.axhline(5.0, color="grey", ls=":", lw=1)
        ax.axhline(1.14, color="grey", ls="--", lw=1)
        ax.legend(fontsize=7, ncol=2, title="mirror level", title_fontsize=7)
        ax = axes[row, 1]
        ks = [k for k in r["mixed"]["counts"]]
        x = [max(k, 0.5) for k in ks]  # k = 0 (the mirror alone) drawn at 0.5 on the log axis
        _band(ax, x, r["mixed"], 0, label="mirror pairs + k examiner pairs")
        keep = [j for j, k in enumerate(ks) if k > 0]
        alone = {key: [r["examiner"][key][j] for j in keep] for key in ("mean", "lo", "hi")}
        _band(ax, [ks[j] for j in keep], alone, 0, label="k examiner pairs alone")
        ax.axhline(r["mean_pose"]["mean"][0], color="black", ls=":", lw=1, label="the mean pose")
        pair_count_axis(ax, x)
        ax.set_xticklabels(["mirror\nonly" if k == 0 else str(k) for k in ks])
        ax.set_xlabel("examiner pairs taught")
        ax.set_ylabel("NMAE8 on the person [%]")
        ax.set_title(f"the person, level same ({h})", fontsize=10)
        ax.legend(fontsize=7)
    fig.suptitle("The robot at the mirror (dotted: 5.0%, dashed: 1.14%, the follow-up paper's numbers)", fontsize=11)
    fig.tight_layout()
    return io.save_figure(fig, path)
