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


# DINOv2-S/14 (the cut the extractor runs): 12 blocks, width 384, 6 heads of 64, MLP 1536.
VIT_S14 = dict(depth=12, width=384, head_dim=64, mlp=1536)


def vit_bound(tokens, depth: int, width: int, head_dim: int, mlp: int, lam: float = 6.0,
              sides: int = 2) -> np.ndarray:
    """Bound of the difference between two float32 runs of one ViT that differ only in summation order
    (ONNX Runtime picks its GEMM blocking and fusions by batch size, graph and CPU), per image.

    Each block sums products over its matrix products' reduction lengths: the Q, K, V projection, the
    output projection and the MLP's first layer over ``width``, the attention scores over ``head_dim``,
    the weighted values over the T tokens, the MLP's second layer over ``mlp``; in all
    K = depth (3 width + head_dim + T + mlp) roundings lie on the path from the input to an output.
    Worst-case (Higham's gamma_K) bounds of a 12-block network are of order one and test nothing, so
    this is the probabilistic bound of Higham and Mary (2019): rounding errors that are independent
    and of mean zero sum to at most lam sqrt(K) eps, except with probability below 2 K exp(-lam^2 / 2)
    (about 1e-3 for K = 36,000 at lam = 6), relative to the magnitude of the values they round. The
    layer norms rescale the residual stream and its errors alike, so the magnitude is the output's:
    the largest |token| of the image.

    Args:
      tokens: (..., T, width) one run's output tokens (float32).
      depth, width, head_dim, mlp: the ViT's shape (``VIT_S14`` for the extractor's model).
      lam: the bound's number of standard deviations.
      sides: 2 when both runs round.

    Returns:
      (...) the bound of max |difference| per image (broadcasts against (..., 1, 1) after [..., None, None]).
    """
    t = np.asarray(tokens, np.float64)
    k = depth * (3 * width + head_dim + t.shape[-2] + mlp)
    eps = float(np.finfo(np.float32).eps)
    return sides * lam * np.sqrt(k) * eps * np.abs(t).max(axis=(-2, -1))


def assert_vit_close(got, want, **shape) -> None:
    """``got`` and ``want`` (tokens (..., T, n), or one token (..., n) of them given with its image's
    tokens in ``shape['tokens']``) agree within :func:`vit_bound` of ``want``'s image."""
    tokens = shape.pop("tokens", want)
    bound = vit_bound(tokens, **{**VIT_S14, **shape})
    err = np.abs(np.asarray(got, np.float64) - np.asarray(want, np.float64))
    err = err.reshape(*np.shape(bound), -1).max(-1)
    assert np.all(err <= bound), f"max |difference| {err.max():.3g} over the derived bound {np.min(bound):.3g}"
