"""The attention memory of the paper (§2.3): A(q, K, V) = softmax(q K^T / d) V over the stored pairs.

A memory is a pytree of fixed capacity C, so ``jit`` never retraces as it fills. Its array leaves are
the keys K (C, n) (image features), the values V (C, m) (latents), a validity mask, the count, the
running sum of the stored keys (key centring in O(1)), the log of the scale d, and the running mean
of recent queries (query centring). Its static part is a frozen, hashable :class:`MemoryConfig`
carried as pytree metadata: changing it retraces, filling the memory never does.

ACQUIRE is O(n + m) and updates the buffers in place when they are donated
(``jax.jit(acquire, donate_argnums=0)``); it refuses a pair holding a NaN or an infinity (nothing
changes, ``written`` does not grow), so one bad feature never poisons the memory; :func:`load`
checks every invariant of a file before trusting it.

Every function here is pure and works on one memory; queries may carry any leading batch. Batch
independent memories with ``jax.vmap`` (build them under ``jax.vmap`` or stack single memories
with ``jax.tree.map(lambda *x: jnp.stack(x), *memories)``).

The reference configuration is the paper's: dot-product similarity, d = n^(1/3), no centring, no
top-k. The options:

* ``scale``: d = n^(1/3) ("cbrt"), n^(1/2) ("sqrt") or any positive number. The memory keeps
  log d as an array leaf (``log_scale``), and ``use`` accepts a ``log_scale`` argument, so the
  temperature can be learned by differentiating with respect to it.
* ``similarity="cosine"``: logits cos(q, k) / t with t = ``temperature``, on L2-normalised
  (optionally centred) queries and keys.
* ``center_keys``: subtract the mean of the stored keys, mu_K, from keys and query. For the dot
  product the key side only adds a constant to every logit of one query, which softmax ignores, so
  it is applied to the query alone; for cosine it changes the norms and is applied to both.
* ``center_queries``: subtract c = (running mean of recent queries) from the query instead of mu_K.
  c starts at mu_K and moves towards the queries seen by :func:`observe` with momentum
  ``query_momentum`` (c = qbar + beta * mu_K, where qbar is the exponential moving sum of the
  queries and beta = momentum^t the weight still on the prior). It adapts to a new room or shirt
  at test time.
* ``top_k``: attend only to the k stored keys of highest logit.
* ``full``: what ACQUIRE does with a full memory: "reject" the new pair, "ring" overwrite the oldest
  slot, or "redundant": overwrite the stored pair whose key is nearest to the new key (Euclidean
  distance for the dot product, angle for cosine), which costs one O(C n) search when full (and,
  with centring, a copy of K on every ACQUIRE, as the replaced key must leave the running sum).
* ``novelty``: epsilon of novelty-gated acquisition: a pair is stored only when the memory's
  current answer for its key is farther than epsilon (Euclidean, value units) from its value; an
  empty memory always stores. This costs one USE, O(C n).
* ``prior``: the answer of an empty memory (default the origin of the value space).
* ``local_linear``: lambda of the local linear answer (:mod:`~oneshot.memory.local`): the
  softmax's answer with its first-order bias removed by a linear fit of the stored values around
  the query, weighted by the same attention (a C x C solve a query; cosine, no top-k, C <= 4,096).

USE over many keys and a batch of queries is evaluated in chunks of keys with an online
(log-sum-exp merging) softmax once the batch × capacity logits would exceed ``max_logits``. On the
CPU, USE of up to ``cpu_kernel.MAX_BATCH`` float32 queries runs one fused kernel
(:mod:`oneshot.cpu_kernel`) that reads only the key rows holding a pair; under ``vmap`` and for
derivatives it is the XLA path.

The package's modules: :mod:`~oneshot.memory.config` (the config and its checks),
:mod:`~oneshot.memory.state` (the pytree, its statistics, :func:`observe`),
:mod:`~oneshot.memory.fold` (the chunked online-softmax and top-k fold), :mod:`~oneshot.memory.attention`
(:func:`use`, :func:`attend`), :mod:`~oneshot.memory.kernel` (dispatch to the CPU kernel),
:mod:`~oneshot.memory.acquisition` (ACQUIRE, :func:`of_pairs`) and :mod:`~oneshot.memory.files`
(:func:`save`, :func:`load`, :func:`read_meta`), :mod:`~oneshot.memory.local` (the local linear
answer) and :mod:`~oneshot.memory.combine` (a memory's pairs in
the order it stored them, :func:`resize`, :func:`merge`). Everything is importable from ``oneshot.memory`` itself.
"""

from oneshot.memory.acquisition import acquire, acquire_many, of_pairs
from oneshot.memory.attention import IMPLEMENTATIONS, Attention, attend, use
from oneshot.memory.config import DTYPES, FULL_POLICIES, PRECISIONS, SCALES, SIMILARITIES, MemoryConfig
from oneshot.memory.combine import differences, merge, of_stored, pairs, resize
from oneshot.memory.files import FILE_FORMAT, load, read_meta, save
from oneshot.memory.state import Memory, init, is_empty, key_mean, observe, query_centre

# Internals that oneshot.sharding and the tests reach through ``oneshot.memory``.
from oneshot.memory.fold import _finish, _logits, _prepare, _prepare_queries, _scan, _scan_keys, _Softmax, _TopK
from oneshot.memory.state import _DATA_FIELDS, _check_last

__all__ = [
    "DTYPES", "FILE_FORMAT", "FULL_POLICIES", "IMPLEMENTATIONS", "PRECISIONS", "SCALES", "SIMILARITIES",
    "Attention", "Memory", "MemoryConfig",
    "acquire", "acquire_many", "attend", "differences", "init", "is_empty", "key_mean", "load", "merge",
    "observe", "of_pairs", "of_stored", "pairs", "query_centre", "read_meta", "resize", "save", "use",
]
