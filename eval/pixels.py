"""Gradients from pixels: the answered pose as a differentiable function of the examiner's image.

The whole chain is JAX: the image's pixels (float grey levels, BGR, as the camera gives them)
-> the project's preprocessing as a linear map (:func:`preprocess_float`) -> F, the ONNX file's ViT
in Flax (``oneshot.extractor.jax_vit``) -> a head (:func:`jax_head`: the CLS token or the pooled,
relative grid) -> the attention memory A (ACQUIREd from genuine pairs, USE through
``oneshot.game.recall``, so a memory that centres its queries adapts to the session's images,
the attacked one among them) -> the VAE decoder G -> joint angles (and, through the DH kinematics,
the hand's position).

On this function:

* :func:`saliency`: per pixel, the norm of d(answered shoulder and elbow angles) / d(pixel) over
  the joints and the colour channels, and :func:`mass_share`, the share of it on a mask (the
  examiner's body, their shirt);
* :func:`attack`: projected gradient ascent in L-infinity (signed steps, then the projection onto
  the eps-ball, the mask and [0, 255]) on the largest change of the answer, for a sequence of
  growing eps, warm-started from the smaller eps's perturbation; a success is confirmed on the
  perturbed image rounded to uint8 and answered through the exact pipeline (onnxruntime's F,
  the host's fixed-point preprocessing), not on the float one the gradient is taken through.

The float preprocessing uses the very taps and 11-bit weights of ``oneshot.extractor.preprocess``
(OpenCV's bilinear resize of the short side, centre crop), as a product with two (S, H) and (S, W)
matrices; on uint8 images it differs from the host's fixed-point result by its rounding only (at
most 1 + 1/64 grey levels a pixel, ``PREPROCESS_ROUNDING``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from eval.metrics import MOVING_JOINTS
from oneshot.errors import InputError
from oneshot.extractor.heads import pool_matrix
from oneshot.extractor.preprocess import _COEF_BITS, IMAGENET_MEAN, IMAGENET_STD, _linear_taps
from oneshot.game import recall

PREPROCESS_ROUNDING = 1.0 + 1.0 / 64.0
"""Grey levels between :func:`preprocess_float` and the host's fixed-point result on a uint8 image:
the horizontal pass truncates (< 1/16 of a level after the vertical weights), each vertical term
truncates (< 1/32 each), and the last shift rounds (1/2) with its offset (1/2): < 1 + 1/64."""

SALIENCY_JOINTS = tuple(int(j) for j in MOVING_JOINTS)
"""The answered angles the saliency is of: shoulder pitch, roll, yaw and elbow of each arm (the 8
moving joints of the metric)."""


def resize_weights(h: int, w: int, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(Ry (S, H), Rx (S, W)) float64: the preprocessing's bilinear scale of the short side to S and
    centre crop as two matrices, out = Ry @ image @ Rx^T per channel, built from the host's own taps
    and 11-bit weights (``oneshot.extractor.preprocess._linear_taps``)."""
    if (h, w) == (size, size):
        return np.eye(size), np.eye(size)
    factor = max(np.float32(size) / np.float32(w), np.float32(size) / np.float32(h))
    x0 = (int(np.rint(w * float(factor))) - size) // 2
    y0 = (int(np.rint(h * float(factor))) - size) // 2
    mats = []
    for n, start, clamp in ((h, y0, False), (w, x0, True)):
        s0, s1, w0, w1 = _linear_taps(n, factor, start, size, clamp=clamp)
        m = np.zeros((size, n))
        one = float(1 << _COEF_BITS)
        np.add.at(m, (np.arange(size), s0), w0 / one)
        np.add.at(m, (np.arange(size), s1), w1 / one)
        mats.append(m)
    return mats[0], mats[1]


def preprocess_float(images, size: int, rgb: bool = False):
    """The preprocessing of float images, differentiable: (N, H, W, 3) grey levels in [0, 255]
    (BGR unless ``rgb``) -> (N, 3, S, S) normalised pixels in the images' dtype."""
    x = jnp.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise InputError(f"images: shape {x.shape}; expected (N, H, W, 3)")
    ry, rx = (jnp.asarray(m, x.dtype) for m in resize_weights(x.shape[1], x.shape[2], size))
    x = jnp.einsum("sh,nhwc,tw->nstc", ry, x, rx, precision=lax.Precision.HIGHEST)
    if not rgb:
        x = x[..., ::-1]
    mean, std = jnp.asarray(IMAGENET_MEAN, x.dtype), jnp.asarray(IMAGENET_STD, x.dtype)
    return ((x / 255.0 - mean) / std).transpose(0, 3, 1, 2)


