"""The condition splits are held out for real, measured on thousands of sampled conditions per split
and on every level's variant of each: train and test hues never share a bin and keep the stated
margin (the hue computed back from the RGB), skin tones, hair colours and backdrop patterns are
disjoint, and ``perturb`` keeps every variant inside its split's palettes. The levels ``stranger``
and ``crowd`` change what they name; the bystander's fields serialise, validate and default to
"nobody", so an old condition's dict is what it was."""

import colorsys
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot.errors import InputError
from robots.examiner import conditions as K
from robots.examiner import constants as E
from robots.examiner.kinematics import to_anatomical

N = 2000
"""Base conditions per split."""
M = 500
"""Variants per level and split (of the first M base conditions)."""
SPACE = K.DEFAULT_SPACE
HUE_FIELDS = ("shirt_rgb", "trousers_rgb", "backdrop_rgb", "floor_rgb")
BYSTANDER_HUE_FIELDS = ("bystander_shirt_rgb", "bystander_trousers_rgb")
OLD_FIELDS = ("split", "stature_m", "build", "skin_rgb", "hair_rgb", "shirt_rgb", "trousers_rgb", "sleeves",
              "backdrop", "backdrop_rgb", "floor_rgb", "light_azimuth_deg", "light_elevation_deg",
              "light_intensity", "ambient", "distance_m", "lateral_m", "camera_shift_m", "camera_tilt_deg")
"""The fields a condition had before the bystander existed."""
MILD_FIELDS = {"light_azimuth_deg", "light_elevation_deg", "light_intensity", "ambient", "distance_m",
               "lateral_m", "camera_shift_m", "camera_tilt_deg"}
EPS = np.finfo(np.float64).eps


@pytest.fixture(scope="module")
def drawn():
    """split -> (N base conditions, {level: M variants, one per base of the first M})."""
    out = {}
    for split in K.SPLITS:
        base = K.sample_conditions(split, N, seed=11)
        rng = np.random.default_rng(12)
        out[split] = base, {lvl: [K.perturb(c, lvl, rng) for c in base[:M]] for lvl in K.LEVELS}
    return out


def _everything(drawn, split):
    base, variants = drawn[split]
    return base + [c for lvl in K.LEVELS for c in variants[lvl]]


def _colours(c):
    fields = HUE_FIELDS + (BYSTANDER_HUE_FIELDS if c.bystander else ())
    return [getattr(c, f) for f in fields]


def _hue(rgb):
    """(hue [deg], chroma, the hue's float rounding bound [deg]) of an RGB colour. colorsys's hue
    is 60 deg x (a channel difference) / chroma, each term a few roundings off the drawn value, so
    its error is at most 360 x 4 eps / chroma."""
    chroma = max(rgb) - min(rgb)
    return 360.0 * colorsys.rgb_to_hsv(*rgb)[0], chroma, 360.0 * 4 * EPS / max(chroma, EPS)


def _hues(conditions):
    """(hues, tolerances) of every coloured colour of the conditions, and how many were grey."""
    hues, tols, grey = [], [], 0
    for c in conditions:
        for rgb in _colours(c):
            h, chroma, tol = _hue(rgb)
            if chroma <= K.HUE_MIN_CHROMA:
                grey += 1
                continue
            hues.append(h)
            tols.append(tol)
    return np.array(hues), np.array(tols), grey


def _circular_gap(a, b):
    """Least circular distance [deg] between any element of ``a`` and any of ``b``."""
    b = np.sort(b)
    ext = np.concatenate([b - 360.0, b, b + 360.0])
    i = np.clip(np.searchsorted(ext, a), 1, len(ext) - 1)
    return float(np.min(np.minimum(np.abs(a - ext[i - 1]), np.abs(a - ext[i]))))


