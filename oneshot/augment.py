"""One example, several keys: ACQUIRE stores the keys of augmented copies of the one taught image,
all with the same value v.

The copies are of the examiner's crop (``oneshot.person``: the person alone, the room blanked to the
ImageNet mean colour), so that what changes is the person, not the room:

* **the person's colours**: the hue of every pixel of the examiner's mask is rotated (clothes, skin
  and hair alike: a new wardrobe, roughly another skin tone), its saturation and brightness scaled;
* **their build and place**: the crop is scaled about its centre, stretched sideways against its
  height (a broader or slimmer build) and shifted by a few pixels (the crop's square is found
  again in every image, and where it lands moves with the arms).

Copy j of every image gets the same transformation, drawn once from ``AugmentConfig.seed`` (NumPy's
PCG64, the same on every CPU), and the hue rotations are spread evenly round the circle: copy j
turns the hue by 360 (j + 1) / (copies + 1) degrees. So the copies of a session's taught images are
one fixed set of looks, and a memory taught k pairs holds (copies + 1) k.

ACQUIRE with augmentation is :func:`acquire_augmented`: the (copies + 1) keys of one image and the
one value, stored in one step (``oneshot.memory.acquire_many``), equal to storing the pairs one by
one. It costs copies more runs of F per taught image and (copies + 1) times the memory's slots and
USE's work; USE itself is unchanged.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from oneshot.errors import InputError
from oneshot.person import IMAGENET_MEAN_BGR, PersonCrop


@dataclasses.dataclass(frozen=True)
class Augmentation:
    """One copy's transformation: hue rotation [deg], saturation and brightness factors, scale about
    the crop's centre, sideways stretch (width over height), and shift (dx, dy) [fraction of the side]."""

    hue_deg: float
    saturation: float
    value: float
    scale: float
    stretch: float
    dx: float
    dy: float


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """How many copies, and the ranges their transformations are drawn from (uniformly).

    Attributes:
      copies: augmented copies per taught image (0: none).
      saturation, value: ranges of the saturation and brightness factors of the person's pixels.
      scale: range of the scale about the crop's centre.
      stretch: range of the sideways stretch (width over height).
      shift: largest shift of the crop, in each direction, as a fraction of its side.
      seed: draws the copies' transformations.
    """

    copies: int = 3
    saturation: tuple[float, float] = (0.6, 1.4)
    value: tuple[float, float] = (0.75, 1.25)
    scale: tuple[float, float] = (0.9, 1.1)
    stretch: tuple[float, float] = (0.9, 1.1)
    shift: float = 0.04
    seed: int = 0

    def __post_init__(self):
        if not (isinstance(self.copies, int) and 0 <= self.copies <= 64):
            raise InputError(f"augment copies {self.copies!r}: expected an integer in 0..64")
        for name in ("saturation", "value", "scale", "stretch"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi <= 4.0:
                raise InputError(f"augment {name} {(lo, hi)}: expected a range 0 < lo <= hi <= 4")
        if not 0.0 <= self.shift <= 0.25:
            raise InputError(f"augment shift {self.shift}: expected a fraction of the side in 0..0.25")

    def augmentations(self) -> tuple[Augmentation, ...]:
        """The copies' transformations, copy 0 first (the same on every machine)."""
        out = []
        for j in range(self.copies):
            r = np.random.default_rng([self.seed, j])
            u = r.random(6)
            between = lambda rng, x: float(rng[0] + (rng[1] - rng[0]) * x)  # noqa: E731
            out.append(Augmentation(360.0 * (j + 1) / (self.copies + 1), between(self.saturation, u[0]),
                                    between(self.value, u[1]), between(self.scale, u[2]),
                                    between(self.stretch, u[3]), float(self.shift * (2 * u[4] - 1)),
                                    float(self.shift * (2 * u[5] - 1))))
        return tuple(out)

    def describe(self) -> str:
        """A short stable text of the settings (names caches of augmented features)."""
        return (f"augment(n{self.copies},s{self.saturation[0]:g}-{self.saturation[1]:g},v{self.value[0]:g}-"
                f"{self.value[1]:g},z{self.scale[0]:g}-{self.scale[1]:g},w{self.stretch[0]:g}-{self.stretch[1]:g},"
                f"d{self.shift:g},r{self.seed})")


def recolour(image: np.ndarray, mask: np.ndarray, aug: Augmentation) -> np.ndarray:
    """(S, S, 3) uint8 BGR ``image`` with the pixels of ``mask`` ((S, S) weights in [0, 1]) given the
    copy's colours: hue rotated by ``aug.hue_deg``, saturation and brightness scaled (in float HSV,
    so the rotation is not rounded to OpenCV's 2-degree steps); other pixels blended by the weight."""
    hsv = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_BGR2HSV)  # H in [0, 360)
    hsv[..., 0] = np.mod(hsv[..., 0] + aug.hue_deg, 360.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * aug.saturation, 0.0, 1.0)
    hsv[..., 2] = np.clip(hsv[..., 2] * aug.value, 0.0, 1.0)
    turned = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR) * 255.0
    w = np.clip(np.asarray(mask, np.float32), 0.0, 1.0)[..., None]
    return np.clip(np.rint(w * turned + (1.0 - w) * image), 0, 255).astype(np.uint8)