def visible(h: int, w: int, size: int) -> np.ndarray:
    """(H, W) bool: the pixels the preprocessing reads (those outside the centre crop never reach F)."""
    ry, rx = resize_weights(h, w, size)
    return (np.abs(ry).sum(0) > 0)[:, None] & (np.abs(rx).sum(0) > 0)[None, :]


def jax_head(tokens, pool: int, relative: bool = False):
    """``oneshot.extractor.heads.head`` in JAX: (B, T, n) tokens -> (B, n) CLS (pool 0) or the patch
    tokens pooled on a pool x pool grid, each cell minus the mean patch token when ``relative``."""
    if pool == 0:
        return tokens[:, 0]
    side = math.isqrt(tokens.shape[1] - 1)
    if side * side != tokens.shape[1] - 1:
        raise InputError(f"pool {pool}: {tokens.shape[1]} tokens, expected 1 CLS + a square grid")
    patches = tokens[:, 1:]
    p = jnp.asarray(pool_matrix(side, pool), tokens.dtype)
    pooled = jnp.einsum("cp,bpn->bcn", p, patches, precision=lax.Precision.HIGHEST)
    if relative:
        pooled = pooled - patches.mean(axis=1, keepdims=True)
    return pooled.reshape(tokens.shape[0], -1)


@dataclasses.dataclass(frozen=True, eq=False)
class Pipeline:
    """Pixels -> features, differentiable.

    Attributes:
      tokens: (params, (N, 3, S, S) preprocessed pixels) -> (N, T, n) tokens (the ViT; its
        parameters an argument, so that a jitted caller takes them as data, not as constants).
      size: S, the ViT's input side.
      pool, relative: the head (``jax_head``).
      rgb: the images are RGB (the camera's are BGR).
    """

    tokens: Callable
    size: int
    pool: int
    relative: bool = False
    rgb: bool = False

    def features(self, params, images):
        """(N, H, W, 3) float grey levels -> (N, n) features."""
        return jax_head(self.tokens(params, preprocess_float(images, self.size, self.rgb)), self.pool, self.relative)


def answer_fn(pipeline: Pipeline, generator: Callable) -> Callable:
    """(image (H, W, 3) float, params, memory, session (T, n), index) -> pose (10,) [deg]: the
    image's features replace row ``index`` of the session's queries, USE answers the session as
    the game does (``oneshot.game.recall``: a memory that centres queries observes all T first),
    and G maps row ``index``'s latent to joint angles."""

    def answer(image, params, memory, session, index):
        q = pipeline.features(params, image[None])[0].astype(session.dtype)
        latent = recall(memory, session.at[index].set(q))[index]
        return generator(latent)

    return answer


def feature_answer_fn(generator: Callable) -> Callable:
    """(features (n,), memory, session (T, n), index) -> pose (10,): the same answer from features
    (those of the exact pipeline: onnxruntime's F)."""

    def answer(q, memory, session, index):
        return generator(recall(memory, session.at[index].set(q.astype(session.dtype)))[index])

    return answer


def saliency(answer: Callable, image, *args, joints=SALIENCY_JOINTS):
    """(H, W) per pixel: sqrt(sum over ``joints`` and channels of (d angle / d pixel)^2), degrees
    per grey level; ``args`` those of :func:`answer_fn` after the image."""
    jac = jax.jacrev(lambda x: answer(x, *args)[jnp.asarray(joints)])(image)  # (J, H, W, 3)
    return jnp.sqrt(jnp.sum(jac * jac, axis=(0, -1)))


def mass_share(map_: np.ndarray, mask: np.ndarray) -> float:
    """The share of a nonnegative map's sum that lies on ``mask``."""
    m = np.asarray(map_, np.float64)
    total = m.sum()
    return float(m[np.asarray(mask, bool)].sum() / total) if total > 0 else float("nan")


def pose_change(pose, reference, joints=MOVING_JOINTS):
    """The largest |change| of an answer over ``joints`` [deg] (the attack's criterion)."""
    return jnp.max(jnp.abs(jnp.asarray(pose)[..., joints] - jnp.asarray(reference)[..., joints]), axis=-1)


