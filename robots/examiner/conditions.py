"""The conditions a picture of the examiner is taken under, their random sampling, splits and levels.

One concept: the ``Condition`` (everything about a picture but the pose), the one ``ConditionSpace``
it is drawn from, the splits' disjoint palettes and the levels of change. It stays one file because
sampling, the splits and ``perturb`` share the space's private draw helpers.

A ``Condition`` is a plain frozen dataclass of numbers, booleans, tuples and strings: hashable
(renders can be cached by content) and serialisable (``to_dict`` / ``from_dict``). Everything random
is drawn from one ``ConditionSpace`` with a seeded NumPy generator.

Splits: ``train`` and ``test`` are held out from each other.

* Hues (shirt, trousers, backdrop, floor, and the bystander's clothes): the circle is cut into
  ``hue_bins`` bins of 30 deg that alternate between the splits, and a hue is drawn only from the
  inner part of one of its split's bins, ``hue_margin_deg / 2`` in from each edge, so any train hue
  and any test hue are at least ``hue_margin_deg`` (10 deg) apart and never share a bin. Colours are
  kept at full float precision, so the hue ``colorsys.rgb_to_hsv`` computes back from the RGB is the
  drawn one to float rounding. A colour whose channels spread less than ``HUE_MIN_CHROMA`` (one 8-bit
  step) is grey to any image and has no meaningful hue; the guarantee is stated (and tested) above
  that spread, though every hue is drawn from the ranges.
* Skin tones and hair colours: the palettes' even entries are train's, the odd ones test's.
* Backdrop patterns: ``SPLIT_BACKDROPS`` gives each split its own patterns (train: plain, checker,
  grid, dots; test: stripes, gradient, blocks), disjoint.

Continuous ranges (stature, build, distance, light, ...) are shared by the splits.

Levels of change between the condition a pair was taught in and the one it is tested in
(``LEVELS``); every level keeps the split and draws new colours from the split's own palettes:

* ``same``: only the pose differs.
* ``mild``: light, small offsets of distance and lateral position, camera jitter.
* ``strong``: everything ``mild`` changes, plus clothing, background and the examiner's stature and
  build; skin and hair stay (the same person).
* ``stranger``: another person in the same room and light: new skin and new hair (both different
  from the base's), stature, build and clothes; backdrop, floor, light, ambient and the camera stay
  exactly. The new person stands where people stand, not on the same spot: distance and lateral
  position get ``mild``'s small offsets.
* ``crowd``: everything ``mild`` changes, plus a bystander: a second person beside and behind the
  examiner (always at least ``bystander_behind_m[0]`` farther from the robot, so it is drawn behind
  the examiner's body), dressed from the split's palettes and holding one of a few natural
  ``POSTURES`` (jittered) that has nothing to do with the robot's pose.

Without a bystander (``bystander=False``, the default) a condition is what it was before the
bystander existed: ``to_dict`` leaves the bystander's fields out while they hold their defaults, and
``from_dict`` of a dict without them gives the same condition.
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
from typing import Any

import numpy as np

from oneshot.errors import InputError
from robots.examiner import constants as E

SPLITS = ("train", "test")
LEVELS = ("same", "mild", "strong", "stranger", "crowd")
SPLIT_BACKDROPS = {"train": ("plain", "checker", "grid", "dots"), "test": ("stripes", "gradient", "blocks")}
"""Each split's backdrop patterns (disjoint)."""
BACKDROPS = SPLIT_BACKDROPS["train"] + SPLIT_BACKDROPS["test"]
SLEEVES = ("short", "long")

HUE_MIN_CHROMA = 1.0 / 255.0
"""Below this spread of its channels (max - min, in [0, 1]) a colour shows no hue in an 8-bit image."""

BYSTANDER_MAX_DEPTH_M = 3.6
"""Farthest a bystander may stand from the robot (the backdrop is 4.2 m away; its arms need room)."""

SKIN_TONES = (
    (0.96, 0.80, 0.69), (0.92, 0.74, 0.62), (0.87, 0.70, 0.58), (0.80, 0.60, 0.46),
    (0.72, 0.52, 0.38), (0.60, 0.42, 0.30), (0.47, 0.32, 0.22), (0.36, 0.24, 0.17),
)
HAIR_COLOURS = (
    (0.08, 0.07, 0.06), (0.25, 0.16, 0.10), (0.45, 0.30, 0.16), (0.80, 0.66, 0.40),
    (0.62, 0.62, 0.62), (0.55, 0.22, 0.10), (0.15, 0.11, 0.08), (0.35, 0.25, 0.18),
)

