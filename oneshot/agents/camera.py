"""The camera agent: frames from a webcam, a video file, a folder of images or any callable -> ``camera``.

Sources (``open_source``):

- an int (or a string of digits): a webcam index for ``cv2.VideoCapture``; the device sets the pace;
- a video file: ``cv2.VideoCapture(path)``, paced at the file's frame rate unless ``fps`` is given;
- a folder: its images (.png, .jpg, .jpeg, .bmp, .tif, .tiff, .webp) in name order, at ``fps``
  (default 10 frames/s);
- a callable returning an (H, W, 3) uint8 BGR image or None when it has no more (e.g. the simulated
  world's robot-eye view), at ``fps`` when given, else as fast as it returns.

Each frame is written to ``camera`` as a ``Frame``. When the source ends (end of file or folder, the
callable returns None, a webcam stops delivering) the agent ends cleanly with a message naming the
source and the number of frames, and, by default, asks the system to stop.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from oneshot.agents.base import Agent, StopAgent, Wake
from oneshot.errors import InputError
from oneshot.extractor import check_image

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
FOLDER_FPS = 10.0


@dataclasses.dataclass(frozen=True)
class Frame:
    """One camera frame on the blackboard.

    Attributes:
      image: (H, W, 3) uint8 BGR.
      index: 0, 1, 2, ... in the order the source gave the frames.
      time: the blackboard clock when the frame was taken [s].
      source: what the frame came from (``"webcam 0"``, a path, ``"callable"``).
    """

    image: np.ndarray
    index: int
    time: float
    source: str


class FrameSource:
    """Something that gives frames: ``read()`` returns an image or None at the end.

    Attributes:
      description: names the source in messages.
      fps: the pace at which the agent should deliver frames (None: the source paces itself).
    """

    description = "source"
    fps: float | None = None

    def read(self) -> np.ndarray | None:
        raise NotImplementedError

    def interrupt(self) -> None:
        """Called from another thread when the system stops: unblock a ``read`` in progress if the
        source can (the default can't; the agent's own waits between frames end at once anyway)."""

    def close(self) -> None:
        pass


class CaptureSource(FrameSource):
    """A webcam index or a video file through ``cv2.VideoCapture``."""

    def __init__(self, target: int | str, fps: float | None = None):
        import cv2

        self.webcam = isinstance(target, int)
        self.description = f"webcam {target}" if self.webcam else str(target)
        if not self.webcam and not Path(target).is_file():
            raise InputError(f"camera: video file {target} does not exist")
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            what = "no webcam at index" if self.webcam else "cannot open video file"
            raise InputError(f"camera: {what} {target}")
        if fps is not None:
            self.fps = fps
        elif not self.webcam:
            file_fps = self._cap.get(cv2.CAP_PROP_FPS)
            self.fps = file_fps if file_fps and np.isfinite(file_fps) and 0 < file_fps <= 1000 else 25.0

    def read(self) -> np.ndarray | None:
        ok, image = self._cap.read()
        return image if ok else None

    def close(self) -> None:
        self._cap.release()


class FolderSource(FrameSource):
    """The images of a folder in name order."""

    def __init__(self, folder: str | os.PathLike, fps: float | None = None):
        folder = Path(folder)
        self.description = str(folder)
        self.paths = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.paths:
            raise InputError(f"camera: folder {folder} holds no images ({', '.join(IMAGE_SUFFIXES)})")
        self.fps = FOLDER_FPS if fps is None else fps
        self._next = 0

    def read(self) -> np.ndarray | None:
        import cv2

        if self._next >= len(self.paths):
            return None
        path = self.paths[self._next]
        self._next += 1
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise InputError(f"camera: cannot read image {path}")
        return image


class CallableSource(FrameSource):
    """Frames from a function of no arguments; None ends the source."""

    def __init__(self, fn: Callable[[], np.ndarray | None], fps: float | None = None, description: str | None = None):
        self._fn = fn
        self.fps = fps
        self.description = description or getattr(fn, "__name__", "callable")

    def read(self) -> np.ndarray | None:
        return self._fn()

    def close(self) -> None:
        """The function's own ``close`` where it has one (called in the camera's thread)."""
        close = getattr(self._fn, "close", None)
        if callable(close):
            close()


def open_source(source, fps: float | None = None) -> FrameSource:
    """A ``FrameSource`` for a webcam index, a video file, a folder, a callable or a ``FrameSource``.

    Args:
      source: see the module docstring.
      fps: frames a second to deliver (None: the source's own pace).

    Raises:
      InputError: the path does not exist, the webcam or file cannot be opened, the folder has no
        images, or ``fps`` is not positive.
    """
    if fps is not None and not (fps > 0 and np.isfinite(fps)):
        raise InputError(f"camera: fps must be > 0, got {fps}")
    if isinstance(source, FrameSource):
        if fps is not None:
            source.fps = fps
        return source
    if isinstance(source, bool):
        raise InputError(f"camera: unknown source {source!r}")
    if isinstance(source, int) or (isinstance(source, str) and source.isdigit()):
        return CaptureSource(int(source), fps)
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if path.is_dir():
            return FolderSource(path, fps)
        if not path.exists():
            raise InputError(f"camera: {path} is neither a webcam index, a video file nor a folder")
        return CaptureSource(str(path), fps)
    if callable(source):
        return CallableSource(source, fps)
    raise InputError(f"camera: unknown source of type {type(source).__name__}")


class CameraAgent(Agent):
    """Reads frames from a source and writes each as a ``Frame`` to ``camera``.

    Args:
      source: a webcam index, a video file, a folder of images, a callable or a ``FrameSource``.
      fps: frames a second (None: the source's pace: a file's frame rate, 10 for a folder, as fast as
        a callable returns, the device's for a webcam).
      name: the agent's name.
      output: the block to write.
      max_frames: end after this many frames (None: when the source ends).
      stops_system: ask the system to stop when the source ends.
    """

    def __init__(self, source, fps: float | None = None, *, name: str = "camera", output: str = "camera",
                 max_frames: int | None = None, stops_system: bool = True):
        super().__init__(name, stops_system=stops_system)
        self.source = open_source(source, fps)
        self.output = output
        self.max_frames = max_frames
        self.frames = 0
        self._t0: float | None = None

    def step(self, wake: Wake) -> bool | None:
        src = self.source
        if self.max_frames is not None and self.frames >= self.max_frames:
            raise StopAgent(f"{src.description}: stopped after {self.frames} frames (max_frames)")
        if src.fps:
            now = time.monotonic()
            if self._t0 is None:
                self._t0 = now
            due = self._t0 + self.frames / src.fps
            if due < now - 1.0 / src.fps:
                self._t0 = now - self.frames / src.fps
            elif self.sleep(due - now):
                return None
        image = src.read()
        if image is None:
            what = "stopped delivering frames" if getattr(src, "webcam", False) else "ended"
            raise StopAgent(f"{src.description}: {what} after {self.frames} frames")
        check_image(image, f"camera frame {self.frames} from {src.description}")
        self.write(self.output, Frame(image, self.frames, self.board.clock(), src.description))
        self.frames += 1
        return None

    def interrupt(self) -> None:
        self.source.interrupt()

    def teardown(self) -> None:
        self.source.close()