def objective_fn(answer: Callable, smooth_deg: float = 0.1, tau_deg: float = 2.0) -> Callable:
    """(delta, image, mask, reference, *args) -> ((value, pose), d value / d delta): a smooth
    largest |change| over the moving joints (log-sum-exp at ``tau_deg`` of sqrt(change^2 +
    smooth^2)), which the attack ascends, and its gradient, jitted: one step's work. ``args`` are
    those of :func:`answer_fn` after the image."""

    def objective(delta, image, mask, reference, *args):
        pose = answer(image + delta * mask, *args)
        d = pose[MOVING_JOINTS] - reference[MOVING_JOINTS]
        a = jnp.sqrt(d * d + smooth_deg**2)
        return tau_deg * jax.nn.logsumexp(a / tau_deg), pose

    return jax.jit(jax.value_and_grad(objective, has_aux=True))


@dataclasses.dataclass
class Attack:
    """One image's attack under one rule and mask.

    Attributes:
      smallest_eps: the smallest eps (grey levels of 255) whose confirmed change reached the
        threshold, or None when none of the eps tried did.
      change_deg: {eps: the largest change of the answer [deg] confirmed at that eps} (the uint8
        image through the exact pipeline), for each eps tried until the first success.
      steps: gradient steps taken in all.
      adversarial: (H, W, 3) uint8, the last confirmed perturbed image (the success's, else the
        largest eps's).
    """

    smallest_eps: int | None
    change_deg: dict
    steps: int
    adversarial: np.ndarray


def _project(delta, image, mask, eps):
    """Onto the eps-ball, the mask and the image range [0, 255]."""
    delta = np.clip(delta, -eps, eps) * mask
    return np.clip(image + delta, 0.0, 255.0) - image


def attack(step, forward, confirm, image: np.ndarray, mask: np.ndarray, args: tuple, reference: np.ndarray,
           epsilons, steps: int, threshold: float, rng: np.random.Generator) -> Attack:
    """Projected gradient ascent of the answer's largest change, eps by eps (growing), each eps
    warm-started from the last one's perturbation, the first from uniform noise in its ball.

    Args:
      step: :func:`objective_fn`'s jitted value and gradient.
      forward: (image, *args) -> pose, jitted (the float pipeline's answer).
      confirm: (uint8 image) -> the change of its exact answer from the clean image's exact
        answer [deg] (onnxruntime's F, the host's preprocessing).
      image: (H, W, 3) float32 grey levels of the clean uint8 image.
      mask: (H, W, 1) float32, 1 where pixels may change.
      args: (params, memory, session, index) of :func:`answer_fn`.
      reference: (10,) the float pipeline's answer for the clean image.
      epsilons: growing integer eps in grey levels.
      steps: signed gradient steps per eps (step size 2.5 eps / steps).
      threshold: the change [deg] that counts as a success.
      rng: the random start's generator.
    """
    delta = _project(rng.uniform(-epsilons[0], epsilons[0], image.shape).astype(np.float32), image, mask, epsilons[0])
    changes, taken, adversarial = {}, 0, image.astype(np.uint8)
    for eps in epsilons:
        delta = _project(delta, image, mask, eps)
        alpha = 2.5 * eps / steps
        best, best_delta = -1.0, delta
        for k in range(steps + 1):
            if k < steps:
                (_, pose), grad = step(delta, image, mask, reference, *args)
                taken += 1
            else:
                pose = forward(image + delta * mask, *args)
            change = float(pose_change(np.asarray(pose), reference))
            if change > best:
                best, best_delta = change, delta
            if change >= threshold or k == steps:  # confirm on the uint8 image, exact pipeline
                adversarial = np.rint(image + (delta if k < steps else best_delta)).astype(np.uint8)
                confirmed = float(confirm(adversarial))
                changes[eps] = max(changes.get(eps, 0.0), confirmed)
                if confirmed >= threshold:
                    return Attack(int(eps), changes, taken, adversarial)
                if k == steps:
                    break
            delta = _project(delta + alpha * np.sign(np.asarray(grad)), image, mask, eps)
    return Attack(None, changes, taken, adversarial)


def random_change(confirm, image: np.ndarray, mask: np.ndarray, eps: int, rng: np.random.Generator) -> float:
    """The control: the exact answer's change [deg] under random signs of size eps on the mask."""
    delta = _project(eps * rng.choice([-1.0, 1.0], image.shape).astype(np.float32), image, mask, eps)
    return float(confirm(np.rint(image + delta).astype(np.uint8)))