POSTURES = {
    "arms down": ((4, 6, 0, 12, 0), (4, 6, 0, 12, 0)),
    "hands on hips": ((15, 40, 60, 95, 0), (15, 40, 60, 95, 0)),
    "arms folded": ((35, 12, 60, 115, 0), (35, 12, 60, 115, 0)),
    "waving": ((10, 125, -35, 80, 0), (4, 6, 0, 12, 0)),
    "phone": ((40, 10, 25, 135, 0), (4, 8, 0, 20, 0)),
}
"""Natural arm postures of a bystander: name -> (right arm, left arm) hinge angles [deg] (flexion,
abduction, rotation, elbow, pronation; see ``constants.ARM_JOINTS``). None reaches far forward, so a
bystander behind the examiner stays behind it."""

RGB = tuple[float, float, float]
ARMS = tuple[float, float, float, float, float, float, float, float, float, float]


@dataclasses.dataclass(frozen=True)
class Condition:
    """Everything about a picture except the pose. Lengths in metres, angles in degrees, colours RGB
    in [0, 1]."""

    split: str = "train"
    stature_m: float = 1.75
    build: float = 1.0
    """Girth factor: radii of limbs, torso and neck relative to an average build."""
    skin_rgb: RGB = (0.87, 0.70, 0.58)
    hair_rgb: RGB = (0.20, 0.14, 0.10)
    shirt_rgb: RGB = (0.20, 0.35, 0.70)
    trousers_rgb: RGB = (0.18, 0.18, 0.22)
    sleeves: str = "short"
    backdrop: str = "plain"
    backdrop_rgb: RGB = (0.80, 0.80, 0.76)
    floor_rgb: RGB = (0.62, 0.60, 0.56)
    light_azimuth_deg: float = 20.0
    """Where the key light comes from, about the vertical: 0 = from behind the robot (lighting the
    examiner's front), positive = from the examiner's left."""
    light_elevation_deg: float = 45.0
    light_intensity: float = 0.7
    """Diffuse intensity of the key light (white)."""
    ambient: float = 0.3
    distance_m: float = 2.0
    """From the robot's root (the torso axis) to the examiner's feet, along the robot's gaze."""
    lateral_m: float = 0.0
    """Sideways offset of the examiner, + toward the robot's right (the examiner's left)."""
    camera_shift_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Eye camera jitter: shift in the robot's root frame."""
    camera_tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Eye camera jitter: small rotations about the camera's own x (tilt, + up), y (pan, + left) and
    z (roll)."""
    bystander: bool = False
    """Whether a second person, who does not copy the robot, stands in view. The other
    ``bystander_*`` fields describe it and are ignored without it."""
    bystander_behind_m: float = 0.6
    """How much farther from the robot than the examiner the bystander stands, along the gaze."""
    bystander_beside_m: float = 0.7
    """Sideways offset of the bystander from the examiner, + toward the robot's right."""
    bystander_yaw_deg: float = 0.0
    """The bystander's heading relative to facing the robot's torso axis, + counter-clockwise seen
    from above."""
    bystander_stature_m: float = 1.70
    bystander_build: float = 1.0
    bystander_skin_rgb: RGB = (0.60, 0.42, 0.30)
    bystander_hair_rgb: RGB = (0.08, 0.07, 0.06)
    bystander_shirt_rgb: RGB = (0.70, 0.30, 0.20)
    bystander_trousers_rgb: RGB = (0.25, 0.22, 0.18)
    bystander_sleeves: str = "long"
    bystander_arms_deg: ARMS = (4.0, 6.0, 0.0, 12.0, 0.0, 4.0, 6.0, 0.0, 12.0, 0.0)
    """The bystander's arm hinge angles [deg], fixed for the condition: the right arm's 5
    (``constants.ARM_JOINTS``), then the left arm's."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict (tuples become lists); the bystander's fields are left out while
        there is none and they hold their defaults (a dict as before the bystander existed)."""
        quiet = not self.bystander and all(getattr(self, n) == getattr(Condition, n) for n in BYSTANDER_FIELDS)
        out = {}
        for f in dataclasses.fields(self):
            if quiet and f.name in BYSTANDER_FIELDS:
                continue
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Condition":
        """Build and validate a condition from ``to_dict``'s output (InputError when bad); missing
        fields take their defaults."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise InputError(f"condition: unknown field {unknown[0]!r}")
        kwargs = {}
        for k, v in d.items():
            default = getattr(cls, k)
            if isinstance(default, tuple):
                if not isinstance(v, (list, tuple)) or len(v) != len(default):
                    raise InputError(f"condition.{k}: expected {len(default)} numbers, got {v!r}")
                v = tuple(float(x) for x in v)
            elif isinstance(default, float):
                v = float(v)
            kwargs[k] = v
        return cls(**kwargs).validate()

    def validate(self) -> "Condition":
        """Check every field's type and range; raise InputError naming the first bad one."""
        for name, choices in _CHOICES:
            if getattr(self, name) not in choices:
                raise InputError(f"condition.{name} = {getattr(self, name)!r}: expected one of {choices}")
        if not isinstance(self.bystander, bool):
            raise InputError(f"condition.bystander = {self.bystander!r}: expected true or false")
        for name, (lo, hi) in _RANGES.items():
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise InputError(f"condition.{name} = {v!r}: expected a number in [{lo}, {hi}]")
        for name in _COLOURS:
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) and 0.0 <= x <= 1.0 for x in v):
                raise InputError(f"condition.{name} = {v!r}: expected 3 numbers in [0, 1]")
        for name, bound in (("camera_shift_m", 0.05), ("camera_tilt_deg", 10.0)):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(x) and abs(x) <= bound for x in v):
                raise InputError(f"condition.{name} = {v!r}: expected 3 numbers within +-{bound}")
        arms = self.bystander_arms_deg
        if len(arms) != 10 or not all(math.isfinite(x) and lo <= x <= hi for x, (lo, hi) in zip(arms, _ARM_LIMITS)):
            raise InputError(f"condition.bystander_arms_deg = {arms!r}: expected 10 hinge angles [deg] "
                             f"(right arm, then left) within {E.HINGE_RANGES_DEG.tolist()} per joint")
        if self.bystander and self.distance_m + self.bystander_behind_m > BYSTANDER_MAX_DEPTH_M:
            raise InputError(f"condition.bystander_behind_m = {self.bystander_behind_m!r}: expected "
                             f"distance_m + bystander_behind_m <= {BYSTANDER_MAX_DEPTH_M} m (before the backdrop)")
        return self


