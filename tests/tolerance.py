"""Rounding bounds for tests that compare two valid float computations of the same attention.

Two implementations of one formula (vectorised and one by one, a fused kernel and XLA, one device and
four) sum in different orders, and which order a CPU takes depends on its vector width, so their
float32 answers are not bit-equal and differ between machines. A test bounds the difference by what
rounding can do, derived from the computation, instead of a constant that happens to hold on one CPU:

- a logit is a sum of n products: its error is at most eps * (n + c) times the sum of the |terms|
  (Higham's gamma_n bound; c more roundings when a centre of c keys was subtracted first), over d;
- the softmax turns a logit error e into at most 2 e max|v| in the answer, and the weighted sum of
  c values adds eps * c * max|v|.

Both sides of a comparison round, so the bound of their difference is twice that of one side.
"""

from __future__ import annotations

import numpy as np


def logit_magnitude(queries, keys, scale: float, similarity: str = "dot", key_centre=None,
                    query_centre=None) -> float:
    """Largest sum of |terms| of one logit over d (or t), in float64, as the memory forms it."""
    q = np.asarray(queries, np.float64).reshape(-1, np.shape(keys)[-1])
    k = np.asarray(keys, np.float64)
    k0 = k
    if key_centre is not None:
        k = k - np.asarray(key_centre, np.float64)
    if query_centre is not None:
        q = q - np.asarray(query_centre, np.float64)
    if similarity == "cosine":
        norm = lambda x: np.linalg.norm(x, axis=-1, keepdims=True)
        # centring before normalising costs a relative error of the raw size over the centred size
        grow = 2 * (norm(k0).max() + (0 if key_centre is None else np.linalg.norm(key_centre))) / norm(k).min()
        q, k = q / norm(q), k / norm(k)
        return float((np.abs(q) @ np.abs(k).T).max() * grow / scale)
    return float((np.abs(q) @ np.abs(k).T).max() / scale)


def attention_bound(queries, keys, values, scale: float, similarity: str = "dot", key_centre=None,
                    query_centre=None, dtype=np.float32, sides: int = 2) -> float:
    """Bound of the max difference of two answers of softmax(q K^T / d) V computed in ``dtype``."""
    eps = float(np.finfo(dtype).eps)
    n, c = np.shape(keys)[-1], np.shape(keys)[0]
    dl = eps * (n + c) * logit_magnitude(queries, keys, scale, similarity, key_centre, query_centre)
    return sides * float((2 * dl + eps * c) * np.abs(np.asarray(values, np.float64)).max())


def game_metric_rtol(pool, games, k: int, eps: float) -> float:
    """Relative rounding bound of one side's per-game error metric (NMAE, joint errors, mm) after
    teaching ``k`` pairs of each game with the paper's rule (dot product over d = n^(1/3)).

    Each logit is a sum of n products, and the answer a weighted sum of k values, so a logit moves by
    at most eps (n + k) times the largest sum of |terms| of a logit over d; the answer's relative
    error is at most twice that (softmax) plus eps k, and G and the metric add a few more roundings
    of the same size (the 10).
    """
    n = pool.features.shape[-1]
    f = np.asarray(pool.features, np.float64)[games.condition]
    keys = np.take_along_axis(f[:, 0], np.asarray(games.teach)[:, :k, None], 1)
    test = np.asarray(games.test)[:, :, None]
    terms = max(np.max(np.abs(np.take_along_axis(f[:, level], test, 1)) @ np.abs(keys).transpose(0, 2, 1))
                for level in range(f.shape[1])) / n ** (1 / 3)
    return float(eps * (n + k) * (2 * terms + 10))


def decoder_bound(params, z, half, dtype=np.float32, sides: int = 2) -> np.ndarray:
    """Bound of the difference of two evaluations of the VAE decoder G(z) = mid + half tanh(MLP(z))
    (Dense layers, ReLU between them) in ``dtype``, in degrees per joint: each Dense layer sums
    fan_in products and a bias (eps (fan_in + 1) times the sum of their |terms|) and passes the
    error of its input on through |W| (ReLU is 1-Lipschitz); tanh scales an error e of its input by
    at most sech^2(|x| - e) (so a saturated joint is exact) and rounds once, and mid + half u
    rounds twice.

    Args:
      params: the decoder's parameters {"Dense_i": {"kernel", "bias"}}.
      z: (..., latent_dim) latents as the decoder sees them (clipped; the same on both sides).
      half: (n_joints,) the joint ranges' half-widths [deg].
      dtype: the dtype both sides compute in.
      sides: 2 when both sides round, 1 against an exact reference.

    Returns:
      (..., n_joints) the bound [deg].
    """
    eps = float(np.finfo(dtype).eps)
    x = np.asarray(z, np.float64)
    err = np.zeros_like(x)
    for i in range(len(params)):
        w = np.asarray(params[f"Dense_{i}"]["kernel"], np.float64)
        b = np.asarray(params[f"Dense_{i}"]["bias"], np.float64)
        pre = x @ w + b
        err = err @ np.abs(w) + eps * (w.shape[0] + 1) * (np.abs(x) @ np.abs(w) + np.abs(b))
        x = np.maximum(pre, 0.0) if i < len(params) - 1 else pre
    slope = 1.0 - np.tanh(np.maximum(np.abs(x) - err, 0.0)) ** 2
    half = np.abs(np.asarray(half, np.float64))
    return sides * (half * (np.minimum(err * slope, 2.0) + eps) + 2 * eps * (half + 180.0))  # |mid + half u| < 180
