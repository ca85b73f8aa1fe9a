"""Pictures of what the crop view looks at: the eye image with the examiner's square, the mask
against the empty room and the crop F is given (:func:`crop_sheet`), the augmented copies ACQUIRE
stores beside a taught crop (:func:`augment_sheet`), and how well a crop setting finds the examiner
against the simulator's true silhouette (:func:`figure_quality`)."""

from __future__ import annotations

import numpy as np

from eval.views import CROP
from oneshot.errors import InputError
from oneshot.person import CropConfig


def crop_sheet(world, pose_deg, conditions, labels, crop: CropConfig = CROP) -> np.ndarray:
    """What the crop view looks at, a row per condition: the eye image with the examiner's square
    drawn (green), the examiner's mask against the empty room (white; other figures, a bystander,
    grey), and the crop F is given (background and bystanders blanked), scaled to the image height.

    Args:
      world: the renderer (``robots.scene.World``).
      pose_deg: (10,) the robot's pose [deg], which the examiner copies.
      conditions: R conditions (e.g. one base condition under every level).
      labels: R labels, written on the eye images.
      crop: how the examiner is found and cropped.

    Returns:
      (R h, 2 w + h, 3) uint8 BGR, h x w the eye image's size.
    """
    import cv2

    from oneshot.person import changed_mask, person_crop, person_mask
    from robots.scene import label_tile

    conditions = list(conditions)
    if len(labels) != len(conditions) or not conditions:
        raise InputError(f"crop sheet: expected a label per condition, got {len(conditions)} conditions "
                         f"and {len(labels)} labels")
    eyes = world.render(np.tile(np.asarray(pose_deg, float), (len(conditions), 1)), conditions)
    empties = world.empty(conditions)
    rows = []
    for eye, empty, text in zip(eyes, empties, labels):
        where = f"crop sheet, {text}"
        found = person_crop(eye, empty, crop, where)
        chosen, _ = person_mask(eye, empty, crop, where)
        everyone = changed_mask(eye, empty, crop)
        mask = np.where(chosen, 255, np.where(everyone, 96, 0)).astype(np.uint8)
        x0, y0, side = found.box
        boxed = eye.copy()
        cv2.rectangle(boxed, (round(x0), round(y0)), (round(x0 + side), round(y0 + side)), (0, 200, 0), 2)
        h = eye.shape[0]
        rows.append(np.concatenate([label_tile(boxed, text), np.repeat(mask[..., None], 3, -1),
                                    cv2.resize(found.image, (h, h), interpolation=cv2.INTER_AREA)], axis=1))
    return np.concatenate(rows, axis=0)


def figure_quality(world, poses_deg, conditions, configs: dict, per_condition: int) -> dict:
    """How well each crop setting finds the examiner, against the simulator's true silhouette
    (``World.examiner_masks``).

    Args:
      world: the renderer.
      poses_deg: (len(conditions) * per_condition, 10) robot poses [deg], ``per_condition`` for each
        condition in turn.
      conditions: the conditions.
      configs: {name: CropConfig}.
      per_condition: poses per condition.

    Returns:
      {name: {"recall": (N,), "precision": (N,)}}: of each image, the share of the examiner's true
      pixels inside the chosen figure, and the share of the chosen figure that is the examiner (a
      bystander or the room in it lowers it); 0 and 0 where nobody was found.
    """
    from oneshot.person import person_mask

    conditions = list(conditions)
    poses = np.asarray(poses_deg, np.float64)
    if len(poses) != len(conditions) * per_condition or not len(poses):
        raise InputError(f"figure quality: {len(poses)} poses for {len(conditions)} conditions x "
                         f"{per_condition}; expected one pose per image")
    each = [c for c in conditions for _ in range(per_condition)]
    eyes, truth, empties = world.render(poses, each), world.examiner_masks(poses, each), world.empty(conditions)
    out = {}
    for name, cfg in configs.items():
        recall, precision = np.zeros(len(eyes)), np.zeros(len(eyes))
        for i, (eye, true) in enumerate(zip(eyes, truth)):
            try:
                mask, _ = person_mask(eye, empties[i // per_condition], cfg)
            except InputError:
                continue
            both = np.count_nonzero(mask & true)
            recall[i], precision[i] = both / max(np.count_nonzero(true), 1), both / np.count_nonzero(mask)
        out[name] = {"recall": recall, "precision": precision}
    return out


def augment_sheet(world, pose_deg, rows, labels, config=None, crop: CropConfig = CROP) -> np.ndarray:
    """The augmented copies ACQUIRE stores beside a taught crop, and what they stand in for: a row per
    base condition, the crop of the examiner copying ``pose_deg`` as taught (``same``), each of its
    copies (``oneshot.augment``, labelled with their transformation), then the crops of the same pose
    under the row's other levels (another wardrobe, another person, a bystander), which no copy saw.

    Args:
      world: the renderer.
      pose_deg: (10,) the robot's pose [deg].
      rows: rows of conditions, each a base condition (``same``) first, then its other levels.
      labels: the conditions' labels, in the same rows.
      config: the copies (``oneshot.augment.AugmentConfig``; default its defaults).
      crop: how the examiner is found and cropped.

    Returns:
      (R S, (1 + copies + levels - 1) S, 3) uint8 BGR, S the crop's side.
    """
    from oneshot.augment import AugmentConfig, augment_crop
    from oneshot.person import person_crop

    config = AugmentConfig() if config is None else config
    rows, labels = [list(r) for r in rows], [list(t) for t in labels]
    if not rows or any(len(r) != len(t) or not r for r, t in zip(rows, labels)) or len(rows) != len(labels):
        raise InputError(f"augment sheet: expected a label per condition, got {[len(r) for r in rows]} conditions "
                         f"and {[len(t) for t in labels]} labels")
    augs, out = config.augmentations(), []
    for conds, texts in zip(rows, labels):
        eyes = world.render(np.tile(np.asarray(pose_deg, float), (len(conds), 1)), conds)
        empties = world.empty(conds)
        crops = [person_crop(e, b, crop, f"augment sheet, {t}") for e, b, t in zip(eyes, empties, texts)]
        tiles = [_outlined(crops[0].image, f"taught: {texts[0]}")]
        tiles += [_outlined(augment_crop(crops[0], a, crop.fill).image, f"copy {j}: hue +{a.hue_deg:.0f} deg",
                            f"size x{a.scale:.2f}, width x{a.stretch:.2f}") for j, a in enumerate(augs)]
        tiles += [_outlined(c.image, f"seen: {t}") for c, t in zip(crops[1:], texts[1:])]
        out.append(np.concatenate(tiles, axis=1))
    return np.concatenate(out, axis=0)


def _outlined(image: np.ndarray, *lines: str, scale: float = 0.4) -> np.ndarray:
    """A copy of ``image`` with ``lines`` of white text outlined in black in its top-left corner (the
    outline is the text drawn shifted, so it keeps the text's own letter spacing at any size)."""
    import cv2

    out = image.copy()
    for i, text in enumerate(lines):
        y = 14 + round(i * 30 * scale)
        for dx, dy in [(a, b) for a in (-1, 0, 1) for b in (-1, 0, 1) if a or b]:
            cv2.putText(out, text, (5 + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(out, text, (5, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return out