BYSTANDER_FIELDS = tuple(f.name for f in dataclasses.fields(Condition) if f.name.startswith("bystander"))
"""The fields that describe the bystander (``bystander`` itself included)."""

_CHOICES = (("split", SPLITS), ("sleeves", SLEEVES), ("backdrop", BACKDROPS), ("bystander_sleeves", SLEEVES))
_RANGES = {
    "stature_m": (1.2, 2.2), "build": (0.6, 1.6), "light_elevation_deg": (0.0, 90.0),
    "light_azimuth_deg": (-180.0, 180.0), "light_intensity": (0.0, 2.0), "ambient": (0.0, 1.0),
    "distance_m": (1.0, 3.5), "lateral_m": (-1.0, 1.0), "bystander_behind_m": (0.3, 1.5),
    "bystander_beside_m": (-1.5, 1.5), "bystander_yaw_deg": (-90.0, 90.0),
    "bystander_stature_m": (1.2, 2.2), "bystander_build": (0.6, 1.6),
}
_ARM_LIMITS = tuple(tuple(r) for r in np.tile(E.HINGE_RANGES_DEG, (2, 1)).tolist())
_COLOURS = ("skin_rgb", "hair_rgb", "shirt_rgb", "trousers_rgb", "backdrop_rgb", "floor_rgb",
            "bystander_skin_rgb", "bystander_hair_rgb", "bystander_shirt_rgb", "bystander_trousers_rgb")


