"""The local linear answer (``MemoryConfig.local_linear``, ``oneshot.memory.local``) against a NumPy
float64 reference written in the other (primal) form: the weighted ridge fit of the values on the
keys in n dimensions, B = V_c^T W X_c (X_c^T W X_c + r I_n)^-1, where the memory solves the C x C
dual. The two are equal in exact arithmetic (the push-through identity), so they differ by the
solves' rounding: bounded by eps x cond x (C + n) x max|v|, cond the primal system's condition
number, computed here for each case.

Also: values linear in the (normalised) keys are answered exactly (the fit is exact, the softmax's
answer is not); a very large ridge gives the softmax's answer back; an empty memory answers its prior;
a memory of capacity C holding k pairs answers as a memory of those k; the gradient with respect to
the query passes ``check_grads``; and the config refuses what the answer cannot do.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from eval import trials
from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.game import play

N, M_DIM, CAP, COUNT = 8, 2, 20, 13
EPS64, EPS32 = float(np.finfo(np.float64).eps), float(np.finfo(np.float32).eps)
FLOOR = 3 * COUNT + 4  # the ridge's floor for COUNT pairs, in the dtype's eps (oneshot.memory.local)
played = jax.jit(play, static_argnames=("method",))

OPTIONS = {"cosine": {}, "centred cosine": {"center_keys": True}}
use = jax.jit(M.use)


def _unit(x):
    return x / np.sqrt((x * x).sum(-1, keepdims=True) + 1e-12)


def reference(keys, values, q, t, lam, centre_keys=False, eps=EPS64):
    """(answers (B, m), condition numbers (B,)) of the local linear fit in the primal form, float64;
    the condition number is the larger of the primal system's and the dual one's that the code solves."""
    keys, values, q = (np.asarray(x, np.float64) for x in (keys, values, q))
    c = keys.mean(0) if centre_keys else 0.0
    kn, qn = _unit(keys - c), _unit(q - c)
    out, conds = [], []
    for qi in qn:
        logits = kn @ qi / t
        w = np.exp(logits - logits.max())
        w /= w.sum()
        kbar, vbar = w @ kn, w @ values
        xc, vc = kn - kbar, values - vbar
        r = lam * float(w @ (xc * xc).sum(1)) * float(w @ w) + eps
        a = xc.T @ (w[:, None] * xc) + r * np.eye(kn.shape[1])
        out.append(vbar + vc.T @ (w[:, None] * xc) @ np.linalg.solve(a, qi - kbar))
        # the code solves the dual (C x C) system, whose condition number is at least the primal's:
        # G's nonzero eigenvalues are the primal's less r, its other C - rank ones are 0
        dual = np.linalg.eigvalsh(np.sqrt(w)[:, None] * (xc @ xc.T) * np.sqrt(w)[None, :])
        conds.append(max(np.linalg.cond(a), (dual.max() + r) / r))
    return np.array(out), np.array(conds)


def memory(dtype, t=0.3, lam=0.1, capacity=CAP, count=COUNT, seed=0, **options):
    rng = np.random.default_rng(seed)
    keys = (1.5 + rng.normal(size=(count, N))).astype(dtype)
    values = rng.normal(size=(count, M_DIM)).astype(dtype)
    cfg = M.MemoryConfig(capacity, N, M_DIM, similarity="cosine", temperature=t, local_linear=lam,
                         dtype=np.dtype(dtype).name, **options)
    q = (1.5 + rng.normal(size=(6, N))).astype(dtype)
    return M.of_pairs(cfg, jnp.asarray(keys), jnp.asarray(values)), keys, values, q


@pytest.mark.parametrize("lam", [0.03, 1.0])
@pytest.mark.parametrize("name", list(OPTIONS))
def test_the_dual_answer_equals_the_primal_weighted_ridge_fit_in_float64(name, lam):
    with jax.enable_x64(True):
        mem, keys, values, q = memory(np.float64, lam=lam, **OPTIONS[name])
        got = np.asarray(use(mem, jnp.asarray(q)))
        softmax = np.asarray(use(dataclasses.replace(mem, config=dataclasses.replace(mem.config, local_linear=None)),
                                 jnp.asarray(q)))
    want, cond = reference(keys, values, q, 0.3, lam, OPTIONS[name].get("center_keys", False), eps=FLOOR * EPS64)
    bound = EPS64 * cond.max() * (CAP + N) * max(np.abs(want).max(), 1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=bound)
    assert np.abs(softmax - want).max() > 1e3 * bound  # the correction is not nothing


def test_float32_answer_within_the_solves_rounding_of_float64():
    mem, keys, values, q = memory(np.float32, lam=0.1)
    got = np.asarray(use(mem, jnp.asarray(q)))
    want, cond = reference(keys, values, q, 0.3, 0.1, eps=FLOOR * EPS32)
    bound = EPS32 * cond.max() * (CAP + N) * max(np.abs(want).max(), 1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=bound)


def test_values_linear_in_the_keys_are_answered_exactly():
    """v = A^T k on unit keys: the local fit is exact up to its ridge, the softmax's mean is not."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        keys = rng.normal(size=(3 * N, N))
        a = rng.normal(size=(N, M_DIM))
        values = _unit(keys) @ a
        q = rng.normal(size=(5, N))
        truth = _unit(q) @ a
        cfg = M.MemoryConfig(3 * N, N, M_DIM, similarity="cosine", temperature=0.5, local_linear=1e-10, dtype="float64")
        mem = M.of_pairs(cfg, jnp.asarray(keys), jnp.asarray(values))
        got = np.asarray(use(mem, jnp.asarray(q)))
        plain = np.asarray(use(M.of_pairs(dataclasses.replace(cfg, local_linear=None), jnp.asarray(keys),
                                          jnp.asarray(values)), jnp.asarray(q)))
    _, cond = reference(keys, values, q, 0.5, 1e-10)
    # the ridge's bias is at most r / (sigma_min + r) of the slope; r <= 1e-10 x trace <= 4e-10 here
    bound = (4e-10 * cond.max() + EPS64 * cond.max() * 4 * N) * np.abs(a).sum()
    np.testing.assert_allclose(got, truth, rtol=0, atol=bound)
    assert np.abs(plain - truth).max() > 0.05


