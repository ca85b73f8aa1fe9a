"""Where the project keeps what it makes itself (datasets, trained models, cut ONNX graphs, caches).

``ONESHOT_CACHE`` overrides the cache root (default ``~/.cache/oneshot``); nothing is ever fetched
from the internet at run time.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator


def cache_dir(*parts: str) -> Path:
    """The cache folder (created), or a sub-folder of it."""
    root = Path(os.environ.get("ONESHOT_CACHE", Path.home() / ".cache" / "oneshot")).expanduser()
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


@contextlib.contextmanager
def build_lock(target: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock beside ``target`` (``target.lock``) while checking for it and
    building it, so that two processes that need the same cached file build it once: the second
    waits, then finds it made. An advisory ``flock`` (released if the holder dies); where the
    platform has none, no lock."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(target.with_name(target.name + ".lock"), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
