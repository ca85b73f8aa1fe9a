"""The fused CPU kernel of USE for small batches (``csrc/attend_cpu.cc``), built once per machine.

XLA:CPU runs a single-query USE as a GEMV plus a dozen small loops on one core; the kernel reads
every key row once, for all queries of a small batch, on the caller and XLA's intra-op threads, and
folds the softmax as it goes (see the source). :func:`oneshot.memory.use` calls it on the CPU for
float32 memories, batches of at most :data:`MAX_BATCH` queries, no top-k and no slot bias; under
``jax.vmap`` and for derivatives it falls back to the XLA path (same answers, see the tests).

The shared library is compiled on first use with the system C++ compiler (``$CXX``, else ``c++``
or ``g++``) against the XLA FFI headers shipped in jaxlib, with ``-march=native``, into
``<cache>/kernels/`` under a name that hashes the source, the jaxlib version, the compiler and the
CPU, and loaded from there afterwards. Without a compiler, or where the build fails, USE keeps the
XLA path and :func:`status` says why. ``ONESHOT_CPU_KERNEL=0`` turns the kernel off.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.metadata
import logging
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

import jax
import numpy as np

from oneshot.paths import build_lock, cache_dir

log = logging.getLogger(__name__)

TARGET = "oneshot_attend_f32"
SOURCE = Path(__file__).with_name("csrc") / "attend_cpu.cc"
MAX_BATCH = 8  # beyond this XLA's GEMM (one pass over K for the whole batch, all cores) wins
MAX_DOT_FLOATS = 1 << 20  # dot product over more keys (4 MB): XLA's GEMV streams them as fast (measured at 10,000 x 384)
MODES = {"dot": 0, "cosine": 1, "cosine_centred": 2}

_lock = threading.Lock()
_state: dict[str, object] = {}  # "ok": bool, "why": str, "path": Path


def enabled_by_env() -> bool:
    return os.environ.get("ONESHOT_CPU_KERNEL", "1").strip().lower() not in ("0", "false", "no", "off")


def _compiler() -> str | None:
    for c in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if c and shutil.which(c):
            return c
    return None


def _cpu_id() -> str:
    """What -march=native depends on: the CPU model and its feature flags."""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        return "\n".join(sorted(set(lines)))
    except OSError:
        return platform.processor() or platform.machine()


def library_path(compiler: str) -> Path:
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    h = hashlib.sha256()
    for part in (SOURCE.read_bytes(), jax.__version__.encode(), importlib.metadata.version("jaxlib").encode(),
                 version.encode(), _cpu_id().encode(), platform.machine().encode()):
        h.update(part)
        h.update(b"\0")
    return cache_dir("kernels") / f"attend_cpu-{h.hexdigest()[:16]}.so"


def _build(compiler: str, target: Path) -> None:
    include = jax.ffi.include_dir()
    with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
        out = Path(tmp) / target.name
        cmd = [compiler, "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w", f"-I{include}",
               str(SOURCE), "-o", str(out)]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{r.stderr.strip()[-2000:]}")
        os.replace(out, target)  # atomic: a reader sees no library or the whole one


def _load() -> None:
    if not enabled_by_env():
        _state.update(ok=False, why="turned off by ONESHOT_CPU_KERNEL=0")
        return
    if platform.machine().lower() not in ("x86_64", "amd64", "aarch64", "arm64"):
        _state.update(ok=False, why=f"no kernel for {platform.machine()}")
        return
    compiler = _compiler()
    if compiler is None:
        _state.update(ok=False, why="no C++ compiler (set CXX, or install g++)")
        return
    try:
        path = library_path(compiler)
        with build_lock(path):
            if not path.exists():
                log.info("building the CPU attention kernel (once per machine) into %s", path)
                _build(compiler, path)
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.OneshotAttendF32), platform="cpu")
    except Exception as e:  # any failure leaves the XLA path, which is always correct
        _state.update(ok=False, why=f"build or load failed: {type(e).__name__}: {e}")
        log.warning("oneshot: CPU attention kernel unavailable, USE stays on XLA (%s)", _state["why"])
        return
    _state.update(ok=True, why="built and registered", path=path)


def available() -> bool:
    """Whether the kernel is built and registered (builds it on the first call)."""
    with _lock:
        if "ok" not in _state:
            _load()
        return bool(_state["ok"])


def status() -> dict[str, object]:
    """{"available": bool, "why": str, "path": str or None}."""
    ok = available()
    return {"available": ok, "why": str(_state["why"]), "path": str(_state["path"]) if ok else None}


def attend(keys, values, valid, queries, query_centre, key_centre, log_scale, prior, mode: str, eps: float,
           max_threads: int = 1 << 20):
    """(B, m) answers of raw queries (B, n); see ``csrc/attend_cpu.cc`` for the modes. The centres
    are (n,) or (0,) for none (the key centre only in mode "cosine_centred"); log_scale is ()."""
    out = jax.ShapeDtypeStruct((queries.shape[0], values.shape[1]), queries.dtype)
    return jax.ffi.ffi_call(TARGET, out)(keys, values, valid, queries, query_centre, key_centre, log_scale, prior,
                                         mode=np.int64(MODES[mode]), eps=np.float32(eps),
                                         max_threads=np.int64(max_threads))
