"""One attention memory sharded over its pairs, and multi-host start-up.

A memory too large for one device keeps its keys K (C, n), values V (C, m) and validity mask split
over the devices of one mesh axis ("pairs"); everything else (the count, the running key sum, the
scale d, the query centre) is replicated. USE then runs inside ``jax.shard_map``: every device folds
its own C / D keys into an online-softmax state (running maximum ``mx``, sum of exponentials ``s``
and weighted value sum ``acc``, chunked as in :mod:`oneshot.memory`), and the D states are merged
with collectives, the numerically stable distributed softmax:

    M = pmax(mx),  S = psum(s exp(mx - M)),  A = psum(acc exp(mx - M)),  answer = A / S.

Only (B,) and (B, m) numbers cross devices, never logits or keys. The answer equals
:func:`oneshot.memory.use` for every similarity and centring option (top-k excepted).

:func:`maybe_initialize_distributed` starts ``jax.distributed`` when the environment says that
this process is one of several (see docs/multihost.md); the entry points call it first.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from oneshot import memory as M
from oneshot.errors import InputError

PAIRS = "pairs"


def make_mesh(devices: int | Sequence[jax.Device] | None = None, axis: str = PAIRS) -> Mesh:
    """A one-axis mesh over the first ``devices`` devices (all when None; every host's in a
    multi-host run).

    Args:
      devices: a device count D, a list of devices, or None for all of ``jax.devices()``.
      axis: the mesh axis name.

    Returns:
      A :class:`jax.sharding.Mesh` of shape (D,) named ``axis``.
    """
    every = jax.devices()
    if devices is None:
        chosen = every
    elif isinstance(devices, (int, np.integer)) and not isinstance(devices, bool):
        if not 1 <= devices <= len(every):
            raise InputError(f"devices must be in 1..{len(every)} (the devices JAX sees), got {devices}")
        chosen = every[:int(devices)]
    else:
        chosen = list(devices)
        if not chosen:
            raise InputError("devices: the device list is empty")
    return Mesh(np.asarray(chosen), (axis,))


def pad_pairs(memory: M.Memory, multiple: int) -> M.Memory:
    """The memory with its capacity rounded up to a multiple of ``multiple`` by invalid slots.

    The answers of USE do not change; the padded memory is meant for USE (a ring ACQUIRE would
    cycle over the larger capacity).

    Args:
      memory: a memory of capacity C.
      multiple: D, the number of shards.

    Returns:
      A memory of capacity ceil(C / D) * D.
    """
    cfg = memory.config
    extra = -cfg.capacity % int(multiple)
    if extra == 0:
        return memory
    rows = ((0, extra), (0, 0))
    return dataclasses.replace(
        memory,
        keys=jnp.pad(memory.keys, rows),
        values=jnp.pad(memory.values, rows),
        valid=jnp.pad(memory.valid, (0, extra)),
        config=dataclasses.replace(cfg, capacity=cfg.capacity + extra),
    )


def _specs(memory: M.Memory, axis: str) -> M.Memory:
    """The memory's pytree with a PartitionSpec per leaf: K, V, valid split over ``axis``."""
    rep = {f: P() for f in M._DATA_FIELDS}
    return dataclasses.replace(memory, **{**rep, "keys": P(axis), "values": P(axis), "valid": P(axis)})


def shard_memory(memory: M.Memory, mesh: Mesh, axis: str = PAIRS) -> M.Memory:
    """Place a memory on a mesh: K, V and the mask split over ``axis`` (padded with invalid slots
    to a multiple of its size), the other leaves replicated.

    Args:
      memory: a memory of capacity C (on one device or host).
      mesh: the mesh; ``axis`` must be one of its axes.
      axis: the axis over which the pairs are split.

    Returns:
      The padded memory whose leaves are sharded :class:`jax.Array`s.
    """
    _check_axis(mesh, axis)
    memory = pad_pairs(memory, mesh.shape[axis])
    specs = _specs(memory, axis)
    leaves, tree = jax.tree.flatten(memory)
    spec_leaves = jax.tree.leaves(specs, is_leaf=lambda x: isinstance(x, P))
    placed = [place(np.asarray(x), NamedSharding(mesh, s)) for x, s in zip(leaves, spec_leaves)]
    return jax.tree.unflatten(tree, placed)


def place(x: np.ndarray, sharding: NamedSharding) -> Array:
    """A global array from a host copy of it, each process filling only its own devices (works
    on one host and on several)."""
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def _check_axis(mesh: Mesh, axis: str) -> None:
    if axis not in mesh.axis_names:
        raise InputError(f"mesh has axes {tuple(mesh.axis_names)}, not {axis!r}")


