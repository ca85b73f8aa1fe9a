"""Small helpers shared by the tests of the live system (agents on a blackboard)."""

from __future__ import annotations

import time

import jax.numpy as jnp


def linear_g(latent):
    """A stand-in generator G: a 2-d latent -> 10 numbers, linear (its answers are easy to check)."""
    return jnp.concatenate([latent * 10.0] * 5, axis=-1)


def wait_until(pred, timeout: float = 10.0) -> None:
    """Poll ``pred`` until it holds; AssertionError after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.005)


def checkpoint_f64(folder):
    """A VAE checkpoint's model config, its parameters in float64 and the joint ranges' midpoints
    and half-widths (the decoder maps tanh onto them), for NumPy re-implementations in tests."""
    import json

    import numpy as np

    cfg = json.loads((folder / "config.json").read_text())["model"]
    with np.load(folder / "params.npz") as f:
        params = {k: np.asarray(f[k], np.float64) for k in f.files}
    lim = np.asarray(cfg["limits_deg"], np.float64)
    return cfg, params, lim.mean(1), (lim[:, 1] - lim[:, 0]) / 2
