"""Nuisance directions removed from a session's keys and queries, fitted once and offline.

T(x) = x - (x U) U^T, with U (n, r) the top r within-pose directions of one feature head: the
directions along which one pose's features move when only the room, the person or the light change
(``eval.key_space.within_pose_directions``). The benchmark estimates U on its validation conditions
and chooses r on its selection conditions (``eval.selection.choose_nuisance``; its test rows
``default_nuisance``). A session applies the same T to every key it stores at ACQUIRE and every query
it answers at USE, so ACQUIRE and USE stay one step each; the arithmetic is
``eval.key_space.without_directions``' own, in the features' float32.

The directions a session can take are files named in :data:`NAMES`, written by
``python -m scripts.nuisance_directions`` from the full benchmark's cached validation pool. A file
holds ``directions`` (n, r) float32 and ``meta`` (JSON: the head, the rank, the benchmark run it
comes from and the SHA-256 of the directions). :func:`load` checks it before any work; a Perception
with the directions applied (:func:`applied`) names them in its record, and its identity includes
their hash, so a memory taught with raw keys is never answered with projected ones, or the reverse.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from oneshot import io
from oneshot.errors import InputError

EMBEDDED = Path(__file__).resolve().parent.parent / "train" / "embedded"

NAMES = {"crop_pool8_relative-r8": EMBEDDED / "nuisance-crop_pool8_relative-r8.npz"}
"""The directions a session can remove, by name: the full benchmark's 8 for ``crop_pool8_relative``."""

FORMAT = "oneshot.nuisance/1"


@dataclasses.dataclass(frozen=True, eq=False)
class Directions:
    """Nuisance directions read from a file: its ``name``, ``u`` (n, r) float32 with orthonormal
    columns and ``record`` (what a memory's record keeps of them: name, head, rank, sha256)."""

    name: str
    u: np.ndarray
    record: dict


def digest(u: np.ndarray) -> str:
    """SHA-256 of the directions' float32 bytes (C order) and shape."""
    u = np.ascontiguousarray(u, np.float32)
    return hashlib.sha256(repr(u.shape).encode() + u.tobytes()).hexdigest()


def write(path, u: np.ndarray, head: str, **meta) -> Path:
    """Write the directions ``u`` (n, r) of feature head ``head`` atomically, with ``meta``'s fields."""
    u = np.ascontiguousarray(u, np.float32)
    record = {"format": FORMAT, "head": head, "rank": int(u.shape[1]), "size": int(u.shape[0]),
              "sha256": digest(u), **meta}
    return io.write_npz(path, directions=u, meta=np.asarray(json.dumps(record, sort_keys=True)))


def path_of(name: str) -> Path:
    """The file of the directions named ``name`` (:data:`NAMES`); InputError for another name."""
    if name not in NAMES:
        raise InputError(f"--nuisance {name}: expected one of {', '.join(NAMES)} or none")
    return NAMES[name]


def resolve(head: str | None, nuisance: str | None = "auto") -> str | None:
    """The directions (a name of :data:`NAMES`, or None) a session of F head ``head`` removes:
    ``auto`` gives ``eval.defaults.NUISANCE`` for ``eval.defaults.HEAD`` and none for another head;
    ``none`` (or None) none; a name that one (its head is checked when it is loaded)."""
    from eval import defaults

    if nuisance in (None, "none"):
        return None
    if nuisance == "auto":
        return defaults.NUISANCE if (head or defaults.HEAD) == defaults.HEAD else None
    path_of(nuisance)  # an unknown name is said at once
    return nuisance


def recorded(meta: dict | None) -> str:
    """The directions a saved memory's keys were made with (their name), or "none" (a record without
    them, or none: the files of sessions before the directions were part of one)."""
    rec = ((meta or {}).get("features") or {}).get("nuisance")
    return rec.get("name", "none") if isinstance(rec, dict) else "none"


def load(name: str, size: int, head: str | None = None, path=None) -> Directions:
    """The directions named ``name`` (from :data:`NAMES`, or ``path`` when given), checked for a
    session whose features have ``size`` numbers of feature head ``head``.

    Raises:
      InputError: one line naming the file, the field and the expected value: no such file, a
        missing field, the wrong format, shape or head, non-finite or non-orthonormal columns, or
        a hash that is not the directions'.
    """
    path = Path(path) if path is not None else path_of(name)
    data = io.read_npz(path, "nuisance directions file")
    for field in ("directions", "meta"):
        if field not in data:
            raise InputError(f"{path}: no field {field!r}; expected a file of python -m scripts.nuisance_directions")
    try:
        meta = json.loads(str(data["meta"]))
    except (TypeError, ValueError) as e:
        raise InputError(f"{path}: field 'meta' is not JSON ({e}); expected the record of the directions") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise InputError(f"{path}: field 'meta.format' is {meta.get('format') if isinstance(meta, dict) else meta!r}; "
                         f"expected {FORMAT!r}")
    u = data["directions"]
    if u.dtype != np.float32 or u.ndim != 2 or u.shape[0] != int(size) or not 1 <= u.shape[1] <= u.shape[0]:
        raise InputError(f"{path}: field 'directions' is {u.dtype} {tuple(u.shape)}; expected float32 ({int(size)}, r) "
                         "with 1 <= r (the session's feature size)")
    if head is not None and meta.get("head") != head:
        raise InputError(f"{path}: field 'meta.head' is {meta.get('head')!r}; expected {head!r} (the session's head)")
    if not np.all(np.isfinite(u)):
        raise InputError(f"{path}: field 'directions' holds NaN or inf; expected finite numbers")
    if meta.get("sha256") != digest(u):
        raise InputError(f"{path}: field 'meta.sha256' is {meta.get('sha256')!r}; expected {digest(u)} (the "
                         "directions' own hash: the file was changed after it was written)")
    gram = u.astype(np.float64).T @ u.astype(np.float64)
    # float32 columns rounded from orthonormal float64 ones: |u_i.u_j - delta_ij| <= eps32 (to first order,
    # by Cauchy-Schwarz), plus the float64 factorisation's own n eps64
    bound = float(np.finfo(np.float32).eps) * 1.01 + 10 * u.shape[0] * float(np.finfo(np.float64).eps)
    err = float(np.max(np.abs(gram - np.eye(u.shape[1]))))
    if err > bound:
        raise InputError(f"{path}: field 'directions' has columns {err:.2e} from orthonormal; expected at most "
                         f"{bound:.2e}")
    record = {"name": name, "head": meta.get("head"), "rank": int(u.shape[1]), "sha256": meta["sha256"]}
    return Directions(name, u, record)


def remove(features: np.ndarray, u: np.ndarray) -> np.ndarray:
    """features - (features U) U^T in the features' dtype (``eval.key_space.without_directions``' arithmetic)."""
    f = np.asarray(features)
    u = np.asarray(u, f.dtype)
    return f - (f @ u) @ u.T


def applied(perception, directions: Directions):
    """``perception`` (an ``eval.session.Perception``) with the directions removed from every
    feature it gives; its record names them and its identity includes their hash."""
    u = directions.u

    def wrap(batch):
        return lambda images: remove(np.asarray(batch(images), np.float32), u)

    record = {**perception.record, "nuisance": dict(directions.record),
              "identity": f"{perception.record['identity']}/nuisance-{directions.record['sha256'][:12]}"}
    looks_at = None if perception.looks_at is None else (lambda empty: wrap(perception.looks_at(empty)))
    return dataclasses.replace(perception, record=record, batch=wrap(perception.batch), looks_at=looks_at)
