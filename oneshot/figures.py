"""Telling the figures in view apart: the examiner's figure joined from the pieces the difference with
the empty room cut it into (:func:`join_parts`), and the front person parted from a bystander who
touches them (:func:`split_figure`). Masks in, masks out; ``oneshot.person`` finds the figures."""

from __future__ import annotations

import cv2
import numpy as np


def join_parts(closed: np.ndarray, labels: np.ndarray, stats: np.ndarray, big: int, reach: int,
               least: float) -> np.ndarray:
    """The labels of the examiner's figure ``big`` and of its parts that the difference with the
    room cut away.

    Where clothes match the room (a dark shirt on a dark backdrop, a pattern of the shirt's colour),
    the changed pixels fall apart into pieces of one body: the legs below the waist, a forearm. A
    piece joins the examiner when

    * its columns overlap the columns of the examiner's torso (the pixels at least half the figure's
      greatest depth inside it, its distance transform): the head above, the legs below; or
    * it is thin (its own greatest depth is less than half the torso's: a limb, not another
      person's body) and comes within ``reach`` pixels of what has joined so far.

    Another person stands beside the examiner with a body of their own, so neither holds for them
    unless they touch the examiner (then they are one figure already; ``split`` parts them).

    Args:
      closed: (H, W) uint8 0/1, the changed pixels after the closing.
      labels: (H, W) int32, its connected figures (0: the room).
      stats: (n, 5) OpenCV's statistics of the figures (``connectedComponentsWithStats``).
      big: the examiner's label (the largest figure).
      reach: [px] how far a limb may lie from the body.
      least: [px] the smallest piece that may join (smaller ones are noise).

    Returns:
      (k,) int labels, ``big`` first.
    """
    n = len(stats)
    area = stats[:, cv2.CC_STAT_AREA]
    left, right = stats[:, cv2.CC_STAT_LEFT], stats[:, cv2.CC_STAT_LEFT] + stats[:, cv2.CC_STAT_WIDTH] - 1
    dist = cv2.distanceTransform(closed, cv2.DIST_L2, 5)
    depth = np.zeros(n, np.float32)
    np.maximum.at(depth, labels.ravel(), dist.ravel())
    torso = depth[big]
    cols = np.flatnonzero((dist * (labels == big) >= 0.5 * torso).any(axis=0))
    pieces = [k for k in range(1, n) if k != big and area[k] >= least]
    joined = {big} | {k for k in pieces if left[k] <= cols.max() and right[k] >= cols.min()}
    thin = [k for k in pieces if depth[k] < 0.5 * torso]
    while True:
        away = cv2.distanceTransform((~np.isin(labels, list(joined))).astype(np.uint8), cv2.DIST_L2, 5)
        gap = np.full(n, np.inf, np.float32)
        np.minimum.at(gap, labels.ravel(), away.ravel())
        new = {k for k in thin if k not in joined and gap[k] <= reach}
        if not new:
            return np.array([big] + sorted(joined - {big}))
        joined |= new


