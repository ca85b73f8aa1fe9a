"""Where the project keeps what it makes itself (datasets, trained models, cut ONNX graphs, caches).

The cache root is ``ONESHOT_CACHE`` where it is set, else the platform's user cache folder for
``oneshot`` (``platformdirs``): ``$XDG_CACHE_HOME/oneshot``, by default ``~/.cache/oneshot``, on
Linux; ``~/Library/Caches/oneshot`` on macOS; ``%LOCALAPPDATA%\\oneshot\\Cache`` on Windows. Nothing
is ever fetched from the internet at run time.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path
from typing import Iterator

import filelock
import platformdirs


def cache_root() -> Path:
    """The cache root (not created): ``ONESHOT_CACHE``, else the user cache folder of ``oneshot``."""
    override = os.environ.get("ONESHOT_CACHE")
    if override:
        return Path(override).expanduser()
    return platformdirs.user_cache_path("oneshot", appauthor=False)


def cache_dir(*parts: str) -> Path:
    """The cache folder (created), or a sub-folder of it."""
    path = cache_root().joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path


def lock_path(target: str | os.PathLike) -> Path:
    """The lock file of ``target``: in the cache's ``locks`` folder (never beside ``target``, which
    may be a user's output path), named after ``target`` and a hash of its absolute path."""
    target = Path(target).expanduser().resolve()
    digest = hashlib.sha256(os.fsencode(target)).hexdigest()[:16]
    return cache_dir("locks") / f"{target.name[:80]}-{digest}.lock"


@contextlib.contextmanager
def build_lock(target: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on ``target`` while checking for it and building it, so that two
    processes that need the same file build it once: the second waits (without a time limit), then
    finds it made. A ``filelock.FileLock`` on ``lock_path(target)``, a file in the cache folder, so
    nothing is left beside ``target``: an OS lock (``flock`` on POSIX, ``LockFileEx`` on Windows)
    that the OS releases if the holder dies; on a file system without one, filelock's lock file."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(lock_path(target)):
        yield
