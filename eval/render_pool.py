"""Rendering in worker processes, beside F in this one: a pool's images drawn on the host's cores
while the main process runs F on the batches already drawn.

A pool is built from units, each one condition's poses (``eval.benchmark.build_pool``), rendered
and put through F in batches of ``eval.game._RENDER_BATCH``. With workers (:func:`render_workers`),
each worker process makes its own ``robots.scene.World`` from the main world's picklable config once
(a MuJoCo model and an EGL context do not survive a fork, nor does JAX: the workers are spawned),
and for each batch renders the images, checks that the examiner is in view, computes the heads
that need no F (the pose view's: BlazePose on the CPU) and finds the examiner's crops that F's crop
heads read (``eval.views.find_crops``: the person's mask, the colour crop; on a GPU host they were
most of the main process's time). The main process keeps about two batches per worker in flight and
takes them back in order, running only F on each (whole image, crop, colour crop): the same
batches, the same calls in the same order as the serial path, so the pool is bit-identical to it,
its errors the same one-line errors, raised at the same batch.

Timings (summed into the benchmark's "timings"): ``render_s``, rendering summed over the workers;
``pose_s``, the pose view's heads and ``crop_s``, finding the crops (in the workers, summed);
``features_s``, F in the main process; ``wait_s``, the main process blocked waiting for a batch
(0 when serial).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
import time
from typing import Callable, Iterable, Iterator

import numpy as np

from oneshot.errors import InputError

ENV = "ONESHOT_RENDER_WORKERS"
"""Environment variable: the number of render worker processes (0: render in the main process)."""

MAX_WORKERS = 12
"""The default's ceiling: beyond a dozen workers F in the main process is the bottleneck."""

CPU_VIEWS = ("pose", "pose_colours")
"""Views (``eval.views.view_of``) computed on the CPU without F: in the workers, beside the rendering."""

IN_FLIGHT = 2
"""Batches in flight per worker: one being drawn, one waiting (double-buffered)."""


def default_workers(cpus: int | None = None) -> int:
    """0 (serial) on a host of at most 2 usable cores, else ``cpus - 2`` (two left for the main
    process's F and the system) up to :data:`MAX_WORKERS`."""
    if cpus is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return 0 if cpus <= 2 else min(cpus - 2, MAX_WORKERS)


def render_workers(environ=None) -> int:
    """The number of render workers: ``ONESHOT_RENDER_WORKERS`` where set, else :func:`default_workers`.

    Raises:
      InputError: the variable is not a whole number in 0..256.
    """
    raw = (os.environ if environ is None else environ).get(ENV)
    if raw is None or not raw.strip():
        return default_workers()
    try:
        n = int(raw.strip())
    except ValueError:
        n = -1
    if not 0 <= n <= 256:
        raise InputError(f"{ENV}={raw!r}: expected a whole number of render worker processes, 0..256 "
                         "(0: render in the main process)")
    return n


def split_cpu(heads: dict) -> tuple[dict, dict]:
    """(heads that need F, heads of :data:`CPU_VIEWS`), each in the order of ``heads``."""
    from eval.views import view_of

    cpu = {n: s for n, s in heads.items() if view_of(s) in CPU_VIEWS}
    return {n: s for n, s in heads.items() if n not in cpu}, cpu


@dataclasses.dataclass(eq=False)
class Unit:
    """One condition's poses, rendered and through F: ``key`` names it to the caller; ``take``, the
    examiner's attempt; ``where`` names it in errors; the first ``len(kept)`` images are copied into
    ``kept``; ``ids`` name the poses (``eval.game.pose_ids``); ``colours``, the examiner's, for the
    heads of the colour crop (as ``eval.game._render_and_extract`` takes them)."""

    key: object
    poses: np.ndarray
    condition: object
    take: int
    heads: dict
    where: str
    kept: np.ndarray
    ids: np.ndarray
    colours: np.ndarray | None = None


