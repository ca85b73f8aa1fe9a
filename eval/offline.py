"""The game on one's own data, offline: teach a memory from images and the poses they show (one CSV
row per image), and answer images with a taught memory (the joint angles per frame, and pictures).

Images come from a folder (its images in name order, the suffixes of ``oneshot.agents.camera``) or
a video file (its frames in order). The poses CSV (``read_poses``) has a header row naming its
columns and one row per image, in the images' order:

- either the 10 joint angles the robot showed, in degrees, named as ``robots.icub.constants.
  POSE_JOINTS`` (``right_shoulder_pitch`` ... ``left_wrist_prosup``), each within iCub_SIM's range
  (``POSE_LIMITS_DEG``, the range G covers); teaching encodes them to the latent with the VAE's
  encoder mean E(p);
- or the latent itself: ``latent_0`` ... ``latent_{m-1}`` (m = 2 for the project's G);
- and optionally ``image``: the image's file name (a folder) or frame number from 0 (a video),
  checked against the image it pairs with.

Everything in the CSV is checked before F runs: a missing or unknown column, a row of the wrong
length, a value that is not a finite number or lies outside a joint's range, as many rows as
images. Each problem is one line naming the file, the row (and the line), the column and what was
expected.

The answers CSV (``ANSWER_COLUMNS``): ``frame`` (0, 1, ...), ``image`` (file name, or the frame
number of a video), the 10 joint angles answered (G of the latent) [deg], ``latent_0`` ...,
``top_pair`` (the stored pair of most attention weight, 0-based, oldest first), ``top_weight``
(its weight), and when judged (``answer --judge``, ``eval.judge``) ``judge_deg`` (empty: nobody).
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from oneshot import memory as M
from oneshot.errors import InputError
from robots.icub import constants as C

JOINTS = C.POSE_JOINTS
"""The joint columns of a poses or answers CSV [deg]."""

IMAGE = "image"
BATCH = 16
"""Images F takes at once."""


def latent_columns(m: int) -> tuple[str, ...]:
    return tuple(f"latent_{j}" for j in range(m))


def answer_columns(m: int, judge: bool = False) -> tuple[str, ...]:
    """The columns of an answers CSV for latents of size m (module docstring), with ``judge_deg``
    last where the answers were judged."""
    return ("frame", IMAGE, *JOINTS, *latent_columns(m), "top_pair", "top_weight") + (("judge_deg",) if judge else ())


# -- images -----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Images:
    """A folder's images in name order, or a video's frames: ``names`` (file names, or None for a
    video), ``frames(limit)`` yields (name, BGR image) in order."""

    path: Path
    names: tuple[str, ...] | None

    @property
    def what(self) -> str:
        return f"the images of {self.path} (in name order)" if self.names is not None else f"the frames of {self.path}"

    def frames(self, limit: int | None = None) -> Iterator[tuple[str, np.ndarray]]:
        import cv2

        if self.names is not None:
            for name in self.names[:limit]:
                image = cv2.imread(str(self.path / name), cv2.IMREAD_COLOR)
                if image is None:
                    raise InputError(f"{self.path / name}: not an image OpenCV can read; expected a colour image")
                yield name, image
            return
        cap = cv2.VideoCapture(str(self.path))
        try:
            i = 0
            while limit is None or i < limit:
                ok, image = cap.read()
                if not ok:
                    return
                yield str(i), image
                i += 1
        finally:
            cap.release()

    def count(self, limit: int | None = None) -> int:
        """The number of images (of a video: decoded, up to ``limit``)."""
        if self.names is not None:
            return len(self.names)
        return sum(1 for _ in self.frames(limit))


def open_images(source, field: str = "IMAGES_OR_VIDEO") -> Images:
    """A folder of images or a video file, checked: InputError when it is neither, holds no image,
    or the video cannot be opened."""
    import cv2

    from oneshot.agents.camera import IMAGE_SUFFIXES

    path = Path(source)
    if path.is_dir():
        names = tuple(sorted(p.name for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()))
        if not names:
            raise InputError(f"{field} {path}: the folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
        return Images(path, names)
    if not path.is_file():
        raise InputError(f"{field} {path}: no such folder or video file")
    cap = cv2.VideoCapture(str(path))
    ok = cap.isOpened() and cap.read()[0]
    cap.release()
    if not ok:
        raise InputError(f"{field} {path}: cannot open it as a video (OpenCV reads no frame); expected a video "
                         "file or a folder of images")
    return Images(path, None)


# -- the poses CSV ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Poses:
    """What a poses CSV holds: ``kind`` "joints" ((N, 10) degrees) or "latent" ((N, m))."""

    path: Path
    kind: str
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.values)


def _columns(path: Path, header: list[str]) -> tuple[str, list[str]]:
    """(kind, the value columns in order) of a poses CSV's header, or InputError."""
    names = [h.strip() for h in header]
    seen = set()
    for name in names:
        if name in seen or not name:
            raise InputError(f"{path}: header column {name!r} is {'empty' if not name else 'given twice'}; "
                             "expected distinct column names")
        seen.add(name)
    joints = [j for j in JOINTS if j in seen]
    latents = sorted((n for n in seen if n.startswith("latent_")), key=lambda n: (len(n), n))
    if joints and latents:
        raise InputError(f"{path}: header has joint columns ({joints[0]}, ...) and latent columns ({latents[0]}, ...); "
                         "expected one kind: the 10 joint angles or the latent")
    if latents:
        want = list(latent_columns(len(latents)))
        if latents != want:
            raise InputError(f"{path}: latent columns {', '.join(latents)}; expected {', '.join(want)}")
        kind, value_columns = "latent", want
    elif joints:
        missing = [j for j in JOINTS if j not in seen]
        if missing:
            odd = [n for n in names if n not in JOINTS and n != IMAGE]
            also = f" (the header has the unknown column {odd[0]!r})" if odd else ""
            raise InputError(f"{path}: column {missing[0]!r} is missing{also}; expected all 10 joint columns "
                             f"({', '.join(JOINTS)}) in degrees")
        kind, value_columns = "joints", list(JOINTS)
    else:
        raise InputError(f"{path}: no pose columns in the header {names}; expected the 10 joint angles in degrees "
                         f"({', '.join(JOINTS)}) or the latent (latent_0, latent_1)")
    unknown = [n for n in names if n not in value_columns and n != IMAGE]
    if unknown:
        raise InputError(f"{path}: unknown column {unknown[0]!r}; expected only {', '.join(value_columns)} and "
                         f"optionally {IMAGE}")
    return kind, value_columns


