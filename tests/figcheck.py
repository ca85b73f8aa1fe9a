"""Checks that a saved figure or picture shows something, for the tests that write them.

``img.std() > 10`` passes for a figure that is only axes and text, for a picture of noise, or for a
contact sheet whose every panel is the same image. These helpers ask for what a reader would see:

* the size lies in the range the figure's layout implies (``expected_size``);
* it is not blank: a real share of the pixels differ from the background (its most common colour),
  and they spread over the picture, not one corner;
* it has several distinct colours: distinct *hues* of saturated pixels, counted on 12 hue bins of
  30 degrees (text, axes and grid lines are black and grey and count for nothing; anti-aliasing
  blends a line with the white background but keeps its hue);
* for contact sheets and rows of pictures: each panel is itself not blank, and the panels differ
  from each other (``distinct_panels``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

HUE_BINS = 12
CHROMA_MIN = 48
"""A pixel is coloured when max - min of its channels is at least this (of 255): grey, black and
white text and axes never are; a matplotlib default-cycle colour is (at least 80) even when
anti-aliasing blends it halfway with white."""
DIFF_LEVEL = 12
"""Two pixels differ when a channel differs by more than this (of 255): above PNG/rendering noise."""


def load(path: str | Path) -> np.ndarray:
    """The image file as (H, W, 3) uint8 BGR; fails if it is missing or does not decode."""
    path = Path(path)
    assert path.is_file() and path.stat().st_size > 0, f"{path}: no figure written"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None, f"{path}: not a readable image"
    return img


def expected_size(figsize_in: tuple[float, float], dpi: float = 120.0, tight: bool = True) -> tuple[tuple[int, int], tuple[int, int]]:
    """((h_min, h_max), (w_min, w_max)) pixels of a matplotlib figure of ``figsize_in`` inches
    (width, height) saved at ``dpi``: exactly that untrimmed, and with ``bbox_inches="tight"`` at
    most that plus titles placed above the figure (a quarter more), at least half (the margins a
    tight box trims are far smaller than half a figure)."""
    w, h = figsize_in[0] * dpi, figsize_in[1] * dpi
    if not tight:
        return (round(h), round(h)), (round(w), round(w))
    return (int(0.5 * h), int(1.25 * h) + 1), (int(0.5 * w), int(1.25 * w) + 1)


def background(img: np.ndarray) -> np.ndarray:
    """The most common colour (3,) of the image."""
    flat = img.reshape(-1, 3).astype(np.int32)
    packed = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]  # one integer per colour
    top = int(np.argmax(np.bincount(packed, minlength=1 << 24)))
    return np.array([top >> 16, (top >> 8) & 255, top & 255], dtype=img.dtype)


def ink(img: np.ndarray, bg: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels that differ from the background."""
    bg = background(img) if bg is None else bg
    return np.any(np.abs(img.astype(np.int16) - bg.astype(np.int16)) > DIFF_LEVEL, axis=-1)