@dataclasses.dataclass(frozen=True, eq=False)
class _Batch:
    """What a worker renders (poses of one condition and take), its CPU heads' inputs, and F's heads
    (``f_heads``), whose crops it finds."""

    poses: np.ndarray
    condition: object
    take: int
    ids: np.ndarray
    background: np.ndarray
    heads: dict
    check_where: str
    where: str
    colours: np.ndarray | None
    f_heads: dict


def extract_units(world, extractor, units: Iterable[Unit], seconds: dict, bar, workers: int,
                  serial: Callable) -> Iterator[tuple[object, dict]]:
    """(unit key, {head: (K, n) float32}) of each unit in turn, as ``serial`` (``eval.game.
    _render_and_extract``) gives them; with ``workers`` >= 1, rendered in that many processes
    (:class:`RenderPool`). Adds to ``seconds``' "render_s", "features_s", "pose_s", "crop_s" and "wait_s"."""
    if workers == 0:
        for u in units:
            yield u.key, serial(world, extractor, u.poses, u.condition, u.take, u.heads, u.where, u.kept,
                                seconds, bar, u.ids, u.colours)
        return
    with RenderPool(world.config, workers) as pool:
        yield from _pipelined(pool, world, extractor, iter(units), seconds, bar)


def _batches(world, units: Iterator[Unit]):
    """(unit, index of the batch's first pose in it, batch, whether the unit's last) of every
    unit, in the serial path's batches."""
    from eval.game import _RENDER_BATCH

    for u in units:
        background = world.empty([u.condition])[0]
        f_heads, cpu = split_cpu(u.heads)
        for s in range(0, len(u.poses), _RENDER_BATCH):
            p = u.poses[s:s + _RENDER_BATCH]
            yield u, s, _Batch(p, u.condition, u.take, u.ids[s:s + _RENDER_BATCH], background, cpu,
                            f"{u.where}, poses {s}..{s + len(p) - 1}", f"{u.where}, pose", u.colours, f_heads), \
                s + _RENDER_BATCH >= len(u.poses)


def _pipelined(pool: "RenderPool", world, extractor, units: Iterator[Unit], seconds: dict, bar):
    """:func:`extract_units` with workers: batches submitted ahead, taken back (and through F) in order.
    An error in making the next units (e.g. the examiner's reference colours) is raised once the
    batches before it are done, where the serial path meets it."""
    from eval import views

    jobs, inflight, deferred = _batches(world, units), collections.deque(), []
    for k in ("render_s", "features_s", "pose_s", "crop_s", "wait_s"):
        seconds.setdefault(k, 0.0)

    def fill():
        while not deferred and len(inflight) < IN_FLIGHT * pool.workers:
            try:
                job = next(jobs)
            except StopIteration:
                deferred.append(None)
                return
            except Exception as e:  # noqa: BLE001 - raised in its turn, below
                deferred.append(e)
                return
            inflight.append((*job, pool.submit(job[2])))

    fill()
    chunks = None
    while inflight:
        u, s, batch, last, future = inflight.popleft()
        t0 = time.perf_counter()
        images, cpu_out, found, render_s, pose_s, crop_s = pool.result(future)
        seconds["wait_s"] += time.perf_counter() - t0
        fill()  # the workers draw the next batches while F runs on this one
        seconds["render_s"] += render_s
        seconds["pose_s"] += pose_s
        seconds["crop_s"] += crop_s
        t0 = time.perf_counter()
        out = views.features(extractor, images, batch.background, batch.f_heads, batch.where, u.colours, found)
        seconds["features_s"] += time.perf_counter() - t0
        if isinstance(cpu_out, InputError):  # where the serial path raises it: after F's heads
            raise type(cpu_out)(*cpu_out.args) from None
        out.update(cpu_out)
        chunks = chunks or {name: [] for name in u.heads}
        for name in u.heads:
            chunks[name].append(out[name])
        if s < len(u.kept):
            n = min(len(u.kept) - s, len(images))
            u.kept[s:s + n] = images[:n]
        bar.update(len(images))
        if last:
            yield u.key, {name: np.concatenate(c) for name, c in chunks.items()}
            chunks = None
    if deferred and deferred[0] is not None:
        raise deferred[0]


