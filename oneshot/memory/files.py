"""A memory on disk: :func:`save` writes it (any leading batch of memories) and its config to an
.npz file, atomically; :func:`load` reads one back, trusting nothing in the file until every
invariant that ACQUIRE keeps has been checked (a bad file raises one line naming the file, the
field and what it should hold).

A file may also carry ``meta``, a JSON object the caller gives :func:`save` (the live system
records there which F made the keys and which G the values are latents of); :func:`read_meta`
reads it back. The memory itself never reads it, and files without it load as before.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from oneshot.errors import InputError
from oneshot.io import read_npz, write_npz
from oneshot.memory.config import MemoryConfig
from oneshot.memory.state import _DATA_FIELDS, Memory

FILE_FORMAT = "oneshot.memory/1"


def save(path: str | os.PathLike, memory: Memory, meta: dict | None = None) -> Path:
    """Write a memory (any leading batch of memories) and its config to an .npz file, atomically;
    ``meta``, a JSON object, is kept beside them (:func:`read_meta`)."""
    arrays = {name: np.asarray(getattr(memory, name)) for name in _DATA_FIELDS}
    if meta is not None:
        if not isinstance(meta, dict):
            raise InputError(f"{path}: meta must be a JSON object (a dict), got {type(meta).__name__}")
        arrays["meta"] = np.array(json.dumps(meta))
    return write_npz(
        path,
        format=np.array(FILE_FORMAT),
        config=np.array(json.dumps(memory.config.to_dict())),
        **arrays,
    )


def read_meta(path: str | os.PathLike) -> dict | None:
    """The ``meta`` object a memory file carries (:func:`save`), or None when it carries none.

    Raises:
      InputError: not a memory file, or its ``meta`` is not a JSON object.
    """
    path = Path(path)
    data = read_npz(path, "memory file")
    if "format" not in data or str(data["format"]) != FILE_FORMAT:
        raise InputError(f"{path}: not a oneshot memory file (field 'format' is not {FILE_FORMAT!r})")
    if "meta" not in data:
        return None
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: field 'meta' is not JSON ({e.msg}); expected a JSON object") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: field 'meta' is a JSON {type(meta).__name__}; expected a JSON object")
    return meta


def load(path: str | os.PathLike, expect: MemoryConfig | None = None) -> Memory:
    """Read a memory written by :func:`save`, checking every invariant of the file first.

    The file is not trusted: besides the format, the config and the shapes, each field must hold
    what ACQUIRE could have made (for each memory of a batch):

    * ``count`` and ``written``: integers; 0 <= count <= capacity; ``written`` equals ``count``
      ("reject"), is at least ``count`` ("redundant"), or has min(written, capacity) = count
      ("ring");
    * ``valid``: bool, exactly the first ``count`` slots;
    * every float field finite in the config's dtype, ``query_decay`` in [0, 1];
    * with centring, ``key_sum`` the sum of the valid keys (within the rounding of ``written``
      running-sum updates); with the ring policy, ``ring_next`` the key at slot written % capacity.

    A float64 memory needs jax's x64 mode: loading one without it raises (it would otherwise
    become float32 silently).

    Args:
      path: the .npz file.
      expect: if given, the config the file must hold (else :class:`InputError` naming the fields
        that differ).

    Returns:
      The memory, its arrays on the default device.

    Raises:
      InputError: one line naming the file, the field and what it should hold.
    """
    path = Path(path)
    data = read_npz(path, "memory file")
    if "format" not in data or str(data["format"]) != FILE_FORMAT:
        raise InputError(f"{path}: not a oneshot memory file (field 'format' is not {FILE_FORMAT!r})")
    try:
        config = MemoryConfig.from_dict(json.loads(str(data["config"])))
    except (KeyError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: memory config missing or not JSON ({e})") from None
    except InputError as e:
        raise InputError(f"{path}: {e}") from None
    if expect is not None and expect != config:
        diff = [f"{f.name}={getattr(config, f.name)!r} (expected {getattr(expect, f.name)!r})"
                for f in dataclasses.fields(MemoryConfig) if getattr(config, f.name) != getattr(expect, f.name)]
        raise InputError(f"{path}: memory config differs: " + ", ".join(diff))
    if jax.dtypes.canonicalize_dtype(jnp.dtype(config.dtype)) != jnp.dtype(config.dtype):
        raise InputError(f"{path}: config field 'dtype' is {config.dtype!r} but jax's x64 mode is off, so the "
                         "memory would silently become float32; enable it first "
                         "(jax.config.update('jax_enable_x64', True) or JAX_ENABLE_X64=1)")
    _check_shapes(path, config, data)
    arrays = _checked_fields(path, config, data)
    leaves = {name: jnp.asarray(a) for name, a in arrays.items()}
    return Memory(config=config, **leaves)


def _check_shapes(path: Path, config: MemoryConfig, data: dict[str, np.ndarray]) -> None:
    """Every data field present, with the config's shape after the file's batch of memories."""
    c, n, m = config.capacity, config.key_dim, config.value_dim
    trailing = {"keys": (c, n), "values": (c, m), "valid": (c,), "count": (), "written": (), "key_sum": (n,), "ring_next": (n,),
                "log_scale": (), "query_mean": (n,), "query_decay": ()}
    missing = [k for k in _DATA_FIELDS if k not in data]
    if missing:
        raise InputError(f"{path}: memory file lacks fields {missing}")
    batch = data["count"].shape
    for name, shape in trailing.items():
        want = batch + shape
        if data[name].shape != want:
            raise InputError(f"{path}: field {name!r} has shape {data[name].shape}, config (capacity={c}, key_dim={n}, value_dim={m}) needs {want}")


_FLOAT_FIELDS = ("keys", "values", "key_sum", "ring_next", "log_scale", "query_mean", "query_decay")


def _checked_fields(path: Path, cfg: MemoryConfig, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The file's data fields in the memory's dtypes, once every invariant of :func:`load` holds."""
    _check_dtypes(path, cfg, data)
    count, written, valid = _checked_counts(path, cfg, data)
    dt = np.dtype(cfg.dtype)
    out: dict[str, np.ndarray] = {"valid": valid, "count": count.astype(np.int32), "written": written.astype(np.int32)}
    with np.errstate(over="ignore", invalid="ignore"):
        for name in _FLOAT_FIELDS:
            x = data[name].astype(dt)
            if not np.all(np.isfinite(x)):
                raise _bad(path, name, f"holds NaN or inf (as {cfg.dtype}); expected finite numbers")
            out[name] = x
    decay = out["query_decay"]
    if np.any((decay < 0) | (decay > 1)):
        raise _bad(path, "query_decay", f"is {_first(decay[(decay < 0) | (decay > 1)])}; expected a number in [0, 1]")
    _check_key_stats(path, cfg, out)
    return out


