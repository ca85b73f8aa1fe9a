"""Memories combined: the pairs a memory holds in the order it stored them (:func:`pairs`), a memory
of exactly given pairs in slots 0, 1, ... (:func:`of_stored`), a memory moved into a larger one
(:func:`resize`), two memories' pairs in one (:func:`merge`) and the config fields that keep two
memories apart (:func:`differences`).

Two memories can be combined when their configs agree in every field but the capacity: the same
key size, value size, similarity, scale, centring, policies and dtype. The pairs keep their order,
and no policy is applied again: a merged memory holds every pair of A then every pair of B, even
those its novelty gate would now refuse, so it answers as a memory that stored those pairs in that
order answers.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp
import numpy as np

from oneshot.errors import InputError
from oneshot.memory.acquisition import acquire_many
from oneshot.memory.config import MemoryConfig
from oneshot.memory.state import Memory, init

COMBINABLE = ("capacity",)
"""The config fields in which two memories may differ and still be combined."""


def differences(a: MemoryConfig, b: MemoryConfig, ignore: tuple[str, ...] = COMBINABLE) -> list[tuple[str, Any, Any]]:
    """(field, value in ``a``, value in ``b``) of every config field that differs, but ``ignore``."""
    return [(f.name, getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(MemoryConfig)
            if f.name not in ignore and getattr(a, f.name) != getattr(b, f.name)]


def _single(memory: Memory, what: str) -> None:
    if np.ndim(memory.count) != 0:
        raise InputError(f"{what}: expected one memory, got a batch of shape {np.shape(memory.count)}")


def pairs(memory: Memory) -> tuple[np.ndarray, np.ndarray]:
    """The stored pairs, oldest first: (keys (count, n), values (count, m)).

    "reject" keeps its pairs in slots 0 .. count-1 in the order it stored them; a ring that has
    wrapped holds its oldest pair at slot ``written % capacity``; "redundant" overwrites a slot in
    place when full, so its slot order is the only order it keeps.
    """
    _single(memory, "pairs")
    count, written, cap = int(memory.count), int(memory.written), memory.config.capacity
    keys, values = np.asarray(memory.keys), np.asarray(memory.values)
    order = np.arange(count)
    if memory.config.full == "ring" and written > cap:
        order = (written + np.arange(cap)) % cap
    return keys[order], values[order]


def of_stored(config: MemoryConfig, keys, values) -> Memory:
    """A memory of ``config`` holding exactly these pairs in slots 0 .. B-1, in order, with no
    policy applied (no novelty gate, nothing refused for being full); the rest of its state is that
    of a fresh memory (the config's scale, no query seen).

    Raises:
      InputError: more pairs than the config's capacity, or a pair that is not finite.
    """
    keys, values = jnp.asarray(keys, config.dtype), jnp.asarray(values, config.dtype)
    if keys.shape[0] > config.capacity:
        raise InputError(f"memory: {keys.shape[0]} pairs do not fit a capacity of {config.capacity}; "
                         f"expected a capacity >= {keys.shape[0]}")
    plain = dataclasses.replace(config, full="reject", novelty=None)
    mem = acquire_many(init(plain), keys, values)
    if int(mem.count) != keys.shape[0]:
        raise InputError(f"memory: {keys.shape[0] - int(mem.count)} of {keys.shape[0]} pairs hold a NaN or an "
                         "infinity; expected finite keys and values")
    mem = dataclasses.replace(mem, config=config)
    return dataclasses.replace(mem, ring_next=mem.keys[mem.written % config.capacity])


def resize(memory: Memory, capacity: int) -> Memory:
    """The memory's pairs, oldest first, in a memory of ``capacity`` slots that keeps its scale and
    its running query mean (it continues the same session). The same memory when the capacity is
    its own.

    Raises:
      InputError: ``capacity`` below the pairs it holds.
    """
    _single(memory, "resize")
    if capacity == memory.config.capacity:
        return memory
    keys, values = pairs(memory)
    new = of_stored(dataclasses.replace(memory.config, capacity=int(capacity)), keys, values)
    return dataclasses.replace(new, log_scale=memory.log_scale, query_mean=memory.query_mean,
                               query_decay=memory.query_decay)


def merge(a: Memory, b: Memory, capacity: int | None = None) -> Memory:
    """One memory holding the pairs of ``a`` (oldest first) then those of ``b``.

    Args:
      a, b: memories whose configs agree but for the capacity, and whose scales (``log_scale``,
        which a gradient step may have moved) are equal.
      capacity: the merged memory's capacity; None: the largest of the two capacities and the
        pairs they hold together.

    Returns:
      The merged memory: the config of ``a`` with that capacity, the scale of both, and the
      running query mean of a fresh memory (the queries either one saw came from its own room).

    Raises:
      InputError: the configs or the scales differ, or ``capacity`` is below the pairs held.
    """
    _single(a, "merge")
    _single(b, "merge")
    diff = differences(a.config, b.config)
    if diff:
        name, x, y = diff[0]
        raise InputError(f"merge: memory config field {name!r} is {x!r} in the first memory and {y!r} in the "
                         "second; expected the same")
    if not np.array_equal(np.asarray(a.log_scale), np.asarray(b.log_scale)):
        raise InputError(f"merge: field 'log_scale' is {float(a.log_scale)!r} in the first memory and "
                         f"{float(b.log_scale)!r} in the second; expected the same")
    held = int(a.count) + int(b.count)
    if capacity is None:
        capacity = max(a.config.capacity, b.config.capacity, held)
    if capacity < held:
        raise InputError(f"merge: capacity {capacity} cannot hold the {held} pairs of both memories; "
                         f"expected a capacity >= {held}")
    (ka, va), (kb, vb) = pairs(a), pairs(b)
    cfg = dataclasses.replace(a.config, capacity=int(capacity))
    new = of_stored(cfg, np.concatenate([ka, kb]), np.concatenate([va, vb]))
    return dataclasses.replace(new, log_scale=a.log_scale)
