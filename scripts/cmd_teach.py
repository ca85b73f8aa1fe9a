"""``oneshot teach IMAGES_OR_VIDEO --poses FILE.csv --out memory.npz``: a memory taught offline from
one's own images and the poses they show (``eval.offline``), with the F, head and memory options of
``oneshot play`` (``eval.session``: the default on the whole image, ``eval.defaults``, unless ``--head`` and
``--memory-config`` name others)."""

from __future__ import annotations

import argparse
import dataclasses

from eval import defaults
from eval.session import PERCEPTIONS
from scripts import settings
from scripts.cmd_play import HEAD_HELP, OPTIONS_HELP, PlayConfig
from train.dataset import DatasetConfig


@dataclasses.dataclass(frozen=True)
class GeneratorSettings:
    """Which G decodes the latents: the VAE trained on the natural-pose dataset of these settings.

    Attributes:
      dataset_step_mm: grid step of the natural-pose dataset G is trained on [mm]; a memory that
        records its G uses that one.
      dataset_samples: poses in that dataset; a memory that records its G uses that one.
    """

    dataset_step_mm: float = PlayConfig.dataset_step_mm
    dataset_samples: int = PlayConfig.dataset_samples

    @classmethod
    def quick(cls):
        """The quick dataset's VAE (as ``oneshot play --quick``)."""
        data = DatasetConfig.quick()
        return cls(dataset_step_mm=data.step_mm, dataset_samples=data.samples)


@dataclasses.dataclass(frozen=True)
class TeachConfig(GeneratorSettings):
    """The settings of ``oneshot teach``.

    Attributes:
      extractor: F: the ONNX DINOv2 (dino, as oneshot play) or 'pixels', a downsampled image (smoke runs).
      capacity: memory capacity C; none: the larger of 64 and the rows, as oneshot play sizes a memory.
    """

    extractor: str = dataclasses.field(default=PlayConfig.extractor, metadata={"choices": PERCEPTIONS})
    head: str = dataclasses.field(default=defaults.WHOLE_IMAGE_HEAD, metadata={"metavar": "NAME", "help": HEAD_HELP})
    memory_config: str = dataclasses.field(default=defaults.WHOLE_IMAGE_MEMORY,
                                           metadata={"metavar": "NAME", "help": OPTIONS_HELP})
    capacity: int | None = None


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "teach", help="teach a memory offline from images and the poses they show (a CSV)",
        description="Teach a memory from a folder of images (in name order) or a video's frames and a CSV of one "
                    "row per image: the 10 joint angles in degrees (encoded to the latent by the VAE's encoder "
                    "mean) or the latent itself. The CSV is checked before F runs. The memory has oneshot play's "
                    "F, head and memory options (or those --head and --memory-config name), records them, and "
                    "can be resumed (play --memory), shown, merged or answered.")
    p.add_argument("images", metavar="IMAGES_OR_VIDEO", help="a folder of images (name order) or a video file")
    p.add_argument("--poses", required=True, metavar="FILE.csv",
                   help="one row per image, named columns: the 10 joint angles [deg] or latent_0, latent_1; "
                        "optionally image (required)")
    p.add_argument("--out", required=True, metavar="memory.npz",
                   help="the memory file to write; one already there is kept as memory.N.npz (required)")
    settings.add_quick(p, "the quick dataset's VAE as G, as play --quick")
    settings.add_fields(p, TeachConfig)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from eval import offline, session
    from eval.game import ensure_dataset, ensure_generator
    from eval.play import DEFAULT_CAPACITY
    from oneshot import memory as M
    from oneshot.errors import InputError
    from oneshot.io import check_output_file, write_keeping_previous

    cfg = settings.from_args(TeachConfig, args)
    session.check_setup(cfg.head, cfg.memory_config, crop=False)
    session.check_pixels_head(cfg.extractor, "head" in getattr(args, settings.GIVEN, set()))
    out = check_output_file(args.out, "--out")
    images = offline.open_images(args.images)
    poses = offline.read_poses(args.poses, images)  # every row checked before G and F load
    capacity = cfg.capacity if cfg.capacity is not None else max(DEFAULT_CAPACITY, len(poses))
    if capacity < len(poses):
        raise InputError(f"--capacity {capacity}: the CSV has {len(poses)} rows; expected a capacity >= {len(poses)}")
    dataset, _ = ensure_dataset(progress=False, step_mm=cfg.dataset_step_mm, samples=cfg.dataset_samples)
    generator, _ = ensure_generator(dataset, progress=False)
    perception = session.load_perception(cfg.extractor, cfg.head)
    memory, names = offline.teach(images, poses, perception, generator, capacity, cfg.memory_config)
    meta = session.memory_meta(perception, generator, cfg.dataset_step_mm, cfg.dataset_samples, cfg.memory_config,
                               taught_from=str(Path(args.images)), poses_csv=str(Path(args.poses)))
    previous = write_keeping_previous(out, lambda path: M.save(path, memory, meta))
    if previous is not None:
        print(f"teach: kept the memory that was at {out} as {previous}")
    print(f"teach: wrote {out}: {int(memory.count)} / {capacity} pairs, F {session.describe_features(perception.record)},"
          f" memory options {cfg.memory_config}, G {generator.folder.name}")
    if poses.kind == "joints":  # what G can show of the poses taught: G(E(p)) against p
        from eval.metrics import nmae

        back = np.asarray(generator.g(memory.values[:len(poses)]))
        err = np.asarray(nmae(back, poses.values))
        print(f"teach: G(E(p)) against the CSV's poses: NMAE8 mean {100 * err.mean():.2f}%, max {100 * err.max():.2f}% "
              f"(row {int(err.argmax()) + 1}); the robot can show each pose only as G(E(p))")
    return 0