def hues(img: np.ndarray, min_pixels: int) -> int:
    """How many of the 12 hue bins hold at least ``min_pixels`` coloured pixels."""
    px = img.reshape(-1, 3).astype(np.int16)
    chroma = px.max(1) - px.min(1)
    coloured = img.reshape(-1, 1, 3)[chroma >= CHROMA_MIN]
    if len(coloured) == 0:
        return 0
    hue = cv2.cvtColor(coloured, cv2.COLOR_BGR2HSV)[:, 0, 0].astype(int) * 2  # OpenCV hue is 0..179
    counts = np.bincount(hue * HUE_BINS // 360, minlength=HUE_BINS)
    return int(np.sum(counts >= min_pixels))


def check_image(img: np.ndarray, *, size=None, min_ink: float = 0.02, max_ink: float = 1.0, min_hues: int = 0,
                min_span: float = 0.5, name: str = "image") -> dict:
    """Asserts an (H, W, 3) picture shows something; returns what it measured.

    Args:
      size: ((h_min, h_max), (w_min, w_max)) or None.
      min_ink, max_ink: bounds on the share of pixels unlike the background.
      min_hues: at least this many distinct hues, each on at least 0.05% of the pixels (and 20).
      min_span: the non-background pixels reach over at least this share of the rows and of the
        columns (a lone mark in one corner fails).
    """
    assert img.ndim == 3 and img.shape[-1] == 3 and img.dtype == np.uint8, (name, img.shape, img.dtype)
    h, w = img.shape[:2]
    if size is not None:
        (h0, h1), (w0, w1) = size
        assert h0 <= h <= h1 and w0 <= w <= w1, f"{name}: {h}x{w} pixels, expected {h0}-{h1} x {w0}-{w1}"
    mask = ink(img)
    share = float(mask.mean())
    assert min_ink <= share <= max_ink, f"{name}: {100 * share:.2f}% of pixels unlike the background"
    rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
    span = min((rows.max() - rows.min() + 1) / h, (cols.max() - cols.min() + 1) / w)
    assert span >= min_span, f"{name}: content spans only {100 * span:.0f}% of the picture"
    n_hues = hues(img, max(20, int(5e-4 * h * w)))
    assert n_hues >= min_hues, f"{name}: {n_hues} distinct hues, expected at least {min_hues}"
    return {"shape": (h, w), "ink": share, "span": span, "hues": n_hues}


def check_figure(path: str | Path, **kw) -> np.ndarray:
    """``check_image`` on a saved file; returns the image."""
    img = load(path)
    check_image(img, name=str(path), **kw)
    return img


def grid(img: np.ndarray, rows: int, cols: int) -> list[np.ndarray]:
    """The rows x cols equal tiles of an image laid out as a grid (row-major)."""
    h, w = img.shape[0] // rows, img.shape[1] // cols
    assert h * rows == img.shape[0] and w * cols == img.shape[1], (img.shape, rows, cols)
    return [img[r * h:(r + 1) * h, c * w:(c + 1) * w] for r in range(rows) for c in range(cols)]


def picture_panels(img: np.ndarray, min_area: float = 0.004, min_fill: float = 0.5) -> list[np.ndarray]:
    """The pictures (``imshow`` panels) inside a matplotlib figure on a white background: solid
    rectangles of non-background pixels (holes filled), each at least ``min_area`` of the figure, in
    reading order."""
    # the figure's own background: the most common colour of its outer border (the pictures
    # themselves may hold more pixels of another colour, e.g. a black sky)
    border = np.concatenate([img[0], img[-1], img[:, 0], img[:, -1]])[None]
    raw = ink(img, background(border)).astype(np.uint8)
    # fill holes (a white robot inside a framed picture is background-coloured, not ink)
    contours, _ = cv2.findContours(raw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    mask = cv2.drawContours(np.zeros_like(raw), contours, -1, 1, thickness=cv2.FILLED)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=4)
    out = []
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        # a solid rectangle, mostly ink itself: a picture (an empty plot's frame, filled, is not)
        if (area >= min_area * mask.size and area >= 0.9 * w * h and min(w, h) >= 16
                and raw[y:y + h, x:x + w].mean() >= min_fill):
            out.append((y, x, img[y:y + h, x:x + w]))
    rows = sorted(out, key=lambda t: (t[0], t[1]))
    return [p for _, _, p in rows]


COMPARE_WIDTH = 80
PANEL_DIFF_LEVEL = 24
"""Panels are compared area-averaged to ``COMPARE_WIDTH`` pixels wide (which smooths away
anti-aliased edges), a cell differing when a channel differs by more than
``PANEL_DIFF_LEVEL``. A pasted copy differs in no cell; pictures of the examiner in two different
poses differ in about 1% of the cells or more (an arm moved). One picture that matplotlib resampled
at two sub-pixel offsets can differ in up to about 0.7%: counting distinct panels is a lower bound
on how many different pictures a sheet shows, not a duplicate detector for resampled copies."""


def differ(a: np.ndarray, b: np.ndarray, min_changed: float = 0.005) -> bool:
    """Whether two panels differ in at least ``min_changed`` of their cells, both compared at
    ``COMPARE_WIDTH`` pixels wide (at most their own width) and the same aspect."""
    w = min(COMPARE_WIDTH, a.shape[1], b.shape[1])
    h = max(1, round(w * min(a.shape[0], b.shape[0]) / min(a.shape[1], b.shape[1])))
    a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA).astype(np.int16)
    b = cv2.resize(b, (w, h), interpolation=cv2.INTER_AREA).astype(np.int16)
    return bool(np.mean(np.any(np.abs(a - b) > PANEL_DIFF_LEVEL, axis=-1)) >= min_changed)


