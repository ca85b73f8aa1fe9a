"""What F looks at: the whole eye image (the paper's view), or the examiner's crop found against the
picture of the empty room (``oneshot.person``), and the feature heads on each.

A head of the whole image is a pool grid g (0 = the CLS token) or (g, relative), as
``Extractor.heads`` takes it. A head of the crop is a :class:`CropHead`: the same heads on F's
tokens of the crop, or (``masked``) the patch tokens pooled over the examiner's mask only, on a grid
fixed to the crop (``oneshot.extractor.heads.masked_head``). Every head of a view comes from one
run of F on that view; the two views cost one run each.
"""

from __future__ import annotations

import dataclasses
import math
import threading

import numpy as np

from oneshot.errors import InputError
from oneshot.extractor.heads import head, masked_head, patch_weights
from oneshot.augment import AugmentConfig, augment_crop
from oneshot.person import CropConfig, code_digest, person_crops


@dataclasses.dataclass(frozen=True, repr=False)
class CropHead:
    """A head on F's tokens of the examiner's crop: pool grid g (0 = CLS), ``relative`` (minus the
    mean patch token, over the mask when ``masked``), ``masked`` (pooled over the mask only),
    ``colours`` (the crop of :data:`CROP_COLOURS`: the figure cut to the examiner's own colours)."""

    pool: int
    relative: bool = False
    masked: bool = False
    colours: bool = False

    def __repr__(self) -> str:  # names cached pools: ``colours`` only where it is on, as before it existed
        more = ", colours=True" if self.colours else ""
        return f"CropHead(pool={self.pool}, relative={self.relative}, masked={self.masked}{more})"


CROP = CropConfig(weak=12, colours=0.1, colour_share=0.5, colours_from="front")
"""The crop of every crop head: the examiner (the largest figure that differs from the empty room,
with pixels over 12 that touch it; cut to the colours of its front person, the one reaching lowest
in the image, where half the figure has them: ``oneshot.colours.front_colours``), its box grown by
8% and made square, room and bystanders blanked to the ImageNet mean. Validation probes (README,
"Invariant keys") dropped the torso anchor, parting people and grey levels, took the front colours
in version 4 (crowd 10.96 -> 6.15%), the weak threshold in version 5 (wall-coloured shirts 7.55 -> 6.00%)."""

CROP_COLOURS = dataclasses.replace(CROP, colours_from="picture")
"""The crop with the examiner's colours from a picture of them alone (:func:`reference_colours`):
the pixels at least 0.1 as likely as their most frequent colour, where half of the figure has them.
Chosen on validation conditions (``scripts/probe_crops.py``, README "Invariant keys"): six settings
(share 0.6), then the share from 0.6, 0.5, 0.4 (version 3: 0.5 and 0.4 tied, the nearer one kept)."""

COLOUR_HEADS = {"crop_colours_pool4_relative": CropHead(4, True, colours=True)}
"""Heads of the colour crop's view (``BenchmarkSpec.colours``)."""

CROP_HEADS = {"crop_pool4_relative": CropHead(4, True), "crop_pool8_relative": CropHead(8, True)}
"""Heads of the crop view: the patch tokens minus their mean on a 4x4 and (since version 6) an 8x8
grid. The validation probe put the 8x8 grid ahead of the 4x4 in every crop it measured (README,
"Invariant keys"), at 4x the key size; the CLS token, a 2x2 grid and pooling over the mask did worse."""


@dataclasses.dataclass(frozen=True)
class PoseHead:
    """A key with no F at all: the person's arm landmarks, found by BlazePose (``oneshot.pose``) in
    the examiner's square against the empty room (the crop's look-first picture).

    ``kind``: "dirs", the unit directions of both upper arms and forearms in the person's own frame
    from the model's 3-D world landmarks (12 numbers: right then left arm, upper arm then forearm,
    forward/left/up); "xy", the image points of both shoulders, elbows and wrists minus the shoulders'
    midpoint, over the shoulder width (12 numbers). Nobody found: all zeros (the memory then answers
    near the mean of its values)."""

    kind: str
    colours: bool = False  # the examiner alone: other figures' pixels painted over with the empty room's

    def __post_init__(self):
        if self.kind not in ("dirs", "xy"):
            raise InputError(f"pose head kind {self.kind!r}: expected 'dirs' or 'xy'")

    def __repr__(self) -> str:  # the text of the pools' cache keys: the same as before ``colours``
        return f"PoseHead(kind={self.kind!r}" + (", colours=True)" if self.colours else ")")


