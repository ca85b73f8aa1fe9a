"""The paper's offline protocol (its Figure 8), simulated and measured on several held-out conditions.

Ten examiner poses; a few images of each under varying conditions (the same person and room, with
`mild` changes: light, small offsets, camera jitter, a new attempt at the pose). Teach one image at a
time (pose i's first image at step i) and, after each step, test all ten poses on their OTHER
images. A pose is operational at a step when its mean NMAE8 (``eval.metrics.nmae``, the 8 moving
joints) over its test images is at most the threshold. Reported per step: operational poses; poses
forgotten (operational at an earlier step, not now); poses implicitly learned (operational before
they were taught).

The paper runs this once, on one person in one room; a count of poses there has no interval over
people and rooms. Here the protocol runs once on each of ``conditions`` base conditions (person x
room): the first ones of the benchmark's held-out test set (``eval.benchmark.base_conditions`` of
the full spec, whose first 8 are the demo's), each with its own ten poses from the prior and its own
mild variants. Each curve point (the operational fraction, the mean NMAE8, ... after each step) is
reported as the mean over conditions with a 95% cluster-bootstrap interval (``eval.stats``), the
condition the unit. Nothing is selected or fitted here: the option set is the benchmark's default
on the whole image, chosen on its selection conditions (``selection.project_default(whole_image=True)``,
from ``eval.defaults``; the project's default until version 6).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval import trials
from eval.metrics import OPERATIONAL_NMAE, nmae
from oneshot import io
from oneshot.errors import InputError
from oneshot.provenance import run_info
from oneshot.game import game_arrays

SPLIT_ROLES = {"test": "test", "train": "selection"}
"""The benchmark role whose base conditions the protocol runs on, for each ``--split``."""

FILES = ("protocol.png", "protocol_matrix.png", "protocol.json")
"""What ``run`` writes into its folder: the curves, the first condition's step x pose matrices, the numbers."""


@functools.partial(jax.jit, static_argnames=("method",))
def _step(features, latents, method, count):
    """After teaching step ``count``: poses 0..count-1 taught by their image 0 (level 0), every
    pose answered on its other images (levels 1..I-1). One compiled program for every step."""
    order = jnp.arange(features.shape[1])
    keys, values, queries = game_arrays(features, latents, order, order)
    return method(keys, values, queries[1:], order < count)


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    """The protocol's sizes.

    Attributes:
      poses: examiner poses taught, one a step.
      images_per_pose: images of each pose (the first is taught, the others test it).
      conditions: base conditions (person x room) the protocol runs on, each on its own: the first
        ones of the full benchmark's held-out test set (all 16 by default; the first 8 are the
        demo's), or of its selection set (at most 4) under ``split`` train. One gives no interval.
      threshold: a pose is operational when its mean NMAE8 over its test images is at most this.
      seed: seeds the poses and the mild variants of each condition.
      split: test (the benchmark's held-out conditions) or train (its selection conditions).
      backend: what runs F: onnx (onnxruntime on the CPU) or jax (the same ViT in JAX, on the GPU
        where JAX has one, else the CPU).
      dtype: F's matrix products under the jax backend: float32 or bfloat16.
    """

    poses: int = 10
    images_per_pose: int = dataclasses.field(default=4, metadata={"flag": "--images"})
    conditions: int = 16
    threshold: float = OPERATIONAL_NMAE
    seed: int = 5
    split: str = dataclasses.field(default="test", metadata={"choices": ("train", "test")})
    backend: str = dataclasses.field(default="onnx", metadata={"choices": ("onnx", "jax")})
    dtype: str = dataclasses.field(default="float32", metadata={"choices": ("float32", "bfloat16")})


def available_conditions(split: str) -> int:
    """How many base conditions the protocol can run on under ``split``: the full benchmark's count
    for the role ``SPLIT_ROLES[split]``."""
    from eval.benchmark import BenchmarkSpec

    return getattr(BenchmarkSpec(), f"{SPLIT_ROLES[split]}_conditions")