@dataclasses.dataclass(frozen=True)
class ConditionSpace:
    """All the ranges conditions are drawn from (one place, as a locked default config)."""

    stature_m: tuple[float, float] = (1.55, 1.95)
    build: tuple[float, float] = (0.85, 1.25)
    distance_m: tuple[float, float] = (1.8, 2.5)
    """Closer than 1.8 m the eye (0.94 m high, looking level, 50 deg view) cuts off the head."""
    lateral_m: tuple[float, float] = (-0.3, 0.3)
    light_azimuth_deg: tuple[float, float] = (-60.0, 60.0)
    light_elevation_deg: tuple[float, float] = (20.0, 70.0)
    light_intensity: tuple[float, float] = (0.45, 0.95)
    ambient: tuple[float, float] = (0.15, 0.4)
    camera_shift_m: float = 0.005
    """Largest eye camera shift on each axis."""
    camera_tilt_deg: float = 1.0
    """Largest eye camera rotation about each axis."""
    hue_bins: int = 12
    """Bins of the hue circle, alternating between the splits (even: train, odd: test)."""
    hue_margin_deg: float = 10.0
    """Least hue distance between any train colour and any test colour: hues are drawn only from
    the inner part of a bin, half this margin in from each of its edges."""
    shirt_sv: tuple[tuple[float, float], tuple[float, float]] = ((0.35, 0.9), (0.35, 0.95))
    trousers_sv: tuple[tuple[float, float], tuple[float, float]] = ((0.1, 0.6), (0.12, 0.5))
    backdrop_sv: tuple[tuple[float, float], tuple[float, float]] = ((0.05, 0.5), (0.45, 0.95))
    floor_sv: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.25), (0.35, 0.75))
    long_sleeves: float = 0.5
    """Probability of long sleeves."""
    mild_light_azimuth_deg: float = 25.0
    mild_light_elevation_deg: float = 10.0
    mild_light_intensity: tuple[float, float] = (0.8, 1.25)
    """Factor range on the intensity."""
    mild_ambient: float = 0.05
    mild_distance_m: float = 0.15
    mild_lateral_m: float = 0.1
    bystander_behind_m: tuple[float, float] = (0.5, 1.0)
    """How much farther than the examiner the bystander stands."""
    bystander_beside_m: tuple[float, float] = (0.55, 0.85)
    """Sideways distance of the bystander from the examiner (to either side)."""
    bystander_centre_m: float = 0.1
    """With the examiner more than this off centre, the bystander stands on the side toward the
    centre of the view (on the other side it could leave the picture)."""
    bystander_yaw_deg: float = 30.0
    """Largest turn of the bystander away from facing the robot."""
    bystander_arm_jitter_deg: float = 8.0
    """Largest change of each hinge angle from its posture's value."""

    def __post_init__(self):
        if self.hue_bins < 2 or self.hue_bins % 2:
            raise InputError(f"condition space hue_bins = {self.hue_bins}: expected an even number >= 2")
        if not 0.0 <= self.hue_margin_deg < 360.0 / self.hue_bins:
            raise InputError(f"condition space hue_margin_deg = {self.hue_margin_deg}: expected a number in "
                             f"[0, {360.0 / self.hue_bins:g}) (the bin width)")


DEFAULT_SPACE = ConditionSpace()


def hue_ranges(split: str, space: ConditionSpace = DEFAULT_SPACE) -> tuple[tuple[float, float], ...]:
    """The hue intervals [deg] a split's colours are drawn from (see the module docstring).

    Args:
      split: "train" or "test".
      space: the condition space (its ``hue_bins`` and ``hue_margin_deg``).

    Returns:
      One (low, high) interval in [0, 360] per bin of the split.
    """
    width, half = 360.0 / space.hue_bins, space.hue_margin_deg / 2.0
    return tuple((k * width + half, (k + 1) * width - half)
                 for k in range(SPLITS.index(_split(split)), space.hue_bins, 2))


def palette(colours: tuple[RGB, ...], split: str) -> tuple[RGB, ...]:
    """A split's share of a palette (``SKIN_TONES``, ``HAIR_COLOURS``): even entries train, odd test."""
    return colours[SPLITS.index(_split(split))::2]


def _rng(rng) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _r(x: float) -> float:
    return round(float(x), 4)


def _uniform(rng: np.random.Generator, lo_hi) -> float:
    return _r(rng.uniform(*lo_hi))


def _colour(rng: np.random.Generator, split: str, sv, space: ConditionSpace) -> RGB:
    """A colour whose hue lies in the inner part of one of the split's hue bins (full precision)."""
    ranges = hue_ranges(split, space)
    lo, hi = ranges[int(rng.integers(len(ranges)))]
    hue = rng.uniform(lo, hi)
    s, v = rng.uniform(*sv[0]), rng.uniform(*sv[1])
    return tuple(float(c) for c in colorsys.hsv_to_rgb(hue / 360.0, s, v))


