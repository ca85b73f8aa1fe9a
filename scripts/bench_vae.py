"""Benchmark: the paper's VAE training (10 epochs x 50,000 poses, batch 32) in this project's JAX code
against the same model, loss, optimiser, initial parameters, batches and noise in a plain PyTorch CPU
loop, in one run. Prints a table, writes JSON, and checks the two agree step for step.

    python scripts/bench_vae.py [--data POSES.npz] [--epochs 10] [--repeats 5] [--compilation-cache DIR]
                                [--json runs/bench/vae.json]

Needs the optional ``bench`` extra (torch). Without ``--data`` it uses the synthetic stand-in of the
pose dataset (60,000 poses). Times are wall-clock seconds; JAX's compilation (tracing, lowering and
XLA's compile: everything before the first run) is timed apart from its run, and the run is the
median of ``--repeats`` runs; the ratios are PyTorch time / JAX time.

``--compilation-cache DIR`` switches JAX's persistent compilation cache on in DIR
(``oneshot.compilation.enable``) before the first JAX computation. The table says whether DIR held
a compiled program when the run started: run twice into the same DIR and the first run's
compilation is the cold figure, the second's the warm one (loading the executable from disk).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def torch_train(cfg, tcfg, x_train_deg, x_test_deg, order, eps, eps_test, params0, epochs=None):
    """The same training as ``train.vae.make_train`` as a plain PyTorch loop.

    Args:
      order, eps, eps_test, params0: from ``train.vae.training_randomness`` (NumPy / pytree).
      epochs: how many of the epochs to run (default all).

    Returns:
      (final parameters as a NumPy pytree like ``params0``, test losses per epoch, seconds).
    """
    import torch

    from robots.icub import constants as C

    lo, hi = (torch.tensor(b) for b in cfg.bounds_f32)
    mid = torch.tensor((cfg.lower_deg + cfg.upper_deg) / 2, dtype=torch.float32)
    half = torch.tensor((cfg.upper_deg - cfg.lower_deg) / 2, dtype=torch.float32)
    n = C.N_POSE_PER_ARM

    def linears(p, widths):
        layers = []
        for i in range(len(widths) + 1):
            k = np.asarray(p[f"Dense_{i}"]["kernel"])
            lin = torch.nn.Linear(k.shape[0], k.shape[1])
            with torch.no_grad():
                lin.weight.copy_(torch.from_numpy(k.T.copy()))
                lin.bias.copy_(torch.from_numpy(np.asarray(p[f"Dense_{i}"]["bias"]).copy()))
            layers.append(lin)
        return torch.nn.ModuleList(layers)

    enc = linears(params0["encoder"], cfg.encoder_widths)
    dec = linears(params0["decoder"], cfg.decoder_widths)

    def mlp(layers, x):
        for lin in layers[:-1]:
            x = torch.relu(lin(x))
        return layers[-1](x)

    def decode_unit(z):
        return torch.tanh(mlp(dec, torch.clamp(z, -1e6, 1e6)))

    def violation(z):
        q = torch.minimum(torch.maximum(mid + half * decode_unit(z), lo), hi)
        m = torch.cat([C.coupled_margins(q[:, :n], xp=torch), C.coupled_margins(q[:, n:], xp=torch)], dim=-1)
        return torch.relu(-m).sum(-1).mean()

    def loss_fn(x, e):
        h = mlp(enc, x)
        mu, logvar = h[:, : cfg.latent_dim], h[:, cfg.latent_dim :]
        z = mu + torch.exp(0.5 * logvar) * e
        mse = ((decode_unit(z) - x) ** 2).mean(-1)
        kl = 0.5 * (mu**2 + torch.exp(logvar) - 1.0 - logvar).sum(-1)
        elbo = (tcfg.recon_weight * mse + tcfg.kl_weight * kl).mean()
        if tcfg.constraint_weight > 0:
            return elbo + tcfg.constraint_weight * violation(e), elbo
        return elbo, elbo

    x_tr = (torch.from_numpy(np.array(x_train_deg, np.float32)) - mid) / half
    x_te = (torch.from_numpy(np.array(x_test_deg, np.float32)) - mid) / half
    order_t = torch.from_numpy(np.array(order, np.int64))
    eps_t = torch.from_numpy(np.array(eps))
    eps_test_t = torch.from_numpy(np.array(eps_test))
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=tcfg.learning_rate, betas=(0.9, 0.999), eps=1e-8)
    n_batches, bs = eps.shape[1], eps.shape[2]
    test_losses = []
    t0 = time.perf_counter()
    for ep in range(epochs or tcfg.epochs):
        xb = x_tr[order_t[ep]].reshape(n_batches, bs, -1)
        for b in range(n_batches):
            opt.zero_grad(set_to_none=True)
            loss, _ = loss_fn(xb[b], eps_t[ep, b])
            loss.backward()
            opt.step()
        with torch.no_grad():
            test_losses.append(float(loss_fn(x_te, eps_test_t[ep])[1]))
    seconds = time.perf_counter() - t0

    def back(layers):
        return {
            f"Dense_{i}": {"kernel": lin.weight.detach().numpy().T.copy(), "bias": lin.bias.detach().numpy().copy()}
            for i, lin in enumerate(layers)
        }

    return {"encoder": back(enc), "decoder": back(dec)}, np.array(test_losses), seconds


def jax_train(cfg, tcfg, x_train, x_test, key, repeats=1):
    """This project's training: (params, history, seconds to trace + lower + compile, seconds of each
    of ``repeats`` runs of the compiled program; the first run's results are returned)."""
    import jax

    from train import vae as T

    t0 = time.perf_counter()
    compiled = T.compile_train(T.make_train(cfg, tcfg, len(x_train)), key, x_train, x_test)
    compile_seconds = time.perf_counter() - t0
    runs, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = jax.block_until_ready(compiled(key, x_train, x_test))
        runs.append(time.perf_counter() - t0)
        if out is None:
            out = res
    params, hist = out
    return params, {k: np.asarray(v) for k, v in hist.items()}, compile_seconds, runs


