"""The local linear answer (``MemoryConfig.local_linear``): the softmax's answer with its first-order
bias removed, by a linear fit of the stored values around the query weighted by the same attention.

The softmax answer vbar = sum_i w_i v_i (w = softmax(s(q, K) / t)) is a locally weighted mean: where
the stored keys near q lie more on one side of it, vbar is pulled towards them. The local linear
answer fits v_i ~ a + B (k_i - q) by weighted least squares with the weights w and answers a, the
fit's value at the query. On the L2-normalised (and, when the memory centres, centred) keys k_i and
query q that cosine similarity sees, in the dual form that needs only their inner products:

    a = vbar + V_c^T W^1/2 (G + r I)^-1 W^1/2 X_c (q - kbar),

with kbar = sum_i w_i k_i, X_c and V_c the keys and values less kbar and vbar, W = diag(w), G =
W^1/2 X_c X_c^T W^1/2 (C x C) and the ridge r = lambda trace(G) sum_i w_i^2 + (3P + 4) eps: lambda
times the weighted spread of the keys per effectively attended pair (1 / sum w_i^2 pairs), so that
lambda means the same for any key size or temperature, plus a floor that keeps the factorisation
defined where the weight falls on pairs whose keys (nearly) coincide, G ~ 0. The floor is the
rounding of G's centring: each entry of X_c X_c^T below sums the P stored pairs' unit keys'
similarities in rounded terms (at most (3P + 4) eps off; P the valid pairs, so a padded game's
answers are its valid pairs') and W^1/2 (.) W^1/2 keeps the error's norm within that, as the
weights sum to 1; the pose heads' pools hold duplicated keys, on which the eps-only ridge of the
twenty-fifth session left 16 of 4,000 answers NaN in a probe (none with the floor; a test keeps
one such memory). Should an answer still come out non-finite for a finite query (not seen with the
floor), the softmax's answer vbar is given, the fit's limit when the attended keys have no spread; a
NaN query answers NaN, as the softmax does. Large lambda gives vbar
back. The
products X_c X_c^T and X_c (q - kbar) come from the keys' C x C Gram matrix S and the query's
similarities s, never from a copy of the keys:

    X_c X_c^T = S - S w 1^T - 1 w^T S + (w^T S w) 1 1^T,   X_c (q - kbar) = s - S w - (w . s) 1 + (w^T S w) 1.

It is one step at USE (a C x C solve a query, C the capacity) and learns nothing; ACQUIRE is
unchanged. Cosine similarity only, no top-k, capacity at most ``config.LOCAL_LINEAR_MAX_CAPACITY`` (checked by
the config). Measured on the benchmark's selection and validation conditions, then as version 7's
candidates through the whole benchmark, and not kept: better held out at `same`, worse under
appearance change, and 7x the games' time on a 2-core CPU (README, "Local linear answers").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

from oneshot.memory.fold import _key_centre, _prepare, _query_centre_used
from oneshot.memory.state import Memory, _dot, _normalise


_HIGHEST = lax.Precision.HIGHEST
_MAX_BLOCKS = 24  # the unrolled program holds about blocks^2 / 2 small products
_BLOCK = 24  # columns a block; 20-25 ran as fast as LAPACK for 100 x 100 systems on the 2-core VM


def _cholesky_unblocked(a: Array) -> Array:
    """The lower Cholesky factor of a small SPD ``a``, column by column (a loop of its size)."""
    n = a.shape[0]
    idx = jnp.arange(n)

    def column(j, low):
        v = a[:, j] - low @ low[j, :]  # the columns of ``low`` from j on are still zero
        return low.at[:, j].set(jnp.where(idx >= j, v * lax.rsqrt(v[j]), 0.0))

    return lax.fori_loop(0, n, column, jnp.zeros_like(a))


def _lower_inverse(low: Array) -> Array:
    """The inverse of a small lower triangular ``low``, row by row (a loop of its size)."""
    eye = jnp.eye(low.shape[0], dtype=low.dtype)

    def row(j, y):
        return y.at[j].set((eye[j] - low[j, :] @ y) / low[j, j])  # y's rows from j on are zero

    return lax.fori_loop(0, low.shape[0], row, jnp.zeros_like(low))


def spd_solve(a: Array, b: Array, blocks: int | None = None) -> Array:
    """x with a x = b for a symmetric positive definite (C, C) ``a`` and b of shape (C,) or (C, k).

    A blocked Cholesky factorisation a = L L^T in XLA's own operations: the columns in blocks of
    about ``_BLOCK`` (a padded tail is the identity), each diagonal block factored and inverted by
    short loops, the panel below it and the trailing update as matrix products; then the two block
    substitutions as products with the diagonal blocks' inverses. Under vmap every step is a batched
    product, so the batch is not streamed through memory once per column as a column-by-column loop
    would do (5.7x slower for 4,288 systems of 100 on the 2-core VM, ``scripts/bench_local.py``).
    Not LAPACK's: jaxlib's batched LAPACK kernels (the triangular solve, ``lapack_strsm_ffi``) split
    their batch over XLA's intra-op thread pool and wait for it (``jax::ParallelBatchMap``); with two
    such calls running at once on a 2-core machine's 2-thread pool each waits for work only the
    other's thread could run, and the program never finishes (jaxlib 0.10.2, the benchmark's
    held-out games; native stacks in ``docs/results/probe_interpolation/hang_gdb_threads.txt``).
    ``blocks`` (default: C / ``_BLOCK`` rounded, at most ``_MAX_BLOCKS``) = 1 is the column-by-column
    factorisation, the benchmark's baseline."""
    n = a.shape[0]
    if blocks is None:
        blocks = max(1, min(_MAX_BLOCKS, round(n / _BLOCK)))
    size = -(-n // blocks)
    pad = blocks * size - n
    rhs = b.reshape(n, -1)
    if pad:
        a = jnp.block([[a, jnp.zeros((n, pad), a.dtype)], [jnp.zeros((pad, n), a.dtype), jnp.eye(pad, dtype=a.dtype)]])
        rhs = jnp.concatenate([rhs, jnp.zeros((pad, rhs.shape[1]), rhs.dtype)])
    inverses, panels = [], []  # panels[j]: L's rows below diagonal block j, in its columns
    rest = a
    for _ in range(blocks):
        inverse = _lower_inverse(_cholesky_unblocked(rest[:size, :size]))
        panel = jnp.matmul(rest[size:, :size], inverse.T, precision=_HIGHEST)
        rest = rest[size:, size:] - jnp.matmul(panel, panel.T, precision=_HIGHEST)
        inverses.append(inverse)
        panels.append(panel)

    def below(k: int, j: int) -> Array:  # L's block (j, k) for j > k
        return panels[k][(j - k - 1) * size:(j - k) * size]

    ys: list[Array] = []
    for j in range(blocks):  # L y = rhs
        r = rhs[j * size:(j + 1) * size]
        for k in range(j):
            r = r - jnp.matmul(below(k, j), ys[k], precision=_HIGHEST)
        ys.append(jnp.matmul(inverses[j], r, precision=_HIGHEST))
    xs: list[Array] = [ys[0]] * blocks
    for j in reversed(range(blocks)):  # L^T x = y
        r = ys[j]
        for k in range(j + 1, blocks):
            r = r - jnp.matmul(below(j, k).T, xs[k], precision=_HIGHEST)
        xs[j] = jnp.matmul(inverses[j].T, r, precision=_HIGHEST)
    return jnp.concatenate(xs)[:n].reshape(b.shape)


def corrected(memory: Memory, q: Array, weights: Array, answer: Array) -> Array:
    """The local linear answers (B, m) of queries q (B, n), from the softmax's weights (B, C) and
    answers (B, m) on the same memory (the prior stays where the memory is empty)."""
    cfg = memory.config
    dt = memory.keys.dtype
    keys = memory.keys
    centre = _key_centre(memory)
    if centre is not None:
        keys = keys - centre
    keys = jnp.where(memory.valid[:, None], _normalise(keys), 0.0)
    qn = _prepare(cfg, q.astype(dt), _query_centre_used(memory), jnp.zeros((), dt))
    gram = _dot(cfg, keys, keys.T)
    sims = _dot(cfg, keys, qn.T).T  # K q^T, not q K^T: XLA:CPU makes the latter a slow loop for few queries
    values = memory.values.astype(dt)
    floor = (3 * jnp.sum(memory.valid).astype(dt) + 4) * jnp.finfo(dt).eps
    lam = jnp.asarray(cfg.local_linear, dt)

    def one(w, s, vbar):
        sw = _dot(cfg, gram, w)
        wsw = _dot(cfg, w, sw)
        xx = gram - sw[:, None] - sw[None, :] + wsw
        xq = s - sw - _dot(cfg, w, s) + wsw
        root = jnp.sqrt(w)
        g = root[:, None] * xx * root[None, :]
        ridge = lam * jnp.trace(g) * jnp.sum(w * w) + floor
        coef = spd_solve(g + ridge * jnp.eye(g.shape[0], dtype=dt), root * xq)
        a = vbar + _dot(cfg, coef * root, values - vbar)
        return jnp.where(jnp.all(jnp.isfinite(a)) | jnp.any(jnp.isnan(s)), a, vbar)

    out = jax.vmap(one)(weights.astype(dt), sims, answer.astype(dt))
    return out.astype(answer.dtype)