def check_config(cfg: ProtocolConfig) -> None:
    """A one-line ``InputError`` for sizes the protocol cannot run, before any work."""
    if cfg.poses < 2 or cfg.images_per_pose < 2:
        raise InputError("the protocol needs at least 2 poses (--poses) and 2 images per pose (--images)")
    n = available_conditions(cfg.split)
    if not 1 <= cfg.conditions <= n:
        raise InputError(f"--conditions {cfg.conditions}: expected 1 to {n}, the benchmark's "
                         f"{SPLIT_ROLES[cfg.split]} conditions (--split {cfg.split})")


def protocol_conditions(cfg: ProtocolConfig) -> list[list]:
    """For each of the ``cfg.conditions`` base conditions, its ``images_per_pose`` conditions: the
    base itself (the image taught), then mild variants (seeded by ``cfg.seed`` and the condition)."""
    from eval.benchmark import BenchmarkSpec, base_conditions
    from robots.examiner.conditions import perturb

    check_config(cfg)
    bases = base_conditions(BenchmarkSpec(), SPLIT_ROLES[cfg.split])[: cfg.conditions]
    out = []
    for k, base in enumerate(bases):
        rng = np.random.default_rng([cfg.seed, k])
        out.append([base] + [perturb(base, "mild", rng) for _ in range(cfg.images_per_pose - 1)])
    return out


def condition_latents(cfg: ProtocolConfig, k: int, latent_dim: int) -> np.ndarray:
    """(poses, latent_dim) the prior latents the robot shows under condition ``k``: its own draw."""
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), k)
    return np.asarray(jax.random.normal(key, (cfg.poses, latent_dim)), np.float32)


def protocol_features(cfg: ProtocolConfig, k: int, conds: list, world, extractor, generator, heads: dict):
    """({head name: (poses, images, n)} features, (poses, m) latents, (poses, 10) poses, (poses,
    images) images) of condition ``k`` whose images are taken under ``conds``; ``heads`` maps names
    to heads of the whole image or ``eval.views.CropHead``s (all from one run of F an image)."""
    from eval import views

    latents = condition_latents(cfg, k, generator.latent_dim)
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(latents)), np.float32)
    feats, images = {h: [] for h in heads}, []
    for i, c in enumerate(conds):
        img = world.render(poses, c, takes=np.full(cfg.poses, i))
        images.append(img)
        got = views.features(extractor, img, world.empty([c])[0], heads, f"protocol image (condition {k})")
        for h in heads:
            feats[h].append(got[h])
    return {h: np.stack(f, 1) for h, f in feats.items()}, latents, poses, np.stack(images, 1)


def run_protocol(features: np.ndarray, latents: np.ndarray, poses: np.ndarray, method: trials.Method,
                 generator, threshold: float = OPERATIONAL_NMAE) -> dict:
    """Teach pose i's first image at step i; test every pose on its other images after each step.

    Args:
      features: (P, I, n) features of P poses x I images; image 0 is the one taught.
      latents: (P, m) the latents the robot showed; poses (P, 10) = G(latents).
      method: the memory (or a baseline) as a ``trials.Method``.

    Returns:
      {"nmae8": (P steps, P poses) mean NMAE8 of each pose after each step, "operational": bool of
       the same shape, "operational_per_step", "forgotten_per_step", "implicit_per_step"}.
    """
    p = features.shape[0]
    f = jnp.asarray(np.swapaxes(features, 0, 1))  # (I, P, n): image i of every pose is level i
    errors = np.zeros((p, p))
    for step in range(p):
        latent = _step(f, jnp.asarray(latents), method, jnp.int32(step + 1))  # (I-1, P, m)
        answer = generator(jnp.swapaxes(latent, 0, 1))  # (P, I-1, 10)
        errors[step] = np.asarray(nmae(answer, jnp.asarray(poses)[:, None])).mean(-1)
    ok = errors <= threshold
    forgotten = np.array([int(np.sum(ok[:s].any(0) & ~ok[s])) for s in range(p)])
    implicit = np.array([int(np.sum(ok[s, s + 1:])) for s in range(p)])
    return {"nmae8": errors, "operational": ok, "operational_per_step": ok.sum(1),
            "forgotten_per_step": forgotten, "implicit_per_step": implicit,
            "forgotten_by_end": int(np.sum(ok.any(0) & ~ok[-1])),
            "implicitly_learned": int(sum(ok[:j, j].any() for j in range(p)))}


