"""Atomic file writing: a result file is either the old one or the complete new one, never half.

A write goes to a hidden temporary file beside the target, ``.<name>.<pid>-<random>.tmp<suffix>``,
which is flushed to disk (``fsync``) and then renamed over the target; on POSIX the folder is
fsynced after the rename so that the new name survives a crash too. A writer killed mid-write
(``kill -9``, power loss) leaves its temporary file behind: the next write to the same path removes
such leftovers, those whose writer process is gone (the pid in the name) and any older than
``STALE_TEMP_S`` seconds. Operating-system errors while writing (no permission, a full disk, a
path under ``/proc``) become one-line ``InputError``s naming the path.

``check_output_dir`` / ``check_output_file`` check a command's output paths before it starts any
long work; ``keep_previous`` moves an existing file aside (``name.1.ext``, ``name.2.ext``, ...)
instead of overwriting it, and ``write_keeping_previous`` moves it back should the new write fail.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
import time
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from oneshot.errors import InputError

STALE_TEMP_S = 300.0
"""A temporary file of an interrupted write older than this [s] is removed even if its pid lives
(the pid may have been reused); a live writer keeps touching its file while it writes."""


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


def _prepare_dir(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise InputError(f"{path}: {_existing_non_folder(path.parent)} is a file, expected a folder") from None
    except OSError as e:
        raise InputError(f"{path}: cannot create folder {path.parent} ({_reason(e)})") from None
    if not os.access(path.parent, os.W_OK):
        raise InputError(f"{path}: folder {path.parent} is not writable")


def _existing_non_folder(folder: Path) -> Path:
    """The first component of ``folder`` that exists and is not a folder (``folder`` itself if none)."""
    for p in [*reversed(folder.parents), folder]:
        if p.exists() and not p.is_dir():
            return p
    return folder


# -- checking output paths up front ---------------------------------------------------------------

def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_can_create(folder: Path, field: str, shown: Path) -> None:
    """``folder`` exists as a writable folder, or can be created (its nearest existing ancestor is a
    writable folder). Probes by creating and removing a hidden file, since permission bits say
    nothing about read-only mounts or ``/proc`` (and everything is allowed to root)."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise InputError(f"{field} {shown}: cannot create folder {folder} ({base} is a file; expected a folder)")
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=f".oneshot-probe.{os.getpid()}-")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(f"{field} {shown}: cannot write in {base} ({_reason(e)}); expected a writable folder") from None