POSE_HEADS = {"pose_dirs": PoseHead("dirs"), "pose_xy": PoseHead("xy")}
"""Heads of the pose view (``BenchmarkSpec.pose``). ``pose_dirs`` also feeds the peer: the same
directions retargeted onto the robot's joints (``robots.examiner.retarget``), with no memory."""


@dataclasses.dataclass(frozen=True)
class Flipped:
    """A head (of the whole image or a :class:`CropHead`) on the view mirrored left to right: F of
    what the robot would see were the scene its mirror image. With the arms exchanged in the pose
    (``robots.icub.kinematics.mirror_pose``), one taught image gives a second pair (the mirrored
    view, the mirrored pose) for free; ``eval.pools.with_mirrored`` makes the games that use them."""

    of: object


MIRRORED = "_mirrored"
"""Suffix of a head's mirrored twin: F of the taught images mirrored left to right, for the games
that teach each pair twice (``eval.pools.with_mirrored``)."""


def mirrored_heads(heads: dict) -> dict:
    """{name + MIRRORED: Flipped(head)} of every head."""
    return {f"{h}{MIRRORED}": Flipped(s) for h, s in heads.items()}


@dataclasses.dataclass(frozen=True)
class Augmented:
    """A crop head on copy ``copy`` of the augmented copies of the examiner's crop
    (``oneshot.augment``: the person's colours, build and place changed): one example, several
    keys, each stored with the taught value (``eval.pools.with_taught_copies``)."""

    of: CropHead
    copy: int
    config: AugmentConfig

    def __post_init__(self):
        if not isinstance(self.of, CropHead) or not 0 <= self.copy < self.config.copies:
            raise InputError(f"augmented head of {self.of!r}, copy {self.copy}: expected a crop head and a copy "
                             f"in 0..{self.config.copies - 1}")


AUGMENTED = "_aug"
"""Infix of a head's augmented copies: ``{head}_aug{j}``, F of copy j of the taught images' crops."""


def augmented_heads(heads: dict, config: AugmentConfig) -> dict:
    """{name + AUGMENTED + j: Augmented(head, j, config)} of every crop head, for each copy j."""
    return {f"{h}{AUGMENTED}{j}": Augmented(s, j, config) for h, s in heads.items() if isinstance(s, CropHead)
            for j in range(config.copies)}


def augmented_of(name: str) -> tuple[str, int] | None:
    """(the head, the copy) of an augmented copy's head name, or None for any other head."""
    head, sep, j = name.rpartition(AUGMENTED)
    return (head, int(j)) if sep and head and j.isdigit() else None


def head_plan(plan, spec) -> tuple:
    """The sections (``eval.pools.Section``) of one head's features in a pool of sections ``plan``: a
    :class:`Flipped` or :class:`Augmented` head holds the teach candidates at ``same`` only (what
    ACQUIRE sees), every other head the whole plan."""
    if not isinstance(spec, (Flipped, Augmented)):
        return tuple(plan)
    return tuple(dataclasses.replace(s, levels=("same",) if s.name == "teach" else ()) for s in plan)


def is_crop(spec) -> bool:
    return isinstance(spec.of if isinstance(spec, (Flipped, Augmented)) else spec, CropHead)


def view_of(spec) -> str:
    """The view a head reads: "full", "crop", "crop_colours", "pose", one of the first three
    mirrored ("..._flip"), or a crop's augmented copies ("..._aug")."""
    if isinstance(spec, PoseHead):
        return "pose_colours" if spec.colours else "pose"
    if isinstance(spec, Augmented):
        return view_of(spec.of) + "_aug"
    inner = spec.of if isinstance(spec, Flipped) else spec
    view = ("crop_colours" if inner.colours else "crop") if is_crop(inner) else "full"
    return view + ("_flip" if isinstance(spec, Flipped) else "")