def test_the_hue_ranges_alternate_and_leave_the_margin_between_the_splits():
    ranges = sorted((lo, hi, s) for s in K.SPLITS for lo, hi in K.hue_ranges(s))
    assert len(ranges) == SPACE.hue_bins and SPACE.hue_margin_deg >= 10.0
    width = 360.0 / SPACE.hue_bins
    for (lo, hi, s), (lo2, _, s2) in zip(ranges, ranges[1:] + [(ranges[0][0] + 360.0, 0.0, ranges[0][2])]):
        assert s != s2  # neighbouring ranges belong to different splits
        assert abs(lo2 - hi - SPACE.hue_margin_deg) <= 4 * EPS * 360.0
        assert int(lo // width) == int(hi // width)  # one range inside one bin
    with pytest.raises(InputError, match="hue_margin_deg"):
        K.ConditionSpace(hue_margin_deg=30.0)
    with pytest.raises(InputError, match="hue_bins"):
        K.ConditionSpace(hue_bins=7)


def test_every_hue_lies_in_its_splits_ranges_a_margin_away_from_the_other_splits(drawn):
    found = {}
    for split in K.SPLITS:
        conds = _everything(drawn, split)
        hues, tols, grey = _hues(conds)
        assert len(hues) > 0.95 * (len(hues) + grey)  # nearly every colour has a hue to test
        ranges = np.array(K.hue_ranges(split))
        inside = (hues[:, None] >= ranges[None, :, 0] - tols[:, None]) & (hues[:, None] <= ranges[None, :, 1] + tols[:, None])
        assert inside.any(axis=1).all(), hues[~inside.any(axis=1)][:5]
        parity = K.SPLITS.index(split)
        assert np.all((hues // (360.0 / SPACE.hue_bins)).astype(int) % 2 == parity)  # never the other's bins
        found[split] = hues, tols
    (a, ta), (b, tb) = found["train"], found["test"]
    gap = _circular_gap(a, b)
    assert gap >= SPACE.hue_margin_deg - ta.max() - tb.max(), gap
    # The ranges are filled up to their edges: the margin is the real closest approach.
    assert gap < SPACE.hue_margin_deg + 0.5, gap


def test_skin_hair_and_backdrops_of_the_splits_are_disjoint_and_all_used(drawn):
    seen = {}
    for split in K.SPLITS:
        conds = _everything(drawn, split)
        crowd = [c for c in conds if c.bystander]
        skin = {c.skin_rgb for c in conds} | {c.bystander_skin_rgb for c in crowd}
        hair = {c.hair_rgb for c in conds} | {c.bystander_hair_rgb for c in crowd}
        backdrops = {c.backdrop for c in conds}
        assert skin == set(K.palette(K.SKIN_TONES, split))
        assert hair == set(K.palette(K.HAIR_COLOURS, split))
        assert backdrops == set(K.SPLIT_BACKDROPS[split]) and len(backdrops) >= 3
        seen[split] = skin, hair, backdrops
    for a, b in zip(seen["train"], seen["test"]):
        assert not a & b
    assert set(K.BACKDROPS) == seen["train"][2] | seen["test"][2]


_RANGES = {s: np.array(K.hue_ranges(s)) for s in K.SPLITS}


def _outside_palette(c):
    """What of ``c`` lies outside its split's palettes (empty: nothing)."""
    bad = [] if c.backdrop in K.SPLIT_BACKDROPS[c.split] else ["backdrop"]
    people = [("", c)] + ([("bystander_", c)] if c.bystander else [])
    for prefix, _ in people:
        bad += [] if getattr(c, f"{prefix}skin_rgb") in K.palette(K.SKIN_TONES, c.split) else [f"{prefix}skin"]
        bad += [] if getattr(c, f"{prefix}hair_rgb") in K.palette(K.HAIR_COLOURS, c.split) else [f"{prefix}hair"]
    for rgb in _colours(c):
        h, chroma, tol = _hue(rgb)
        if chroma > K.HUE_MIN_CHROMA and not any(lo - tol <= h <= hi + tol for lo, hi in _RANGES[c.split]):
            bad.append(rgb)
    return bad


def test_perturb_keeps_every_level_inside_its_splits_palette(drawn):
    for split in K.SPLITS:
        base, variants = drawn[split]
        for lvl in K.LEVELS:
            assert all(v.split == split for v in variants[lvl])
            bad = [(v, out) for v in variants[lvl] for out in [_outside_palette(v)] if out]
            assert not bad, (lvl, bad[:2])
    # A train condition perturbed under the test split's rules would fail: the check can fail.
    crossed = dataclasses.replace(drawn["train"][0][0], split="test")
    assert _outside_palette(crossed)


def _changed(a, b):
    return {f.name for f in dataclasses.fields(a) if getattr(a, f.name) != getattr(b, f.name)}


def test_stranger_is_another_person_in_the_same_room_and_light(drawn):
    allowed = {"skin_rgb", "hair_rgb", "stature_m", "build", "shirt_rgb", "trousers_rgb", "sleeves",
               "distance_m", "lateral_m"}
    for split in K.SPLITS:
        base, variants = drawn[split]
        counts = dict.fromkeys(allowed, 0)
        for b, s in zip(base, variants["stranger"]):
            changed = _changed(b, s)
            assert changed <= allowed, changed - allowed
            assert s.skin_rgb != b.skin_rgb and s.hair_rgb != b.hair_rgb  # another person, always
            assert abs(s.distance_m - b.distance_m) <= SPACE.mild_distance_m + 1e-9
            assert abs(s.lateral_m - b.lateral_m) <= SPACE.mild_lateral_m + 1e-9
            for name in changed:
                counts[name] += 1
        # Everything that may change does, nearly always (sleeves: a coin toss).
        assert min(counts[n] for n in allowed - {"sleeves"}) > 0.9 * M and counts["sleeves"] > 0.3 * M


def test_crowd_is_mild_plus_a_bystander_beside_and_behind(drawn):
    for split in K.SPLITS:
        base, variants = drawn[split]
        postures = np.array([np.ravel(p) for p in K.POSTURES.values()])
        used = set()
        for b, c in zip(base, variants["crowd"]):
            assert _changed(b, c) <= MILD_FIELDS | set(K.BYSTANDER_FIELDS)
            assert c.bystander and not b.bystander
            assert SPACE.bystander_behind_m[0] <= c.bystander_behind_m <= SPACE.bystander_behind_m[1]
            assert SPACE.bystander_beside_m[0] - 1e-4 <= abs(c.bystander_beside_m) <= SPACE.bystander_beside_m[1] + 1e-4
            if abs(c.lateral_m) > SPACE.bystander_centre_m:  # off centre: the bystander stands toward it
                assert np.sign(c.bystander_beside_m) == -np.sign(c.lateral_m)
            assert c.distance_m + c.bystander_behind_m <= K.BYSTANDER_MAX_DEPTH_M
            dev = np.abs(postures - np.array(c.bystander_arms_deg)).max(axis=1)
            assert dev.min() <= SPACE.bystander_arm_jitter_deg + 1e-4
            used.add(int(dev.argmin()))
        assert used == set(range(len(postures)))
        sides = np.sign([c.bystander_beside_m for c in variants["crowd"]])
        assert 0.3 < np.mean(sides > 0) < 0.7  # both sides
    # The mild part is mild's: the same draws give the same light, offsets and jitter.
    b = drawn["test"][0][0]
    assert {k: getattr(K.perturb(b, "crowd", 5), k) for k in MILD_FIELDS} == \
        {k: getattr(K.perturb(b, "mild", 5), k) for k in MILD_FIELDS}


def test_every_posture_jittered_anywhere_stays_within_human_ranges():
    """The shoulder's anatomical rotation depends on all three shoulder hinges: a 9^3 grid over the
    jitter box of each arm of each posture; elbow and pronation are their own coordinates."""
    j = SPACE.bystander_arm_jitter_deg
    grid = np.stack(np.meshgrid(*[np.linspace(-j, j, 9)] * 3), -1).reshape(-1, 3)
    lim = E.RANGES_DEG
    arms = np.array([a for p in K.POSTURES.values() for a in p], float)  # (2 x postures, 5)
    q = np.repeat(arms, len(grid), axis=0)
    q[:, :3] += np.tile(grid, (len(arms), 1))
    q[:, 3:] += np.sign(q[:, 3:] - lim[3:].mean(1)) * j  # elbow and pronation: toward the nearer limit
    a = np.asarray(jax.jit(jax.vmap(to_anatomical))(jnp.asarray(q, jnp.float32)))
    assert np.all((a >= lim[:, 0]) & (a <= lim[:, 1])), (a.min(0), a.max(0))


def test_a_condition_without_a_bystander_serialises_as_before_and_crowds_round_trip(drawn):
    plain = drawn["test"][0][0]
    assert tuple(plain.to_dict()) == OLD_FIELDS
    old = {k: plain.to_dict()[k] for k in OLD_FIELDS}
    assert K.Condition.from_dict(json.loads(json.dumps(old))) == plain
    crowd = drawn["test"][1]["crowd"][:20]
    back = [K.Condition.from_dict(json.loads(json.dumps(c.to_dict()))) for c in crowd]
    assert back == crowd and len({*back, *crowd}) == len(crowd)
    assert set(crowd[0].to_dict()) == set(OLD_FIELDS) | set(K.BYSTANDER_FIELDS)
    # Bystander fields set without a bystander are written, so the round trip stays exact.
    odd = dataclasses.replace(plain, bystander_build=1.3)
    assert K.Condition.from_dict(odd.to_dict()) == odd


@pytest.mark.parametrize("change, field", [
    ({"bystander": "yes"}, "condition.bystander "),
    ({"bystander_sleeves": "none"}, "condition.bystander_sleeves"),
    ({"bystander_behind_m": 0.1}, "condition.bystander_behind_m"),
    ({"bystander_beside_m": 2.0}, "condition.bystander_beside_m"),
    ({"bystander_yaw_deg": 120.0}, "condition.bystander_yaw_deg"),
    ({"bystander_stature_m": 2.5}, "condition.bystander_stature_m"),
    ({"bystander_build": 0.2}, "condition.bystander_build"),
    ({"bystander_shirt_rgb": (0.2, 1.5, 0.1)}, "condition.bystander_shirt_rgb"),
    ({"bystander_arms_deg": (0.0,) * 3 + (170.0,) + (0.0,) * 6}, "condition.bystander_arms_deg"),
    ({"bystander_arms_deg": (0.0,) * 9}, "condition.bystander_arms_deg"),
    ({"bystander": True, "distance_m": 3.4, "bystander_behind_m": 0.5}, "condition.bystander_behind_m"),
])
def test_bad_bystander_fields_are_one_line_input_errors(change, field):
    with pytest.raises(InputError, match=field) as err:
        dataclasses.replace(K.Condition(), **change).validate()
    assert "\n" not in str(err.value)
    # Through from_dict too (JSON has lists, not tuples).
    d = {**K.Condition().to_dict(), **{k: list(v) if isinstance(v, tuple) else v for k, v in change.items()}}
    with pytest.raises(InputError, match="condition.bystander"):
        K.Condition.from_dict(d)


def test_the_depth_limit_holds_only_with_a_bystander():
    far = dataclasses.replace(K.Condition(), distance_m=3.4, bystander_behind_m=0.5)
    assert far.validate() is far


def test_levels_are_five_and_an_unknown_level_is_named():
    assert K.LEVELS == ("same", "mild", "strong", "stranger", "crowd")
    with pytest.raises(InputError, match=r"level 'huge': expected one of \('same', 'mild', 'strong', 'stranger', 'crowd'\)"):
        K.perturb(K.Condition(), "huge", 0)
    c = K.sample_conditions("train", 1, seed=3)[0]
    assert all(K.perturb(c, lvl, 4) == K.perturb(c, lvl, 4) for lvl in K.LEVELS)  # seeded
    assert K.perturb(c, "same", 4) is c