def front_body(depth: np.ndarray, figure: np.ndarray, share: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                             list, int]:
    """The bodies of a figure and the one nearest the robot.

    The bodies are the figure's cores, the 8-connected pixels at least ``share`` of its greatest
    depth inside it (``depth``, its distance transform), of at least a tenth of the largest core's
    area. Everyone stands on the floor, and a camera above it sees the floor the lower the nearer it
    is: the front body is the one whose columns of the figure reach lowest (bodies reaching the same
    row, the image's bottom edge: the larger).

    Returns:
      (the cores' labels (H, W) (0: none), their first columns (k,), their ends (k,), the bodies'
      indices (label - 1), the front body's index).
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats((depth >= share * depth.max()).astype(np.uint8),
                                                          connectivity=8)
    area = stats[1:, cv2.CC_STAT_AREA]
    x0, x1 = stats[1:, cv2.CC_STAT_LEFT], stats[1:, cv2.CC_STAT_LEFT] + stats[1:, cv2.CC_STAT_WIDTH]
    lowest = np.where(figure, np.arange(figure.shape[0])[:, None], -1).max(axis=0)  # each column's lowest pixel
    bodies = [k for k in range(n - 1) if area[k] >= 0.1 * area.max()]
    front = max(bodies, key=lambda k: (lowest[x0[k]:x1[k]].max(), area[k]))
    return labels, x0, x1, bodies, front


def nearest_core(cores: np.ndarray) -> np.ndarray:
    """(H, W) int: the label of the core (``cores``' labels, 0: none) each pixel is nearest to."""
    # distances to the zero pixels of (not a core) label each pixel with its nearest zero's component;
    # each such component lies in one core, so the labels map back to the cores
    _, nearest = cv2.distanceTransformWithLabels((cores == 0).astype(np.uint8), cv2.DIST_L2, 5,
                                                 labelType=cv2.DIST_LABEL_CCOMP)
    of_core = np.zeros(int(nearest.max()) + 1, cores.dtype)
    of_core[nearest[cores > 0]] = cores[cores > 0]
    return of_core[nearest]


def split_figure(mask: np.ndarray, split: float, front: bool = False) -> tuple[np.ndarray, int]:
    """The front person of a figure in which people touch or overlap (a bystander beside and
    behind the examiner), and how many others were parted from them.

    The pixels at least ``split`` x the figure's greatest depth inside it (its distance transform)
    are the bodies' cores: arms, neck and legs are thinner than that and drop out, each torso and
    head stays. The largest core is the examiner's body; with ``front``, the core whose pixels (those
    nearest to it: its person's legs and feet) reach lowest in the image, the person standing
    nearest the robot (a bystander stands behind the examiner, so their feet meet the floor higher
    in the view), the larger core where both reach the image's bottom row. Cores whose columns
    overlap its columns are the same person (head above, legs below); any other core is another
    person. Every pixel of the figure goes to its nearest core, and the examiner keeps the pixels
    nearest to theirs. A figure with one person is returned unchanged.

    Returns:
      ((H, W) bool mask of the front person, the number of people parted from them).
    """
    dist = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    core = (dist >= split * dist.max()).astype(np.uint8)
    n, seeds, stats, _ = cv2.connectedComponentsWithStats(core, connectivity=8)
    if n <= 2:
        return mask, 0
    areas = stats[1:, cv2.CC_STAT_AREA]
    big = int(np.argmax(areas))
    x0 = stats[1:, cv2.CC_STAT_LEFT]
    x1 = x0 + stats[1:, cv2.CC_STAT_WIDTH]
    same = (x0 < x1[big]) & (x1 > x0[big])  # columns overlap the body's columns
    others = (~same) & (areas >= 0.1 * areas[big])
    if not others.any():
        return mask, 0
    core_of = nearest_core(seeds)  # every pixel's nearest core
    if front:  # the body whose nearest pixels reach lowest (then the larger) is the examiner's
        rows = np.broadcast_to(np.arange(mask.shape[0])[:, None], mask.shape)
        lowest = np.full(len(areas), -1)
        np.maximum.at(lowest, core_of[mask] - 1, rows[mask])
        bodies = np.flatnonzero(areas >= 0.1 * areas[big])
        big = int(bodies[np.lexsort((areas[bodies], lowest[bodies]))[-1]])
        same = (x0 < x1[big]) & (x1 > x0[big])
        others = (~same) & (areas >= 0.1 * areas[big])
        if not others.any():
            return mask, 0
    o0, o1 = x0[others], x1[others]
    theirs = ((x0[:, None] < o1[None]) & (x1[:, None] > o0[None])).any(axis=1)
    mine = np.flatnonzero(same | ((areas < 0.1 * areas[big]) & ~theirs)) + 1  # the examiner's cores, specks
    return mask & np.isin(core_of, mine), int(others.sum())


PART_DEPTHS = (0.5, 0.6, 0.7, 0.8)
""":func:`part_by_colour`: the depths (shares of the figure's greatest) tried in turn until the
figure's thick parts fall into bodies apart: two torsos that overlap in the picture merge at the
lower ones."""


def _bodies(depth: np.ndarray, figure: np.ndarray) -> tuple[np.ndarray, list, int] | None:
    """(the cores' labels, the labels of the bodies side by side with the front body, the front body's
    label) at the first depth of :data:`PART_DEPTHS` where some body lies in other columns than the
    front body's (:func:`front_body`); None where the figure holds one body at every depth."""
    for share in PART_DEPTHS:
        labels, x0, x1, bodies, front = front_body(depth, figure, share)
        others = [k + 1 for k in bodies if x0[k] >= x1[front] or x1[k] <= x0[front]]
        if others:
            return labels, others, front + 1
    return None


def part_by_colour(image: np.ndarray, figure: np.ndarray, depth: np.ndarray, start: str = "nearest",
                   iterations: int = 3) -> np.ndarray:
    """The front person of a figure that holds two people, parted by colour models of both.

    Where a bystander's body touches or overlaps the examiner's in the picture, and their clothes
    share the examiner's colours somewhere, neither the examiner's colours nor the figure's shape
    parts them. Each body's own torso does: the bodies are the figure's thick parts (:func:`_bodies`),
    the front one (reaching lowest) seeds the examiner's colour model, the others the bystander's
    together with the room outside the figure, and OpenCV's GrabCut (Gaussian mixtures of both, a
    smoothness term between neighbours) gives every other pixel of the figure to the more likely
    side. The examiner is then the piece of their side that holds the front body. A figure of one
    body is returned as it is.

    Args:
      image: (H, W, 3) uint8 BGR.
      figure: (H, W) bool, the figure that differs from the empty room.
      depth: its distance transform (``oneshot.colours.figure_depth``).
      start: where GrabCut starts the figure's other pixels: "nearest", on the side of the body each
        is nearest to (its models then start from each person's own pixels), or "figure", all on the
        examiner's side (the bystander's model starts from their torso and the room alone; it does
        not part two overlapping bodies of flat colours, ``tests/test_person.py``).
      iterations: GrabCut's rounds. OpenCV's random generator is seeded before each call (GrabCut
        starts its mixtures with k-means), so a figure is parted the same in any process and order.
    """
    found = _bodies(depth, figure)
    if found is None:
        return figure
    labels, theirs, front = found
    gc = np.where(figure, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    if start == "nearest":  # each pixel of the figure on the side of the body it is nearest to
        gc[figure & np.isin(nearest_core(labels), theirs)] = cv2.GC_PR_BGD
    gc[labels == front] = cv2.GC_FGD
    gc[np.isin(labels, theirs)] = cv2.GC_BGD
    cv2.setRNGSeed(0)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(image, gc, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    mine = figure & ((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD))
    _, pieces = cv2.connectedComponents(mine.astype(np.uint8), connectivity=8)
    keep = np.unique(pieces[(labels == front) & mine])
    return np.isin(pieces, keep[keep > 0])


FLOOR_BAND = 0.25
""":func:`off_the_floor`: the bottom band of the examiner's figure, as a share of its height, where
their legs and feet are and their hands do not reach."""


def off_the_floor(labels: np.ndarray, parts: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """The joined parts (:func:`join_parts`, the examiner's figure first) less the pieces on the floor
    beside the examiner's legs: a piece wholly in the bottom :data:`FLOOR_BAND` of the figure's height
    whose columns miss the columns the examiner's own figure takes in that band. A bystander hidden
    behind the examiner but for their shoes, which share the examiner's colours, leaves those shoes
    there (they stand behind and beside); the examiner's own cut-away pieces are limbs, which a hand
    takes above the band, or their feet, which stand under their legs."""
    big = int(parts[0])
    top = stats[parts, cv2.CC_STAT_TOP].min()
    bottom = (stats[parts, cv2.CC_STAT_TOP] + stats[parts, cv2.CC_STAT_HEIGHT]).max()
    band = bottom - FLOOR_BAND * (bottom - top)
    own = np.flatnonzero((labels[int(np.ceil(band)):] == big).any(axis=0))
    keep = [big]
    for k in parts[1:]:
        x0, y0 = stats[k, cv2.CC_STAT_LEFT], stats[k, cv2.CC_STAT_TOP]
        x1 = x0 + stats[k, cv2.CC_STAT_WIDTH]
        beside = y0 >= band and not (own.size and ((own >= x0) & (own < x1)).any())
        if not beside:
            keep.append(int(k))
    return np.array(keep)