def _taught(m: np.ndarray) -> np.ndarray:
    """(P,) the mean of each step's row over the poses taught so far (row s: poses 0..s)."""
    return np.array([m[s, : s + 1].mean() for s in range(m.shape[0])])


CURVES = {
    "operational": lambda r: np.asarray(r["operational"], float).mean(1),
    "operational_taught": lambda r: _taught(np.asarray(r["operational"], float)),
    "nmae8": lambda r: np.asarray(r["nmae8"]).mean(1),
    "nmae8_taught": lambda r: _taught(np.asarray(r["nmae8"])),
    "forgotten": lambda r: np.asarray(r["forgotten_per_step"], float),
    "implicit": lambda r: np.asarray(r["implicit_per_step"], float),
    "forgotten_by_end": lambda r: np.float64(r["forgotten_by_end"]),
    "implicitly_learned": lambda r: np.float64(r["implicitly_learned"]),
}
"""Each curve of one condition's ``run_protocol`` result, a value per step (the last two: one value).
operational: the fraction of all P poses operational after each step; _taught: of the poses taught
so far; nmae8: the mean NMAE8 over the poses; forgotten, implicit: counts of poses."""


def summarise(per_condition: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """The mean over conditions of every curve point and its 95% cluster-bootstrap interval.

    Args:
      per_condition: one ``run_protocol`` result per base condition (the independent unit).
      n_boot, seed: the bootstrap's (``eval.stats.cluster_bootstrap``, one value a condition).

    Returns:
      {curve: {"mean", "lo", "hi", "between_sd": a value per step (or one value), "per_condition":
      (conditions, ...) values, "n_conditions"}}; with one condition "lo", "hi" and "between_sd"
      are None (no interval over conditions).
    """
    from eval.stats import cluster_bootstrap

    c = len(per_condition)
    out = {}
    for name, curve in CURVES.items():
        v = np.stack([curve(r) for r in per_condition], -1)  # (..., C)
        row = {"mean": v.mean(-1).tolist(), "lo": None, "hi": None, "between_sd": None}
        if c > 1:
            ci = cluster_bootstrap(v, np.arange(c), n_boot=n_boot, seed=seed)
            row = {"mean": ci.mean.tolist(), "lo": ci.lo.tolist(), "hi": ci.hi.tolist(),
                   "between_sd": ci.between_sd.tolist()}
        out[name] = {**row, "per_condition": np.moveaxis(v, -1, 0).tolist(), "n_conditions": c}
    return out


def figure(results: dict[str, dict], path: str | Path, threshold: float = OPERATIONAL_NMAE,
           title: str = "Offline one-shot protocol (paper's Fig. 8), simulated examiner") -> Path:
    """The step x pose matrix of each method: operational cells blue, the others orange (Okabe and
    Ito's colour-blind-safe pair, also apart in lightness), each cell's NMAE8 written in it, the pose
    taught at each step outlined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch, Rectangle

    not_ok, ok_colour = "#E69F00", "#0072B2"
    fig, axes = plt.subplots(1, len(results), figsize=(4.5 * len(results), 4.4), squeeze=False,
                             layout="constrained")
    for ax, (name, r) in zip(axes[0], results.items()):
        err, ok = np.asarray(r["nmae8"]) * 100, np.asarray(r["operational"], bool)
        p = err.shape[0]
        ax.imshow(ok.astype(int), cmap=ListedColormap([not_ok, ok_colour]), vmin=0, vmax=1)
        for s in range(p):
            for j in range(p):
                ax.text(j, s, f"{err[s, j]:.0f}", ha="center", va="center", fontsize=6,
                        color="white" if ok[s, j] else "black")
            ax.add_patch(Rectangle((s - 0.5, s - 0.5), 1, 1, fill=False, lw=2))
        ax.set_xlabel("pose")
        ax.set_ylabel("after teaching step")
        ax.set_xticks(range(p))
        ax.set_yticks(range(p))
        ax.set_title(f"{name}\n{int(r['operational_per_step'][-1])}/{p} operational at the end, "
                     f"{r['forgotten_by_end']} forgotten, {r['implicitly_learned']} learned "
                     f"implicitly\n(NMAE8 % in each cell)", fontsize=8)
    fig.legend(handles=[Patch(color=ok_colour, label=f"operational (NMAE8 \u2264 {100 * threshold:g}%)"),
                        Patch(color=not_ok, label="not operational"),
                        Patch(fill=False, edgecolor="k", lw=2, label="the pose taught at this step")],
               loc="outside lower center", ncol=3, fontsize=8)
    fig.suptitle(title)
    return io.save_figure(fig, path)


PANELS = (("operational", "operational, of all poses", 100), ("operational_taught", "operational, of the poses taught", 100),
          ("nmae8", "mean NMAE8 over all poses (%)", 100), ("nmae8_taught", "mean NMAE8 over the poses taught (%)", 100))


def curve_figure(curves: dict[str, dict], path: str | Path, threshold: float = OPERATIONAL_NMAE) -> Path:
    """Four panels of ``summarise``'d curves, one line a method: the mean over conditions after each
    teaching step with its 95% cluster-bootstrap band (Okabe and Ito's blue and vermilion, the
    default solid, the paper's dashed); the threshold dotted on the NMAE8 panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours, styles = ("#D55E00", "#0072B2"), ("--", "-")
    fig, axes = plt.subplots(2, 2, figsize=(10, 7.2), layout="constrained", sharex=True)
    n = next(iter(curves.values()))["operational"]["n_conditions"]
    for ax, (key, label, scale) in zip(axes.ravel(), PANELS):
        for i, (name, c) in enumerate(curves.items()):
            mean = np.asarray(c[key]["mean"]) * scale
            steps = np.arange(1, len(mean) + 1)
            ax.plot(steps, mean, styles[i % 2], color=colours[i % 2], lw=2, marker="o", ms=3, label=name)
            if c[key]["lo"] is not None:
                ax.fill_between(steps, np.asarray(c[key]["lo"]) * scale, np.asarray(c[key]["hi"]) * scale,
                                color=colours[i % 2], alpha=0.2, lw=0)
        if key.startswith("nmae8"):
            ax.axhline(100 * threshold, color="k", ls=":", lw=1, label=f"threshold {100 * threshold:g}%")
        else:
            ax.set_ylim(-3, 103)
            ax.yaxis.set_major_formatter(matplotlib.ticker.PercentFormatter())
        ax.set_title(label, fontsize=10)
        ax.set_xticks(steps)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("after teaching step (poses taught)")
    handles, labels = axes[1, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=3, fontsize=9)
    band = "band: 95% cluster-bootstrap interval over conditions" if n > 1 else "one condition: no interval"
    fig.suptitle(f"Offline one-shot protocol (paper's Fig. 8): mean over {n} held-out people x rooms; {band}",
                 fontsize=10)
    return io.save_figure(fig, path)


def run(out_dir: str | Path = "runs/protocol", cfg: ProtocolConfig = ProtocolConfig(),
        progress: bool = True, log=print) -> dict:
    """The protocol on each base condition, for the paper's rule and the project's default option set;
    writes ``FILES`` into ``out_dir``."""
    from eval.benchmark import DemoSpec, pool_heads
    from eval.game import ensure_dataset, ensure_generator
    from eval.selection import project_default
    from oneshot.extractor import load_extractor
    from robots.scene import World, WorldConfig

    conds = protocol_conditions(cfg)  # checks cfg before any work
    out_dir = Path(out_dir)
    path, _ = ensure_dataset(progress)
    generator, _ = ensure_generator(path, progress, log=lambda s: None)
    extractor = load_extractor(backend=cfg.backend, dtype=cfg.dtype)
    with World(WorldConfig()) as world:
        head, default = project_default(whole_image=True)
        known = pool_heads(DemoSpec(), "selection")  # the heads a demo pool holds: the default's among them
        heads = {h: known[h] for h in dict.fromkeys(("cls", head))}
        data = []
        for k, c in enumerate(conds):
            data.append(protocol_features(cfg, k, c, world, extractor, generator, heads))
            if progress:
                log(f"condition {k + 1}/{len(conds)}: {cfg.poses} poses x {cfg.images_per_pose} images")
    default = dataclasses.replace(default, key_dim=data[0][0][head].shape[-1])
    methods = {"paper: CLS, dot, d = n^(1/3)": ("cls", trials.memory_method(trials.paper_config())),
               f"default: {head} keys, {_describe(default)}": (head, trials.memory_method(default))}
    per = {name: [run_protocol(f[h], lat, poses, m, generator, cfg.threshold) for f, lat, poses, _ in data]
           for name, (h, m) in methods.items()}
    curves = {name: summarise(rs) for name, rs in per.items()}
    curve_figure(curves, out_dir / FILES[0], cfg.threshold)
    figure({name: rs[0] for name, rs in per.items()}, out_dir / FILES[1], cfg.threshold,
           title="Offline one-shot protocol (paper's Fig. 8), the first held-out condition")
    io.write_json(out_dir / FILES[2], {
        "config": dataclasses.asdict(cfg), "role": SPLIT_ROLES[cfg.split],
        "base_conditions": [dataclasses.asdict(c[0]) for c in conds], "curves": curves,
        "per_condition": {name: [{k: np.asarray(v).tolist() for k, v in r.items()} for r in rs]
                          for name, rs in per.items()},
        "run": run_info(cfg)})
    for line in report_lines(curves, cfg.poses):
        log(line)
    log(f"wrote {', '.join(str(out_dir / f) for f in FILES)}")
    return curves


def report_lines(curves: dict[str, dict], poses: int) -> list[str]:
    """Each method's operational poses and mean NMAE8 after each step: mean [95% interval] over conditions."""
    def fmt(c, scale, digits):
        mean = np.atleast_1d(c["mean"]) * scale
        if c["lo"] is None:
            return ", ".join(f"{m:.{digits}f}" for m in mean)
        lo, hi = np.atleast_1d(c["lo"]) * scale, np.atleast_1d(c["hi"]) * scale
        return ", ".join(f"{m:.{digits}f} [{a:.{digits}f}, {b:.{digits}f}]" for m, a, b in zip(mean, lo, hi))

    lines = []
    for name, c in curves.items():
        n = c["operational"]["n_conditions"]
        lines += [f"{name} ({n} condition{'s' * (n > 1)}; mean [95% interval] over conditions):",
                  f"  operational poses of {poses} after each step: {fmt(c['operational'], poses, 1)}",
                  f"  mean NMAE8 (%) after each step: {fmt(c['nmae8'], 100, 1)}",
                  f"  forgotten by the end: {fmt(c['forgotten_by_end'], 1, 2)}; "
                  f"learned implicitly: {fmt(c['implicitly_learned'], 1, 2)}"]
    return lines


def _describe(config) -> str:
    """The option set in words: similarity, d or t, centring."""
    sim = f"cosine, t = {config.temperature:g}" if config.similarity == "cosine" else f"dot, d = {config.scale}"
    queries = f", queries centred on their running mean (m = {config.query_momentum:g})" if config.center_queries else ""
    return sim + (", centred keys" if config.center_keys else "") + queries
