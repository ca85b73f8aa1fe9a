"""JAX's persistent compilation cache in the project's cache folder, on by default.

A second run of the same program loads its compiled executables from disk instead of compiling
them again. The folder's name is a digest of everything a compiled executable depends on that JAX's
own cache key might not cover on every platform: the JAX and jaxlib versions, the backend, and the
host CPU (model and instruction-set flags; an executable compiled for AVX-512 must never run on a
CPU without it). Another JAX or another CPU therefore gets a folder of its own.

``ONESHOT_COMPILATION_CACHE=0`` turns the cache off. An unreadable or foreign entry is a cache miss:
JAX warns and compiles anew (it never raises unless ``JAX_RAISE_PERSISTENT_CACHE_ERRORS`` is set).

The cache must be switched on before the first JAX computation of the process (JAX initialises it
then), so the CLI calls :func:`enable` first thing.
"""

from __future__ import annotations

import hashlib
import os
import platform
from pathlib import Path

ENV = "ONESHOT_COMPILATION_CACHE"
"""Environment variable: "0" turns the persistent compilation cache off."""

THREADS_ENV = "ONESHOT_COMPILE_THREADS"
"""Environment variable: how many programs :func:`compile_together` compiles at once (1: one by one)."""


def host_signature() -> str:
    """What a CPU executable depends on: the CPU model and its instruction-set flags."""
    model, flags = platform.processor() or platform.machine(), ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and model in ("", platform.machine(), platform.processor()):
                    model = value.strip()
                elif key in ("flags", "Features") and not flags:
                    flags = " ".join(sorted(value.split()))
    except OSError:
        pass
    return f"{platform.machine()}|{model}|{flags}"


def cache_key() -> str:
    """The digest naming this JAX + backend + host's cache folder."""
    import jax
    import jaxlib

    text = "|".join([jax.__version__, jaxlib.__version__, jax.default_backend(), host_signature()])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def enabled() -> bool:
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "false", "no", "off")


def enable(folder: str | os.PathLike | None = None, min_compile_seconds: float = 0.0) -> Path | None:
    """Switch JAX's persistent compilation cache on (in ``folder``, default the project's cache:
    ``<cache>/jax/<cache_key()>``), caching every executable whatever its size that took at least
    ``min_compile_seconds`` to compile (0: every one, as the CLI does; the test suite keeps those of
    1 s or more, where writing them costs less than it saves).

    Returns the folder, or None when ``ONESHOT_COMPILATION_CACHE=0`` turns the cache off.
    """
    import jax

    if not enabled():
        return None
    if folder is None:
        from oneshot.paths import cache_dir

        folder = cache_dir("jax", cache_key())
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


class CompileCounter:
    """Counts the XLA compilations inside a ``with`` block (JAX's monitoring events): how many
    programs were asked for, how many came from the persistent cache, and the seconds spent.

    ``compiled`` is ``requested - cache_hits``: the programs XLA really compiled.
    """

    _BACKEND = "/jax/core/compile/backend_compile_duration"
    _HIT = "/jax/compilation_cache/cache_hits"

    def __init__(self):
        self.requested = 0
        self.cache_hits = 0
        self.seconds = 0.0

    @property
    def compiled(self) -> int:
        return self.requested - self.cache_hits

    def _duration(self, event: str, seconds: float, **kwargs) -> None:
        if event == self._BACKEND:
            self.requested += 1
            self.seconds += seconds

    def _event(self, event: str, **kwargs) -> None:
        if event == self._HIT:
            self.cache_hits += 1

    def __enter__(self) -> "CompileCounter":
        import jax

        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)
        return self

    def __exit__(self, *exc) -> None:
        import jax

        jax.monitoring.unregister_event_duration_listener(self._duration)
        jax.monitoring.unregister_event_listener(self._event)

    def describe(self) -> str:
        return (f"{self.requested} programs ({self.compiled} compiled, {self.cache_hits} from the "
                f"persistent cache; {self.seconds:.1f} s)")


def compile_threads() -> int:
    """Programs compiled side by side by :func:`compile_together`: ``ONESHOT_COMPILE_THREADS``, else 1 where
    JAX's default backend is the CPU (XLA already spreads one CPU program's compilation over the cores:
    on the 2-core AMD EPYC VM one head's five games' programs compiled in 3.73 s one at a time and in
    3.92 s two at a time, ``scripts/bench_compile_threads.py``), and on an accelerator half the host's
    cores this process may use, at most 8. An InputError names the variable if it is not a positive
    integer."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        import jax

        if jax.default_backend() == "cpu":
            return 1
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        return max(1, min(8, cores // 2))
    if not value.isdigit() or int(value) < 1:
        from oneshot.errors import InputError

        raise InputError(f"{THREADS_ENV}={value!r}: expected a positive integer (1 compiles one program at a time)")
    return int(value)


def compile_together(lowered: list, threads: int | None = None) -> None:
    """Compile lowered programs (``jax.jit(f).lower(...)``) side by side in ``threads`` threads
    (:func:`compile_threads` when None), so that their later calls find them compiled. XLA compiles
    outside Python's interpreter lock, so a batch of programs costs about its longest one where cores
    are free; tracing and lowering stay sequential (they hold the lock). One program, or one
    thread, compiles nothing here: the calls compile as before. ``CompileCounter.seconds`` then
    sums the programs' compile times, which overlap."""
    threads = compile_threads() if threads is None else threads
    if threads < 2 or len(lowered) < 2:
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(min(threads, len(lowered))) as pool:
        list(pool.map(lambda low: low.compile(), lowered))