def _pick(rng: np.random.Generator, split: str, colours, avoid: RGB | None = None) -> RGB:
    """One of the split's palette entries, other than ``avoid``."""
    choices = [c for c in palette(colours, split) if c != avoid]
    return choices[int(rng.integers(len(choices)))]


def _split(split: str) -> str:
    if split not in SPLITS:
        raise InputError(f"split {split!r}: expected one of {SPLITS}")
    return split


def _jitter(rng: np.random.Generator, space: ConditionSpace) -> dict[str, Any]:
    return {
        "camera_shift_m": tuple(_r(x) for x in rng.uniform(-1, 1, 3) * space.camera_shift_m),
        "camera_tilt_deg": tuple(_r(x) for x in rng.uniform(-1, 1, 3) * space.camera_tilt_deg),
    }


def _clothing(rng, split: str, space: ConditionSpace, prefix: str = "") -> dict[str, Any]:
    return {
        f"{prefix}shirt_rgb": _colour(rng, split, space.shirt_sv, space),
        f"{prefix}trousers_rgb": _colour(rng, split, space.trousers_sv, space),
        f"{prefix}sleeves": SLEEVES[int(rng.uniform() < space.long_sleeves)],
    }


def _background(rng, split: str, space: ConditionSpace) -> dict[str, Any]:
    patterns = SPLIT_BACKDROPS[split]
    return {
        "backdrop": patterns[int(rng.integers(len(patterns)))],
        "backdrop_rgb": _colour(rng, split, space.backdrop_sv, space),
        "floor_rgb": _colour(rng, split, space.floor_sv, space),
    }


def _build(rng, space: ConditionSpace, prefix: str = "") -> dict[str, Any]:
    return {f"{prefix}stature_m": _uniform(rng, space.stature_m), f"{prefix}build": _uniform(rng, space.build)}


def sample_condition(split: str, rng, space: ConditionSpace = DEFAULT_SPACE) -> Condition:
    """One random condition of ``split`` drawn with ``rng`` (a NumPy Generator or a seed); no bystander."""
    split, rng = _split(split), _rng(rng)
    return Condition(
        split=split,
        **_build(rng, space),
        skin_rgb=_pick(rng, split, SKIN_TONES),
        hair_rgb=_pick(rng, split, HAIR_COLOURS),
        **_clothing(rng, split, space),
        **_background(rng, split, space),
        light_azimuth_deg=_uniform(rng, space.light_azimuth_deg),
        light_elevation_deg=_uniform(rng, space.light_elevation_deg),
        light_intensity=_uniform(rng, space.light_intensity),
        ambient=_uniform(rng, space.ambient),
        distance_m=_uniform(rng, space.distance_m),
        lateral_m=_uniform(rng, space.lateral_m),
        **_jitter(rng, space),
    ).validate()


def sample_conditions(split: str, n: int, seed: int = 0,
                      space: ConditionSpace = DEFAULT_SPACE) -> list[Condition]:
    """``n`` random conditions of a named split, reproducible from ``seed``.

    Args:
      split: "train" or "test" (disjoint palettes, see the module docstring).
      n: how many.
      seed: the seed; the split is mixed into it, so the two splits never share a stream.

    Returns:
      A list of ``n`` conditions.
    """
    _split(split)
    if n < 0:
        raise InputError(f"number of conditions must be >= 0, got {n}")
    rng = np.random.default_rng([int(seed), SPLITS.index(split)])
    return [sample_condition(split, rng, space) for _ in range(n)]


def _clip(x: float, lo_hi) -> float:
    return _r(min(max(x, lo_hi[0]), lo_hi[1]))


def _offsets(rng, c: Condition, space: ConditionSpace) -> dict[str, float]:
    return {
        "distance_m": _clip(c.distance_m + rng.uniform(-1, 1) * space.mild_distance_m, space.distance_m),
        "lateral_m": _clip(c.lateral_m + rng.uniform(-1, 1) * space.mild_lateral_m, space.lateral_m),
    }


