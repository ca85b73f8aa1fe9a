"""Look at the room first: the person's mask from the difference with the empty scene, and a tight,
square, scale-normalised crop of them for F.

At the start of a session the robot takes a picture of the room with nobody in it (the
*background*). In every later image, the pixels that differ from it by more than a threshold are
the people in view. A closing joins one figure's parts (a thin forearm, the gap at a bent elbow)
and the connected figures are found; the **largest** figure is the examiner (the one who stands
in front of the robot to copy it; a bystander beside or behind is smaller in the image). Its
bounding box, grown by a margin on every side and made square about its centre, is resampled to
F's input size, so that F sees the person at one scale wherever they stand and however far away.
With ``blank`` the pixels outside the examiner's mask are set to the ImageNet mean colour, which
F's normalisation maps to zero: the room, and any bystander standing apart, leave the crop.

Options measured and not taken by default (README, "Invariant keys"): parting touching people
(``split``), a square fixed to the torso instead of the box (``anchor="torso"``), grey levels
(``gray``).

Everything here is robot-agnostic: images in, images and masks out (OpenCV does the morphology,
the labelling and the resampling). The cost is bounded by the input image and the crop's size.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from oneshot.errors import InputError, NobodyInView
from oneshot.figures import join_parts, off_the_floor, part_by_colour, split_figure

PERSON_CODE = ("person.py", "figures.py", "colours.py", "augment.py")
"""The files of the code that finds and cuts the person (:func:`code_digest`)."""

IMAGENET_MEAN_BGR = (104, 116, 124)
"""The ImageNet mean colour (0.485, 0.456, 0.406) x 255 as BGR uint8: zero after F's normalisation."""


