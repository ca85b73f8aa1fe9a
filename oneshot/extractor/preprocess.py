"""Preprocessing of F's input: the paper's ``cv2.dnn.blobFromImage`` crop and resize, then ImageNet mean/std.

The paper preprocesses as ``cv2.dnn.blobFromImage(img, 1/255, (224, 224), swapRB=True, crop=True)``
followed by the ImageNet mean/std; ``preprocess`` gives the same pixels, bit for bit, cropping first
so that the cost is bounded by the output whatever the image's size (``resize_crop``).
"""

from __future__ import annotations

import numpy as np

from oneshot.errors import InputError

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)

# Changes whenever preprocessing changes, so that cached features of the old kind are never reused.
PREPROCESSING = "blobFromImage(1/255, crop, swapRB)+imagenet/v1"


MAX_ASPECT = 20
"""The longest image side may be at most this many times the shortest (a camera frame is 4:3 or 16:9)."""
MAX_PIXELS = 100_000_000
"""At most this many pixels an image (100 megapixels, 300 MB as uint8 BGR)."""


def check_image(image: object, where: str = "image") -> np.ndarray:
    """Check that ``image`` is an (H, W, 3) uint8 array of a sane size and return it.

    Sane: H, W >= 1, an aspect ratio of at most ``MAX_ASPECT``:1 and at most ``MAX_PIXELS`` pixels.

    Raises:
      InputError naming ``where``, the image's size and the expected form.
    """
    expected = "expected an (H, W, 3) uint8 colour image as cv2.imread gives"
    if not isinstance(image, np.ndarray):
        raise InputError(f"{where}: got {type(image).__name__}; {expected}")
    if image.dtype != np.uint8:
        raise InputError(f"{where}: dtype {image.dtype}; {expected}")
    if image.ndim != 3 or image.shape[2] != 3:
        raise InputError(f"{where}: shape {image.shape}; {expected}")
    h, w = image.shape[:2]
    if h < 1 or w < 1:
        raise InputError(f"{where}: empty image of shape {image.shape}; {expected}")
    if max(h, w) > MAX_ASPECT * min(h, w):
        raise InputError(f"{where}: size {w}x{h} pixels (width x height), an aspect ratio of "
                         f"{max(h, w) / min(h, w):.4g}:1; expected at most {MAX_ASPECT}:1")
    if h * w > MAX_PIXELS:
        raise InputError(f"{where}: size {w}x{h} pixels (width x height), {h * w} pixels in all; "
                         f"expected at most {MAX_PIXELS} ({MAX_PIXELS / 1e6:g} megapixels)")
    return image


def preprocess(image: np.ndarray, size: int = 224, rgb: bool = False) -> np.ndarray:
    """The paper's preprocessing of one image, equal to blobFromImage then ImageNet mean/std.

    blobFromImage scales the short side to ``size`` (OpenCV's bilinear resize of uint8, fixed
    point) and keeps the centre ``size`` x ``size``; channels go to RGB, values to [0, 1], then
    (x - mean) / std. Here the crop comes first: only the kept square is interpolated (see
    :func:`resize_crop`), so the cost is bounded by the output whatever the image's size, and the
    pixels are the same, bit for bit.

    Args:
      image: (H, W, 3) uint8, BGR (or RGB when ``rgb``), at most ``MAX_ASPECT``:1.
      size: S, the side of the model's input.
      rgb: the image is already RGB.

    Returns:
      (3, S, S) float32, channels R, G, B.
    """
    check_image(image)
    if image.shape[:2] != (size, size):
        image = resize_crop(image, size)
    if not rgb:
        image = image[..., ::-1]
    x = image.astype(np.float32) * np.float32(1.0 / 255.0)
    x = (x - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1))


_COEF_BITS = 11  # OpenCV's INTER_RESIZE_COEF_BITS: bilinear weights in units of 1/2048


