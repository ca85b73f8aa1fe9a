"""Vectorised trials sharded over a "games" mesh axis: the same jitted ACQUIRE/USE code on 1 or N
devices (or hosts).

The games' index arrays (condition, teach, test) are split over the devices with ``NamedSharding``;
the feature pool, latents and poses are replicated. :func:`eval.trials.answers` (vmapped over
games, jitted once per method) and :func:`eval.trials.score` then run
unchanged: XLA partitions the vmapped batch, every device plays its own games, and the per-game
results are gathered to the host. A game's answer does not depend on the others, so the results
equal :func:`eval.trials.evaluate` on one device.
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import jax
import numpy as np
from jax import Array
from jax.sharding import NamedSharding, PartitionSpec as P

from eval import trials
from oneshot.sharding import gather, make_mesh, place

GAMES = "games"


def evaluate(games: trials.Games, methods: Mapping[str, trials.Method],
             counts: Sequence[int], generator: Callable[[Array], Array],
             oracle: Callable[[Array], Array] | None = None, batch_games: int | None = None,
             taught: bool = True, devices: int | Sequence[jax.Device] | None = None,
             per_pose: tuple[str, ...] = (), extra_tests: dict | None = None) -> dict:
    """:func:`eval.trials.evaluate` with the games split over ``devices``.

    Args:
      games, methods, counts, generator, oracle, taught, per_pose, extra_tests: as for
        :func:`eval.trials.evaluate`.
      batch_games: games per jitted call over all devices together (all when None); rounded up
        to a multiple of the device count D.
      devices: D (the first D of ``jax.devices()``), a device list, or None for every device.

    Returns:
      The same dictionary as :func:`eval.trials.evaluate`: {"novel"/"taught": {method: {metric:
      (len(counts), L, G)}}}, NumPy on every process.
    """
    return trials.evaluate(games, methods, counts, generator, oracle, batch_games, taught,
                           placement=_GamesSplit(make_mesh(devices, GAMES)), per_pose=per_pose,
                           extra_tests=extra_tests)


class _GamesSplit:
    """Placement for ``trials.evaluate``: the pool replicated, the games split over the mesh."""

    def __init__(self, mesh):
        self.d = mesh.shape[GAMES]
        self.rep, self.split = NamedSharding(mesh, P()), NamedSharding(mesh, P(GAMES))

    def arrays(self, pool: trials.FeaturePool):
        # the pool's own dtype, as on one device (a float64 pool under x64 stays float64)
        return tuple(place(np.asarray(x), self.rep) for x in (pool.features, pool.latents, pool.poses))

    def batch(self, size: int) -> int:
        return -(-size // self.d) * self.d

    def games(self, rows: np.ndarray, batch: int):
        return place(trials.pad_rows(rows, batch), self.split)

    def results(self, metrics: dict, n: int) -> dict:
        return _take(metrics, n)


def _take(metrics: dict, n: int) -> dict:
    """Per-game metrics (L, G_padded) gathered to the host, the first n games."""
    return {m: gather(v)[..., :n] for m, v in metrics.items()}


GAMES_DEVICES = ("default", "cpu")
"""Where a benchmark's games run (``benchmark --games-on``): JAX's default device (the GPU where JAX
has one), or the host's CPU."""


def games_on(where: str):
    """A context in which the games' programs run on ``where`` (:data:`GAMES_DEVICES`).

    "default" leaves the placement to JAX; "cpu" makes the host's CPU JAX's default device for the
    block, also where F runs on a GPU. Arrays already on another device move with the first program
    that takes them (they are uncommitted), so the numbers are the same computation either way. On
    the 16-core GPU host the games on its CPU compiled in 15.5 s instead of 97.6 s but ran longer:
    343 s against 308 s on the GPU in the same session (README's performance table), so the default
    stays JAX's.
    """
    import contextlib

    if where not in GAMES_DEVICES:
        from oneshot.errors import InputError

        raise InputError(f"games device {where!r}: expected one of {list(GAMES_DEVICES)}")
    return jax.default_device(jax.devices("cpu")[0]) if where == "cpu" else contextlib.nullcontext()