@dataclasses.dataclass(frozen=True)
class CropConfig:
    """How the person is found and cropped.

    Attributes:
      threshold: a pixel is changed when some channel differs from the background by more than this
        (0..255).
      weak: hysteresis (0: off): a pixel that differs by more than ``weak`` (< ``threshold``) is
        changed too where it touches changed pixels (8-connected through such pixels): a shirt of
        the wall's colour differs from the wall by its shading only. Set it above the camera's noise.
      close: side [px] of the closing that joins one figure's parts before the figures are labelled.
      margin: the box grows by this fraction of its longer side on every side.
      size: the crop's side [px] (F's input size).
      blank: set the pixels outside the examiner's mask to ``fill``.
      fill: BGR colour of blanked and out-of-image pixels.
      min_fraction: an image whose examiner covers less than this fraction of its pixels has
        nobody in view (ACQUIRE refuses it).
      split: the depth, as a fraction of the figure's greatest, that parts two touching people
        (:func:`split_figure`); 0 keeps touching people as one figure.
      part_colours: where the figure holds two bodies, part them by colour models of both
        (:func:`oneshot.figures.part_by_colour`, after the examiner's colours), GrabCut started as
        this names ("nearest" or "figure"; "": off). Measured on validation conditions and not
        taken into the crop view (README, "What finding the person costs").
      floor_pieces: leave out of the examiner's joined parts the pieces on the floor beside their
        legs (:func:`oneshot.figures.off_the_floor`: a hidden bystander's shoes).
      split_front: the parted examiner is the body that reaches lowest in the image (the person
        nearest the robot; a bystander stands behind), not the largest body. Measured on
        validation conditions and not taken into the crop view (README, "What finding the person costs").
      gray: give F the crop in grey levels (the same grey in every channel), dropping the colours
        of clothes, skin and hair.
      anchor: "torso" (:func:`torso_box`: the crop is fixed to the body, its side ``torso_sides``
        torso widths, whatever the arms do and also when the legs leave the frame) or "box" (the
        figure's bounding box grown by ``margin``, :func:`square_box`).
      torso_sides: the side of a torso-anchored crop in torso widths.
      join: the reach [px] within which thin figures (limbs) join the examiner, and whether the
        examiner's parts are joined at all (:func:`join_parts`; 0: the largest figure alone).
      colours: with the examiner's colours known (:func:`oneshot.colours.examiner_colours`), keep
        only the figure's pixels whose hue and saturation (and lightness, with ``value_bins``) are
        at least this likely under them (0..1 of the most likely; 0: colours unused), then the
        largest figure of those; a bystander in other clothes leaves it. Where under
        ``colour_share`` of the figure, or under ``min_fraction`` of the image, keeps the colours
        (the examiner changed clothes, or the light moved them), the figure stays as it is.
      colour_share: see ``colours``.
      colours_from: where the examiner's colours come from: "picture", a picture of them alone
        (passed to :func:`person_mask`), or "front", the image itself: the figure's pixels in the
        columns of the body that reaches lowest in the image, the person nearest the robot
        (:func:`oneshot.colours.front_colours`; no picture needed, so the live system can run it),
        where the cut takes a body away (:func:`oneshot.colours.takes_a_body`).
      regrow: [px] the examiner's figure of their own colours grows back by this much inside the
        changed pixels (their shadows and the colours the light moved; 0: their colours only).
      value_bins: the examiner's colours also by lightness, in this many bins of HSV's value
        (0: hue and saturation only; greys of any lightness then look alike).
    """

    threshold: int = 24
    weak: int = 0
    close: int = 7
    margin: float = 0.08
    size: int = 224
    blank: bool = True
    fill: tuple[int, int, int] = IMAGENET_MEAN_BGR
    min_fraction: float = 0.01
    split: float = 0.0
    split_front: bool = False
    part_colours: str = ""
    floor_pieces: bool = False
    gray: bool = False
    anchor: str = "box"
    torso_sides: float = 5.0
    join: int = 21
    colours: float = 0.0
    regrow: int = 0
    colour_share: float = 0.5
    value_bins: int = 0
    colours_from: str = "picture"

    def __post_init__(self):
        if not 0 <= self.threshold < 255:
            raise InputError(f"crop threshold {self.threshold}: expected an integer in 0..254")
        if not (isinstance(self.weak, int) and 0 <= self.weak < max(self.threshold, 1)):
            raise InputError(f"crop weak {self.weak!r}: expected an integer in 0..{self.threshold - 1} (below the "
                             f"threshold {self.threshold}; 0: off)")
        if self.close < 1 or self.size < 16 or not 0.0 <= self.margin <= 1.0:
            raise InputError(f"crop settings close={self.close}, size={self.size}, margin={self.margin}: "
                             "expected close >= 1, size >= 16 and margin in 0..1")
        if self.anchor not in ("torso", "box") or not 1.0 <= self.torso_sides <= 20.0:
            raise InputError(f"crop anchor {self.anchor!r}, torso_sides {self.torso_sides}: expected "
                             "'torso' or 'box', and 1..20 torso widths")
        if not 0 <= self.join <= 200:
            raise InputError(f"crop join {self.join}: expected a reach of 0..200 pixels")
        if not 0.0 <= self.colours < 1.0 or not 0 <= self.regrow <= 100 or not 0.0 <= self.colour_share <= 1.0:
            raise InputError(f"crop colours {self.colours}, regrow {self.regrow}, colour_share {self.colour_share}: "
                             "expected a likelihood in 0..1 (0: off), 0..100 pixels and a share in 0..1")
        if not (isinstance(self.value_bins, int) and 0 <= self.value_bins <= 64):
            raise InputError(f"crop value_bins {self.value_bins!r}: expected an integer in 0..64 (0: hue and saturation only)")
        if self.part_colours not in ("", "nearest", "figure"):
            raise InputError(f"crop part_colours {self.part_colours!r}: expected 'nearest', 'figure' or '' (off)")
        if self.colours_from not in ("picture", "front"):
            raise InputError(f"crop colours_from {self.colours_from!r}: expected 'picture' or 'front'")
        if not 0.0 < self.min_fraction < 1.0:
            raise InputError(f"crop min_fraction {self.min_fraction}: expected a fraction in (0, 1)")

    def describe(self) -> str:
        """A short stable text of the settings (names caches of cropped features)."""
        return (f"crop(t{self.threshold}{f'w{self.weak}' if self.weak else ''},c{self.close},m{self.margin:g},s{self.size},"
                f"{'blank' if self.blank else 'keep'},{'-'.join(map(str, self.fill))},f{self.min_fraction:g},"
                f"p{self.split:g}{'f' if self.split and self.split_front else ''}{f',gc-{self.part_colours}' if self.part_colours else ''}{',floor' if self.floor_pieces else ''}{',gray' if self.gray else ''},{self.anchor}{self.torso_sides:g}"
                f"{f',j{self.join}' if self.join else ''}"
                f"{f',col{self.colours:g}r{self.regrow}s{self.colour_share:g}' if self.colours else ''}"
                f"{f'v{self.value_bins}' if self.colours and self.value_bins else ''}"
                f"{',front' if self.colours and self.colours_from == 'front' else ''})")


@dataclasses.dataclass(frozen=True)
class PersonCrop:
    """One image's crop: ``image`` (S, S, 3) uint8 BGR, ``mask`` (S, S) float32 in [0, 1] (the
    examiner's mask resampled like the image), ``box`` (x0, y0, side) in the source image [px] and
    ``figures``, how many figures were in view."""

    image: np.ndarray
    mask: np.ndarray
    box: tuple[float, float, float]
    figures: int