def test_duplicated_keys_give_finite_answers_and_the_mean_where_they_take_the_weight():
    """Pairs whose keys coincide (the pose heads' pools hold such) leave G ~ 0 where they take the
    weight: the ridge's floor keeps the factorisation defined, and where they take all the weight
    the answer is their values' mean, the fit's limit. The memory is the 25th of a probe's draws
    (seed 2), on which the eps-only ridge answered NaN for 16 of these 20 queries."""
    rng = np.random.default_rng(2)
    for _ in range(25):  # replay the probe's draws to its 25th memory
        keys = (1 + rng.normal(size=(100, 12))).astype(np.float32)
        copies = int(rng.integers(1, 5))
        keys[1:1 + copies] = keys[0]
        values = rng.normal(size=(100, M_DIM)).astype(np.float32)
        q = (keys[:1] + rng.normal(size=(20, 12)) * np.logspace(-7, -1, 20)[:, None]).astype(np.float32)
    cfg = M.MemoryConfig(100, 12, M_DIM, similarity="cosine", temperature=0.02, local_linear=0.1)
    answers = np.asarray(use(M.of_pairs(cfg, jnp.asarray(keys), jnp.asarray(values)), jnp.asarray(q)))
    assert np.all(np.isfinite(answers))
    cold = M.of_pairs(dataclasses.replace(cfg, temperature=1e-4), jnp.asarray(keys), jnp.asarray(values))
    alone = np.asarray(use(cold, jnp.asarray(keys[:1]))) - values[:1 + copies].mean(0)
    assert np.abs(alone).max() <= 8 * EPS32 * np.abs(values).max() * 100  # eps x the sum's length x |v|, x 8


