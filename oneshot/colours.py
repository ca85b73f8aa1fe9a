"""The examiner's own colours: a hue x saturation (x lightness) histogram of their figure in a picture of
them alone (:func:`examiner_colours`), or of the image's own front person, the body reaching lowest
(:func:`front_colours`, no picture needed), and how likely each pixel of a later image is under it.
The colour crop (``CropConfig.colours``, ``oneshot.person.person_mask``) keeps the figure's pixels in
these colours, so that a bystander in other clothes who touches the examiner leaves the crop.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from oneshot.figures import front_body
from oneshot.person import CropConfig, person_mask


COLOUR_BINS = (30, 32)
"""Bins of the examiner's colour histogram: hue (OpenCV's 0..180) x saturation (0..255)."""


def examiner_colours(image: np.ndarray, background: np.ndarray, config: CropConfig = CropConfig(),
                     where: str = "picture of the examiner") -> np.ndarray:
    """The examiner's colours, from a picture of them alone (the session's first look at the person,
    before anyone else steps in): :func:`figure_colours` of their figure.

    Returns:
      :data:`COLOUR_BINS` (+ ``(config.value_bins,)``) float32 in [0, 1].
    """
    mask, _ = person_mask(image, background, dataclasses.replace(config, colours=0.0, split=0.0), where)
    return figure_colours(image, mask, config.value_bins)


FRONT_DEPTH = 0.5
""":func:`front_colours`: a body is the pixels at least this share of the figure's greatest depth
inside it (its distance transform): torsos, and heads near the camera; arms and legs are thinner."""


def figure_depth(figure: np.ndarray) -> np.ndarray:
    """(H, W) float32: each pixel's distance to the nearest pixel outside ``figure`` (OpenCV's L2)."""
    return cv2.distanceTransform(figure.astype(np.uint8), cv2.DIST_L2, 5)


def front_colours(image: np.ndarray, figure: np.ndarray, value_bins: int = 0,
                  depth: np.ndarray | None = None) -> np.ndarray:
    """The colours of the person nearest the robot, from the image itself: no picture of them alone.

    A bystander behind the examiner may touch them in the image, so the changed pixels are one
    figure of two people. Everyone stands on the floor, and a camera above it sees the floor the
    lower the nearer it is: the examiner is the body (:data:`FRONT_DEPTH`) whose columns of the
    figure reach lowest (bodies reaching the same row, the image's bottom edge: the larger body).
    Their colours are those of the figure's pixels in that body's columns (head, shirt, trousers
    and what of the arms crosses them), as :func:`figure_colours` counts them.

    Args:
      image: (H, W, 3) uint8 BGR.
      figure: (H, W) bool, the figure that differs from the empty room (``person_mask``'s, before
        its colours are used).
      value_bins: as ``CropConfig.value_bins``.
      depth: the figure's distance transform (:func:`figure_depth`), where the caller has it.
    """
    _, x0, x1, _, body = front_body(figure_depth(figure) if depth is None else depth, figure, FRONT_DEPTH)
    strip = np.zeros_like(figure, dtype=bool)
    strip[:, x0[body]:x1[body]] = figure[:, x0[body]:x1[body]]
    return figure_colours(image, strip, value_bins)


def takes_a_body(figure: np.ndarray, kept: np.ndarray, depth: np.ndarray | None = None) -> bool:
    """Whether the pixels of ``figure`` (H, W) bool that ``kept`` leaves out hold a body: some pixel
    at least :data:`FRONT_DEPTH` of the figure's greatest depth inside it. A bystander cut away
    takes their body with them; where only thin parts would go (the examiner's own arms, in a shirt
    the colour of the wall, which then leaves only its outline in the figure), the cut is no
    bystander's and the crop keeps the figure whole. ``depth``: as for :func:`front_colours`."""
    dist = figure_depth(figure) if depth is None else depth
    gone = figure & ~kept
    return bool(gone.any() and dist[gone].max() >= FRONT_DEPTH * dist.max())


def figure_colours(image: np.ndarray, mask: np.ndarray, value_bins: int = 0) -> np.ndarray:
    """The hue x saturation histogram of the pixels of ``mask`` (x lightness, in ``value_bins``
    bins, where asked), blurred over neighbouring bins (light moves colours a little) and scaled to
    1 at its most frequent: :data:`COLOUR_BINS` (+ ``(value_bins,)``) float32 in [0, 1]."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    v = value_bins
    if not v:
        hist = cv2.calcHist([hsv], [0, 1], mask.astype(np.uint8), list(COLOUR_BINS), [0, 180, 0, 256])
        hist = cv2.GaussianBlur(hist, (3, 3), 0)
        return (hist / hist.max()).astype(np.float32)
    # with lightness: OpenCV takes a 3-d array for a 2-d one of several channels, so the histogram is
    # counted here over the same uniform bins, blurred over neighbouring hue x saturation bins in each
    # lightness (as above), then over neighbouring lightness bins
    hist = np.zeros((*COLOUR_BINS, v), np.float32)
    np.add.at(hist, _hsv_bins(hsv, v, mask), 1.0)
    hist = np.stack([cv2.GaussianBlur(np.ascontiguousarray(hist[..., k]), (3, 3), 0) for k in range(v)], -1)
    padded = np.pad(hist, ((0, 0), (0, 0), (1, 1)), mode="reflect" if v > 1 else "edge")
    hist = 0.25 * padded[..., :-2] + 0.5 * padded[..., 1:-1] + 0.25 * padded[..., 2:]
    return (hist / hist.max()).astype(np.float32)


def _hsv_bins(hsv: np.ndarray, value_bins: int, mask: np.ndarray | None = None) -> tuple:
    """Each pixel's (hue, saturation, value) bin of the examiner's histogram (OpenCV's uniform bins:
    floor(x * bins / range)), for the pixels of ``mask`` where one is given."""
    px = hsv[mask] if mask is not None else hsv.reshape(-1, 3)
    px = px.astype(np.int32)
    return (px[:, 0] * COLOUR_BINS[0] // 180, px[:, 1] * COLOUR_BINS[1] // 256, px[:, 2] * value_bins // 256)


def colour_likelihood(image: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1]: each pixel's hue and saturation (and lightness, where the colours
    have it) under the examiner's colours (:func:`examiner_colours`; OpenCV's back-projection)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    if colours.ndim == 3:
        # rounded to 1/255 as OpenCV's back-projection (scale 255, into uint8) rounds the 2-d one
        return (np.rint(colours[_hsv_bins(hsv, colours.shape[2])] * 255.0) / 255.0).reshape(hsv.shape[:2]).astype(np.float32)
    return cv2.calcBackProject([hsv], [0, 1], colours, [0, 180, 0, 256], 255.0).astype(np.float32) / 255.0