def code_digest() -> str:
    """Hash of the code that finds and cuts the person (:data:`PERSON_CODE`): it names the cached
    features of every view that finds the person, so none made by other code is reused."""
    import hashlib
    from pathlib import Path

    return hashlib.sha256(b"".join(f.encode() + (Path(__file__).parent / f).read_bytes()
                                   for f in PERSON_CODE)).hexdigest()[:16]


def check_background(background: object, image: np.ndarray, where: str = "background") -> np.ndarray:
    """The background picture as (H, W, 3) uint8, the image's size; InputError otherwise."""
    if not isinstance(background, np.ndarray) or background.dtype != np.uint8 or background.ndim != 3 \
            or background.shape[2] != 3:
        got = background.shape if isinstance(background, np.ndarray) else type(background).__name__
        raise InputError(f"{where}: got {got}; expected an (H, W, 3) uint8 picture of the empty room")
    if background.shape != image.shape:
        raise InputError(f"{where}: size {background.shape[1]}x{background.shape[0]} differs from the "
                         f"image's {image.shape[1]}x{image.shape[0]}; take it with the same camera and size")
    return background


def changed_mask(image: np.ndarray, background: np.ndarray, config: CropConfig = CropConfig()) -> np.ndarray:
    """(H, W) bool: the pixels of ``image`` that differ from the empty room ``background`` by more
    than ``config.threshold`` in some channel (everyone in view, before the figures are told apart),
    and with ``config.weak`` those by more than it in the same 8-connected regions."""
    diff = np.abs(image.astype(np.int16) - background.astype(np.int16)).max(axis=-1)
    strong = diff > config.threshold
    if not config.weak:
        return strong
    n, regions = cv2.connectedComponents((diff > config.weak).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[regions[strong]] = True
    keep[0] = False
    return keep[regions]


def person_mask(image: np.ndarray, background: np.ndarray, config: CropConfig = CropConfig(),
                where: str = "image", colours: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The examiner's mask: the largest figure that differs from the empty room (of the examiner's
    own colours, where ``config.colours`` asks).

    Args:
      image: (H, W, 3) uint8, what the robot sees.
      background: (H, W, 3) uint8, the same view with nobody in it.
      config: the crop's settings.
      where: names the image in errors.
      colours: the examiner's colours (:func:`oneshot.colours.examiner_colours`); needed when
        ``config.colours`` takes them from a picture (``colours_from="picture"``), unused otherwise.

    Returns:
      ((H, W) bool mask of the largest figure, the number of figures in view).

    Raises:
      InputError: the background is not a picture of the image's size, nobody is in view, or the
        crop uses colours and none are given.
    """
    check_background(background, image)
    if config.colours and config.colours_from == "picture" and colours is None:
        raise InputError(f"{where}: the crop keeps the examiner's colours (colours = {config.colours:g}); "
                         "expected their colours from a picture of them alone (oneshot.colours.examiner_colours)")
    changed = changed_mask(image, background, config).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (config.close, config.close))
    mask, figures = _figure(cv2.morphologyEx(changed, cv2.MORPH_CLOSE, kernel), config, where)
    if config.colours and config.colours_from == "front":
        from oneshot.colours import figure_depth, front_colours, takes_a_body

        depth = figure_depth(mask)  # made once for both
        cut = _own_colours(mask, image, front_colours(image, mask, config.value_bins, depth), config, kernel)
        mask = cut if takes_a_body(mask, cut, depth) else mask
    elif config.colours:
        mask = _own_colours(mask, image, colours, config, kernel)
    if config.part_colours:
        from oneshot.colours import figure_depth

        mask = part_by_colour(image, mask, figure_depth(mask), config.part_colours)
    if config.split > 0:
        mask, parted = split_figure(mask, config.split, config.split_front)
        figures += parted
    return mask, figures


def _figure(closed: np.ndarray, config: CropConfig, where: str) -> tuple[np.ndarray, int]:
    """The largest figure of the closed changed pixels with its parts joined, and the figures in view."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(closed, connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    need = config.min_fraction * closed.shape[0] * closed.shape[1]
    if n < 2 or areas.max() < need:
        biggest = 0.0 if n < 2 else 100.0 * areas.max() / (closed.shape[0] * closed.shape[1])
        raise NobodyInView(f"{where}: nobody in view (the largest figure that differs from the empty room "
                         f"covers {biggest:.2f}% of the image; expected >= {100 * config.min_fraction:g}%)")
    big = 1 + int(np.argmax(areas))
    parts = join_parts(closed, labels, stats, big, config.join, need / 10) if config.join else np.array([big])
    if config.floor_pieces and len(parts) > 1:
        parts = off_the_floor(labels, parts, stats)
    figures = int(np.sum(areas >= need)) - int(np.sum(areas[parts[1:] - 1] >= need))
    return np.isin(labels, parts), figures


def _own_colours(mask: np.ndarray, image: np.ndarray, colours: np.ndarray, config: CropConfig,
                 kernel: np.ndarray) -> np.ndarray:
    """The largest figure of the mask's pixels in the examiner's own colours (``config.colours``),
    grown back by ``config.regrow`` inside the mask; the mask as it is where under
    ``config.colour_share`` of it has those colours (new clothes: no cue) or that figure covers under
    ``config.min_fraction`` of the image (the light moved the colours)."""
    from oneshot.colours import colour_likelihood

    own = (mask & (colour_likelihood(image, colours) >= config.colours)).astype(np.uint8)
    if np.count_nonzero(own) < config.colour_share * np.count_nonzero(mask):
        return mask
    try:
        mine, _ = _figure(cv2.morphologyEx(own, cv2.MORPH_CLOSE, kernel), config, "")
    except InputError:
        return mask
    if not config.regrow:
        return mask & mine
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * config.regrow + 1,) * 2)
    return mask & cv2.dilate(mine.astype(np.uint8), grow).astype(bool)


