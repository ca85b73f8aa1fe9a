"""The Fig. 8 protocol's bookkeeping, on features made in the test."""

import jax.numpy as jnp
import numpy as np

from eval import protocol, trials
from scripts.bench_trials import synthetic_pool


def test_protocol_counts_operational_forgotten_and_implicit():
    pool, generator = synthetic_pool(6, n_conditions=1, seed=2)
    # 6 poses x 4 images: image 0 taught, 1-3 tested (the pool's three levels of the same poses).
    feats = np.concatenate([pool.features[0, :1], pool.features[0]], 0).transpose(1, 0, 2)
    method = trials.memory_method(trials.candidate_configs()["centred_cosine_t0.02"])
    r = protocol.run_protocol(feats, pool.latents, pool.poses, method, generator, threshold=0.05)
    p = 6
    assert r["nmae8"].shape == (p, p) and r["operational"].shape == (p, p)
    ok = r["operational"]
    # Taught poses are imitated right after their one example ...
    assert np.mean([ok[s, s] for s in range(p)]) >= 0.6  # measured 0.7 on this synthetic pool
    # ... and the bookkeeping agrees with its definitions.
    for s in range(p):
        assert r["operational_per_step"][s] == ok[s].sum()
        assert r["forgotten_per_step"][s] == np.sum(ok[:s].any(0) & ~ok[s])
        assert r["implicit_per_step"][s] == np.sum(ok[s, s + 1:])
    # The answers are the method's: recompute one step by hand.
    keys, vals = jnp.asarray(feats[:4, 0]), jnp.asarray(pool.latents[:4])
    ans = np.asarray(generator(method(keys, vals, jnp.asarray(feats[:, 1:]))))
    from eval.metrics import POSE_RANGE_DEG

    moving = [0, 1, 2, 3, 5, 6, 7, 8]  # NMAE8: all but the prosups
    ref = (np.abs(ans - pool.poses[:, None]) / POSE_RANGE_DEG)[..., moving].mean(-1).mean(-1)
    np.testing.assert_allclose(r["nmae8"][3], ref, rtol=1e-4)


def test_protocol_summary_counts():
    ok = np.array([[1, 0, 0], [1, 1, 1], [0, 1, 1]], bool)
    assert int(np.sum(ok.any(0) & ~ok[-1])) == 1
    # The same definitions through run_protocol on a method that returns fixed answers.
    pool, generator = synthetic_pool(3, n_conditions=1, seed=2)
    feats = np.concatenate([pool.features[0, :1], pool.features[0]], 0).transpose(1, 0, 2)
    r = protocol.run_protocol(feats, pool.latents, pool.poses, trials.mean_latent, generator)
    p = 3
    ok = r["operational"]
    assert r["forgotten_by_end"] == int(np.sum(ok.any(0) & ~ok[-1]))
    assert r["implicitly_learned"] == int(sum(ok[:j, j].any() for j in range(p)))
