"""A cache of feature vectors q = F(image), keyed by image content and extractor identity.

Repeated trials show the extractor the same images again and again; with a cache the ViT runs once
per (image, extractor). The key of an image is the SHA-256 of its pixels, shape, dtype and colour
order; the key of an extractor is ``Extractor.identity`` (model file hash, output, input size, head,
preprocessing). Entries live in memory and, when a folder is given, on disk as one ``.npz`` a
feature (written atomically), so a later process finds them too. Nothing on disk is trusted: an entry
is served only when it is a finite float vector of the expected length; a bad one is said (a warning)
and recomputed. A non-finite feature is never stored.
"""

from __future__ import annotations

import hashlib
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

from oneshot.io import write_npz


def _problem(feature: np.ndarray, size: int | None) -> str:
    """What is wrong with a cached feature ("" if nothing): it must be (n,) floats, all finite."""
    if feature.dtype.kind != "f":
        return f"has dtype {feature.dtype}; expected float32"
    if feature.ndim != 1 or feature.size == 0 or (size is not None and feature.shape != (size,)):
        return f"has shape {feature.shape}; expected ({size if size is not None else 'n'},)"
    with np.errstate(over="ignore"):
        if not np.all(np.isfinite(feature.astype(np.float32))):
            return "holds NaN or inf; expected finite numbers"
    return ""


def image_key(image: np.ndarray, colour: str = "bgr") -> str:
    """The content key of one image.

    Args:
      image: (H, W, C) array, as given to the extractor.
      colour: the colour order the extractor reads it in (``"bgr"`` or ``"rgb"``).

    Returns:
      A 64-character hex SHA-256 over colour order, shape, dtype and pixel bytes.
    """
    a = np.ascontiguousarray(image)
    h = hashlib.sha256()
    h.update(f"{colour}|{a.dtype.str}|{a.shape}|".encode())
    h.update(memoryview(a).cast("B"))
    return h.hexdigest()


class FeatureCache:
    """Features by (extractor identity, image key), in memory and optionally in a folder.

    Args:
      folder: where entries are kept on disk (``<folder>/<identity>/<image key>.npz``); None keeps
        them in memory only. ``oneshot.paths.cache_dir("features")`` is the project's usual place.
      memory: also keep entries in this process's memory.
    """

    def __init__(self, folder: str | os.PathLike | None = None, memory: bool = True):
        self.folder = Path(folder) if folder is not None else None
        self._memory: dict[tuple[str, str], np.ndarray] | None = {} if memory else None
        self.hits = 0
        self.misses = 0
        self.bad = 0  # entries found broken (unreadable, wrong shape, not finite) and not served

    def _file(self, identity: str, key: str) -> Path:
        assert self.folder is not None
        return self.folder / identity / f"{key}.npz"

    def get(self, identity: str, key: str, size: int | None = None) -> np.ndarray | None:
        """The cached feature (n,) float32, or None (a miss).

        An entry is served only when it is a 1-D float vector of finite numbers (of length ``size``
        when given); anything else, like an unreadable file, is said (a ``UserWarning`` naming the
        entry) and counts as a miss, so that the caller recomputes it and ``put`` replaces it.
        """
        if self._memory is not None and (identity, key) in self._memory:
            feature = self._memory[(identity, key)]
            problem = _problem(feature, size)
            if not problem:
                self.hits += 1
                return feature
            del self._memory[(identity, key)]
            self._bad(f"feature cache entry {identity}/{key}", problem)
        elif self.folder is not None:
            path = self._file(identity, key)
            if path.is_file():
                try:
                    with np.load(path, allow_pickle=False) as data:
                        feature = np.asarray(data["feature"])
                except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
                    feature, problem = None, f"is not a readable feature file ({type(e).__name__})"
                else:
                    problem = _problem(feature, size)
                if not problem:
                    feature = feature.astype(np.float32)
                    if self._memory is not None:
                        self._memory[(identity, key)] = feature
                    self.hits += 1
                    return feature
                self._bad(str(path), problem)
        self.misses += 1
        return None

    def _bad(self, where: str, problem: str) -> None:
        self.bad += 1
        warnings.warn(f"{where}: cached feature {problem}; recomputing it", UserWarning, stacklevel=3)

    def put(self, identity: str, key: str, feature: np.ndarray) -> bool:
        """Store one feature (n,) for (identity, key); a non-finite one is never stored.

        Returns:
          Whether it was stored.
        """
        feature = np.asarray(feature, dtype=np.float32)
        if _problem(feature, None):
            return False
        if self._memory is not None:
            self._memory[(identity, key)] = feature
        if self.folder is not None:
            write_npz(self._file(identity, key), feature=feature)
        return True

    def __len__(self) -> int:
        return len(self._memory) if self._memory is not None else 0