def _linear_taps(n_src: int, factor: np.float32, start: int, count: int, clamp: bool):
    """Source taps and fixed-point weights of output pixels start .. start+count-1 along one axis,
    as OpenCV's resize computes them for the scale ``factor``.

    OpenCV maps output pixel d to x = (float)((d + 0.5) / factor - 0.5) (in double, rounded to
    float), takes s = floor(x), and weights the taps s, s+1 by round((1 - f) * 2048), round(f * 2048)
    with f = x - s (float arithmetic). Along x (``clamp``) a tap beyond the image is pinned with
    f = 0; along y the weights stay and the rows are clipped to the image.

    Returns:
      (s0, s1, w0, w1): int64 taps clipped to [0, n_src - 1] and int32 weights, each (count,).
    """
    scale = 1.0 / float(factor)
    x = ((np.arange(start, start + count, dtype=np.float64) + 0.5) * scale - 0.5).astype(np.float32)
    s = np.floor(x)
    f = (x - s).astype(np.float32)
    s = s.astype(np.int64)
    if clamp:
        pinned = (s < 0) | (s >= n_src - 1)
        f[pinned] = 0.0
        s = np.clip(s, 0, n_src - 1)
    one = np.float32(1 << _COEF_BITS)
    w0 = np.rint((np.float32(1.0) - f) * one).astype(np.int32)
    w1 = np.rint(f * one).astype(np.int32)
    return np.clip(s, 0, n_src - 1), np.clip(s + 1, 0, n_src - 1), w0, w1


def resize_crop(image: np.ndarray, size: int) -> np.ndarray:
    """The centre ``size`` x ``size`` of the image with its short side scaled to ``size``.

    Bit for bit what ``cv2.resize(image, (0, 0), fx=f, fy=f, interpolation=cv2.INTER_LINEAR)``
    followed by the centre crop gives (blobFromImage's ``crop=True``), with f = max(size / W,
    size / H) in float32, but crop first: only the kept pixels are interpolated, from at most
    2 x size source rows and columns, with OpenCV's fixed-point arithmetic (11-bit weights, a
    horizontal pass into int32, then ((w0 * (a >> 4)) >> 16) + ((w1 * (b >> 4)) >> 16) + 2) >> 2).
    Time and memory are O(size^2) whatever the image's size (resizing first costs O(size^2 x the
    aspect ratio): 650 MB for a 1 x 4000 image).

    Args:
      image: (H, W, C) uint8.
      size: S, the side of the output.

    Returns:
      (S, S, C) uint8.
    """
    h, w, c = image.shape
    factor = max(np.float32(size) / np.float32(w), np.float32(size) / np.float32(h))
    # the resized size OpenCV computes (round half to even of W * f), and blobFromImage's crop origin
    x0 = (int(np.rint(w * float(factor))) - size) // 2
    y0 = (int(np.rint(h * float(factor))) - size) // 2
    xs0, xs1, a0, a1 = _linear_taps(w, factor, x0, size, clamp=True)
    ys0, ys1, b0, b1 = _linear_taps(h, factor, y0, size, clamp=False)
    # crop: the source window that the kept square reads (a view), then the pixels its taps read,
    # as (rows, taps x channels): taps s0 of the S columns, then taps s1
    top, left = int(ys0[0]), int(xs0[0])
    window = image[top : int(ys1[-1]) + 1, left : int(xs1[-1]) + 1]
    rows, which = np.unique(np.concatenate([ys0, ys1]) - top, return_inverse=True)
    if window.strides[1:] == (c, 1):  # pixels contiguous along a row (cv2.imread, crops): a 2-D view
        flat = np.lib.stride_tricks.as_strided(window, (window.shape[0], window.shape[1] * c),
                                               (window.strides[0], 1), writeable=False)
        channel = np.arange(c)
        taps = np.concatenate([((xs0 - left) * c)[:, None] + channel, ((xs1 - left) * c)[:, None] + channel]).ravel()
        if rows.size * flat.shape[1] <= 8 * taps.size * size:
            picked = flat[rows][:, taps]  # two cheap gathers
        else:
            picked = flat[rows[:, None], taps]  # a wide window (a large downscale): only the taps
    else:
        picked = window[rows[:, None], np.concatenate([xs0, xs1]) - left].reshape(rows.size, -1)
    # resize: the horizontal pass, only on the rows that the kept output rows read, then the vertical
    band = picked[:, : size * c].astype(np.int32) * np.repeat(a0, c)
    band += picked[:, size * c :].astype(np.int32) * np.repeat(a1, c)
    band = np.right_shift(band, np.int32(4))
    out = np.right_shift(band[which[:size]] * b0[:, None], np.int32(16))
    out += np.right_shift(band[which[size:]] * b1[:, None], np.int32(16))
    out += np.int32(2)
    return np.right_shift(out, np.int32(2)).astype(np.uint8).reshape(size, size, c)
