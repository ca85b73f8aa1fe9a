"""Small helpers shared by the benchmarks: timing with compile apart, a table, JSON with the machine."""

from __future__ import annotations

import os
import platform
import time
from typing import Any, Callable

import numpy as np


def machine() -> dict[str, Any]:
    import jax

    dev = jax.devices()[0]
    return {
        "platform": dev.platform,
        "device": getattr(dev, "device_kind", str(dev)),
        "n_devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "jax": jax.__version__,
    }


def block(x):
    import jax

    return jax.block_until_ready(x)


def time_compiled(fn: Callable, *args, repeats: int = 5) -> tuple[float, float]:
    """(seconds of the first call = compile + run, median seconds of later calls)."""
    t0 = time.perf_counter()
    block(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times))


def print_table(rows: list[dict[str, Any]], columns: list[str]) -> None:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    print(" | ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("-+-".join("-" * w for w in widths))
    for row in cells:
        print(" | ".join(v.ljust(w) for v, w in zip(row, widths)))


def counted_args(argv, prog: str, doc: str, out: str, **counts: int):
    """The options of a benchmark or probe: one integer option per ``counts`` item (its default) and
    ``--out``, parsed, and the checked output file."""
    import argparse

    from oneshot import io

    p = argparse.ArgumentParser(prog=prog, description=doc.splitlines()[0])
    for name, default in counts.items():
        p.add_argument(f"--{name}", type=int, default=default)
    p.add_argument("--out", default=out)
    a = p.parse_args(argv)
    return a, io.check_output_file(a.out, "--out")


def image_bench_args(argv, prog: str, doc: str, out: str):
    """:func:`counted_args` of a benchmark over eye images: ``--images``, ``--repeats``, ``--out``."""
    return counted_args(argv, prog, doc, out, images=32, repeats=3)


def best_of(runs: dict[str, Callable[[], Any]], repeats: int) -> dict[str, float]:
    """{name: the best of ``repeats`` timings [s]} of each callable, the callables interleaved
    within each repeat (so that they share the machine's noise)."""
    best = {k: float("inf") for k in runs}
    for _ in range(repeats):
        for k, fn in runs.items():
            t0 = time.perf_counter()
            fn()
            best[k] = min(best[k], time.perf_counter() - t0)
    return best