def check_output_dir(path: str | os.PathLike, field: str = "--out", files: Iterable[str] = ()) -> Path:
    """Check, before any long work, that results can be written into the folder ``path``.

    Args:
      path: the output folder (it need not exist yet; nothing is created).
      field: the option that named it, for the message (e.g. ``--out``).
      files: names of the files the command will write there; none may be an existing folder.

    Returns:
      ``path`` as a Path.

    Raises:
      InputError: ``path`` is a file, a file the command writes is a folder, or the folder cannot
        be written or created.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"{field} {path}: is a file, expected a folder (new or existing) to write results into")
    for name in files:
        if (path / name).is_dir():
            raise InputError(f"{field} {path}: {path / name} is a folder, expected a file there (or nothing)")
    _check_can_create(path, field, path)
    return path


def check_output_file(path: str | os.PathLike, field: str = "--out") -> Path:
    """Check, before any long work, that the file ``path`` can be written (created or replaced).

    Raises:
      InputError: ``path`` is a folder, or its folder cannot be written or created.
    """
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{field} {path}: is a folder, expected a file path (e.g. {path / 'result.npz'})")
    if path.name in ("", ".", ".."):
        raise InputError(f"{field} {path}: expected a file path, got a folder name")
    _check_can_create(path.parent, field, path)
    return path


def keep_previous(path: str | os.PathLike) -> Path | None:
    """Move an existing file ``path`` aside to the first free ``stem.N.suffix`` (N = 1, 2, ...), so
    that writing ``path`` again loses nothing. Returns where it went, or None if there was no file."""
    path = Path(path)
    if not path.is_file():
        return None
    n = 1
    while True:
        target = path.with_name(f"{path.stem}.{n}{path.suffix}")
        if not target.exists():
            break
        n += 1
    try:
        os.replace(path, target)
    except OSError as e:
        raise InputError(f"{path}: cannot keep the previous file as {target} ({_reason(e)})") from None
    return target


def write_keeping_previous(path: str | os.PathLike, write) -> Path | None:
    """Write ``path`` by ``write(path)`` (an atomic write), a file already there first moved aside by
    ``keep_previous``; should the write fail, that file moves back, so ``path`` holds either the old
    file or the whole new one. Returns where the old file went, or None if there was none."""
    path = Path(path)
    previous = keep_previous(path)
    try:
        write(path)
    except BaseException:
        if previous is not None and not path.exists():
            os.replace(previous, path)
        raise
    return previous


# -- atomic writes --------------------------------------------------------------------------------

def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    except (OSError, ValueError, OverflowError):
        return True  # cannot tell: leave it to the age rule
    return True


def remove_stale_temps(path: str | os.PathLike, max_age_s: float = STALE_TEMP_S) -> list[Path]:
    """Remove temporary files left beside ``path`` by interrupted atomic writes of it.

    A temporary file ``.<name>.<pid>-<random>.tmp...`` is stale when its writer (``pid``) no longer
    runs or when it is older than ``max_age_s``; one in the older format without a pid
    (``.<name>.<8 random characters><suffix>``) when it is older than ``max_age_s``.

    Returns:
      The files removed.
    """
    path = Path(path)
    name = re.escape(path.name)
    ours = re.compile(rf"^\.{name}\.(\d+)-[a-z0-9_]{{8}}\.tmp(\.[^/]*)?$")
    suffixes = "|".join(re.escape(x) for x in {path.suffix, ".npz", ".png", ".gif", ".jsonl"} if x)
    legacy = re.compile(rf"^\.{name}\.[a-z0-9_]{{8}}({suffixes})?$")
    removed = []
    try:
        candidates = [p for p in path.parent.iterdir() if p.name.startswith(f".{path.name}.")]
    except OSError:
        return removed
    now = time.time()
    for p in candidates:
        m = ours.match(p.name)
        if m is None and not legacy.match(p.name):
            continue
        try:
            old = now - p.lstat().st_mtime > max_age_s
        except OSError:
            continue
        if old or (m is not None and not _pid_alive(int(m.group(1)))):
            try:
                p.unlink()
                removed.append(p)
            except OSError:
                pass
    return removed


def _fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (POSIX); filesystems that cannot fsync a folder are skipped."""
    if os.name != "posix":
        return
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    The temporary file is fsynced before the rename and the folder after it (POSIX). Stale
    temporary files of earlier, interrupted writes of ``path`` are removed first
    (``remove_stale_temps``). An ``OSError`` while writing (in the ``with`` body too) becomes an
    ``InputError`` naming ``path``.
    """
    path = Path(path)
    _prepare_dir(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder, expected a file path")
    remove_stale_temps(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}-",
                                   suffix=".tmp" + (suffix or path.suffix))
    except OSError as e:
        raise InputError(f"{path}: cannot write ({_reason(e)})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
            yield tmp_path
            _fsync_file(tmp_path)
            os.replace(tmp_path, path)
        except OSError as e:
            raise InputError(f"{path}: cannot write ({_reason(e)})") from None
        _fsync_dir(path.parent)
    finally:
        try:
            tmp_path.unlink()
        except OSError:  # already renamed (FileNotFoundError), or cannot be removed
            pass


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    text = json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n"
    return write_bytes(path, text.encode())


def write_npz(path: str | os.PathLike, **arrays: Any) -> Path:
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return Path(path)


def write_png(path: str | os.PathLike, image_bgr: np.ndarray) -> Path:
    """Write a BGR uint8 image (as OpenCV holds it) to a PNG file atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image_bgr))
    if not ok:
        raise InputError(f"{path}: could not encode image of shape {image_bgr.shape} as PNG")
    return write_bytes(path, buf.tobytes())


def save_figure(fig, path: str | os.PathLike, dpi: int = 120) -> Path:
    """Save a matplotlib figure to PNG atomically and close it."""
    import matplotlib.pyplot as plt

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=dpi, format="png", bbox_inches="tight")
    plt.close(fig)
    return Path(path)


def jsonable(x: Any) -> Any:
    """``x`` with mapping keys as text and arrays (NumPy, JAX, their scalars) as lists and numbers:
    what ``json`` writes (nested dicts, lists and tuples are walked)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        return jsonable(np.asarray(x).tolist())
    return x


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_npz(path: str | os.PathLike, what: str = "file", hint: str = "") -> dict[str, np.ndarray]:
    """All arrays of an .npz file (no pickles), or an InputError naming the file.

    Args:
      path: the file.
      what: what the file should be, for the messages ("no such {what}", "not a readable .npz {what}").
      hint: appended to the missing-file message, e.g. how to make one.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such {what}{' ' + hint if hint else ''}")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except Exception as e:  # zipfile, OSError, ValueError...: all mean an unreadable file
        raise InputError(f"{path}: not a readable .npz {what} ({type(e).__name__}: {e})") from None


def read_image(path: str | os.PathLike, name: str, expected: str) -> np.ndarray:
    """The colour image (H, W, 3) uint8 BGR in the file ``path``, read with OpenCV.

    Args:
      path: the image file.
      name: how messages name it (the path, or the option and the path).
      expected: what it should be, for the messages ("a picture of the empty room").

    Raises:
      InputError: one line, when the file is missing or OpenCV cannot read it.
    """
    import cv2

    if not Path(path).is_file():
        raise InputError(f"{name}: no such file; expected {expected}")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"{name}: not an image OpenCV can read; expected {expected}")
    return image
