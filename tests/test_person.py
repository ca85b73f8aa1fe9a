"""The examiner's crop against the empty room (oneshot.person) and the heads on it (eval.views,
oneshot.extractor.heads.masked_head), each against a small reference built by hand."""

import dataclasses

import numpy as np
import pytest

from eval.pools import Section
from oneshot.errors import InputError
from oneshot.extractor.heads import head, masked_head, patch_weights
from oneshot.person import (IMAGENET_MEAN_BGR, CropConfig, changed_mask, person_crop, person_mask, square_box,
                             torso_box)


def _room(h=120, w=160):
    rng = np.random.default_rng(0)
    return rng.integers(0, 60, (h, w, 3)).astype(np.uint8)  # a textured dark room


def _with_box(room, y0, y1, x0, x1, colour=(200, 180, 40)):
    img = room.copy()
    img[y0:y1, x0:x1] = colour
    return img


def test_a_synthetic_figure_gives_the_expected_square_crop():
    room = _room()
    img = _with_box(room, 30, 90, 70, 100)  # 60 tall, 30 wide
    mask, figures = person_mask(img, room)
    assert figures == 1 and mask.sum() == 60 * 30
    x0, y0, side = square_box(mask, 0.1)
    assert side == pytest.approx(60 * 1.2) and x0 + side / 2 == pytest.approx(85) and y0 + side / 2 == pytest.approx(60)
    crop = person_crop(img, room, CropConfig(size=72, margin=0.1, anchor="box"))  # 1 source px = 1 crop px
    # the figure fills rows 6..65 and columns 21..50 of the crop; everything else is blanked
    inside = crop.image[8:64, 23:49]
    assert np.all(inside == (200, 180, 40))
    assert np.all(crop.image[:4] == IMAGENET_MEAN_BGR) and np.all(crop.image[:, :19] == IMAGENET_MEAN_BGR)
    assert crop.mask[8:64, 23:49].min() == 1.0 and crop.mask[:4].max() == 0.0
    assert crop.mask.sum() == pytest.approx(60 * 30, rel=0.02)


def test_the_largest_figure_is_the_examiner_and_a_bystander_is_blanked():
    room = _room()
    img = _with_box(_with_box(room, 20, 100, 20, 60), 50, 80, 120, 140, colour=(20, 200, 200))
    mask, figures = person_mask(img, room)
    assert figures == 2 and mask[60, 40] and not mask[60, 130]
    keep = person_crop(img, room, CropConfig(blank=False, size=64, anchor="box"))
    blank = person_crop(img, room, CropConfig(size=64, anchor="box"))
    assert not np.any(np.all(blank.image == (20, 200, 200), axis=-1))  # the bystander is gone
    assert keep.box == blank.box


def test_nobody_in_view_or_a_wrong_background_is_refused_in_one_line():
    room = _room()
    with pytest.raises(InputError, match="nobody in view"):
        person_mask(room, room)
    with pytest.raises(InputError, match="nobody in view"):
        person_mask(_with_box(room, 10, 12, 10, 12), room)  # 4 pixels: noise, not a person
    with pytest.raises(InputError, match="differs from the image's"):
        person_mask(room, room[:60])
    with pytest.raises(InputError, match="empty room"):
        person_mask(room, room.astype(np.float32))
    with pytest.raises(InputError, match="threshold"):
        CropConfig(threshold=300)


def test_masked_head_equals_a_hand_computed_weighted_pool_and_the_plain_head_with_a_full_mask():
    rng = np.random.default_rng(1)
    tokens = rng.normal(size=(2, 1 + 16, 3)).astype(np.float32)  # a 4 x 4 patch grid
    full = np.ones((2, 16), np.float32)
    eps = float(np.finfo(np.float32).eps)
    # float32 pooling (head) against float64 (masked_head, rounded once): eps x (16 patches + the
    # mean's 16 + 2 roundings) x the largest |token|, from both sides
    bound = 2 * eps * (16 + 16 + 2) * float(np.abs(tokens).max())
    np.testing.assert_allclose(masked_head(tokens, full, 2, True), head(tokens, 2, True), rtol=0, atol=bound)
    w = np.zeros((2, 16), np.float32)
    w[:, [0, 1, 4]] = [1.0, 0.5, 0.25]  # three patches of the top-left cell, nothing elsewhere
    got = masked_head(tokens, w, 2, False).reshape(2, 4, 3)
    ref = (1.0 * tokens[:, 1] + 0.5 * tokens[:, 2] + 0.25 * tokens[:, 5]) / 1.75
    np.testing.assert_allclose(got[:, 0], ref, rtol=0, atol=2 * eps * 5 * float(np.abs(tokens).max()))  # 3 terms, /1.75
    assert np.all(got[:, 1:] == 0.0)  # cells holding none of the mask
    rel = masked_head(tokens, w, 2, True).reshape(2, 4, 3)
    np.testing.assert_allclose(rel[:, 0], 0.0, atol=eps * float(np.abs(tokens).max()))  # itself is the mean (float64, rounded once)


