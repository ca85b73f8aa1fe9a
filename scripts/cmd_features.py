"""``oneshot features IMAGE...``: the feature vectors q = F(image) of image files, printed or saved."""

from __future__ import annotations

import argparse
import dataclasses

from oneshot.extractor import BACKENDS, DTYPES, QUANTIZE, ExtractorConfig
from scripts import settings


@dataclasses.dataclass(frozen=True)
class FeaturesConfig:
    """The extractor F that ``oneshot features`` runs (the fields of ``ExtractorConfig`` it offers).

    Attributes:
      model: registry name (dinov2-s14, dino-vits8) or a path to an ONNX image model.
      pool: 0: the CLS token (the paper); G: patch tokens mean-pooled onto a GxG grid.
      relative: with --pool G >= 2: every cell minus the image's mean patch token.
      input_size: input side in pixels for a model by path (none: the registry's or the graph's).
      output_name: graph output to read for a model by path (none: the registry's or the first).
      batch_size: images per onnxruntime call.
      threads: onnxruntime threads (0: all cores).
      backend: what runs the ViT: onnx (onnxruntime on the CPU) or jax (the same network read from
        the ONNX file into JAX; on the GPU where JAX has one, else the CPU).
      dtype: the matrix products under --backend jax: float32 or bfloat16.
      quantize: none (float32) or int8: onnxruntime runs the model's dynamically quantised twin
        (int8 weights), made once into the model cache; its features are cached apart.
    """

    model: str = dataclasses.field(default=ExtractorConfig.model,
                                   metadata={"flag": "--extractor", "metavar": "NAME|PATH"})
    pool: int = dataclasses.field(default=ExtractorConfig.pool, metadata={"metavar": "G"})
    relative: bool = ExtractorConfig.relative
    input_size: int | None = dataclasses.field(default=ExtractorConfig.input_size, metadata={"metavar": "S"})
    output_name: str | None = dataclasses.field(default=ExtractorConfig.output_name, metadata={"metavar": "NAME"})
    batch_size: int = ExtractorConfig.batch_size
    threads: int = ExtractorConfig.threads
    backend: str = dataclasses.field(default=ExtractorConfig.backend, metadata={"choices": BACKENDS})
    dtype: str = dataclasses.field(default=ExtractorConfig.dtype, metadata={"choices": DTYPES})
    # no argparse choices: a bad value is the extractor's one-line InputError, before any image is read
    quantize: str = dataclasses.field(default=ExtractorConfig.quantize, metadata={"metavar": "|".join(QUANTIZE)})

    def extractor_config(self) -> ExtractorConfig:
        return ExtractorConfig(**dataclasses.asdict(self))


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "features",
        help="feature vectors of images through the ONNX extractor F",
        description=(
            "Run the feature extractor F (a DINO-family ViT from ONNX, the paper's preprocessing) on "
            "image files and print the features or save them to an .npz (features (N, n), paths (N,))."
        ),
    )
    p.add_argument("images", nargs="*", metavar="IMAGE", help="image files (anything cv2.imread reads)")
    settings.add_config(p, FeaturesConfig)
    settings.add_fields(p, FeaturesConfig)
    p.add_argument("--out", default=None, metavar="F.npz",
                   help="save features here instead of printing them (default: none, print them)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not read or write the on-disk feature cache (default: off, use the cache)")
    p.add_argument("--models", action="store_true", help="list the named extractors and exit (default: off)")
    p.add_argument("--download", default=None, metavar="NAME",
                   help="fetch a named model's published weights into the cache (needs internet), then exit "
                        "(default: none)")
    p.add_argument("--url", default=None,
                   help="with --download: fetch from this address (default: none, the registry's)")
    p.add_argument("--sha256", default=None,
                   help="with --download: the expected SHA-256 of the file (default: none, the registry's)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from oneshot.errors import InputError
    from oneshot.extractor import REGISTRY, check_image, download, load_extractor, registry_table
    from oneshot.features_cache import FeatureCache
    from oneshot.io import write_npz
    from oneshot.paths import cache_dir

    if args.models:
        print(registry_table())
        return 0
    if args.download:
        spec = REGISTRY.get(args.download)
        if spec is None or not (spec.url or args.url):
            raise InputError(f"--download {args.download}: no published file known; named models with one: "
                             + ", ".join(n for n, s in REGISTRY.items() if s.url))
        url = args.url or spec.url
        dest = cache_dir("models") / Path(url.split("?")[0]).name
        path, sha, recorded = download(url, dest, args.sha256 or spec.sha256)
        state = "recorded (no published checksum; later downloads are held to it)" if recorded else "verified"
        print(f"{path}\nsha256 {sha} {state}")
        if spec.notes:
            print(spec.notes)
        return 0
    if not args.images:
        raise InputError("give at least one IMAGE file (or --models / --download NAME)")
    if args.out:
        from oneshot.io import check_output_file

        check_output_file(args.out, "--out")

    cfg = settings.from_args(FeaturesConfig, args)
    config = cfg.extractor_config()  # a bad option (from --config too) is said before any image is read

    from oneshot.io import read_image

    images = []
    for name in args.images:
        path = Path(name)
        image = read_image(path, str(path), "a PNG/JPEG colour image")
        images.append(check_image(image, str(path)))  # its size, before the model loads

    extractor = load_extractor(config)
    cache = None if args.no_cache else FeatureCache(cache_dir("features"))
    features = extractor(images, cache=cache)
    finite = np.all(np.isfinite(features.reshape(len(images), -1)), axis=1)
    if not finite.all():
        bad = [name for name, ok in zip(args.images, finite) if not ok]
        more = f" (and {len(bad) - 1} more image(s))" if len(bad) > 1 else ""
        raise InputError(f"{bad[0]}: the extractor {cfg.model} gives non-finite features (NaN or inf) for "
                         f"this image{more}; expected finite numbers, nothing written")

    if args.out:
        write_npz(args.out, features=features, paths=np.array([str(p) for p in args.images]),
                  extractor=np.array(extractor.identity), pool=np.array(cfg.pool),
                  relative=np.array(cfg.relative))
        head = f"pool {cfg.pool}{' relative' if cfg.relative else ''}" if cfg.pool else "CLS token"
        print(f"{args.out}: features {features.shape} from {extractor.config.model} ({head})")
    else:
        np.set_printoptions(precision=4, suppress=True, linewidth=120)
        for name, q in zip(args.images, features):
            print(f"{name}: n = {q.size}, |q| = {np.linalg.norm(q):.4f}, q[:8] = {q[:8]}")
    return 0