def distinct_panels(panels: list[np.ndarray], min_changed: float = 0.005) -> int:
    """How many mutually different panels there are (panels equal up to ``differ`` count once)."""
    groups: list[np.ndarray] = []
    for p in panels:
        if all(differ(p, g, min_changed) for g in groups):
            groups.append(p)
    return len(groups)


def check_panels(panels: list[np.ndarray], *, count: int | None = None, min_distinct: int | None = None,
                 min_ink: float = 0.02, min_changed: float = 0.005, name: str = "panels") -> None:
    """Asserts each panel shows something against its own background and that the panels are not
    copies of each other: at least ``min_distinct`` different ones (all of them by default)."""
    if count is not None:
        assert len(panels) == count, f"{name}: {len(panels)} panels found, expected {count}"
    assert panels, f"{name}: no panels"
    for i, p in enumerate(panels):
        share = float(ink(p).mean())
        assert share >= min_ink, f"{name}[{i}]: blank ({100 * share:.2f}% unlike its background)"
    want = len(panels) if min_distinct is None else min_distinct
    got = distinct_panels(panels, min_changed)
    assert got >= want, f"{name}: only {got} of {len(panels)} panels differ from each other (expected {want})"


# Layout checks on a matplotlib figure (a ``Figure`` object, drawn before it is measured): what a
# reader cannot see because something lies on it. All boxes are in display pixels.

OVERLAP_PX = 1.0
"""Two boxes overlap when they share more than this many pixels both across and up (anti-aliased
edges that touch do not count)."""


def captured_figures(monkeypatch, write: bool = True) -> list:
    """Every matplotlib figure the project saves from now on; the list fills as figures are saved.
    ``oneshot.io.save_figure`` still writes each one, or with ``write=False`` only returns its path
    (drawing a figure is what takes the time; the layout checks draw it themselves)."""
    from pathlib import Path

    from oneshot import io

    figs, save = [], io.save_figure

    def keep(fig, path, *a, **k):
        figs.append(fig)
        return save(fig, path, *a, **k) if write else Path(path)

    monkeypatch.setattr(io, "save_figure", keep)
    return figs