def test_patch_weights_average_the_mask_over_each_patch():
    m = np.zeros((1, 8, 8), np.float32)
    m[0, :4, :4] = 1.0
    m[0, 4:, 4:6] = 1.0
    np.testing.assert_allclose(patch_weights(m, 2), [[1.0, 0.0, 0.0, 0.5]])


def _body(img, cx, top, height, colour, width=None):
    """A stick person: head, torso, legs and two arms out sideways, ``height`` px tall, its torso
    ``width`` px wide (``height`` / 5 when None)."""
    w = width or height // 5
    img[top:top + w, cx - w // 3:cx + w // 3] = colour  # head
    img[top + w:top + 3 * w, cx - w // 2:cx + w // 2] = colour  # torso
    img[top + 3 * w:top + height, cx - w // 2:cx - w // 6] = colour  # legs
    img[top + 3 * w:top + height, cx + w // 6:cx + w // 2] = colour
    img[top + w + 2:top + w + 5, cx - 2 * w:cx + 2 * w] = colour  # arms, 3 px thick
    return img


def test_touching_people_are_parted_and_the_front_one_is_kept():
    room = _room(160, 200)
    alone = _body(room.copy(), 70, 20, 120, (200, 180, 40))
    both = _body(alone.copy(), 140, 26, 90, (40, 200, 200))  # smaller, farther; its arm touches
    lone_mask, _ = person_mask(alone, room, CropConfig(split=0.0))
    assert person_mask(both, room, CropConfig(split=0.0))[1] == 1  # one figure without the split
    mask, figures = person_mask(both, room, CropConfig(split=0.4))
    assert figures == 2
    # the examiner's body is kept whole (head, torso, legs) and nothing of the bystander's body
    body = lone_mask.copy()
    body[:, 70 + 12:] = False  # left of the examiner's right shoulder: the arm may be cut between them
    assert np.all(mask[body])
    assert not mask[:, 120:].any()
    assert mask.sum() >= 0.9 * lone_mask.sum()
    # a single person is never cut
    assert np.array_equal(person_mask(alone, room, CropConfig(split=0.4))[0], lone_mask)


def test_the_front_body_is_kept_when_a_larger_bystander_stands_behind():
    # a bystander of a wider build behind the examiner: their feet meet the floor higher in the view,
    # their torso is larger in the image; the largest body is theirs, the front body the examiner's
    room = _room(170, 220)
    alone = _body(room.copy(), 70, 40, 125, (200, 180, 40), width=20)
    both = _body(alone.copy(), 150, 26, 120, (40, 200, 200), width=34)  # arms touch; feet at row 145, theirs 164
    lone_mask, _ = person_mask(alone, room, CropConfig(split=0.0))
    largest, _ = person_mask(both, room, CropConfig(split=0.4))
    assert not largest[lone_mask].mean() > 0.5  # the largest body is the bystander's
    mask, figures = person_mask(both, room, CropConfig(split=0.4, split_front=True))
    assert figures == 2
    body = lone_mask.copy()
    body[:, 70 + 10:] = False  # the arm may be cut between them
    assert np.all(mask[body]) and not mask[:, 125:].any()
    assert mask.sum() >= 0.9 * lone_mask.sum()
    assert np.array_equal(person_mask(alone, room, CropConfig(split=0.4, split_front=True))[0], lone_mask)
    assert CropConfig(split=0.4, split_front=True).describe() != CropConfig(split=0.4).describe()


def test_two_people_whose_bodies_overlap_are_parted_by_colour_models_of_both():
    # the bystander stands behind and beside the examiner, their torsos overlapping in the picture (a
    # single core at half the figure's depth), in a shirt of the examiner's trousers' colour
    from oneshot.colours import figure_depth
    from oneshot.figures import part_by_colour

    room = _room(170, 220)
    shirt, trousers, other = (200, 60, 40), (40, 160, 60), (180, 180, 200)
    back = _body(room.copy(), 128, 30, 118, other, width=30)
    back[30 + 90:30 + 118, 108:148] = trousers  # the bystander's legs in the examiner's trousers' colour
    both = _body(back, 96, 40, 125, shirt, width=30)
    both[40 + 90:40 + 125, 81:111] = trousers  # the examiner's legs
    alone = _body(room.copy(), 96, 40, 125, shirt, width=30)
    alone[40 + 90:40 + 125, 81:111] = trousers
    true = np.abs(alone.astype(int) - room.astype(int)).max(-1) > 0
    figure = np.abs(both.astype(int) - room.astype(int)).max(-1) > 0
    shade = np.random.default_rng(1).integers(-12, 13, both.shape)  # cloth is shaded, not flat
    both = np.where(figure[..., None], np.clip(both.astype(int) + shade, 0, 255), both).astype(np.uint8)
    alone = np.where(true[..., None], np.clip(alone.astype(int) + shade, 0, 255), alone).astype(np.uint8)
    mask = part_by_colour(both, figure, figure_depth(figure))
    recall, precision = (mask & true).sum() / true.sum(), (mask & true).sum() / mask.sum()
    assert recall >= 0.9 and precision >= 0.95, (recall, precision)
    assert np.array_equal(part_by_colour(both, figure, figure_depth(figure)), mask)  # the same every call
    # started all on the examiner's side, the bystander's model is their torso's and the room's alone:
    # it keeps them (precision 0.66 here), the case the geometric start is for
    loose = part_by_colour(both, figure, figure_depth(figure), start="figure")
    assert (loose & true).sum() / loose.sum() < 0.8
    assert figure.sum() > 1.3 * true.sum()  # the figure held much of the bystander
    # one person: returned as it is
    assert np.array_equal(part_by_colour(alone, true, figure_depth(true)), true)
    assert CropConfig(part_colours="nearest").describe() != CropConfig().describe()
    with pytest.raises(InputError, match="part_colours"):
        CropConfig(part_colours="grabcut")


def test_a_hidden_bystander_s_shoes_beside_the_examiner_s_feet_are_left_out_and_a_hand_is_not():
    room = _room(160, 200)
    img = _body(room.copy(), 100, 20, 120, (200, 180, 40), width=24)  # legs in columns 88-96 and 104-112
    img[130:138, 60:73] = (30, 200, 200)  # shoes on the floor beside the feet, 16 px from the left leg
    img[44:53, 40:49] = (200, 180, 40)  # the examiner's hand, cut off the arm's end by 4 px
    shoes = np.zeros(img.shape[:2], bool)
    shoes[130:138, 60:73] = True
    hand = np.zeros_like(shoes)
    hand[44:53, 40:49] = True
    joined, _ = person_mask(img, room, CropConfig())
    assert joined[shoes].all() and joined[hand].all()  # both join as the examiner's own cut-away parts
    mask, _ = person_mask(img, room, CropConfig(floor_pieces=True))
    assert not mask[shoes].any() and mask[hand].all()
    assert np.array_equal(mask | shoes, joined)  # nothing else changes
    assert CropConfig(floor_pieces=True).describe() != CropConfig().describe()


def test_parts_of_the_examiner_cut_apart_by_the_room_are_joined_and_a_bystander_is_not():
    # The examiner's shirt matches the room across the torso (rows 58..69 show the room itself)
    # and at the right forearm (columns 40..51): gaps wider than the closing, so the difference
    # falls apart into the legs' piece (the largest), the head, shoulders and arms, and a forearm's end.
    room = _room(160, 220)
    cut = _body(room.copy(), 70, 20, 120, (200, 180, 40))  # torso rows 44..91, arms 22..117
    cut[58:70] = room[58:70]
    cut[:, 40:52] = room[:, 40:52]
    with_bystander = _body(cut.copy(), 180, 50, 70, (40, 200, 200))  # apart, smaller, a body of its own
    examiner = changed_mask(cut, room)  # every pixel of the examiner that differs from the room
    alone, _ = person_mask(cut, room, CropConfig(join=0))
    assert alone.sum() < 0.7 * examiner.sum()  # the largest piece alone misses the rest
    for img, people in ((cut, 1), (with_bystander, 2)):
        mask, figures = person_mask(img, room)  # the default joins the parts
        assert np.all(mask[examiner]) and figures == people
        assert not mask[:, 140:].any()  # nothing of the bystander
        ys, xs = np.nonzero(examiner)  # and nothing outside the examiner's box
        assert not mask[:ys.min()].any() and not mask[ys.max() + 1:].any() and not mask[:, xs.max() + 1:].any()
    # the crop's box spans the whole examiner again
    assert square_box(person_mask(cut, room)[0], 0.0) == square_box(examiner, 0.0)
    with pytest.raises(InputError, match="join"):
        CropConfig(join=-1)


def test_the_grey_crop_drops_colour_only():
    room = _room()
    img = _with_box(room, 30, 90, 70, 100, colour=(10, 200, 90))
    grey = person_crop(img, room, CropConfig(gray=True, size=72, margin=0.1, anchor="box")).image
    colour = person_crop(img, room, CropConfig(size=72, margin=0.1, anchor="box")).image
    assert np.all(grey[20, 30] == grey[20, 30, 0]) and not np.all(colour[20, 30] == colour[20, 30, 0])
    np.testing.assert_array_equal(grey[:4], colour[:4])  # the blanked background is the same


def test_the_torso_anchored_crop_ignores_the_arms_and_the_legs_leaving_the_frame():
    room = _room(200, 200)
    down = _body(room.copy(), 100, 20, 150, (200, 180, 40))
    up = room.copy()
    _body(up, 100, 20, 150, (200, 180, 40))
    up[20 + 30 + 2:20 + 30 + 5] = room[20 + 30 + 2:20 + 30 + 5]  # no arms out sideways ...
    up[0:52, 60:63] = (200, 180, 40)  # ... but raised (touching the frame's top)
    up[0:52, 137:140] = (200, 180, 40)
    cut = room.copy()
    _body(cut, 100, 60, 150, (200, 180, 40))  # 40 px lower: the legs leave the frame
    cfg = CropConfig(size=100, anchor="torso")
    boxes = [torso_box(person_mask(im, room, cfg)[0], cfg) for im in (down, up, cut)]
    w = 30  # the torso's width: height // 5
    for x0, y0, side in boxes:
        assert side == pytest.approx(cfg.torso_sides * w, rel=0.1)
        assert x0 + side / 2 == pytest.approx(100, abs=2)
    assert boxes[2][1] - boxes[0][1] == pytest.approx(40, abs=3)  # it follows the body down
    assert boxes[1][1] == pytest.approx(boxes[0][1], abs=3)  # raised arms do not move it


class _TokenF:
    """A stand-in F: 1 + 4x4 tokens of 3 numbers, each patch's mean colour (and the CLS their mean)."""

    def tokens(self, images):
        images = np.asarray(images, np.float32)
        b, s = images.shape[0], images.shape[1] // 4
        patches = images.reshape(b, 4, s, 4, s, 3).mean(axis=(2, 4)).reshape(b, 16, 3)
        return np.concatenate([patches.mean(1, keepdims=True), patches], 1)

    def heads(self, images, specs):
        t = self.tokens(np.stack([cv2_resize(im) for im in images]))
        return {sp: head(t, *(sp if isinstance(sp, tuple) else (sp, False))) for sp in specs}


def cv2_resize(im):
    import cv2

    return cv2.resize(im, (64, 64))


def test_crop_heads_are_the_heads_of_the_crops_tokens_and_views_keep_their_order():
    from eval import views

    room = _room()
    imgs = np.stack([_with_box(room, 30, 90, 70, 100), _with_box(room, 20, 100, 40, 90, colour=(90, 20, 220))])
    crop = CropConfig(size=64)
    f = _TokenF()
    heads = {"c4": views.CropHead(4, True), "m2": views.CropHead(2, False, True), "c0": views.CropHead(0)}
    got = views.crop_features(f, imgs, room, heads, crop)
    crops = [person_crop(im, room, crop) for im in imgs]
    tokens = f.tokens(np.stack([c.image for c in crops]))
    np.testing.assert_array_equal(got["c4"], head(tokens, 4, True))
    np.testing.assert_array_equal(got["c0"], head(tokens, 0))
    w = patch_weights(np.stack([c.mask for c in crops]), 4)
    np.testing.assert_array_equal(got["m2"], masked_head(tokens, w, 2, False))
    # blanked: a corner patch of the crop, beside the figure, is the ImageNet mean colour, not the room
    np.testing.assert_allclose(tokens[0, 1], IMAGENET_MEAN_BGR, atol=0.5)
    mixed = views.features(f, imgs, room, {"whole": (4, True), "c4": heads["c4"]})
    assert list(mixed) == ["whole", "c4"]
    np.testing.assert_array_equal(mixed["c4"], views.crop_features(f, imgs, room, {"c4": heads["c4"]})["c4"])
    np.testing.assert_array_equal(mixed["whole"], f.heads(list(imgs), [(4, True)])[(4, True)])
    assert views.split_views({"whole": 0, "c4": heads["c4"]}) == {"full": {"whole": 0}, "crop": {"c4": heads["c4"]}}
    with pytest.raises(InputError, match="nobody in view"):
        views.crop_features(f, np.stack([room]), room, heads, crop)


def test_mirrored_heads_are_the_heads_of_the_mirrored_view():
    """A Flipped head is the same head on the image mirrored left to right (the crop found there: the
    crop of the image, mirrored), one more view each, and not the unmirrored head (the images are
    not symmetric)."""
    from eval import views

    room = _room()
    imgs = np.stack([_with_box(room, 30, 90, 70, 100), _with_box(room, 20, 100, 40, 90, colour=(90, 20, 220))])
    # an arm to one side, in the figure's own colour (the crop keeps its front person's colours):
    # neither figure is its own mirror
    imgs[0, 35:45, 100:120], imgs[1, 35:45, 100:120] = (200, 180, 40), (90, 20, 220)
    f = _TokenF()
    heads = {"whole": (4, True), "c4": views.CropHead(4, True),
             "whole_m": views.Flipped((4, True)), "c4_m": views.Flipped(views.CropHead(4, True))}
    got = views.features(f, imgs, room, heads)
    assert list(got) == list(heads)
    mirrored = views.features(f, imgs[:, :, ::-1], room[:, ::-1], {"whole": (4, True), "c4": views.CropHead(4, True)})
    for name in ("whole", "c4"):
        np.testing.assert_array_equal(got[f"{name}_m"], mirrored[name])
        assert np.abs(got[f"{name}_m"] - got[name]).max() > 1e-3
    assert list(views.split_views(heads)) == ["full", "crop", "full_flip", "crop_flip"]


def test_augmented_heads_are_the_crop_heads_of_each_augmented_copy_of_the_crop():
    """An Augmented head is its crop head on copy j of the examiner's crop (``oneshot.augment``), the
    copies one view per crop, held (like the mirrored twins) for the teach candidates only."""
    from eval import views
    from oneshot.augment import AugmentConfig, augment_crop

    room = _room()
    imgs = np.stack([_with_box(room, 30, 90, 70, 100), _with_box(room, 20, 100, 40, 90, colour=(90, 20, 220))])
    f, cfg = _TokenF(), AugmentConfig(copies=2)
    heads = {"c4": views.CropHead(4, True), "whole": (4, True)}
    copies = views.augmented_heads(heads, cfg)  # crop heads only: the whole image's room would move too
    assert list(copies) == ["c4_aug0", "c4_aug1"] and views.augmented_of("c4_aug1") == ("c4", 1)
    assert views.augmented_of("c4") is None and views.augmented_of("pool4_relative") is None
    got = views.features(f, imgs, room, {**heads, **copies})
    crops = [person_crop(im, room, views.CROP) for im in imgs]
    for j, aug in enumerate(cfg.augmentations()):
        want = head(f.tokens(np.stack([augment_crop(c, aug).image for c in crops])), 4, True)
        np.testing.assert_array_equal(got[f"c4_aug{j}"], want)
        assert np.abs(got[f"c4_aug{j}"] - got["c4"]).max() > 1e-3
    assert list(views.split_views({**heads, **copies})) == ["full", "crop", "crop_aug"]
    plan = views.head_plan([Section("teach", 0, 4, ("same", "retake")), Section("shown", 4, 6, ("same", "mild"))],
                           copies["c4_aug0"])
    assert [(s.name, s.levels) for s in plan] == [("teach", ("same",)), ("shown", ())]
    assert "augment(n2" in views.describe(copies)  # the copies' settings name their cached pools
    with pytest.raises(InputError, match="copy"):
        views.Augmented(views.CropHead(4, True), 2, cfg)


def test_the_examiners_colours_cut_a_touching_bystander_and_new_clothes_keep_the_figure():
    """With the examiner's colours from a picture of them alone, a bystander in other clothes who
    touches them leaves the figure (the mask is the examiner's box exactly); an examiner in new
    clothes (too little of the figure in their colours) keeps the whole figure; a crop asked to keep
    colours without them is a one-line error."""
    from oneshot.colours import colour_likelihood, examiner_colours

    room = _room()
    alone = _with_box(room, 30, 90, 60, 90)  # the examiner, BGR (200, 180, 40)
    colours = examiner_colours(alone, room)
    assert colours.shape == (30, 32) and colours.max() == 1.0
    crowd = _with_box(alone, 40, 80, 90, 110, colour=(90, 20, 220))  # a bystander touching them (behind: smaller)
    cfg = CropConfig(colours=0.05)
    together, _ = person_mask(crowd, room, CropConfig())
    examiner = np.zeros(room.shape[:2], bool)
    examiner[30:90, 60:90] = True
    bystander = np.zeros(room.shape[:2], bool)
    bystander[40:80, 90:110] = True
    assert together[bystander].all()  # without colours one figure holds both
    cut, _ = person_mask(crowd, room, cfg, colours=colours)
    assert np.array_equal(cut, examiner)
    assert colour_likelihood(crowd, colours)[bystander].max() < 0.05 < colour_likelihood(crowd, colours)[examiner].min()
    # new clothes: the figure has none of the examiner's colours, so it stays whole
    changed = _with_box(_with_box(room, 30, 90, 60, 90, colour=(20, 200, 60)), 40, 100, 90, 130, colour=(90, 20, 220))
    assert np.array_equal(person_mask(changed, room, cfg, colours=colours)[0], person_mask(changed, room)[0])
    with pytest.raises(InputError, match="expected their colours from a picture of them alone"):
        person_mask(crowd, room, cfg)
    with pytest.raises(InputError, match="crop colours 2"):
        CropConfig(colours=2.0)


def test_the_colour_crop_cuts_a_bystander_nearly_as_large_as_the_examiner():
    """``views.CROP_COLOURS``: a bystander in other clothes nearly as large as the examiner (one step
    behind them; here 1,400 px against the examiner's 1,800, so 0.56 of the joined figure has the
    examiner's colours) leaves the colour crop's mask; at the share of 0.6 the setting had before
    it the figure stayed whole (both in the crop). Where under half of the figure has the colours
    (new clothes) it stays whole."""
    from eval import views
    from oneshot.colours import examiner_colours

    room = _room()
    alone = _with_box(room, 30, 90, 60, 90)  # the examiner: 60 x 30 px
    colours = examiner_colours(alone, room)
    crowd = _with_box(alone, 34, 90, 90, 115, colour=(90, 20, 220))  # 56 x 25 px, touching them
    examiner = np.zeros(room.shape[:2], bool)
    examiner[30:90, 60:90] = True
    whole, _ = person_mask(crowd, room, CropConfig())
    assert 0.5 <= examiner.sum() / whole.sum() < 0.6
    bystander = np.zeros(room.shape[:2], bool)
    bystander[34:90, 90:115] = True
    cut, _ = person_mask(crowd, room, views.CROP_COLOURS, colours=colours)
    assert cut[examiner].all() and not cut[bystander].any()
    before = dataclasses.replace(views.CROP_COLOURS, colour_share=0.6)
    assert np.array_equal(person_mask(crowd, room, before, colours=colours)[0], whole)
    changed = _with_box(_with_box(room, 30, 90, 60, 90, colour=(20, 200, 60)), 34, 90, 90, 115, colour=(90, 20, 220))
    assert np.array_equal(person_mask(changed, room, views.CROP_COLOURS, colours=colours)[0], person_mask(changed, room)[0])


def test_the_front_persons_colours_cut_a_bystander_behind_with_no_picture_of_the_examiner():
    """``CropConfig(colours_from="front")`` (the crop view's, ``views.CROP``): the colours come from
    the image itself, from the body whose columns reach lowest (the person nearest the robot), so a
    touching bystander in other clothes standing behind (feet higher in the image) leaves the mask,
    also when their body is the larger one, as a picture of the examiner alone would have done."""
    from eval import views
    from oneshot.colours import examiner_colours, front_colours

    room = _room(160, 200)
    alone = _body(room.copy(), 70, 30, 130, (200, 180, 40))  # the examiner: feet at the bottom edge
    lone, _ = person_mask(alone, room, CropConfig())
    # behind (feet at rows 128 and 118), arms at the examiner's arms' rows; the second one's torso is
    # the wider (28 px against 26: its body, not the examiner's, is the figure's deepest)
    for cx, top, height, width in ((140, 38, 90, None), (150, 28, 90, 28)):
        crowd = _body(alone.copy(), cx, top, height, (40, 60, 220), width)
        whole, _ = person_mask(crowd, room, CropConfig())
        assert whole.sum() > 1.5 * lone.sum()  # one figure of both without colours
        own = front_colours(crowd, whole)
        np.testing.assert_allclose(own, examiner_colours(alone, room), atol=0.05)  # the examiner's, not theirs
        cut, _ = person_mask(crowd, room, views.CROP)
        shown = lone & (crowd == (200, 180, 40)).all(-1)  # the examiner's pixels the bystander left in view
        assert cut[shown].all()
        bystander = whole & ~lone
        assert cut[bystander].sum() <= 0.05 * bystander.sum()
    # alone, the front person is the examiner and the crop keeps their figure
    assert np.array_equal(person_mask(alone, room, views.CROP)[0], lone)
    with pytest.raises(InputError, match="colours_from 'side'"):
        CropConfig(colours=0.1, colours_from="side")


def test_the_front_persons_colours_never_cut_the_examiners_own_arms_away():
    """``takes_a_body``: where the examiner's shirt is the wall's colour, only the outline of their
    arms and their trousers, head and hands differ from the room; the trousers are the figure's
    deepest part and their colours would leave only the legs. The cut takes no body away (only thin
    arms), so the crop keeps the figure whole; a cut that takes a torso away is a bystander's."""
    import cv2

    from eval import views
    from oneshot.colours import front_colours, takes_a_body
    from oneshot.person import _own_colours

    room = _room(160, 200)
    img = room.copy()
    img[100:160, 62:70], img[100:160, 74:82] = (20, 20, 30), (20, 20, 30)  # trousers, two legs 8 px wide
    img[20:36, 66:78] = (60, 90, 140)  # the head
    # both arms held out sideways, their outlines only (sleeves the wall's colour), 3 px thick
    img[44:47, 20:60], img[44:47, 86:126] = (170, 40, 40), (170, 40, 40)
    fig, _ = person_mask(img, room, dataclasses.replace(views.CROP, colours=0.0))  # the figure, uncut
    assert fig[44:47, 20:60].all() and fig[44:47, 86:126].all()  # the arms are the examiner's (joined)
    own = front_colours(img, fig)  # the legs' columns: trousers and head, not the arms
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (views.CROP.close,) * 2)
    unguarded = _own_colours(fig, img, own, views.CROP, k)
    assert not unguarded[44:47, 20:60].any()  # the colours alone would cut both arms away
    cut, _ = person_mask(img, room, views.CROP)
    assert np.array_equal(cut, fig)
    assert not takes_a_body(fig, fig & ~(np.arange(200)[None, :] < 60))  # the left arm alone: thin
    thick = np.zeros_like(fig)
    thick[40:100, 100:140] = True  # a torso, 40 px wide, beside a thin figure
    assert takes_a_body(fig | thick, fig)


def test_lightness_bins_tell_a_bystander_in_darker_grey_from_the_examiner():
    """``CropConfig.value_bins``: greys of any lightness share a hue x saturation bin, so a touching
    bystander in darker grey has the examiner's colours and stays in the figure; with lightness bins
    the bystander leaves it. The histogram gains the lightness axis, and a bad bin count is a
    one-line error."""
    from oneshot.colours import colour_likelihood, examiner_colours

    room = _room()
    alone = _with_box(room, 30, 90, 60, 90, colour=(200, 200, 200))  # the examiner in light grey
    crowd = _with_box(alone, 40, 80, 90, 110, colour=(110, 110, 110))  # a bystander in darker grey
    examiner = np.zeros(room.shape[:2], bool)
    examiner[30:90, 60:90] = True
    bystander = np.zeros(room.shape[:2], bool)
    bystander[40:80, 90:110] = True
    flat, tone = CropConfig(colours=0.1), CropConfig(colours=0.1, value_bins=8)
    hs, hsv = examiner_colours(alone, room, flat), examiner_colours(alone, room, tone)
    assert hs.shape == (30, 32) and hsv.shape == (30, 32, 8) and hsv.max() == 1.0
    assert colour_likelihood(crowd, hs)[bystander].min() > 0.1  # the same grey to hue and saturation
    assert colour_likelihood(crowd, hsv)[bystander].max() < 0.1 < colour_likelihood(crowd, hsv)[examiner].min()
    assert person_mask(crowd, room, flat, colours=hs)[0][bystander].all()
    cut, _ = person_mask(crowd, room, tone, colours=hsv)
    assert cut[examiner].all() and not cut[bystander].any()
    assert "v8" in tone.describe() and "v" not in flat.describe().split("col")[1]
    # the lightness histogram's bins are OpenCV's: on a random image, hue x saturation counted and
    # looked up through them equal cv2.calcHist and cv2.calcBackProject exactly
    import cv2

    from oneshot.colours import COLOUR_BINS, _hsv_bins

    hsv_img = cv2.cvtColor(np.random.default_rng(1).integers(0, 256, (60, 80, 3)).astype(np.uint8), cv2.COLOR_BGR2HSV)
    h, sat, _ = _hsv_bins(hsv_img, 8)
    counts = np.zeros(COLOUR_BINS, np.float32)
    np.add.at(counts, (h, sat), 1.0)
    np.testing.assert_array_equal(counts, cv2.calcHist([hsv_img], [0, 1], None, list(COLOUR_BINS), [0, 180, 0, 256]))
    table = np.random.default_rng(2).random(COLOUR_BINS).astype(np.float32)
    np.testing.assert_array_equal(np.rint(table[h, sat] * 255.0).reshape(hsv_img.shape[:2]),
                                  cv2.calcBackProject([hsv_img], [0, 1], table, [0, 180, 0, 256], 255.0))
    with pytest.raises(InputError, match="value_bins 100"):
        CropConfig(value_bins=100)


def test_the_colour_crop_is_its_own_view_and_needs_the_examiners_colours():
    from eval import views
    from oneshot.colours import examiner_colours

    room = _room()
    alone = _with_box(room, 30, 90, 60, 90)
    crowd = _with_box(alone, 40, 80, 90, 110, colour=(90, 20, 220))
    colours, f = examiner_colours(alone, room), _TokenF()
    heads = {"c4": views.CropHead(4, True), "k4": views.CropHead(4, True, colours=True)}
    assert list(views.split_views(heads)) == ["crop", "crop_colours"] and views.needs_colours(heads)
    got = views.features(f, np.stack([crowd]), room, heads, colours=colours)
    np.testing.assert_array_equal(got["k4"], views.crop_features(f, np.stack([crowd]), room, {"k4": heads["k4"]},
                                                                 views.CROP_COLOURS, colours=colours)["k4"])
    assert np.abs(got["k4"] - got["c4"]).max() > 1e-3  # the bystander left the colour crop
    assert "colours=True" in repr(heads["k4"]) and "colours" not in repr(heads["c4"])  # old cache names kept
    with pytest.raises(InputError, match="picture of them alone"):
        views.features(f, np.stack([crowd]), room, heads)


def test_the_examiner_alone_paints_a_touching_bystander_over_with_the_empty_room():
    """``views.examiner_alone``: a bystander in other clothes who touches the examiner becomes the
    empty room, pixel for pixel, beyond the mask's closing; the examiner's pixels stay; the pose
    view that reads it is its own view, needs the colours, and leaves the plain pose head's name
    (its pools' cache keys) as it was."""
    from eval import views
    from oneshot.colours import examiner_colours

    room = _room()
    alone = _with_box(room, 30, 90, 60, 90)
    crowd = _with_box(alone, 40, 80, 90, 110, colour=(90, 20, 220))
    colours = examiner_colours(alone, room)
    out, mask = views.examiner_alone(crowd, room, colours)
    examiner = np.zeros(room.shape[:2], bool)
    examiner[30:90, 60:90] = True
    assert np.array_equal(mask, examiner)
    np.testing.assert_array_equal(out[examiner], crowd[examiner])
    far = np.zeros(room.shape[:2], bool)
    far[40:80, 90 + views.CROP_COLOURS.close:110] = True  # the bystander beyond the grown mask
    np.testing.assert_array_equal(out[far], room[far])
    heads = {"p": views.PoseHead("dirs"), "q": views.PoseHead("dirs", colours=True)}
    assert list(views.split_views(heads)) == ["pose", "pose_colours"] and views.needs_colours({"q": heads["q"]})
    assert not views.needs_colours({"p": heads["p"]}) and repr(heads["p"]) == "PoseHead(kind='dirs')"


def test_cached_features_of_views_that_find_the_person_are_named_by_its_code(monkeypatch, tmp_path):
    """``views.describe`` (the cached pools' names) holds ``person.code_digest`` for the crop, colour
    and pose views and not for the whole image's; an edit of the code that finds the person gives
    another digest, so features it made before are not reused."""
    import shutil
    from pathlib import Path

    from eval import views
    from oneshot import person

    d = person.code_digest()
    assert d in views.describe(views.CROP_HEADS) and d in views.describe(views.COLOUR_HEADS)
    assert d in views.describe(views.POSE_HEADS) and d not in views.describe({"cls": 0})
    for name in person.PERSON_CODE:
        shutil.copy(Path(person.__file__).parent / name, tmp_path / name)
    monkeypatch.setattr(person, "__file__", str(tmp_path / "person.py"))
    assert person.code_digest() == d
    (tmp_path / "colours.py").write_text((tmp_path / "colours.py").read_text() + "\n# edited\n")
    assert person.code_digest() != d


def test_the_weak_threshold_joins_faint_pixels_that_touch_the_figure_and_no_others():
    """Hysteresis (``CropConfig.weak``): a body part that differs from the room by less than the
    threshold but more than ``weak`` joins where it touches changed pixels (through such pixels);
    a faint patch that touches none, and a part fainter than ``weak``, stay out."""
    room = np.full((120, 160, 3), 120, np.uint8)
    img = room.copy()
    img[20:40, 70:90] = (180, 120, 120)  # the head: 60 over the room in one channel, over the threshold
    img[40:100, 60:100] = (135, 120, 120)  # the shirt, the wall's colour but for its shading: 15 over
    img[60:70, 130:150] = (135, 120, 120)  # a faint patch apart (a reflection): 15 over, touches nothing
    img[100:110, 60:100] = (128, 120, 120)  # below the shirt: 8 over, under the weak threshold
    strong, weak = CropConfig(), CropConfig(weak=12)
    assert changed_mask(img, room, strong).sum() == 20 * 20
    got = changed_mask(img, room, weak)
    assert got[20:100, 60:100].sum() == 20 * 20 + 60 * 40 and got.sum() == 20 * 20 + 60 * 40
    assert not changed_mask(img, room, CropConfig(weak=15))[40:100, 60:100].any()  # 15 is not over 15
    mask, figures = person_mask(img, room, weak)  # (its closing rounds the head's corners into the shirt)
    assert mask[20:40, 70:90].all() and mask[40:100, 60:100].all() and figures == 1
    assert not mask[:, 110:].any() and not mask[101:].any()
    assert CropConfig(weak=12).describe() != CropConfig().describe() and "w" not in CropConfig().describe().split(",")[0]
    for bad in (24, -1, 12.5):
        with pytest.raises(InputError, match="crop weak"):
            CropConfig(weak=bad)


def test_a_shirt_of_the_walls_colour_stays_in_the_mask_with_the_weak_threshold():
    """Measured against the simulator's true silhouette: training people each in a shirt of their
    wall's colour (its pattern kept). Without the weak threshold the difference with the room sees
    the shirt only where its shading differs by more than 24 (a sixth of the body is lost: recall 0.84
    on these 4 images); with the crop view's weak threshold (12) 0.94, and no more of the room."""
    from eval import views
    from robots.examiner.conditions import camouflaged, sample_conditions
    from robots.icub import constants as C
    from robots.scene import World, WorldConfig

    conds = [camouflaged(b) for b in sample_conditions("train", 4, seed=3)]
    assert all(c.shirt_rgb == c.backdrop_rgb and c.validate().split == "train" for c in conds)
    poses = np.random.default_rng(0).uniform(C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1], (4, 10))
    with World(WorldConfig(threads=1)) as world:
        eyes, truth, empties = world.render(poses, conds), world.examiner_masks(poses, conds), world.empty(conds)
    recall, precision = {}, {}
    for name, cfg in (("strong", dataclasses.replace(views.CROP, weak=0)), ("weak", views.CROP)):
        masks = [person_mask(e, b, cfg)[0] for e, b in zip(eyes, empties)]
        recall[name] = np.mean([(m & t).sum() / t.sum() for m, t in zip(masks, truth)])
        precision[name] = np.mean([(m & t).sum() / m.sum() for m, t in zip(masks, truth)])
    assert views.CROP.weak == 12
    assert recall["strong"] < 0.88 and recall["weak"] > 0.92 and recall["weak"] - recall["strong"] > 0.06  # 0.84, 0.94
    assert precision["weak"] > precision["strong"] - 0.01