def _mild(rng, c: Condition, space: ConditionSpace) -> dict[str, Any]:
    lo, hi = space.mild_light_intensity
    return {
        "light_azimuth_deg": _clip(c.light_azimuth_deg + rng.uniform(-1, 1) * space.mild_light_azimuth_deg,
                                   space.light_azimuth_deg),
        "light_elevation_deg": _clip(c.light_elevation_deg
                                     + rng.uniform(-1, 1) * space.mild_light_elevation_deg,
                                     space.light_elevation_deg),
        "light_intensity": _clip(c.light_intensity * rng.uniform(lo, hi), space.light_intensity),
        "ambient": _clip(c.ambient + rng.uniform(-1, 1) * space.mild_ambient, space.ambient),
        **_offsets(rng, c, space),
        **_jitter(rng, space),
    }


def _stranger(rng, c: Condition, space: ConditionSpace) -> dict[str, Any]:
    """Another person (skin and hair other than ``c``'s) a little off ``c``'s spot."""
    return {
        **_offsets(rng, c, space),
        **_build(rng, space),
        "skin_rgb": _pick(rng, c.split, SKIN_TONES, avoid=c.skin_rgb),
        "hair_rgb": _pick(rng, c.split, HAIR_COLOURS, avoid=c.hair_rgb),
        **_clothing(rng, c.split, space),
    }


def _bystander(rng, split: str, distance_m: float, lateral_m: float, space: ConditionSpace) -> dict[str, Any]:
    """A bystander for an examiner at ``distance_m``, ``lateral_m``: where, who and how it holds its arms."""
    if abs(lateral_m) > space.bystander_centre_m:
        side = -math.copysign(1.0, lateral_m)
    else:
        side = float(rng.choice([-1.0, 1.0]))
    posture = list(POSTURES.values())[int(rng.integers(len(POSTURES)))]
    lim = np.array(_ARM_LIMITS)
    arms = np.ravel(posture) + rng.uniform(-1, 1, 10) * space.bystander_arm_jitter_deg
    return {
        "bystander": True,
        "bystander_behind_m": _uniform(rng, space.bystander_behind_m),
        "bystander_beside_m": _r(side * rng.uniform(*space.bystander_beside_m)),
        "bystander_yaw_deg": _r(rng.uniform(-1, 1) * space.bystander_yaw_deg),
        **_build(rng, space, "bystander_"),
        "bystander_skin_rgb": _pick(rng, split, SKIN_TONES),
        "bystander_hair_rgb": _pick(rng, split, HAIR_COLOURS),
        **_clothing(rng, split, space, "bystander_"),
        "bystander_arms_deg": tuple(_r(x) for x in np.clip(arms, lim[:, 0], lim[:, 1])),
    }


def perturb(condition: Condition, level: str, rng, space: ConditionSpace = DEFAULT_SPACE) -> Condition:
    """A variant of ``condition`` changed by a named level, for testing what was taught under it.

    Args:
      condition: the condition a pair was taught in.
      level: one of ``LEVELS`` (see the module docstring): "same" (returned unchanged), "mild"
        (light, small distance/lateral offsets, camera jitter), "strong" (mild + clothing,
        background, stature and build), "stranger" (another person: skin, hair, stature, build,
        clothing, small distance/lateral offsets; room, light and camera kept) or "crowd" (mild + a
        bystander). New colours come from the condition's own split palette; values stay inside
        ``space``'s ranges. A bystander already in ``condition`` stays unless "crowd" draws a new one.
      rng: a NumPy Generator or a seed.
      space: the ranges.

    Returns:
      The new condition.
    """
    if level not in LEVELS:
        raise InputError(f"level {level!r}: expected one of {LEVELS}")
    if level == "same":
        return condition
    rng, c = _rng(rng), condition
    if level == "stranger":
        return dataclasses.replace(c, **_stranger(rng, c, space)).validate()
    changes = _mild(rng, c, space)
    if level == "strong":
        changes.update(_clothing(rng, c.split, space))
        changes.update(_background(rng, c.split, space))
        changes.update(_build(rng, space))
    if level == "crowd":
        changes.update(_bystander(rng, c.split, changes["distance_m"], changes["lateral_m"], space))
    return dataclasses.replace(c, **changes).validate()


def camouflaged(condition: Condition) -> Condition:
    """``condition`` with the examiner's shirt in the colour of their room's wall (its pattern kept):
    the stress case where the difference with the empty room sees the shirt by its shading alone
    (``oneshot.person.CropConfig.weak``). Drawn from a condition's own palette, so a training
    condition stays one."""
    return dataclasses.replace(condition, shirt_rgb=condition.backdrop_rgb)
