"""``oneshot train-vae``: train the VAE generator G on a pose dataset and save a checkpoint."""

from __future__ import annotations

import argparse


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return sizes


def _widths(text: str) -> tuple[int, ...]:
    return tuple(_sizes(text))


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "train-vae",
        help="train the pose VAE (generator G) and save params, config, metrics and an ONNX decoder",
        description="Train the paper's pose VAE on a dataset .npz (joints_deg, kind, kind_names) and write "
        "params.npz, config.json, metrics.json and decoder.onnx into --out.",
    )
    p.add_argument("--data", required=True, help="pose dataset .npz")
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--figures", default=None, metavar="DIR", help="also write the PNG figures here")
    p.add_argument("--latent-sizes", type=_sizes, default=None, metavar="2,3,4",
                   help="also train one model per latent size and write latent_sizes.json")
    p.add_argument("--latent-dim", type=int, default=2)
    p.add_argument("--widths", type=_widths, default=(6,), metavar="6",
                   help="hidden widths of encoder and decoder, comma-separated")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=0.005)
    p.add_argument("--recon-weight", type=float, default=100.0, help="weight of the MSE (paper: 10)")
    p.add_argument("--kl-weight", type=float, default=1.0)
    p.add_argument("--constraint-weight", type=float, default=10.0,
                   help="weight of coupled-limit violations of prior latents (0: off)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-onnx", action="store_true",
                   help="do not export decoder.onnx (one left in --out by an earlier run is removed)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from eval import figures_vae as FV
    from oneshot.errors import InputError
    from oneshot.io import check_output_dir
    from train import vae as T

    if not Path(args.data).is_file():
        raise InputError(f"--data {args.data}: no such dataset file (expected a pose dataset .npz; "
                         "make one with `oneshot dataset`)")
    check_output_dir(args.out, "--out", T.CHECKPOINT_FILES)
    if args.figures is not None:
        check_output_dir(args.figures, "--figures", FV.FIGURE_FILES)

    cfg = T.default_model_config(args.latent_dim, args.widths, args.widths)
    tcfg = T.TrainConfig(
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        recon_weight=args.recon_weight,
        kl_weight=args.kl_weight,
        constraint_weight=args.constraint_weight,
        seed=args.seed,
    )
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
    return 0