def square_box(mask: np.ndarray, margin: float) -> tuple[float, float, float]:
    """(x0, y0, side) [px]: the mask's bounding box grown by ``margin`` x its longer side on every
    side and made square about its centre (it may reach beyond the image)."""
    ys, xs = np.nonzero(mask)
    x_lo, x_hi, y_lo, y_hi = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    side = max(x_hi - x_lo, y_hi - y_lo) * (1.0 + 2.0 * margin)
    return (float((x_lo + x_hi) / 2 - side / 2), float((y_lo + y_hi) / 2 - side / 2), float(side))


def torso_box(mask: np.ndarray, config: CropConfig) -> tuple[float, float, float]:
    """(x0, y0, side) [px] of a square fixed to the person's torso.

    The torso is the thickest part of a person: the largest disc inside the mask (the maximum m of
    its distance transform) lies in the chest, whatever the arms do, and also when the legs leave
    the frame. The torso's width is w = 2 m, its centre the centroid of the pixels at least 0.85 m
    deep. The square has side ``torso_sides`` x w and is centred half a torso width above that
    centre, so raised and lowered arms both fit.
    """
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    depth = float(dist.max())
    ys, xs = np.nonzero(dist >= 0.85 * depth)
    w = 2.0 * depth
    cx, cy = float(xs.mean()), float(ys.mean()) - 0.5 * w
    side = config.torso_sides * w
    return (cx - side / 2, cy - side / 2, side)


def person_crop(image: np.ndarray, background: np.ndarray, config: CropConfig = CropConfig(),
                where: str = "image", colours: np.ndarray | None = None) -> PersonCrop:
    """The examiner's square crop at ``config.size`` (see the module docstring); ``colours`` as for
    :func:`person_mask`.

    Raises:
      InputError: as :func:`person_mask`.
    """
    mask, figures = person_mask(image, background, config, where, colours)
    return crop_from_mask(image, mask, config, figures)


def crop_from_mask(image: np.ndarray, mask: np.ndarray, config: CropConfig = CropConfig(), figures: int = 1) -> PersonCrop:
    """The square crop of ``image`` around the figure of a (H, W) bool ``mask`` (however it was
    found: against the empty room, or a body's own silhouette), framed, blanked and resampled as
    :func:`person_crop` does."""
    x0, y0, side = torso_box(mask, config) if config.anchor == "torso" else square_box(mask, config.margin)
    s = config.size / side
    warp = np.array([[s, 0.0, -x0 * s], [0.0, s, -y0 * s]], np.float64)
    source = image
    if config.gray:
        source = np.repeat(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)[..., None], 3, axis=-1)
    if config.blank:
        source = np.where(mask[..., None], source, np.asarray(config.fill, np.uint8))
    crop = cv2.warpAffine(source, warp, (config.size, config.size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(int(c) for c in config.fill))
    m = cv2.warpAffine(mask.astype(np.float32), warp, (config.size, config.size), flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return PersonCrop(crop, np.clip(m, 0.0, 1.0), (x0, y0, side), figures)


def person_crops(images, backgrounds, config: CropConfig = CropConfig(),
                 where: str = "image", colours: np.ndarray | None = None) -> list[PersonCrop]:
    """:func:`person_crop` of each image, with one background for all or one each (and the
    examiner's ``colours``, where the crop keeps them)."""
    images = list(images)
    if isinstance(backgrounds, np.ndarray) and backgrounds.ndim == 3:
        backgrounds = [backgrounds] * len(images)
    backgrounds = list(backgrounds)
    if len(backgrounds) != len(images):
        raise InputError(f"backgrounds: got {len(backgrounds)} for {len(images)} images; expected one, or one each")
    return [person_crop(im, bg, config, f"{where} {i}", colours) for i, (im, bg) in enumerate(zip(images, backgrounds))]