VIEWS = ("full", "crop", "crop_colours", "pose", "pose_colours", "full_flip", "crop_flip", "crop_colours_flip",
         "crop_aug", "crop_colours_aug")


def split_views(heads: dict) -> dict[str, dict]:
    """{view: its heads} (:func:`view_of`), in the order full, crop, then the mirrored views; views
    without heads left out. Each view is one run of F and one cache file."""
    out = {v: {n: s for n, s in heads.items() if view_of(s) == v} for v in VIEWS}
    return {v: h for v, h in out.items() if h}


def load_by_view(heads: dict, load_view) -> tuple[dict, object, dict]:
    """Pools of ``heads``, each view's from ``load_view(view_heads, keep)`` (keep: whether this view
    keeps the images; the first does): ({head: pool} in the order of ``heads``, the first view's
    kept images, {"render_s", "features_s" and any other seconds summed, "cached": every view was
    cached})."""
    pools, kept, seconds, cached = {}, None, {"render_s": 0.0, "features_s": 0.0}, True
    for vheads in split_views(heads).values():
        p, k, s = load_view(vheads, kept is None)
        pools.update(p)
        kept = k if kept is None else kept
        cached = cached and s["cached"]
        seconds = {n: seconds.get(n, 0.0) + s.get(n, 0.0) for n in {**seconds, **s} if n != "cached"}
    return {h: pools[h] for h in heads}, kept, {**seconds, "cached": cached}


def crop_features(extractor, images, empty: np.ndarray, heads: dict, crop: CropConfig = CROP,
                  where: str = "image", colours: np.ndarray | None = None,
                  crops: list | None = None) -> dict[str, np.ndarray]:
    """{name: (N, n) float32} of crop heads, from one run of F on the examiner's crops.

    Args:
      extractor: F (``oneshot.extractor.Extractor``).
      images: (N, H, W, 3) uint8 BGR eye images.
      empty: (H, W, 3) uint8, the same view with nobody in it.
      heads: {name: CropHead}.
      crop: how the examiner is found and cropped.
      where: names the images in errors.
      colours: the examiner's colours (``oneshot.colours.examiner_colours``), where ``crop`` keeps them.

      crops: the crops :func:`oneshot.person.person_crops` gives for these arguments, where they were
        found already (:func:`find_crops`, in a render worker); None: found here.

    Raises:
      InputError: nobody in view in some image, or a background of another size.
    """
    return crop_heads(extractor, person_crops(images, empty, crop, where, colours) if crops is None else crops, heads)


def crop_heads(extractor, crops, heads: dict) -> dict[str, np.ndarray]:
    """{name: (N, n) float32} of crop heads from one run of F on ``crops`` (``oneshot.person.PersonCrop``)."""
    tokens = extractor.tokens(np.stack([c.image for c in crops]))
    weights = None
    out = {}
    for name, spec in heads.items():
        if spec.masked:
            if weights is None:
                side = math.isqrt(tokens.shape[1] - 1)
                weights = patch_weights(np.stack([c.mask for c in crops]), side)
            out[name] = masked_head(tokens, weights, spec.pool, spec.relative)
        else:
            out[name] = head(tokens, spec.pool, spec.relative)
    return out