def cache_state(folder) -> str:
    """"off" without a cache folder, else "warm" when it holds any file (an earlier run's executables), else "cold"."""
    if folder is None:
        return "off"
    path = Path(folder)
    return "warm" if path.is_dir() and any(p.is_file() for p in path.rglob("*")) else "cold"


def parity(cfg, tcfg, x_train, x_test, key, n_steps=20):
    """Both implementations for ``n_steps`` Adam steps from the same start on the same batches:
    the largest parameter difference and the two test losses."""
    import dataclasses

    import jax

    from train import vae as T

    small = dataclasses.replace(tcfg, epochs=1)
    n_train, n_test = n_steps * tcfg.batch_size, 256
    xtr, xte = x_train[:n_train], x_test[:n_test]
    params, hist, *_ = jax_train(cfg, small, xtr, xte, key)
    order, eps, eps_test, params0 = jax.device_get(jax.jit(lambda k: T.training_randomness(cfg, small, n_train, n_test, k))(key))
    tparams, tlosses, _ = torch_train(cfg, small, xtr, xte, order, eps, eps_test, params0)
    diff = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(jax.device_get(params)), jax.tree.leaves(tparams)))
    return {"steps": n_steps, "max_param_diff": diff, "jax_test_loss": float(hist["test_loss"][-1]), "torch_test_loss": float(tlosses[-1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None, help="pose dataset .npz (default: synthetic 60,000 poses)")
    ap.add_argument("--epochs", type=int, default=10)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--torch-epochs", type=int, default=None, help="run only this many torch epochs and scale (default: all)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch intra-op threads (default 1: with 2 threads on a busy 2-core machine its "
                    "OpenMP workers slowed this tiny model's loop by up to 50x)")
    ap.add_argument("--repeats", type=int, default=5, help="runs of the compiled JAX program (median reported)")
    ap.add_argument("--compilation-cache", default=None, metavar="DIR",
                    help="switch JAX's persistent compilation cache on in DIR (default: off, every run compiles)")
    ap.add_argument("--json", default="runs/bench/vae.json", help="where to write the results")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: must be at least 1")

    # Before the first JAX computation, which is when JAX reads the cache settings.
    cache = cache_state(args.compilation_cache)
    if args.compilation_cache is not None:
        from oneshot import compilation

        if compilation.enable(args.compilation_cache) is None:
            cache = f"off ({compilation.ENV}=0)"

    import jax
    import torch

    from oneshot.io import write_json
    from train import vae as T

    torch.set_num_threads(args.torch_threads)

    ds = T.load_pose_dataset(args.data) if args.data else T.synthetic_pose_dataset(60_000, seed=0)
    tcfg = T.TrainConfig(epochs=args.epochs, batch_size=args.batch_size)
    cfg = T.default_model_config()
    train_ds, test_ds = T.split_dataset(ds, tcfg.test_fraction, tcfg.seed)
    key = jax.random.key(tcfg.seed)
    x_train = jax.numpy.asarray(train_ds.joints_deg)
    x_test = jax.numpy.asarray(test_ds.joints_deg)
    n_steps = tcfg.epochs * (len(train_ds) // tcfg.batch_size)
    print(f"workload: {tcfg.epochs} epochs x {len(train_ds)} poses, batch {tcfg.batch_size} = {n_steps} Adam steps; "
          f"test set {len(test_ds)}; data {'synthetic' if not args.data else args.data}", flush=True)

    params, hist, j_compile, j_runs = jax_train(cfg, tcfg, x_train, x_test, key, args.repeats)
    j_run = float(np.median(j_runs))
    j_total = j_compile + j_run
    print(f"jax: compile {j_compile:.2f} s (compilation cache {cache}), run {j_run:.2f} s "
          f"(median of {len(j_runs)}: {', '.join(f'{r:.2f}' for r in j_runs)})", flush=True)

    order, eps, eps_test, params0 = jax.device_get(
        jax.jit(lambda k: T.training_randomness(cfg, tcfg, len(train_ds), len(test_ds), k))(key)
    )
    t_epochs = args.torch_epochs or tcfg.epochs
    _, t_losses, t_seconds = torch_train(cfg, tcfg, train_ds.joints_deg, test_ds.joints_deg, order, eps, eps_test, params0, t_epochs)
    t_total = t_seconds * tcfg.epochs / t_epochs
    print(f"torch: {t_seconds:.2f} s for {t_epochs} epochs" + (f" (scaled to {t_total:.2f} s)" if t_epochs != tcfg.epochs else ""), flush=True)

    par = parity(cfg, tcfg, x_train, x_test, key)
    rows = [
        (f"jax (this project), cache {cache.split()[0]}", j_compile, j_run, j_total, n_steps / j_run, float(hist["test_loss"][-1])),
        (f"pytorch {torch.__version__} loop", 0.0, t_total, t_total, n_steps / t_total, float(t_losses[-1])),
    ]
    print()
    print(f"{'implementation':30s} {'compile s':>9s} {'run s':>8s} {'total s':>8s} {'steps/s':>9s} {'test loss':>9s}")
    for name, c, r, tot, sps, tl in rows:
        print(f"{name:30s} {c:9.3f} {r:8.3f} {tot:8.3f} {sps:9.0f} {tl:9.4f}")
    ratio_total, ratio_run = t_total / j_total, t_total / j_run
    print(f"\nspeed-up (torch / jax): {ratio_total:.1f}x including compilation, {ratio_run:.1f}x run only")
    print(f"parity over {par['steps']} steps from the same start: max |param diff| {par['max_param_diff']:.2e}, "
          f"test loss jax {par['jax_test_loss']:.6f} torch {par['torch_test_loss']:.6f}")
    goals = {"jax_total_at_most_1s": j_total <= 1.0, "at_least_20x_including_compile": ratio_total >= 20.0,
             "at_least_20x_run_only": ratio_run >= 20.0}
    print("goals: " + ", ".join(f"{k} {'PASS' if v else 'FAIL'}" for k, v in goals.items()))

    result = {
        "workload": {"epochs": tcfg.epochs, "n_train": len(train_ds), "n_test": len(test_ds), "batch_size": tcfg.batch_size,
                     "steps": n_steps, "data": args.data or "synthetic", "model": cfg.to_dict(), "train": tcfg.to_dict()},
        "machine": {"cpus": len(os.sched_getaffinity(0)), "loadavg_at_end": os.getloadavg(), "platform": platform.platform(),
                    "jax": jax.__version__, "jax_device": jax.devices()[0].device_kind, "torch": torch.__version__,
                    "torch_threads": torch.get_num_threads()},
        "jax": {"compile_seconds": j_compile, "run_seconds": j_run, "run_seconds_each": j_runs, "total_seconds": j_total,
                "compilation_cache": {"dir": args.compilation_cache, "state": cache},
                "final_test_loss": float(hist["test_loss"][-1])},
        "torch": {"seconds": t_total, "measured_epochs": t_epochs, "measured_seconds": t_seconds, "final_test_loss": float(t_losses[-1])},
        "speedup_including_compile": ratio_total,
        "speedup_run_only": ratio_run,
        "parity": par,
        "goals": goals,
    }
    path = write_json(args.json, result)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