def _renderer(fig):
    """Draw ``fig`` with Agg, the renderer its PNG was saved with (a closed figure has lost its
    canvas: give it an Agg one), unless it is drawn and unchanged since; return the renderer."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
        fig.stale = True
    if fig.stale:
        fig.canvas.draw()
    return fig.canvas.get_renderer()


def _overlap(a, b) -> bool:
    return (min(a.x1, b.x1) - max(a.x0, b.x0) > OVERLAP_PX
            and min(a.y1, b.y1) - max(a.y0, b.y0) > OVERLAP_PX)


def legends(fig) -> list:
    """The figure's legends and its axes' legends."""
    return list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]


def _shown_ticks(axis, minor: bool) -> list:
    """The major (or minor) ticks of ``axis`` inside its view interval, in order of location (the
    locator's ticks just outside it are not drawn)."""
    locs = axis.get_minorticklocs() if minor else axis.get_majorticklocs()
    ticks = (axis.get_minor_ticks if minor else axis.get_major_ticks)(len(locs))
    lo, hi = sorted(axis.get_view_interval())
    slack = 1e-9 * (hi - lo)
    inside = sorted((loc, i) for i, loc in enumerate(locs) if lo - slack <= loc <= hi + slack)
    return [ticks[i] for _, i in inside]


def tick_labels(ax, which: str = "x", minor: bool = False) -> list[str]:
    """The non-empty tick labels of ``ax``'s x (or y) axis as drawn, left to right (bottom to top)."""
    _renderer(ax.figure)
    axis = ax.xaxis if which == "x" else ax.yaxis
    return [t.label1.get_text() for t in _shown_ticks(axis, minor) if t.label1.get_visible() and t.label1.get_text()]


def texts(fig) -> list[tuple[str, object]]:
    """(text, box) of every visible, non-empty text the figure draws: titles, axis labels, tick
    labels inside the view, legend entries, annotations."""
    import matplotlib.text as mtext

    r = _renderer(fig)
    axis_owned, shown = set(), []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            axis_owned |= {id(t) for t in axis.findobj(mtext.Text)}
            shown += [axis.label, axis.get_offset_text()]
            for tick in _shown_ticks(axis, False) + _shown_ticks(axis, True):
                shown += [tick.label1, tick.label2]
    shown += [t for t in fig.findobj(mtext.Text) if id(t) not in axis_owned]
    out, seen = [], set()
    for t in shown:
        if id(t) in seen or not t.get_visible() or not t.get_text().strip():
            continue
        seen.add(id(t))
        out.append((t.get_text(), t.get_window_extent(r)))
    return out


def overlapping_texts(fig) -> list[tuple[str, str]]:
    """The pairs of texts of the figure that overlap each other."""
    items = texts(fig)
    return [(a, b) for i, (a, ba) in enumerate(items) for b, bb in items[i + 1:] if _overlap(ba, bb)]


def hidden_by_legends(fig) -> list[str]:
    """What a legend covers: the data lines, markers, scatter points and bars of every axes that
    pass under a legend's box (widened by half the line width and the marker size). Returns
    descriptions (the artist's label, or its kind and axes title)."""
    from matplotlib.transforms import Bbox

    r = _renderer(fig)
    hits = []
    for lg in legends(fig):
        box = lg.get_window_extent(r)
        for ax in fig.axes:
            clip = Bbox.intersection(box, ax.bbox)
            if clip is None or clip.width <= 0 or clip.height <= 0:
                continue
            name = f"in '{ax.get_title()}'"
            for line in ax.lines:
                if line.get_visible() and _line_under(line, clip, fig.dpi):
                    hits.append(f"line {line.get_label()!r} {name}")
            for coll in ax.collections:
                if coll.get_visible() and _collection_under(coll, clip, fig.dpi):
                    hits.append(f"{type(coll).__name__} {coll.get_label()!r} {name}")
            for patch in ax.patches:
                if patch.get_visible() and _overlap(patch.get_window_extent(r), clip):
                    hits.append(f"patch {patch.get_label()!r} {name}")
    return hits


def _collection_under(coll, box, dpi: float) -> bool:
    """Scatter points (their marker size) and line segments (error bars) under ``box``; filled
    bands (``fill_between``'s intervals) may pass under a legend."""
    from matplotlib.collections import LineCollection, PathCollection
    from matplotlib.transforms import Bbox

    if isinstance(coll, PathCollection):
        offsets = coll.get_offset_transform().transform(coll.get_offsets())
        pad = float(np.sqrt(np.max(coll.get_sizes(), initial=1.0))) * dpi / 72 / 2
        return bool(len(offsets)) and _any_inside(offsets, box, pad)
    if isinstance(coll, LineCollection):
        pad = float(np.max(coll.get_linewidths(), initial=1.0)) * dpi / 72 / 2
        wide = Bbox.from_extents(box.x0 - pad, box.y0 - pad, box.x1 + pad, box.y1 + pad)
        tr = coll.get_transform()
        return any(tr.transform_path(p).intersects_bbox(wide, filled=False) for p in coll.get_paths())
    return False


def _any_inside(xy: np.ndarray, box, pad: float) -> bool:
    x, y = xy[:, 0], xy[:, 1]
    return bool(np.any((x >= box.x0 - pad) & (x <= box.x1 + pad) & (y >= box.y0 - pad) & (y <= box.y1 + pad)))


def _line_under(line, box, dpi: float) -> bool:
    from matplotlib.transforms import Bbox

    path = line.get_transform().transform_path(line.get_path())
    marked = line.get_marker() not in (None, "None", "", " ")
    pad = (line.get_linewidth() + (line.get_markersize() if marked else 0)) * dpi / 72 / 2
    wide = Bbox.from_extents(box.x0 - pad, box.y0 - pad, box.x1 + pad, box.y1 + pad)
    if line.get_linestyle() in ("None", "", " ", "none"):  # markers only
        return _any_inside(path.vertices, wide, 0.0)
    return bool(path.intersects_bbox(wide, filled=False))
