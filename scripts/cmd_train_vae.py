"""``oneshot train-vae``: train the VAE generator G on a pose dataset and save a checkpoint."""

from __future__ import annotations

import argparse
import dataclasses

from oneshot.vae import VAEConfig
from scripts import settings


@dataclasses.dataclass(frozen=True)
class ModelSettings:
    """The model sizes ``oneshot train-vae`` offers (the rest of ``VAEConfig`` is the paper's).

    Attributes:
      latent_dim: size of the latent v.
      widths: hidden layer widths of both encoder and decoder.
    """

    latent_dim: int = VAEConfig.latent_dim
    widths: tuple[int, ...] = VAEConfig.encoder_widths

    def __post_init__(self):
        settings.require_positive(self, "latent_dim", "widths")

    @classmethod
    def from_file(cls, path, base: "ModelSettings", siblings: tuple = ()) -> "ModelSettings":
        """Its section of a run's JSON, or the ``VAEConfig`` one ``train.vae.run_train_vae`` records."""
        from oneshot.errors import InputError

        sections = settings.read_sections(path)
        if None in sections or cls.__name__ in sections:
            return settings.load_settings(cls, path, base, siblings)
        if "VAEConfig" not in sections:
            raise InputError(f"{path}: its run block holds neither ModelSettings nor VAEConfig settings")
        model = settings.from_dict(VAEConfig, sections["VAEConfig"], f"{path}: VAEConfig",
                                   VAEConfig(limits_deg=((0.0, 1.0),)))
        if model.encoder_widths != model.decoder_widths:
            raise InputError(f"{path}: encoder widths {model.encoder_widths} differ from decoder widths "
                             f"{model.decoder_widths}; expected equal widths (one --widths)")
        return dataclasses.replace(base, latent_dim=model.latent_dim, widths=model.encoder_widths)


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return sizes


def add_parser(subparsers) -> None:
    from train.vae import TrainConfig

    p = subparsers.add_parser(
        "train-vae",
        help="train the pose VAE (generator G) and save params, config, metrics and an ONNX decoder",
        description="Train the paper's pose VAE on a dataset .npz (joints_deg, kind, kind_names) and write "
        "params.npz, config.json, metrics.json and decoder.onnx into --out.",
    )
    p.add_argument("--data", required=True, help="pose dataset .npz (required)")
    p.add_argument("--out", required=True, help="checkpoint folder to write (required)")
    p.add_argument("--figures", default=None, metavar="DIR",
                   help="also write the PNG figures here (default: none, no figures)")
    p.add_argument("--latent-sizes", type=_sizes, default=None, metavar="2,3,4",
                   help="also train one model per latent size and write latent_sizes.json (default: none)")
    settings.add_config(p, TrainConfig, ModelSettings)
    settings.add_fields(p, ModelSettings)
    settings.add_fields(p, TrainConfig)
    p.add_argument("--no-onnx", action="store_true",
                   help="do not export decoder.onnx (one left in --out by an earlier run is removed; "
                        "default: off, export it)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (default: off)")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from eval import figures_vae as FV
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir
    from oneshot.provenance import stamp
    from train import vae as T

    tcfg = settings.from_args(T.TrainConfig, args)
    model_base = None if not args.config else ModelSettings.from_file(args.config, ModelSettings(),
                                                                      getattr(args, settings.CLASSES))
    model = settings.from_args(ModelSettings, args, base=model_base)
    if not Path(args.data).is_file():
        raise InputError(f"--data {args.data}: no such dataset file (expected a pose dataset .npz; "
                         "make one with `oneshot dataset`)")
    check_output_dir(args.out, "--out", T.CHECKPOINT_FILES)
    if args.figures is not None:
        check_output_dir(args.figures, "--figures", FV.FIGURE_FILES)

    cfg = T.default_model_config(model.latent_dim, model.widths, model.widths)
    T.run_train_vae(
        args.data,
        args.out,
        cfg,
        tcfg,
        latent_sizes=args.latent_sizes,
        onnx=not args.no_onnx,
        progress=not args.quiet,
        report=FV.train_vae_report(args.figures),
    )
    stamp(Path(args.out) / T.vae.METRICS_FILE, model)
    return 0