def warp_matrix(side: int, aug: Augmentation) -> np.ndarray:
    """(2, 3) affine map of the copy's scale, stretch and shift, about the centre of a side x side crop."""
    c = (side - 1) / 2.0
    sx, sy = aug.scale * aug.stretch, aug.scale
    return np.array([[sx, 0.0, c - sx * c + aug.dx * side], [0.0, sy, c - sy * c + aug.dy * side]], np.float64)


def augment_crop(crop: PersonCrop, aug: Augmentation, fill=IMAGENET_MEAN_BGR) -> PersonCrop:
    """The copy of one crop: recoloured (:func:`recolour`), then warped (:func:`warp_matrix`), what
    falls outside filled with ``fill`` (the blanked room's colour); the mask is warped alike."""
    side = crop.image.shape[0]
    if crop.image.shape[:2] != (side, side) or crop.mask.shape != (side, side):
        raise InputError(f"augment: expected a square crop and its mask, got {crop.image.shape} and {crop.mask.shape}")
    m = warp_matrix(side, aug)
    image = cv2.warpAffine(recolour(crop.image, crop.mask, aug), m, (side, side), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(int(c) for c in fill))
    mask = cv2.warpAffine(np.asarray(crop.mask, np.float32), m, (side, side), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return PersonCrop(image, np.clip(mask, 0.0, 1.0), crop.box, crop.figures)


def augmented_copies(crops, config: AugmentConfig, fill=IMAGENET_MEAN_BGR) -> list[list[PersonCrop]]:
    """[copy j: [augmented crop of each image]] for the copies of ``config``."""
    crops = list(crops)
    return [[augment_crop(c, aug, fill) for c in crops] for aug in config.augmentations()]


def acquire_augmented(memory, keys, value):
    """ACQUIRE with augmentation: the keys (1 + copies, n) of one taught image (its own key first,
    then its copies') all stored with the one value (m,), in one step, as if one pair at a time
    (``oneshot.memory.acquire_many``: a pair with a non-finite key is refused and stores nothing)."""
    import jax.numpy as jnp

    from oneshot import memory as M

    keys, value = jnp.asarray(keys), jnp.asarray(value)
    if keys.ndim != 2 or value.ndim != 1:
        raise InputError(f"acquire_augmented: expected keys (1 + copies, n) and one value (m,), got "
                         f"{keys.shape} and {value.shape}")
    return M.acquire_many(memory, keys, jnp.broadcast_to(value, (keys.shape[0], value.shape[0])))