def test_a_very_large_ridge_gives_the_softmax_answer():
    with jax.enable_x64(True):
        mem, _, values, q = memory(np.float64, lam=1e12)
        got = np.asarray(use(mem, jnp.asarray(q)))
        plain = np.asarray(use(dataclasses.replace(mem, config=dataclasses.replace(mem.config, local_linear=None)),
                               jnp.asarray(q)))
    # the correction is V_c^T W^1/2 (G + r I)^-1 W^1/2 X_c (q - kbar), with |G| <= trace and r = 1e12 x
    # trace x sum w^2: at most 4 max|v| / (1e12 sum w^2) <= 4 C max|v| / 1e12
    np.testing.assert_allclose(got, plain, rtol=0, atol=4 * CAP * np.abs(values).max() / 1e12 + 1e-13)


def test_an_empty_memory_answers_its_prior():
    empty = M.init(CAP, N, M_DIM, similarity="cosine", temperature=0.3, local_linear=0.1, prior=(0.5, -1.0))
    got = np.asarray(use(empty, jnp.ones((3, N))))
    np.testing.assert_array_equal(got, np.tile([0.5, -1.0], (3, 1)).astype(np.float32))


def test_a_padded_game_answers_as_the_game_of_its_valid_pairs_float64():
    """The benchmark's games teach k of P pairs into a memory of capacity P (the rest invalid)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        f = jnp.asarray(1.0 + rng.normal(size=(3, 30, N)))
        latents = jnp.asarray(rng.normal(size=(30, M_DIM)))
        teach, test = np.arange(20), np.arange(20, 30)
        method = trials.MemoryMethod(M.MemoryConfig(1, N, M_DIM, similarity="cosine", temperature=0.1,
                                                    local_linear=0.1, dtype="float64"))
        for k in (1, 7, 20):
            padded = np.asarray(played(f, latents, teach, test, method, jnp.int32(k)))
            alone = np.asarray(played(f, latents, teach[:k], test, method))
            want, cond = reference(np.asarray(f[0, teach[:k]]), np.asarray(latents[teach[:k]]),
                                   np.asarray(f[:, test]).reshape(-1, N), 0.1, 0.1, eps=(3 * k + 4) * EPS64)
            bound = EPS64 * cond.max() * (20 + N) * max(np.abs(want).max(), 1.0)
            np.testing.assert_allclose(padded, alone, rtol=0, atol=bound, err_msg=f"k = {k}")
            np.testing.assert_allclose(alone.reshape(-1, M_DIM), want, rtol=0, atol=bound, err_msg=f"k = {k}")


def test_the_gradient_with_respect_to_the_query_passes_check_grads():
    with jax.enable_x64(True):
        mem, _, _, q = memory(np.float64, lam=0.1, capacity=10, count=7)
        check_grads(jax.jit(lambda x: M.use(mem, x)), (jnp.asarray(q[:2]),), order=1, modes=("rev",))


@pytest.mark.parametrize("fields, message", [
    ({"similarity": "dot"}, "similarity 'cosine'"),
    ({"top_k": 3}, "no top_k"),
    ({"local_linear": 0.0}, "local_linear must be None or a number > 0"),
    ({"local_linear": "1"}, "local_linear must be None or a number > 0"),
    ({"capacity": 4097}, "at most 4096"),
])
def test_the_config_refuses_what_the_local_answer_cannot_do(fields, message):
    base = {"capacity": 8, "key_dim": N, "value_dim": M_DIM, "similarity": "cosine", "local_linear": 0.1}
    with pytest.raises(InputError, match=message):
        M.MemoryConfig(**{**base, **fields})


def test_the_option_survives_a_config_round_trip():
    cfg = M.MemoryConfig(8, N, M_DIM, similarity="cosine", local_linear=0.3)
    assert M.MemoryConfig.from_dict(cfg.to_dict()) == cfg
    assert M.MemoryConfig.from_dict({k: v for k, v in cfg.to_dict().items() if k != "local_linear"}).local_linear is None