def features(extractor, images, empty: np.ndarray, heads: dict, where: str = "image",
             colours: np.ndarray | None = None, found: dict | None = None) -> dict[str, np.ndarray]:
    """{name: (N, n) float32} of any heads: the whole-image ones from one run of F on the images,
    the crop ones from one run on the crops, :class:`Flipped` ones the same on the mirrored
    images (the crop found in the mirrored image is the crop of the image, mirrored), and
    :class:`Augmented` ones from one run on each copy of the crops. ``colours``: the examiner's
    colours, for the heads of the colour crop. ``found``: the examiner's crops found already
    (:func:`find_crops` of the same arguments; the render workers find them beside the rendering),
    else found here."""
    views, found = split_views(heads), found or {}
    out = {}
    mirrored = {n: s.of for v in VIEWS if v.endswith("_flip") for n, s in views.get(v, {}).items()}
    if mirrored:  # the same heads on the mirrored images and empty room
        out.update(features(extractor, np.asarray(images)[:, :, ::-1], np.asarray(empty)[:, ::-1], mirrored, where,
                            colours, found.get("flipped")))
    if "full" in views:
        got = extractor.heads(list(images), list(views["full"].values()))
        out.update({n: np.asarray(got[s], np.float32) for n, s in views["full"].items()})
    if "crop" in views:
        out.update(crop_features(extractor, images, empty, views["crop"], CROP, where, crops=found.get("crop")))
    if "crop_colours" in views:
        out.update(crop_features(extractor, images, empty, views["crop_colours"], CROP_COLOURS, where, colours,
                                 found.get("crop_colours")))
    for v, crop in (("crop_aug", CROP), ("crop_colours_aug", CROP_COLOURS)):
        if v in views:
            out.update(augmented_features(extractor, images, empty, views[v], crop, where,
                                          colours if crop.colours_from == "picture" else None, found.get(v[:-4])))
    if "pose" in views:
        out.update(pose_features(images, empty, views["pose"]))
    if "pose_colours" in views:
        out.update(pose_features(images, empty, views["pose_colours"], colours))
    return {n: out[n] for n in heads}


def find_crops(images, empty: np.ndarray, heads: dict, where: str = "image",
               colours: np.ndarray | None = None) -> dict:
    """The examiner's crops that :func:`features` of these arguments would find, as its ``found``:
    {"crop" / "crop_colours": [PersonCrop], "flipped": the same of the mirrored images}, each only
    where a head reads it. Finding them costs more on the host than F on a GPU (about 8 and 11 ms an
    image on one core), so the render workers find them beside the rendering. An error (nobody in
    view) leaves that crop out: :func:`features` then finds it itself and raises the error in its
    place, as the serial path does."""
    views = split_views(heads)
    out = {}
    mirrored = {n: s.of for v in VIEWS if v.endswith("_flip") for n, s in views.get(v, {}).items()}
    if mirrored:
        out["flipped"] = find_crops(np.asarray(images)[:, :, ::-1], np.asarray(empty)[:, ::-1], mirrored, where,
                                    colours)
    for name, crop in (("crop", CROP), ("crop_colours", CROP_COLOURS)):
        if name in views or f"{name}_aug" in views:
            try:
                out[name] = person_crops(images, empty, crop, where, colours if crop.colours_from == "picture" else None)
            except InputError:
                pass
    return out


def augmented_features(extractor, images, empty: np.ndarray, heads: dict, crop: CropConfig = CROP,
                       where: str = "image", colours: np.ndarray | None = None,
                       crops: list | None = None) -> dict[str, np.ndarray]:
    """{name: (N, n) float32} of :class:`Augmented` heads (one config for all): the examiner's
    crops found once (or given: ``crops``, as :func:`crop_features` takes them), then one run of F
    on each copy of them (``oneshot.augment.augment_crop``)."""
    configs = {s.config for s in heads.values()}
    if len(configs) != 1:
        raise InputError(f"augmented heads: expected one augmentation config, got {len(configs)}")
    augs = next(iter(configs)).augmentations()
    crops = person_crops(images, empty, crop, where, colours) if crops is None else crops
    out = {}
    for j in sorted({s.copy for s in heads.values()}):
        copies = [augment_crop(c, augs[j], crop.fill) for c in crops]
        got = crop_heads(extractor, copies, {n: s.of for n, s in heads.items() if s.copy == j})
        out.update(got)
    return out


_DETECTORS = threading.local()


def detector():
    """This thread's ``oneshot.pose.blazepose.PoseDetector`` (made once a thread: not thread-safe)."""
    if not hasattr(_DETECTORS, "one"):
        from oneshot.pose.blazepose import PoseDetector

        _DETECTORS.one = PoseDetector()
    return _DETECTORS.one


