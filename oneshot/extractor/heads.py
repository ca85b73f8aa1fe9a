"""Heads on the ViT's tokens: the CLS token, or the patch tokens mean-pooled onto a g x g grid.

An arm pose is spatial information that a global token may blur, so besides the paper's CLS token
(``pool=0``) F can give the patch tokens pooled onto a g x g grid and flattened (``pool=g``),
optionally each cell minus the image's mean patch token (``relative``).
"""

from __future__ import annotations

import math

import numpy as np

from oneshot.errors import InputError


def pool_matrix(side: int, grid: int) -> np.ndarray:
    """Averaging weights from a side x side patch grid onto a grid x grid one (adaptive bins).

    Cell (i, j) averages the patches of rows floor(i*side/grid) .. ceil((i+1)*side/grid) - 1 and the
    same columns, as adaptive average pooling does; for grid dividing side the cells tile the grid.

    Returns:
      (grid*grid, side*side) float32, rows summing to 1; patches in row-major order.
    """
    if grid < 1 or grid > side:
        raise InputError(f"pool: grid {grid} must be between 1 and the patch grid side {side}")
    lo = [(i * side) // grid for i in range(grid)]
    hi = [-((-(i + 1) * side) // grid) for i in range(grid)]
    rows = np.zeros((grid, side), dtype=np.float64)
    for i in range(grid):
        rows[i, lo[i] : hi[i]] = 1.0 / (hi[i] - lo[i])
    return np.kron(rows, rows).astype(np.float32)


def head(output: np.ndarray, pool: int, relative: bool = False) -> np.ndarray:
    """Features q from a model's output.

    Args:
      output: (B, T, n) tokens, token 0 the CLS token and tokens 1..P the patches of a square
        grid in row-major order; or (B, n), a model that already gives one vector an image.
      pool: 0 for the CLS token (or the vector itself); g >= 1 for the patches pooled onto g x g.
      relative: with pool g >= 2, subtract the image's mean patch token from every cell, keeping
        where things are and dropping what the whole image shares (overall colour, light).

    Returns:
      (B, n) for pool 0, (B, g*g*n) float32 for pool g, cell-major (row, column, channel).
    """
    if relative and pool < 2:
        raise InputError(f"relative: needs a pool grid of 2 or more, got pool {pool}")
    if output.ndim == 2:
        if pool:
            raise InputError(
                f"pool {pool}: this model gives one vector an image (shape {output.shape[1:]}), "
                "not tokens; only pool 0 is possible"
            )
        return np.asarray(output, dtype=np.float32)
    if output.ndim != 3:
        raise InputError(f"model output of shape {output.shape}: expected (batch, n) or (batch, tokens, n)")
    if pool == 0:
        return np.asarray(output[:, 0], dtype=np.float32)
    patches = output.shape[1] - 1
    side = math.isqrt(patches)
    if side * side != patches:
        raise InputError(
            f"pool {pool}: the model gives {output.shape[1]} tokens; expected 1 CLS + a square grid of "
            "patches (models with register tokens are not supported)"
        )
    tokens = output[:, 1:].astype(np.float32)
    pooled = np.einsum("cp,bpn->bcn", pool_matrix(side, pool), tokens)
    if relative:
        pooled = pooled - tokens.mean(axis=1, keepdims=True)
    return pooled.reshape(output.shape[0], -1)


def patch_weights(masks: np.ndarray, side: int) -> np.ndarray:
    """Each patch's share of a mask: (B, S, S) masks in [0, 1] at the model's input size onto the
    side x side patch grid, by area averaging. Returns (B, side*side) float32, row-major."""
    import cv2

    masks = np.asarray(masks, np.float32)
    if masks.ndim != 3 or masks.shape[1] != masks.shape[2]:
        raise InputError(f"masks: expected (B, S, S) at the model's input size, got shape {masks.shape}")
    return np.stack([cv2.resize(m, (side, side), interpolation=cv2.INTER_AREA).ravel() for m in masks])


def masked_head(output: np.ndarray, weights: np.ndarray, pool: int, relative: bool = False) -> np.ndarray:
    """Patch tokens pooled onto a g x g grid over a mask only: cell c is sum_p P[c,p] w_p t_p /
    sum_p P[c,p] w_p (P of :func:`pool_matrix`, w the patches' mask shares), 0 where the cell holds
    none of the mask; with ``relative`` each occupied cell minus the mask's mean token.

    Args:
      output: (B, 1 + side*side, n) tokens (CLS first).
      weights: (B, side*side) patch weights in [0, 1] (:func:`patch_weights`).
      pool: g >= 1.
      relative: subtract the mask-weighted mean patch token from every occupied cell.

    Returns:
      (B, g*g*n) float32, cell-major.
    """
    if output.ndim != 3:
        raise InputError(f"model output of shape {output.shape}: a masked head needs (batch, tokens, n)")
    side = math.isqrt(output.shape[1] - 1)
    if side * side != output.shape[1] - 1 or np.shape(weights) != (output.shape[0], side * side):
        raise InputError(f"masked head: weights of shape {np.shape(weights)}; expected ({output.shape[0]}, "
                         f"{side * side}) for {output.shape[1]} tokens")
    tokens = output[:, 1:].astype(np.float64)
    w = np.asarray(weights, np.float64)
    p = pool_matrix(side, pool).astype(np.float64)
    mass = np.einsum("cp,bp->bc", p, w)
    pooled = np.einsum("cp,bp,bpn->bcn", p, w, tokens) / np.maximum(mass, 1e-12)[..., None]
    if relative:
        mean = np.einsum("bp,bpn->bn", w, tokens) / np.maximum(w.sum(-1), 1e-12)[:, None]
        pooled = pooled - mean[:, None]
    pooled = np.where(mass[..., None] > 1e-6, pooled, 0.0)
    return pooled.reshape(output.shape[0], -1).astype(np.float32)
