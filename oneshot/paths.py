"""Where the project keeps what it makes itself (datasets, trained models, cut ONNX graphs, caches).

``ONESHOT_CACHE`` overrides the cache root (default ``~/.cache/oneshot``); nothing is ever fetched
from the internet at run time.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from pathlib import Path
from typing import Iterator


def cache_dir(*parts: str) -> Path:
    """The cache folder (created), or a sub-folder of it."""
    root = Path(os.environ.get("ONESHOT_CACHE", Path.home() / ".cache" / "oneshot")).expanduser()
    path = root.joinpath(*parts)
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
    processes that need the same file build it once: the second waits, then finds it made. An
    advisory ``flock`` (released if the holder dies) on ``lock_path(target)``, a file in the cache
    folder, so nothing is left beside ``target``; where the platform has none, no lock."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(lock_path(target), "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
