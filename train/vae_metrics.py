"""Test-set quality of a trained VAE: reconstruction errors, KL, and how often prior latents decode
to legal poses (inside the box limits and the coupled shoulder limits of both arms).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from oneshot import vae
from robots.icub import constants as C
from train.poses import PoseDataset

if TYPE_CHECKING:
    from train.vae import TrainConfig


def pose_within_limits(pose_deg: np.ndarray, limits_deg: np.ndarray = C.POSE_LIMITS_DEG, coupled: bool = True) -> np.ndarray:
    """(N, 10) degrees -> (N,) bool: both arms inside the box limits and (optionally) the coupled
    shoulder limits."""
    q = np.asarray(pose_deg, np.float64)
    lim = np.asarray(limits_deg)
    ok = np.all((q >= lim[:, 0] - 1e-6) & (q <= lim[:, 1] + 1e-6), axis=-1)
    if coupled:
        n = C.N_POSE_PER_ARM
        ok &= C.within_limits(q[:, :n], coupled=True) & C.within_limits(q[:, n:], coupled=True)
    return ok


def reconstruct(cfg: vae.VAEConfig, params: vae.Params, pose_deg: Array) -> tuple[Array, Array]:
    """Deterministic reconstruction through the posterior mean: (N, n_joints) deg -> (mu (N, latent_dim), pose (N, n_joints) deg)."""
    mu, _ = vae.encode(cfg, params, vae.to_unit(cfg, pose_deg))
    return mu, vae.decode(cfg, params, mu)


def evaluate(
    cfg: vae.VAEConfig,
    tcfg: TrainConfig,
    params: vae.Params,
    test_ds: PoseDataset,
    n_prior: int = 100_000,
    seed: int = 0,
) -> dict[str, Any]:
    """Test-set quality of a trained VAE.

    Returns:
      A JSON-ready dict: ``test_rmse_deg`` (reconstruction through the posterior mean, all joints),
      ``test_rmse_deg_per_joint`` (by joint name), ``test_rmse_deg_per_kind``, ``test_mae_deg``,
      ``test_kl`` (mean nats per pose), ``test_loss`` (the training loss, sampled noise),
      ``mean_predictor_rmse_deg`` (predicting the test mean, for scale), and the fractions of prior
      latents z ~ N(0, I) decoding within the box limits, and within the box and the coupled limits of
      both arms (``prior_within_limits``, ``prior_within_limits_and_coupled``), plus the same for
      z ~ U[-1, 1]^latent_dim (the authors' measure), and the test poses' own coupled fraction.
    """
    @jax.jit
    def measure(params, x, key):
        k_eps, k_prior, k_unif = jax.random.split(key, 3)
        _, x_hat = reconstruct(cfg, params, x)
        eps = jax.random.normal(k_eps, (x.shape[0], cfg.latent_dim))
        loss, (mse, kl) = vae.batch_loss(cfg, params, vae.to_unit(cfg, x), eps, tcfg.recon_weight, tcfg.kl_weight)
        z_prior = jax.random.normal(k_prior, (n_prior, cfg.latent_dim))
        z_unif = jax.random.uniform(k_unif, (n_prior, cfg.latent_dim), minval=-1.0, maxval=1.0)
        return x_hat, loss, mse, kl, vae.decode(cfg, params, z_prior), vae.decode(cfg, params, z_unif)

    out = jax.device_get(measure(params, jnp.asarray(test_ds.joints_deg), jax.random.key(seed)))
    x_hat, loss, mse, kl, pose_prior, pose_unif = out
    err = np.asarray(x_hat, np.float64) - test_ds.joints_deg.astype(np.float64)
    joint_names = C.POSE_JOINTS if cfg.n_joints == len(C.POSE_JOINTS) else tuple(f"j{i}" for i in range(cfg.n_joints))
    per_kind = {}
    for i, name in enumerate(test_ds.kind_names):
        m = test_ds.kind == i
        if m.any():
            per_kind[name] = float(np.sqrt(np.mean(err[m] ** 2)))
    centred = test_ds.joints_deg - test_ds.joints_deg.mean(axis=0)
    limits = np.array(cfg.limits_deg)
    return {
        "n_test": len(test_ds),
        "test_rmse_deg": float(np.sqrt(np.mean(err**2))),
        "test_mae_deg": float(np.mean(np.abs(err))),
        "test_rmse_deg_per_joint": {n: float(v) for n, v in zip(joint_names, np.sqrt(np.mean(err**2, axis=0)))},
        "test_rmse_deg_per_kind": per_kind,
        "test_kl": float(kl),
        "test_mse_unit": float(mse),
        "test_loss": float(loss),
        "mean_predictor_rmse_deg": float(np.sqrt(np.mean(centred.astype(np.float64) ** 2))),
        "n_prior": n_prior,
        "prior_within_limits": float(np.mean(pose_within_limits(pose_prior, limits, coupled=False))),
        "prior_within_limits_and_coupled": float(np.mean(pose_within_limits(pose_prior, limits))),
        "uniform_within_limits_and_coupled": float(np.mean(pose_within_limits(pose_unif, limits))),
        "test_data_within_limits_and_coupled": float(np.mean(pose_within_limits(test_ds.joints_deg, limits))),
    }
