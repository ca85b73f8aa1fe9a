"""One example, several keys (``oneshot.augment``): each copy's transformation against a small
reference, ACQUIRE with augmentation against storing the pairs one by one, and the games that
teach each pair with its copies (``eval.pools.with_taught_copies``)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import memory as M
from oneshot.augment import (AugmentConfig, Augmentation, acquire_augmented, augment_crop, augmented_copies,
                             recolour, warp_matrix)
from oneshot.errors import InputError
from oneshot.person import IMAGENET_MEAN_BGR, PersonCrop

SIDE = 64
NONE = Augmentation(0.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0)


def _crop(colour=(0, 0, 200)):
    """A crop of one rectangular figure (rows 16..48, columns 24..40) in ``colour`` on the blanked room."""
    image = np.empty((SIDE, SIDE, 3), np.uint8)
    image[:] = IMAGENET_MEAN_BGR
    mask = np.zeros((SIDE, SIDE), np.float32)
    image[16:48, 24:40], mask[16:48, 24:40] = colour, 1.0
    return PersonCrop(image, mask, (0.0, 0.0, float(SIDE)), 1)


def test_the_copies_are_drawn_once_the_same_everywhere_and_spread_round_the_hue_circle():
    cfg = AugmentConfig(copies=3)
    a, b = cfg.augmentations(), AugmentConfig(copies=3).augmentations()
    assert a == b and len(a) == 3
    assert [x.hue_deg for x in a] == [90.0, 180.0, 270.0]
    for x in a:
        assert cfg.saturation[0] <= x.saturation <= cfg.saturation[1] and cfg.value[0] <= x.value <= cfg.value[1]
        assert cfg.scale[0] <= x.scale <= cfg.scale[1] and cfg.stretch[0] <= x.stretch <= cfg.stretch[1]
        assert abs(x.dx) <= cfg.shift and abs(x.dy) <= cfg.shift
    assert AugmentConfig(copies=3, seed=1).augmentations() != a  # the seed draws them
    assert AugmentConfig(copies=0).augmentations() == ()
    assert cfg.describe() != AugmentConfig(copies=4).describe()


@pytest.mark.parametrize("field, value, match", [("copies", -1, "copies"), ("copies", 1.5, "copies"),
                                                 ("scale", (1.2, 1.1), "scale"), ("value", (0.0, 1.0), "value"),
                                                 ("shift", 0.5, "shift")])
def test_a_bad_augmentation_setting_is_a_one_line_error(field, value, match):
    with pytest.raises(InputError, match=match):
        AugmentConfig(**{field: value})


def test_recolouring_turns_the_persons_hue_and_leaves_the_room():
    crop = _crop((0, 0, 200))  # pure red (BGR)
    for deg, want in ((120.0, (0, 200, 0)), (240.0, (200, 0, 0)), (360.0, (0, 0, 200))):
        got = recolour(crop.image, crop.mask, dataclasses.replace(NONE, hue_deg=deg))
        np.testing.assert_allclose(got[30, 30], want, atol=1)  # float HSV: within one level of rounding
        np.testing.assert_array_equal(got[crop.mask == 0], crop.image[crop.mask == 0])
    darker = recolour(crop.image, crop.mask, dataclasses.replace(NONE, value=0.5))
    np.testing.assert_allclose(darker[30, 30], (0, 0, 100), atol=1)
    grey = recolour(crop.image, crop.mask, dataclasses.replace(NONE, saturation=0.0))
    np.testing.assert_allclose(grey[30, 30], (200, 200, 200), atol=1)


def test_the_warp_scales_stretches_and_shifts_the_figure_about_the_crops_centre():
    crop = _crop()
    aug = dataclasses.replace(NONE, scale=0.75, stretch=1.2, dx=0.0625, dy=-0.03125)
    got = augment_crop(crop, aug)
    m = warp_matrix(SIDE, aug)
    c = (SIDE - 1) / 2
    np.testing.assert_allclose(m @ [c, c, 1.0], [c + 4.0, c - 2.0])  # the centre moves by the shift only
    ys, xs = np.nonzero(got.mask > 0.5)
    sx, sy = 0.75 * 1.2, 0.75
    # the figure's centre (31.5, 31.5) maps to c + s (31.5 - c) + shift; its size 16 x 32 to 16 sx x 32 sy
    assert xs.mean() == pytest.approx(c + sx * (31.5 - c) + 4.0, abs=0.5)
    assert ys.mean() == pytest.approx(c + sy * (31.5 - c) - 2.0, abs=0.5)
    assert (xs.max() - xs.min() + 1) == pytest.approx(16 * sx, abs=1.0)
    assert (ys.max() - ys.min() + 1) == pytest.approx(32 * sy, abs=1.0)
    np.testing.assert_array_equal(got.image[0, 0], IMAGENET_MEAN_BGR)  # what falls outside: the blanked room
    same = augment_crop(crop, NONE)
    np.testing.assert_array_equal(same.mask, crop.mask)
    assert np.abs(same.image.astype(int) - crop.image).max() <= 1
    with pytest.raises(InputError, match="square crop"):
        augment_crop(PersonCrop(crop.image[:, :32], crop.mask[:, :32], crop.box, 1), NONE)


def test_every_copy_of_every_crop_is_its_own_transformation():
    crops = [_crop((0, 0, 200)), _crop((200, 60, 0))]
    cfg = AugmentConfig(copies=2)
    got = augmented_copies(crops, cfg)
    assert len(got) == 2 and all(len(c) == 2 for c in got)
    for j, aug in enumerate(cfg.augmentations()):
        for i, crop in enumerate(crops):
            np.testing.assert_array_equal(got[j][i].image, augment_crop(crop, aug).image)
    assert np.abs(got[0][0].image.astype(int) - got[1][0].image).max() > 50


def test_acquire_with_augmentation_equals_storing_the_augmented_pairs_one_by_one():
    rng = np.random.default_rng(0)
    n, m, copies = 8, 2, 3
    keys = [jnp.asarray(rng.normal(size=(1 + copies, n)), jnp.float32) for _ in range(3)]
    values = [jnp.asarray(rng.normal(size=m), jnp.float32) for _ in range(3)]
    for cfg in (M.MemoryConfig(capacity=16, key_dim=n, value_dim=m),
                M.MemoryConfig(capacity=16, key_dim=n, value_dim=m, similarity="cosine", center_keys=True),
                M.MemoryConfig(capacity=10, key_dim=n, value_dim=m, full="ring")):
        together, one_by_one = M.init(cfg), M.init(cfg)
        for k, v in zip(keys, values):
            together = acquire_augmented(together, k, v)
            for row in k:
                one_by_one = M.acquire(one_by_one, row, v)
        stored = np.concatenate([np.asarray(k) for k in keys])
        for name in M.Memory.__dataclass_fields__:
            if name == "config":
                continue
            a, b = np.asarray(getattr(together, name)), np.asarray(getattr(one_by_one, name))
            if name == "key_sum":  # a batch's keys summed first, then added: another order of the float32 sum
                np.testing.assert_allclose(a, b, rtol=0, atol=np.finfo(np.float32).eps * len(stored)
                                           * np.abs(stored).sum(0).max())
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
        q = keys[1][2] + 0.01
        # so the answers are the same but for that rounding: with the one-by-one key sum, to the bit
        same_sum = dataclasses.replace(together, key_sum=one_by_one.key_sum)
        np.testing.assert_array_equal(M.use(same_sum, q), M.use(one_by_one, q))
    # a copy whose key is not finite is refused, and only it
    bad = keys[0].at[1, 0].set(jnp.nan)
    mem = acquire_augmented(M.init(M.MemoryConfig(capacity=16, key_dim=n, value_dim=m)), bad, values[0])
    assert int(mem.count) == copies
    with pytest.raises(InputError, match="one value"):
        acquire_augmented(mem, keys[0], jnp.stack([values[0]] * 4))


def test_games_that_teach_each_pair_with_its_copies_store_them_beside_it():
    from eval.pools import FeaturePool, Games, Section, with_taught_copies

    rng = np.random.default_rng(1)
    b, levels, k, n = 2, ("same", "mild"), 7, 5
    sections = (Section("teach", 0, 4, levels), Section("shown", 4, 7, levels))
    pool = FeaturePool(rng.normal(size=(b, 2, k, n)).astype(np.float32), rng.normal(size=(k, 2)).astype(np.float32),
                       rng.normal(size=(k, 10)).astype(np.float32), levels, sections, "test")
    copies = [dataclasses.replace(pool, features=pool.features + 10.0 * (j + 1)) for j in range(2)]
    games = Games(pool, np.array([0, 1]), np.array([[2, 0, 3], [1, 3, 0]]), np.array([[4, 5], [6, 5]]))
    got = with_taught_copies(games, copies, "augmented")
    assert [s.name for s in got.pool.sections] == ["teach", "shown", "augmented0", "augmented1"]
    assert got.teach.shape == (2, 9) and np.array_equal(got.test, games.test)
    for g in range(2):
        for i, t in enumerate(games.teach[g]):  # each taught pose, then its copies, in order
            own, *theirs = got.teach[g, 3 * i:3 * i + 3]
            assert own == t
            for j, c in enumerate(theirs):
                np.testing.assert_array_equal(got.pool.features[:, 0, c], copies[j].features[:, 0, t])
                np.testing.assert_array_equal(got.pool.latents[c], pool.latents[t])  # the same value
                np.testing.assert_array_equal(got.pool.poses[c], pool.poses[t])