def use(memory: M.Memory, query: Array, mesh: Mesh, axis: str = PAIRS,
        log_scale: Array | None = None) -> Array:
    """USE of a memory whose pairs are split over ``axis`` of ``mesh``: equal to ``M.use``.

    Jit it with the mesh static (``jax.jit(use, static_argnames=("mesh", "axis"))``) or call it
    inside a jitted function. The capacity must be a multiple of the axis size
    (:func:`shard_memory` pads it).

    Args:
      memory: the memory, capacity C = D * C_local (sharded or not; jit moves it as needed).
      query: (..., n) features q, replicated.
      mesh: the device mesh.
      axis: the mesh axis of the pairs, of size D.
      log_scale: () log d (or log t); defaults to ``memory.log_scale``.

    Returns:
      (..., m) the answer A(q, K, V), replicated; the prior where the memory is empty.
    """
    cfg = memory.config
    _check_axis(mesh, axis)
    if cfg.top_k is not None and cfg.top_k < cfg.capacity:
        raise InputError("sharded use: top_k is not supported over sharded pairs (use oneshot.memory.use)")
    if cfg.local_linear is not None:
        raise InputError("sharded use: local_linear is not supported over sharded pairs (use oneshot.memory.use)")
    shards = mesh.shape[axis]
    if cfg.capacity % shards:
        raise InputError(f"sharded use: capacity {cfg.capacity} is not a multiple of the {shards} "
                         f"devices of axis {axis!r}; pad it with shard_memory or pad_pairs")
    q = M._check_last(cfg, query, "key_dim", "query")
    batch = q.shape[:-1]
    qp = M._prepare_queries(memory, q.reshape(-1, cfg.key_dim), log_scale)
    local_cfg = dataclasses.replace(cfg, capacity=cfg.capacity // shards)

    def local(mem: M.Memory, qp: Array) -> tuple[Array, Array]:
        st = M._scan_keys(dataclasses.replace(mem, config=local_cfg), qp)
        mx = lax.pmax(st.mx, axis)
        w = jnp.exp(st.mx - mx)
        return lax.psum(st.s * w, axis), lax.psum(st.acc * w[:, None], axis)

    s, acc = jax.shard_map(local, mesh=mesh, in_specs=(_specs(memory, axis), P()),
                           out_specs=(P(), P()), check_vma=False)(memory, qp)
    value = M._finish(cfg, M._Softmax(jnp.zeros_like(s), s, acc), memory.values.dtype)
    return value.reshape(batch + (cfg.value_dim,))


def sharded_use(keys: Array, values: Array, valid: Array, query: Array, scale: float | str,
                mesh: Mesh, axis: str = PAIRS, similarity: str = "dot", precision: str = "highest",
                chunk: int | None = None) -> Array:
    """A(q, K, V) = softmax(s(q, K) / d) V over pairs split across ``axis`` of ``mesh``.

    Args:
      keys: K, (C, n), C a multiple of the axis size D (pad with invalid slots).
      values: V, (C, m).
      valid: (C,) bool, which slots hold a pair.
      query: (..., n) features q.
      scale: d (dot: "cbrt" = n^(1/3) as in the paper, "sqrt" or a number) or t (cosine).
      mesh, axis: where the pairs are split.
      similarity: "dot" or "cosine".
      precision: matrix-product precision ("highest" keeps the paper's large logits exact on GPUs).
      chunk: keys per block of each device's online softmax (None: automatic).

    Returns:
      (..., m) the answer; zeros where no slot is valid.
    """
    c, n = keys.shape
    m = values.shape[-1]
    options = dict(similarity=similarity, precision=precision, chunk=chunk, dtype=str(jnp.dtype(keys.dtype)))
    if similarity == "cosine":
        options["temperature"] = float(scale)
    else:
        options["scale"] = scale
    cfg = M.MemoryConfig(capacity=c, key_dim=n, value_dim=m, **options)
    mem = dataclasses.replace(M.init(cfg), keys=keys, values=values, valid=valid.astype(bool),
                              count=jnp.sum(valid.astype(jnp.int32)))
    return use(mem, query, mesh, axis)


def distributed_env(environ: dict | None = None) -> dict | None:
    """What the environment says about a multi-process run, or None for a single process.

    Recognised: ``JAX_COORDINATOR_ADDRESS`` with ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``
    (explicit), SLURM (``srun``, more than one task) and Open MPI (``mpirun``, more than one rank),
    whose details JAX's own cluster detection reads.

    Returns:
      None, or keyword arguments for ``jax.distributed.initialize`` (empty for SLURM and Open MPI).
    """
    env = os.environ if environ is None else environ
    if env.get("JAX_COORDINATOR_ADDRESS"):
        missing = [k for k in ("JAX_NUM_PROCESSES", "JAX_PROCESS_ID") if not env.get(k)]
        if missing:
            raise InputError(f"JAX_COORDINATOR_ADDRESS is set but {', '.join(missing)} is not")
        try:
            num, pid = int(env["JAX_NUM_PROCESSES"]), int(env["JAX_PROCESS_ID"])
        except ValueError:
            raise InputError("JAX_NUM_PROCESSES and JAX_PROCESS_ID must be integers") from None
        if not 0 <= pid < num:
            raise InputError(f"JAX_PROCESS_ID must be in 0..{num - 1}, got {pid}")
        return {"coordinator_address": env["JAX_COORDINATOR_ADDRESS"], "num_processes": num, "process_id": pid}
    if env.get("SLURM_JOB_ID") and _int(env.get("SLURM_NTASKS")) > 1:
        return {}
    if _int(env.get("OMPI_COMM_WORLD_SIZE")) > 1:
        return {}
    return None


def _int(text: str | None) -> int:
    try:
        return int(text or 0)
    except ValueError:
        return 0


def maybe_initialize_distributed(environ: dict | None = None) -> bool:
    """Call ``jax.distributed.initialize`` when this process is one of several; else nothing.

    Call it before anything touches a device. Safe to call twice.

    Returns:
      Whether JAX now runs distributed (initialised here or before).
    """
    if jax.distributed.is_initialized():
        return True
    kwargs = distributed_env(environ)
    if kwargs is None:
        return False
    jax.distributed.initialize(**kwargs)
    return True


def gather(x: Array) -> np.ndarray:
    """A host NumPy copy of a (possibly multi-host) global array, on every process."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def roofline_bytes(capacity: int, key_dim: int, value_dim: int, itemsize: int = 4) -> int:
    """Bytes one USE must read at least: K, V and the mask once (the memory-bound floor)."""
    return int(capacity) * (int(key_dim) * itemsize + int(value_dim) * itemsize + 1)


__all__ = ["PAIRS", "make_mesh", "place", "pad_pairs", "shard_memory", "use", "sharded_use", "distributed_env",
           "maybe_initialize_distributed", "gather", "roofline_bytes"]