def _bad(path: Path, name: str, what: str) -> InputError:
    return InputError(f"{path}: field {name!r} {what}")


def _first(x: np.ndarray) -> Any:
    return np.asarray(x).ravel()[0].item()


def _check_dtypes(path: Path, cfg: MemoryConfig, data: dict[str, np.ndarray]) -> None:
    """Integer counts, a bool mask and real numbers elsewhere."""
    for name in ("count", "written"):
        if data[name].dtype.kind not in "iu":
            raise _bad(path, name, f"has dtype {data[name].dtype}; expected an integer")
    if data["valid"].dtype != np.bool_:
        raise _bad(path, "valid", f"has dtype {data['valid'].dtype}; expected bool")
    for name in _FLOAT_FIELDS:
        if data[name].dtype.kind not in "fiu":
            raise _bad(path, name, f"has dtype {data[name].dtype}; expected {cfg.dtype}")


def _checked_counts(path: Path, cfg: MemoryConfig, data: dict[str, np.ndarray]):
    """(count, written, valid) once they agree with each other and with the full policy."""
    cap = cfg.capacity
    count = data["count"].astype(np.int64)
    written = data["written"].astype(np.int64)
    valid = data["valid"]
    top = np.iinfo(np.int32).max
    if np.any((count < 0) | (count > cap)):
        raise _bad(path, "count", f"is {_first(count[(count < 0) | (count > cap)])}; expected 0 to capacity={cap}")
    if np.any((written < 0) | (written > top)):
        raise _bad(path, "written", f"is {_first(written[(written < 0) | (written > top)])}; expected 0 to {top}")
    held = valid.sum(axis=-1)
    if np.any(held != count):
        i = tuple(np.argwhere(held != count)[0])
        raise _bad(path, "count", f"is {count[i]} but field 'valid' marks {held[i]} slots; expected the number of valid slots")
    if np.any(valid != (np.arange(cap) < count[..., None])):
        raise _bad(path, "valid", "marks slots other than the first 'count'; expected slots 0 .. count-1 valid and no other")
    if cfg.full == "reject" and np.any(written != count):
        i = tuple(np.argwhere(written != count)[0])
        raise _bad(path, "written", f"is {written[i]} but 'count' is {count[i]}; a 'reject' memory stores each pair once, expected written = count")
    if cfg.full == "redundant" and np.any(written < count):
        i = tuple(np.argwhere(written < count)[0])
        raise _bad(path, "written", f"is {written[i]} but 'count' is {count[i]}; expected written >= count")
    if cfg.full == "ring" and np.any(np.minimum(written, cap) != count):
        i = tuple(np.argwhere(np.minimum(written, cap) != count)[0])
        raise _bad(path, "written", f"is {written[i]} but 'count' is {count[i]}; a ring memory has count = min(written, capacity={cap})")
    return count, written, valid


def _check_key_stats(path: Path, cfg: MemoryConfig, out: dict[str, np.ndarray]) -> None:
    """With centring, the key sum is that of the valid keys; with a ring, ring_next its next key."""
    keys, valid, count, written = out["keys"], out["valid"], out["count"], out["written"]
    if cfg.tracks_key_sum:
        # Each ACQUIRE moves the running sum by at most two roundings of at most eps * |sum|, and
        # |sum| <= count * max|k|; the batched ACQUIRE's sums stay within the same bound; x2 margin.
        ref = np.sum(np.where(valid[..., None], keys.astype(np.float64), 0.0), axis=-2)
        scale = np.max(np.abs(keys), axis=(-2, -1), initial=0.0) * np.maximum(count, 1)
        tol = 4.0 * float(np.finfo(keys.dtype).eps) * np.maximum(written, 1) * scale
        err = np.max(np.abs(out["key_sum"] - ref), axis=-1, initial=0.0)
        if np.any(err > tol):
            i = tuple(np.argwhere(err > tol)[0])
            raise _bad(path, "key_sum", f"is {err[i]:.3g} away from the sum of the valid keys (rounding allows {tol[i]:.3g}); "
                       "expected the sum of the valid keys")
    if cfg.full == "ring":
        nxt = np.take_along_axis(keys, (written % cfg.capacity)[..., None, None].astype(np.int64), axis=-2)[..., 0, :]
        if not np.array_equal(out["ring_next"], nxt):
            raise _bad(path, "ring_next", "differs from the key at slot written % capacity; expected that key (the ring's next overwrite)")