def _number(path: Path, row: int, line: int, column: str, text: str, kind: str) -> float:
    unit = "an angle in degrees" if kind == "joints" else "a latent value"
    try:
        x = float(text)
    except ValueError:
        x = None
    if x is None or not np.isfinite(x):
        raise InputError(f"{path}: row {row} (line {line}), column {column!r}: {text.strip()!r} is not a finite "
                         f"number; expected {unit}")
    if kind == "joints":
        lo, hi = C.POSE_LIMITS_DEG[JOINTS.index(column)]
        if not lo <= x <= hi:
            raise InputError(f"{path}: row {row} (line {line}), column {column!r}: {x:g} deg is outside the "
                             f"joint's range; expected {lo:g} to {hi:g} deg (iCub_SIM's limits)")
    return x


def read_poses(path, images: Images) -> Poses:
    """The poses CSV at ``path`` (module docstring), checked against ``images`` (one row each).

    Raises:
      InputError: one line naming the file, the row and column, and what was expected.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"--poses {path}: no such file; expected a CSV of one row per image")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = [(reader.line_num, r) for reader in [csv.reader(f)] for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(f"{path}: cannot read it as a CSV ({type(e).__name__}: {e})") from None
    rows = [(line, r) for line, r in rows if any(x.strip() for x in r)]
    if not rows:
        raise InputError(f"{path}: empty; expected a header row and one row per image")
    (_, header), body = rows[0], rows[1:]
    kind, value_columns = _columns(path, header)
    names = [h.strip() for h in header]
    index = {n: i for i, n in enumerate(names)}
    values = np.zeros((len(body), len(value_columns)))
    for r, (line, fields) in enumerate(body, start=1):
        if len(fields) != len(names):
            raise InputError(f"{path}: row {r} (line {line}) has {len(fields)} fields; expected {len(names)}, one per "
                             f"column of the header")
        for j, column in enumerate(value_columns):
            values[r - 1, j] = _number(path, r, line, column, fields[index[column]], kind)
    _check_count(path, len(body), images)
    if IMAGE in index:
        expected = images.names if images.names is not None else [str(i) for i in range(len(body))]
        for r, (line, fields) in enumerate(body, start=1):
            if fields[index[IMAGE]].strip() != expected[r - 1]:
                raise InputError(f"{path}: row {r} (line {line}), column {IMAGE!r}: {fields[index[IMAGE]].strip()!r}; "
                                 f"expected {expected[r - 1]!r} (image {r} of {images.what})")
    return Poses(path, kind, values)


def _check_count(path: Path, rows: int, images: Images) -> None:
    n = images.count(limit=rows + 1)
    if n == rows:
        return
    if images.names is None and n > rows:
        raise InputError(f"{path}: {rows} rows, but {images.path} has more than {rows} frames; expected one row "
                         "per frame")
    raise InputError(f"{path}: {rows} rows; expected {n}, one row per image of {images.what}")


# -- teach and answer -------------------------------------------------------------------------------

def features_of(images: Images, perception, limit: int | None = None) -> tuple[list[str], np.ndarray]:
    """(image names, F of every image (N, n)), in batches of ``BATCH``; InputError naming the
    first image whose features are not finite."""
    names, chunks, batch = [], [], []

    def flush():
        if batch:
            q = np.asarray(perception.batch([im for _, im in batch]), np.float32).reshape(len(batch), -1)
            bad = ~np.all(np.isfinite(q), axis=1)
            if bad.any():
                name = batch[int(np.argmax(bad))][0]
                raise InputError(f"{images.path}: F gives features that are not finite (NaN or inf) for image "
                                 f"{name!r}; expected finite numbers, nothing written")
            chunks.append(q)
            batch.clear()

    for name, image in images.frames(limit):
        names.append(name)
        batch.append((name, image))
        if len(batch) == BATCH:
            flush()
    flush()
    return names, np.concatenate(chunks) if chunks else np.zeros((0, perception.size), np.float32)


def latents_of(poses: Poses, generator) -> np.ndarray:
    """The latents to store: the CSV's own, or E(p), the VAE encoder's mean of its joint angles."""
    if poses.kind == "latent":
        if poses.values.shape[1] != generator.latent_dim:
            raise InputError(f"{poses.path}: {poses.values.shape[1]} latent columns; expected "
                             f"{', '.join(latent_columns(generator.latent_dim))} (G's latent size)")
        return poses.values.astype(np.float32)
    return np.asarray(jax.jit(generator.encode_mean)(jnp.asarray(poses.values, jnp.float32)), np.float32)


def teach(images: Images, poses: Poses, perception, generator, capacity: int,
          options: str | None = None) -> tuple[M.Memory, list[str]]:
    """A session's memory (``eval.session.memory_config`` of the option set ``options``, none: the
    default) holding (F(image i), latent of row i) for every row, ACQUIREd in order: (memory, image names)."""
    from eval import defaults, session

    cfg = session.memory_config(capacity, perception.size, generator.latent_dim, options or defaults.MEMORY)
    latents = latents_of(poses, generator)
    names, keys = features_of(images, perception, limit=len(poses))
    memory = M.acquire_many(M.init(cfg), jnp.asarray(keys), jnp.asarray(latents))
    if int(memory.count) != len(poses):
        raise InputError(f"{poses.path}: the memory stored {int(memory.count)} of {len(poses)} pairs; expected all")
    return memory, names


@dataclasses.dataclass(frozen=True)
class Answers:
    """A memory's answers to frames: names (N,), latents (N, m), poses (N, 10) [deg], the most
    attended pair (N,) and its weight (N,); ``judge`` (N,) [deg] the judge's score of each
    (``eval.judge``, NaN where nobody was found) or None where not judged."""

    names: list[str]
    latents: np.ndarray
    poses: np.ndarray
    top_pair: np.ndarray
    top_weight: np.ndarray
    judge: np.ndarray | None = None

    def rows(self) -> list[list[str]]:
        out = []
        for i, name in enumerate(self.names):
            nums = [*self.poses[i], *self.latents[i]]
            judged = [] if self.judge is None else [f"{self.judge[i]:.9g}" if np.isfinite(self.judge[i]) else ""]
            out.append([str(i), name, *(f"{float(x):.9g}" for x in nums), str(int(self.top_pair[i])),
                        f"{float(self.top_weight[i]):.9g}", *judged])
        return out


def answer(memory: M.Memory, images: Images, perception, generator) -> Answers:
    """USE on every frame in order, one step each as the live system answers (``oneshot.game``'s
    step: a memory that centres queries sees them one after another)."""
    from oneshot.game import make_steps

    if int(memory.count) == 0:
        raise InputError("answer: the memory holds no pairs; expected a taught memory")
    names, queries = features_of(images, perception)
    steps = make_steps(generator.g, with_weights=True, donate=False)
    # weights are over slots; the pairs' order (oldest first) maps slot -> pair for a wrapped ring
    cap, written = memory.config.capacity, int(memory.written)
    order = (written + np.arange(cap)) % cap if memory.config.full == "ring" and written > cap else np.arange(cap)
    pair_of_slot = np.argsort(order)
    lat, pose, top, weight = [], [], [], []
    for q in queries:
        out = steps.use(memory, jnp.asarray(q))
        memory = out.memory
        w = np.asarray(out.weights)
        lat.append(np.asarray(out.latent))
        pose.append(np.asarray(out.pose))
        top.append(int(pair_of_slot[int(np.argmax(w))]))
        weight.append(float(w.max()))
    m = memory.config.value_dim
    return Answers(names, np.asarray(lat, np.float32).reshape(-1, m), np.asarray(pose, np.float64).reshape(-1, 10),
                   np.asarray(top, int), np.asarray(weight))


CAPTION = 28
"""Height of the caption strip under a side-by-side picture [px]."""


def side_by_side(frame: np.ndarray, picture: np.ndarray, caption: tuple[str, str]) -> np.ndarray:
    """(the frame | the answered pose drawn), the frame scaled to the picture's height, each with
    its caption in a white strip beneath: (h + CAPTION, w_frame + w_picture, 3) uint8 BGR."""
    import cv2

    h = picture.shape[0]
    w = max(1, round(frame.shape[1] * h / frame.shape[0]))
    row = np.concatenate([cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA), picture], axis=1)
    out = np.full((h + CAPTION, row.shape[1], 3), 255, np.uint8)
    out[:h] = row
    for x, text in ((0, caption[0]), (w, caption[1])):
        cv2.putText(out, text, (x + 6, h + 19), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return out


RENDER_NAME = "answer_{:05d}.png"
"""The picture of frame i in ``answer --render DIR``."""


def render_answers(images: Images, answers: Answers, folder: Path, size: int = 240) -> list[Path]:
    """One picture per frame into ``folder`` (:data:`RENDER_NAME`), each written atomically:
    the frame | the answered pose drawn (``eval.memory_report.draw_pose``)."""
    from eval.judge import caption
    from eval.memory_report import draw_pose, pose_renderer
    from oneshot.io import write_png

    written = []
    renderer = pose_renderer(size)
    try:
        for i, (name, frame) in enumerate(images.frames(len(answers.names))):
            picture = draw_pose(renderer, answers.poses[i], size)
            caption = (f"frame {i}" + (f": {name}" if name != str(i) else ""),
                       f"answer: most weight on pair {answers.top_pair[i]} ({answers.top_weight[i]:.2f})"
                       + ("" if answers.judge is None else caption(answers.judge[i])))
            written.append(write_png(folder / RENDER_NAME.format(i), side_by_side(frame, picture, caption)))
    finally:
        renderer.close()
    return written


def write_answers(path: Path, answers: Answers) -> Path:
    """The answers CSV (module docstring), atomically."""
    import io as _io

    from oneshot.io import write_bytes

    text = _io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(answer_columns(answers.latents.shape[1], answers.judge is not None))
    writer.writerows(answers.rows())
    return write_bytes(path, text.getvalue().encode())
