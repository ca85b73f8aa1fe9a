"""The paper's offline protocol (its Figure 8), simulated and measured.

Ten examiner poses; a few images of each under varying conditions (the same person and room, with
`mild` changes: light, small offsets, camera jitter, a new attempt at the pose). Teach one image at a
time (pose i's first image at step i) and, after each step, test all ten poses on their OTHER
images. A pose is operational at a step when its mean NMAE8 (``eval.metrics.nmae``, the 8 moving
joints) over its test images is at most the threshold. Reported per step: operational poses; poses
forgotten (operational at an earlier step, not now); poses implicitly learned (operational before
they were taught).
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
from oneshot.provenance import run_info
from oneshot.game import game_arrays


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
      threshold: a pose is operational when its mean NMAE8 over its test images is at most this.
      seed: seeds the poses and the conditions.
      split: the condition split the images are taken under (train or test).
      backend: what runs F: onnx (onnxruntime on the CPU) or jax (the same ViT in JAX, on the GPU
        where JAX has one, else the CPU).
      dtype: F's matrix products under the jax backend: float32 or bfloat16.
    """

    poses: int = 10
    images_per_pose: int = dataclasses.field(default=4, metadata={"flag": "--images"})
    threshold: float = OPERATIONAL_NMAE
    seed: int = 5
    split: str = dataclasses.field(default="test", metadata={"choices": ("train", "test")})
    backend: str = dataclasses.field(default="onnx", metadata={"choices": ("onnx", "jax")})
    dtype: str = dataclasses.field(default="float32", metadata={"choices": ("float32", "bfloat16")})


def protocol_features(cfg: ProtocolConfig, world, extractor, generator, head=0):
    """(poses, images, n) features, the (poses, 10) poses, (poses, images) images of the protocol;
    ``head`` is a head of the whole image or an ``eval.views.CropHead``."""
    from eval import views

    from robots.examiner.conditions import perturb, sample_conditions

    from eval.game import prior_latents

    latents = prior_latents(cfg.poses, generator.latent_dim, cfg.seed)
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(latents)), np.float32)
    base = sample_conditions(cfg.split, 1, seed=cfg.seed)[0]
    rng = np.random.default_rng(cfg.seed)
    conds = [base] + [perturb(base, "mild", rng) for _ in range(cfg.images_per_pose - 1)]
    feats, images = [], []
    for i, c in enumerate(conds):
        img = world.render(poses, c, takes=np.full(cfg.poses, i))
        images.append(img)
        feats.append(views.features(extractor, img, world.empty([c])[0], {"h": head}, "protocol image")["h"])
    return np.stack(feats, 1), latents, poses, np.stack(images, 1)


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


def figure(results: dict[str, dict], path: str | Path, threshold: float = OPERATIONAL_NMAE) -> Path:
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
    fig.suptitle("Offline one-shot protocol (paper's Fig. 8), simulated examiner")
    return io.save_figure(fig, path)


def run(out_dir: str | Path = "runs/protocol", cfg: ProtocolConfig = ProtocolConfig(),
        progress: bool = True, log=print) -> dict:
    """The protocol on the embedded defaults: the paper's rule and the demo's default option set."""
    from eval.benchmark import POOL_HEADS
    from eval.game import ensure_dataset, ensure_generator
    from eval.selection import project_default
    from oneshot.extractor import load_extractor
    from robots.scene import World, WorldConfig

    out_dir = Path(out_dir)
    path, _ = ensure_dataset(progress)
    generator, _ = ensure_generator(path, progress, log=lambda s: None)
    extractor = load_extractor(backend=cfg.backend, dtype=cfg.dtype)
    results = {}
    with World(WorldConfig()) as world:
        head, default = project_default(world, extractor, generator, progress=progress)
        feats = {h: protocol_features(cfg, world, extractor, generator, POOL_HEADS[h]) for h in dict.fromkeys(("cls", head))}
    f, latents, poses, _ = feats["cls"]
    results["paper: CLS, dot, d = n^(1/3)"] = run_protocol(
        f, latents, poses, trials.memory_method(trials.paper_config()), generator, cfg.threshold)
    f2 = feats[head][0]
    default = dataclasses.replace(default, key_dim=f2.shape[-1])
    results[f"default: {head} keys, {_describe(default)}"] = run_protocol(
        f2, latents, poses, trials.memory_method(default), generator, cfg.threshold)
    fig = figure(results, out_dir / "protocol.png", cfg.threshold)
    summary = {name: {k: np.asarray(v).tolist() for k, v in r.items()} for name, r in results.items()}
    io.write_json(out_dir / "protocol.json", {"config": dataclasses.asdict(cfg), "results": summary,
                                              "run": run_info(cfg)})
    for name, r in results.items():
        log(f"{name}: operational per step {r['operational_per_step'].tolist()}; forgotten by the "
            f"end {r['forgotten_by_end']}; learned implicitly {r['implicitly_learned']}")
    log(f"wrote {fig} and {out_dir / 'protocol.json'}")
    return summary


def _describe(config) -> str:
    """The option set in words: similarity, d or t, centring."""
    sim = f"cosine, t = {config.temperature:g}" if config.similarity == "cosine" else f"dot, d = {config.scale}"
    return sim + (", centred keys" if config.center_keys else "") + (", centred queries" if config.center_queries else "")
