"""The imitation game's world side: embedded defaults (dataset, generator, extractor) and the feature
pool of simulated games (render the examiner copying the robot, then F of what the robot saw).

The robot's perception path gets only images: ``build_pool`` hands the world robot poses and
conditions and receives pixels, which go through F. The examiner's joints never leave the world.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zlib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval.trials import FeaturePool
from oneshot import vae
from oneshot.errors import InputError
from oneshot import io
from oneshot.paths import build_lock, cache_dir
from robots.examiner.conditions import LEVELS

HEADS = {"cls": 0, "pool4_relative": (4, True)}
"""Feature heads: the paper's CLS token, and patch tokens pooled on a 4x4 grid minus the image's
mean patch token (spatial, and less dominated by clothing and background colour)."""


@dataclasses.dataclass(frozen=True, eq=False)
class VAEGenerator:
    """G and the oracle G(E(p)) of a trained VAE checkpoint (G itself is any
    :data:`oneshot.game.Generator`; this is the project's trained one)."""

    cfg: vae.VAEConfig
    params: dict
    folder: Path

    def __post_init__(self):
        object.__setattr__(self, "g", vae.make_generator(self.cfg, self.params))

    def __call__(self, latent):
        return self.g(latent)

    def encode_mean(self, pose_deg):
        """E(p): the encoder's mean latent of poses (..., J) [deg]."""
        mu, _ = vae.encode(self.cfg, self.params, vae.to_unit(self.cfg, pose_deg))
        return mu

    def oracle(self, pose_deg):
        """G(E(p)): the pose the generator gives for the encoder's mean latent of p."""
        return self.g(self.encode_mean(pose_deg))

    @property
    def latent_dim(self) -> int:
        return self.cfg.latent_dim


def ensure_dataset(progress: bool = True, step_mm: float = 10.0, samples: int = 60_000):
    """The embedded default dataset (built once, then reused from the cache)."""
    from train.dataset import DatasetConfig, ensure

    path, data, built = ensure(DatasetConfig(step_mm=step_mm, samples=samples), progress=progress)
    return path, built


EMBEDDED_MODELS = Path(__file__).resolve().parent.parent / "train" / "embedded"
"""The project's trained default VAEs (a few kB each), one per default dataset: float32 training
on another CPU sums in another order and ends at another generator (enough, in the first round,
to flip the chosen default), so the embedded generator is the checkpoint trained here once, the
same everywhere. ``oneshot train-vae`` retrains; each folder's ``metrics.json`` says where it was
trained and how well it does."""


HELD_OUT_FILE = "held_out.npz"
"""Beside an embedded generator: the held-out part of the dataset it was trained on (``joints_deg``
(N, 10) float32, ``train.poses.split_dataset`` with the training settings' fraction and seed), the
natural poses it never saw. The dataset itself is rebuilt on each machine, and its inverse
kinematics (float32, iterated, a tolerance test on each target) lands on other solutions on
another CPU or a GPU: the Xeon and H200 hosts' held-out parts differed from the one the generator
trained on (their natural-pose oracles 14.01% and 13.50% against 13.65%). The benchmark's natural
test poses come from this file, so every machine tests the same poses and they are held out for
real."""


def embedded_held_out(generator) -> np.ndarray | None:
    """The held-out natural poses (N, 10) deg of ``generator`` where it is an embedded checkpoint,
    unchanged (its parameters byte-equal to the embedded ones) and shipped with them
    (:data:`HELD_OUT_FILE`); None otherwise (a generator trained here: its own dataset's split)."""
    src = EMBEDDED_MODELS / Path(generator.folder).name
    try:
        if (Path(generator.folder) / vae.PARAMS_FILE).read_bytes() != (src / vae.PARAMS_FILE).read_bytes():
            return None
        with np.load(src / HELD_OUT_FILE) as z:
            return np.asarray(z["joints_deg"], np.float32)
    except FileNotFoundError:
        return None


def generator_digest(dataset_path: Path) -> str:
    """Names the default VAE of a dataset: its file name (its settings' digest) and the training settings."""
    from train import vae as train_vae

    return hashlib.sha256(f"{dataset_path.name}|{train_vae.TrainConfig()}".encode()).hexdigest()[:12]


def ensure_generator(dataset_path: Path, progress: bool = True, log=print) -> tuple[VAEGenerator, bool]:
    """The default VAE of a dataset: from the cache, else the embedded checkpoint (copied into the
    cache), else trained once and cached. Returns (G, whether it was trained now)."""
    import os
    import shutil

    from train import vae as train_vae

    name = f"vae-{generator_digest(dataset_path)}"
    folder = cache_dir("models") / name
    built = False
    with build_lock(folder):
        try:
            cfg, params = vae.load_checkpoint(folder)
        except InputError:
            if (EMBEDDED_MODELS / name / vae.PARAMS_FILE).exists():
                log(f"generator: the embedded {name} (train/embedded)")
                tmp = folder.with_name(f".{name}.{os.getpid()}.tmp")
                shutil.rmtree(tmp, ignore_errors=True)
                shutil.copytree(EMBEDDED_MODELS / name, tmp)
                shutil.rmtree(folder, ignore_errors=True)  # an unreadable one, never trusted
                os.replace(tmp, folder)  # whole, or not at all
            else:
                train_vae.run_train_vae(dataset_path, folder, progress=progress, log=log)
                built = True
            cfg, params = vae.load_checkpoint(folder)
    return VAEGenerator(cfg, params, folder), built


@dataclasses.dataclass(frozen=True)
class PoolSpec:
    """What a feature pool holds: poses drawn from the prior, base conditions and their levels."""

    n_poses: int
    split: str  # "train" or "test": the condition split the base conditions come from
    n_conditions: int
    seed: int = 0
    levels: tuple[str, ...] = LEVELS[:3]
    """``same``, ``mild``, ``strong`` (the gradient study's pools); the benchmark's pools
    (``eval.benchmark``) hold every level, ``stranger`` and ``crowd`` too."""


def prior_latents(n: int, latent_dim: int, seed: int) -> np.ndarray:
    return np.asarray(jax.random.normal(jax.random.PRNGKey(seed), (n, latent_dim)), np.float32)


def pool_conditions(spec: PoolSpec) -> list[list]:
    """The conditions of a pool, B lists of L (the base condition, then its changed variants):
    a pure function of the spec, so a cached pool's conditions can be recovered."""
    from robots.examiner.conditions import perturb, sample_conditions

    base = sample_conditions(spec.split, spec.n_conditions, seed=spec.seed)
    rng = np.random.default_rng(spec.seed + 1)
    return [[c] + [perturb(c, level, rng) for level in spec.levels[1:]] for c in base]


def build_pools(spec: PoolSpec, world, extractor, generator: VAEGenerator,
                heads: dict, progress: bool = True, keep_images: int = 0):
    """Render and extract one pool per feature head, from one pass of the ViT per view.

    Args:
      spec: pool settings.
      world: a ``robots.scene.World`` (renders what the robot's eye sees of the examiner).
      extractor: a ``oneshot.extractor.Extractor``.
      generator: G (the robot shows G(v)).
      heads: name -> (pool grid, relative) of ``Extractor.heads`` (0 = the CLS token), or an
        ``eval.views.CropHead`` (a head on the examiner's crop).
      keep_images: keep the images of the first ``keep_images`` poses (for pictures of the game).

    Returns:
      ({head name: FeaturePool}, kept images (B, L, keep, H, W, 3) BGR, the conditions (B, L),
       {"render_s", "features_s", "pose_s"} seconds spent in each).

    Raises:
      InputError: the examiner is out of the robot's view in some image (it would teach nothing).
    """
    from tqdm import tqdm

    latents = prior_latents(spec.n_poses, generator.latent_dim, spec.seed)
    poses = np.asarray(jax.jit(generator.g)(jnp.asarray(latents)), np.float32)
    conds = pool_conditions(spec)
    ids = pose_ids(f"{spec.split}/{spec.seed}", len(poses))
    kept = np.zeros((spec.n_conditions, len(spec.levels), keep_images, world.config.height,
                     world.config.width, 3), np.uint8)
    seconds = {"render_s": 0.0, "features_s": 0.0, "pose_s": 0.0}
    feats = {name: [[None] * len(spec.levels) for _ in range(spec.n_conditions)] for name in heads}
    total = spec.n_conditions * len(spec.levels) * spec.n_poses
    with tqdm(total=total, desc=f"render + features ({spec.split} conditions)", unit="image",
              disable=not progress, leave=False) as bar:
        for b in range(spec.n_conditions):
            for li in range(len(spec.levels)):
                where = f"{spec.split} condition {b}, level {spec.levels[li]}"
                out = _render_and_extract(world, extractor, poses, conds[b][li], li, heads, where,
                                          kept[b, li], seconds, bar, ids)
                for name in heads:
                    feats[name][b][li] = out[name]
    pools = {name: FeaturePool(np.stack([np.stack(row) for row in f]), latents, poses, spec.levels)
             for name, f in feats.items()}
    return pools, kept, conds, seconds


_RENDER_BATCH = 16


def pose_ids(name: str, k: int) -> np.ndarray:
    """(k,) uint32 ids of a pool's k poses for the examiner's imprecision (``World.render(ids=)``):
    a function of the pool's name and the pose's index only, never of the pose's last bits, so a
    pool's images are the same on every CPU although its poses (decoded or solved there) may differ
    in rounding."""
    return np.array([zlib.crc32(f"{name}/{i}".encode()) for i in range(k)], np.uint32)


def _render_and_extract(world, extractor, poses, condition, take: int, heads: dict, where: str,
                        kept: np.ndarray, seconds: dict, bar, ids: np.ndarray,
                        colours: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Every pose under one condition, rendered and through F in batches: {head: (K, n)}; the
    first ``len(kept)`` images are copied into ``kept``; ``ids`` (K,) name the poses
    (:func:`pose_ids`); ``colours``: the examiner's, for heads of the colour crop. F's heads count
    in ``seconds["features_s"]``, the pose view's (no F, ``eval.render_pool.split_cpu``) in "pose_s"."""
    import time

    from eval import views
    from eval.render_pool import split_cpu

    chunks = {name: [] for name in heads}
    background = world.empty([condition])[0]
    empty = background.astype(np.int16)
    f_heads, cpu_heads = split_cpu(heads)
    for s in range(0, len(poses), _RENDER_BATCH):
        p = poses[s:s + _RENDER_BATCH]
        t0 = time.perf_counter()
        images = world.render(p, condition, takes=np.full(len(p), take), ids=ids[s:s + _RENDER_BATCH])
        seconds["render_s"] += time.perf_counter() - t0
        _check_in_view(images, empty, f"{where}, poses {s}..{s + len(p) - 1}")
        t0 = time.perf_counter()
        out = views.features(extractor, images, background, f_heads, f"{where}, pose", colours)
        seconds["features_s"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        out.update(views.features(None, images, background, cpu_heads, f"{where}, pose", colours))
        seconds["pose_s"] = seconds.get("pose_s", 0.0) + time.perf_counter() - t0
        for name in heads:
            chunks[name].append(out[name])
        if s < len(kept):
            n = min(len(kept) - s, len(p))
            kept[s:s + n] = images[:n]
        bar.update(len(p))
    return {name: np.concatenate(c) for name, c in chunks.items()}


MIN_EXAMINER_PIXELS = 0.01
"""An image in which under 1% of the pixels differ from the empty scene shows no examiner."""


def _check_in_view(images: np.ndarray, empty: np.ndarray, where: str) -> None:
    changed = np.mean(np.any(np.abs(images.astype(np.int16) - empty) > 24, axis=-1), axis=(1, 2))
    if np.any(changed < MIN_EXAMINER_PIXELS):
        j = int(np.argmin(changed))
        raise InputError(f"the examiner is out of the robot's view ({where}: image {j} differs from "
                         f"the empty scene in {100 * changed[j]:.2f}% of its pixels); check the "
                         "condition's distance and lateral offset")


NOT_DRAWN = ("retarget.py",)
"""Modules of ``robots/examiner/`` that draw nothing (the retargeting of a person's arm directions
onto the robot, for the peer and the judge): left out of :func:`world_code_digest`, so that editing
them keeps the cached pools; no module of the world imports them (tests/test_world.py)."""


def world_code_digest() -> str:
    """Hash of the world's source (scene, examiner, robot model): a cached pool made by other code
    is never reused."""
    return hashlib.sha256(b"".join(f.name.encode() + f.read_bytes() for f in world_code_files())).hexdigest()[:16]


def world_code_files() -> list[Path]:
    """The files :func:`world_code_digest` hashes, in order."""
    import robots

    root = Path(robots.__file__).parent
    return sorted(f for f in [root / "scene.py", *root.glob("examiner/*.py"), *root.glob("examiner/*.xml"),
                              *root.glob("icub/*.xml")] if f.name not in NOT_DRAWN)


def pool_cache_key(spec: PoolSpec, extractor_identity: str, generator_folder: Path,
                   world_config, heads: dict | None = None) -> str:
    """Names a pool by what fixes its content; ``heads`` enters only when it is not :data:`HEADS`
    (so that the whole image's pools keep their names as crop heads are added beside them)."""
    what = {"spec": dataclasses.asdict(spec), "extractor": extractor_identity,
            "generator": generator_folder.name, "world": repr(world_config), "world_code": world_code_digest()}
    if heads is not None and heads != HEADS:
        from eval.views import describe

        what["heads"] = describe(heads)
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


def load_pools(spec: PoolSpec, world, extractor, generator: VAEGenerator, progress: bool = True, keep: int = 0,
               heads: dict | None = None):
    """The pools of ``spec`` (every pose at every level) for every head in ``heads`` (default: those
    of :data:`HEADS` and the crop heads of ``eval.views``), each view from its own cache file or
    built (then cached): ({head: FeaturePool}, kept images, {"render_s", "features_s", "cached"}).
    A corrupt cache file is said and rebuilt, never trusted. (The benchmark's pools, which render
    each pose only where it is used, are ``eval.benchmark.load_pool``.)"""
    from eval.views import CROP_HEADS, load_by_view

    heads = {**HEADS, **CROP_HEADS} if heads is None else heads
    return load_by_view(heads, lambda vheads, first: _load_view_pools(
        spec, world, extractor, generator, progress, keep if first else 0, vheads))


def _load_view_pools(spec: PoolSpec, world, extractor, generator, progress: bool, keep: int, heads: dict):
    key = pool_cache_key(spec, extractor.identity, generator.folder, world.config, heads)
    path = cache_dir("pools") / f"pool-{key}.npz"
    with build_lock(path):
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as f:
                    pools = {name: FeaturePool(f[f"features_{name}"], f["latents"], f["poses"], spec.levels)
                             for name in heads}
                    return pools, f["images"], {"render_s": 0.0, "features_s": 0.0, "cached": True}
            except Exception as e:  # noqa: BLE001 - any unreadable cache is rebuilt
                print(f"feature pool cache {path} is unreadable ({type(e).__name__}); rebuilding it")
                path.unlink(missing_ok=True)
        pools, images, _, seconds = build_pools(spec, world, extractor, generator, heads, progress, keep)
        first = next(iter(pools.values()))
        io.write_npz(path, latents=first.latents, poses=first.poses, images=images,
                     **{f"features_{n}": p.features for n, p in pools.items()})
    return pools, images, {**seconds, "cached": False}
