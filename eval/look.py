"""One concept: the robot looks at the room before the person steps in.

A head on the examiner's crop (``eval.views.CROP_HEADS``) finds the examiner as the largest figure
that differs from a picture of the empty room (``oneshot.person``). The live system takes that
picture at the start of a session (:func:`look_first`: everyone steps out of view, the camera's
frames are taken for a moment and their per-pixel median is the picture, which removes most of a
real camera's frame-to-frame noise), or reads one taken earlier with the same camera
(:func:`read_empty`). Either way it is checked before the session starts (:func:`check_empty`):
it must be a colour picture of the camera's frame size, and BlazePose's person detector
(``oneshot.pose``) must find nobody in it; a picture taken with the person in view would make
their old place part of every later difference. The session keeps what it looked at as
``empty.png`` in its output folder.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from oneshot.errors import InputError
from oneshot.person import check_background

LOOK_FRAMES = 10
"""Frames whose median is the empty room's picture."""

LOOK_DELAY_S = 5.0
"""Seconds between asking everyone out of view and taking the empty room's frames."""

PERSON_SCORE = 0.3
"""The person detector's score from which the empty room's picture has a person in it. Below the
detector's own 0.5 (``oneshot.pose.blazepose.PoseConfig.min_detection``): on 48 simulated rooms
(24 training and 24 test conditions, ``sample_conditions(split, 24, seed=3)``) the examiner in
view scored 0.51 at the least and the empty rooms 0.14 at the most, so 0.3 leaves a margin both ways."""

EMPTY_FILE = "empty.png"
"""What a session keeps of the empty room it looked at, in its output folder."""


def look_first(source, frames: int = LOOK_FRAMES, delay_s: float = LOOK_DELAY_S, log=print,
               sleep: Callable[[float], None] = time.sleep) -> np.ndarray:
    """The empty room's picture from a camera: the per-pixel median of ``frames`` frames read after
    ``delay_s`` seconds, said in ``log`` first.

    Args:
      source: a ``oneshot.agents.camera.FrameSource`` (``read`` gives (H, W, 3) uint8 frames, None
        at the end).
      frames: how many frames to take (1..100).
      delay_s: how long everyone has to step out of view [s].
      log: where the robot's request is said.
      sleep: waits ``delay_s`` (tests pass a fake).

    Raises:
      InputError: the source ended before ``frames`` frames, or its frames changed size.
    """
    if not 1 <= int(frames) <= 100 or not 0.0 <= float(delay_s) <= 60.0:
        raise InputError(f"look first: {frames} frames after {delay_s:g} s; expected 1..100 frames and 0..60 s")
    where = getattr(source, "description", "camera")
    log(f"play: look at the room first: everyone out of the camera's view ({where}); the empty room is taken "
        f"in {delay_s:g} s ({frames} frames, their median)")
    sleep(float(delay_s))
    taken = []
    for i in range(int(frames)):
        frame = source.read()
        if frame is None:
            raise InputError(f"{where}: ended after {i} of the {frames} frames of the empty room; expected a camera "
                             "that keeps giving frames")
        if taken and frame.shape != taken[0].shape:
            raise InputError(f"{where}: frame {i} of the empty room is {frame.shape[1]}x{frame.shape[0]}, the first "
                             f"{taken[0].shape[1]}x{taken[0].shape[0]}; expected frames of one size")
        taken.append(np.asarray(frame, np.uint8))
    empty = np.round(np.median(np.stack(taken), axis=0)).astype(np.uint8)
    noise = camera_noise(taken, empty) if len(taken) > 1 else None  # one frame is its own median
    log("play: took the empty room; the person may step in"
        + (f" (the camera's noise: 99.9% of a frame's pixels within {noise:.0f} of it)" if noise is not None else ""))
    from eval.views import CROP

    if noise is not None and CROP.weak and noise >= CROP.weak:
        log(f"play: warning: this camera's frames of the empty room stray up to {noise:.0f} from it (99.9% of a "
            f"frame's pixels), at or over the crop's weak threshold {CROP.weak}: noise beside the examiner may join their "
            "mask; more light or a steadier camera lowers it")
    return empty


def camera_noise(frames, empty: np.ndarray) -> float:
    """How far a camera's frames of the still, empty room stray from its picture ``empty``: in the
    median frame (one with something passing does not count), the 99.9th percentile over pixels of
    the largest channel difference (0..255), what the difference with the room sees of noise alone.
    The crop's weak threshold (``CropConfig.weak``) assumes it stays below; the simulated camera has
    no noise."""
    diff = np.abs(np.stack(frames).astype(np.int16) - empty.astype(np.int16)).max(-1)
    return float(np.median(np.quantile(diff.reshape(len(diff), -1), 0.999, axis=1)))


def read_empty(path: str | Path) -> np.ndarray:
    """The picture of the empty room in the image file ``path`` (BGR uint8), or InputError."""
    from oneshot.io import read_image

    return read_image(path, f"--empty {path}", "a picture of the empty room taken with this camera")


def check_empty(empty: np.ndarray, frame: np.ndarray, where: str = "the empty room", detector=None) -> np.ndarray:
    """``empty`` when it is a picture of ``frame``'s size with nobody in it; else InputError.

    Args:
      empty: the empty room's picture.
      frame: a camera frame of the session (fixes the size).
      where: names the picture in the message (a file, or "the look at the empty room").
      detector: a ``oneshot.pose.blazepose.PoseDetector`` (made here where None).
    """
    check_background(empty, frame, where)
    if detector is None:
        from oneshot.pose.blazepose import PoseDetector

        detector = PoseDetector()
    roi, score = detector.detect(empty)  # without a person found, the best score of any anchor
    if roi is not None or score >= PERSON_SCORE:
        raise InputError(f"{where}: a person is in view (BlazePose's person detector, score {score:.2f} >= "
                         f"{PERSON_SCORE:g}); expected the room with nobody in it")
    return empty


def save_empty(out: Path, empty: np.ndarray) -> Path:
    """Write the empty room's picture as ``out/empty.png``, atomically."""
    import cv2

    from oneshot.io import atomic_path

    path = Path(out) / EMPTY_FILE
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), empty):
            raise InputError(f"{path}: OpenCV could not write the empty room's picture")
    return path