def pose_key(skeleton, kind: str) -> np.ndarray:
    """(12,) float32 key of a :class:`PoseHead` of ``kind`` from one skeleton (zeros: nobody)."""
    from oneshot.pose.blazepose import ARM, arm_directions

    if not skeleton.found:
        return np.zeros(12, np.float32)
    if kind == "dirs":
        return arm_directions(skeleton).reshape(12).astype(np.float32)
    p = skeleton.xy[ARM]  # (2, 3, 2)
    mid, width = p[:, 0].mean(0), np.linalg.norm(p[0, 0] - p[1, 0])
    return ((p - mid) / max(width, 1e-6)).reshape(12).astype(np.float32)


def examiner_alone(image: np.ndarray, empty: np.ndarray, colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the image with every changed pixel outside the examiner's colour mask painted over with the
    empty room's, the examiner's mask): what the robot would see were the examiner alone, for a
    detector that takes the most prominent person. The mask is the colour crop's
    (``CROP_COLOURS``), grown by the crop's closing so that the examiner's own edges stay."""
    import cv2

    from oneshot.person import changed_mask, person_mask

    mask, _ = person_mask(image, empty, CROP_COLOURS, colours=colours)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (CROP_COLOURS.close, CROP_COLOURS.close))
    keep = cv2.dilate(mask.astype(np.uint8), grow).astype(bool)
    other = changed_mask(image, empty, CROP_COLOURS) & ~keep
    return np.where(other[..., None], empty, image), mask


def _skeleton_alone(det, image: np.ndarray, empty: np.ndarray, colours: np.ndarray):
    """BlazePose on :func:`examiner_alone` of the image, its square the examiner's mask's."""
    from oneshot.pose.blazepose import Skeleton

    try:
        alone, mask = examiner_alone(image, empty, colours)
    except InputError:
        return Skeleton.nobody(0.0)
    return det.landmarks(alone, det.roi_from_mask(mask))


def pose_features(images, empty: np.ndarray, heads: dict, colours: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """{name: (N, 12) float32} of :class:`PoseHead` heads from one run of BlazePose on each image,
    the person's square found against the empty room ``empty``; with the examiner's ``colours``
    (heads of the ``pose_colours`` view), on :func:`examiner_alone` of each image."""
    det = detector()
    if colours is not None:
        skeletons = [_skeleton_alone(det, im, empty, colours) for im in images]
    else:
        skeletons = [det(im, empty) for im in images]
    return {n: np.stack([pose_key(sk, h.kind) for sk in skeletons]) if skeletons else np.zeros((0, 12), np.float32)
            for n, h in heads.items()}


def needs_colours(heads: dict) -> bool:
    """Whether some head reads the examiner's colours (then its caller needs :func:`reference_colours`)."""
    return any("colours" in view_of(s) for s in heads.values())


def reference_colours(world, condition, crop: CropConfig = CROP_COLOURS) -> np.ndarray:
    """The examiner's colours in ``condition`` (histogram axes as ``crop`` asks) from a picture of them
    alone: the first look at the person, in the rest pose (as the robot) before anyone else steps in."""
    from oneshot.colours import examiner_colours
    from robots.icub import constants as C

    rest = np.concatenate([C.REST_DEG[:5], C.REST_DEG[:5]])[None]
    return examiner_colours(world.render(rest, condition)[0], world.empty([condition])[0], crop,
                            "the picture of the examiner alone")


def describe(heads: dict) -> str:
    """Stable text naming heads and, where any finds the person, the crop and its code (cache keys)."""
    text = repr(heads)
    text += f" {CROP.describe()} {code_digest()}" if any(is_crop(s) for s in heads.values()) else ""
    text += "".join(sorted({" " + s.config.describe() for s in heads.values() if isinstance(s, Augmented)}))
    if any(isinstance(s, PoseHead) for s in heads.values()):
        from oneshot.pose.blazepose import PoseConfig
        from oneshot.pose.model import FILES

        text += f" {PoseConfig()} {sorted(sha for _, sha in FILES.values())} {code_digest()}"
    return text + (" " + CROP_COLOURS.describe() if needs_colours(heads) else "")