class RenderPool:
    """``workers`` spawned processes, each with its own ``World(config)`` (one render thread: the
    processes are the parallelism), rendering batches (:class:`_Batch`) and computing their CPU heads.

    Use as a context manager: on leaving it normally the workers finish and exit; on an error or
    Ctrl-C (the workers ignore SIGINT; the main process handles it) the batches not started are
    cancelled and the workers terminated, so no process outlives the pool.
    """

    def __init__(self, config, workers: int):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        import jax

        if workers < 1:
            raise InputError(f"render pool: {workers} workers, expected >= 1")
        self.workers = workers
        cache = bool(jax.config.jax_compilation_cache_dir)
        self._executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_start_worker, initargs=(config, cache))

    def submit(self, batch: _Batch):
        with _workers_env():  # a worker spawned now (on demand) starts with JAX on the CPU
            return self._executor.submit(_render_batch, batch)

    @staticmethod
    def result(future):
        """The batch's result; a worker's InputError raised here as the same one-line error."""
        try:
            return future.result()
        except InputError as e:
            raise type(e)(*e.args) from None

    def __enter__(self) -> "RenderPool":
        return self

    def __exit__(self, kind, value, tb) -> None:
        self.close(abort=kind is not None)

    def close(self, abort: bool = False) -> None:
        """Shut the workers down; ``abort``: at once (cancel what is queued, terminate the processes)."""
        if abort:
            for p in list((self._executor._processes or {}).values()):
                p.terminate()
        self._executor.shutdown(wait=True, cancel_futures=abort)


@contextlib.contextmanager
def _workers_env():
    """JAX_PLATFORMS=cpu in this process's environment while a worker may be spawned: a worker only
    solves the examiner's joints with JAX, and a dozen processes must not each take the GPU."""
    before = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"
    try:
        yield
    finally:
        if before is None:
            del os.environ["JAX_PLATFORMS"]
        else:
            os.environ["JAX_PLATFORMS"] = before


_STATE: dict = {}
"""A worker's World, or the error that making it raised (then raised by every batch)."""


def _start_worker(config, cache: bool) -> None:
    import atexit
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle
    try:
        import jax

        jax.config.update("jax_platforms", "cpu")
        if cache:
            from oneshot import compilation

            compilation.enable()
        from robots.scene import World

        _STATE["world"] = World(dataclasses.replace(config, threads=1))
        atexit.register(_STATE["world"].close)
    except Exception as e:  # noqa: BLE001 - handed to the main process with the first batch
        _STATE["error"] = e


def _render_batch(batch: _Batch):
    """(images (B, H, W, 3) uint8, {CPU head: (B, n)} or the InputError computing them raised, the
    crops of F's heads (``eval.views.find_crops``), seconds rendering, on the CPU heads, finding the
    crops), as ``eval.game._render_and_extract`` does them."""
    from eval import views
    from eval.game import _check_in_view

    if "error" in _STATE:
        raise _STATE["error"]
    t0 = time.perf_counter()
    images = _STATE["world"].render(batch.poses, batch.condition, takes=np.full(len(batch.poses), batch.take),
                                    ids=batch.ids)
    render_s = time.perf_counter() - t0
    _check_in_view(images, batch.background.astype(np.int16), batch.check_where)
    t0 = time.perf_counter()
    try:
        out = views.features(None, images, batch.background, batch.heads, batch.where, batch.colours)
    except InputError as e:
        out = e
    pose_s, t0 = time.perf_counter() - t0, time.perf_counter()
    found = views.find_crops(images, batch.background, batch.f_heads, batch.where, batch.colours)
    return images, out, found, render_s, pose_s, time.perf_counter() - t0
