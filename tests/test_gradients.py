"""Gradients through the memory: the losses against references, check_grads over the whole chain
(memory -> G -> forward kinematics -> Cartesian loss), finite at the edges, learning that learns,
influence that finds a planted bad pair (the study end to end: test_cli_quick.py)."""

import dataclasses
import functools
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.test_util import check_grads

from eval import gradients as GR
from eval import trials
from eval.metrics import nmae, point_errors_mm
from oneshot import losses
from oneshot import memory as M
from oneshot import vae
from oneshot.errors import InputError
from train import vae as T
from tolerance import attention_bound


@pytest.fixture(scope="module")
def decoder64():
    """A freshly initialised VAE decoder in float64 (the chain's correctness needs no training)."""
    cfg = T.default_model_config()
    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), vae.init_params(cfg, jax.random.key(5)))
    return functools.partial(vae.decode, cfg, params)


@pytest.fixture(scope="module")
def decoder32():
    cfg = T.default_model_config()
    return vae.make_generator(cfg, vae.init_params(cfg, jax.random.key(5)))


def test_losses_equal_the_metrics_without_smoothing():
    rng = np.random.default_rng(0)
    from robots.icub import constants as C

    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    a, b = (jnp.asarray(rng.uniform(lo, hi, size=(6, 10))) for _ in range(2))
    f32 = float(np.finfo(np.float32).eps)
    # float32 means of the same 8 positive terms |a - b| / range, in two orders: a few roundings of
    # a positive sum each (|x| as sqrt(x^2), the division, 7 additions and the mean's division)
    np.testing.assert_allclose(GR.icub_joint_error(a, b, eps=0.0), nmae(a, b), rtol=2 * f32 * 12)
    elbow, wrist = point_errors_mm(a, b)
    # the same kinematics (elementwise: the same float32 points on both sides), then per side a sum
    # of 3 squares, a square root, x 1000 and a mean of the 4 distances: 8 roundings of positive values
    np.testing.assert_allclose(GR.icub_cartesian_error(a, b, eps=0.0), (elbow + wrist) / 2, rtol=2 * f32 * 8)
    # smoothing moves the value by at most eps per joint, and the loss is 0 at the target
    np.testing.assert_allclose(GR.icub_joint_error(a, b, eps=0.01), nmae(a, b), atol=0.01 / np.min(hi - lo))
    assert np.all(np.asarray(GR.icub_cartesian_error(a, a)) == 0) and np.all(np.asarray(GR.icub_joint_error(a, a)) == 0)


@pytest.mark.slow
def test_check_grads_whole_chain_memory_generator_kinematics_cartesian(decoder64):
    """d/d(query, keys, values, log d) of the Cartesian error of G(A(q, K, V)), float64, fwd + rev."""
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        cfg = M.MemoryConfig(capacity=8, key_dim=12, value_dim=2, dtype="float64")
        keys, values = rng.normal(size=(6, 12)), rng.normal(size=(6, 2))
        mem = M.acquire_many(M.init(cfg), jnp.asarray(keys), jnp.asarray(values))
        q = rng.normal(size=(3, 12))
        targets = jnp.asarray(decoder64(jnp.asarray(rng.normal(size=(3, 2)))))

        def f(q, k, v, log_scale):
            m = dataclasses.replace(mem, keys=mem.keys.at[:6].set(k), values=mem.values.at[:6].set(v))
            return losses.imitation_loss(m, decoder64, GR.icub_cartesian_error, q, targets, log_scale=log_scale)

        args = (jnp.asarray(q), jnp.asarray(keys), jnp.asarray(values), jnp.asarray(np.log(2.0)))
        assert float(f(*args)) > 1.0  # mm: a real error, not a flat spot
        check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5, eps=1e-6)


def _synthetic_split(rng, b=2, l=3, k=12, n=10, games=3, teach=6, test=4, m=2):
    feats = rng.normal(size=(b, l, k, n))
    pool = trials.FeaturePool(feats.astype(np.float32), rng.normal(size=(k, m)).astype(np.float32),
                              np.zeros((k, 10), np.float32))
    g = trials.draw_games(pool, games, teach, test, seed=3)
    return feats, g


def test_check_grads_learned_temperature_and_projection_losses(decoder64):
    rng = np.random.default_rng(2)
    feats, g = _synthetic_split(rng)
    with jax.enable_x64(True):
        latents = jnp.asarray(rng.normal(size=(12, 2)))
        poses = decoder64(jnp.asarray(rng.normal(size=(12, 2))))
        data = GR.on_device(g.on(trials.FeaturePool(jnp.asarray(feats), latents, poses)))
        args = (data.pool, data.condition, data.teach, data.test)
        for mcfg in (M.MemoryConfig(1, 10, 2, dtype="float64", scale=2.0),
                     M.MemoryConfig(1, 10, 2, dtype="float64", similarity="cosine", temperature=0.3)):
            one = GR.game_loss(GR.answer_fn(mcfg), decoder64, GR.icub_joint_error)
            loss = GR.batch_loss(one)

            def temp(ls):
                return loss({"log_scale": ls}, *args)

            check_grads(jax.jit(temp), (jnp.asarray(0.4),), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5,
                        eps=1e-6)
            p = GR.nuisance_params(np.linalg.qr(rng.normal(size=(10, 3)))[0].astype(np.float64), 2, 3)
            p = {k: jnp.asarray(v, jnp.float64) + 0.05 * rng.normal(size=v.shape) for k, v in p.items()}

            def proj(a, bm):
                return loss({"A": a, "B": bm}, *args)

            check_grads(jax.jit(proj), (p["A"], p["B"]), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-5,
                        eps=1e-6)


@functools.cache
def _edge_grads(generator):
    """Jitted once per memory config: loss and grads w.r.t. query, keys, values, log d, slot bias."""

    def f(q, keys, values, log_scale, bias, mem, target):
        m = dataclasses.replace(mem, keys=keys, values=values)
        return losses.imitation_loss(m, generator, GR.icub_cartesian_error, q, target, log_scale=log_scale,
                                     slot_bias=bias)

    grad = jax.value_and_grad(f, argnums=(0, 1, 2, 3, 4))
    return jax.jit(lambda mem, q, target: grad(q, mem.keys, mem.values, mem.log_scale,
                                                 jnp.zeros(mem.config.capacity), mem, target))


@pytest.mark.parametrize("case", ["empty", "one", "full"])
def test_gradients_finite_at_the_edges(decoder32, case):
    rng = np.random.default_rng(4)
    cap = 5
    cfg = M.MemoryConfig(capacity=cap, key_dim=16, value_dim=2)
    mem = M.init(cfg)
    stored = {"empty": 0, "one": 1, "full": 9}[case]  # 9 offered to 5 slots: the memory is full
    if stored:
        mem = M.acquire_many(mem, jnp.asarray(40 * rng.normal(size=(stored, 16)), jnp.float32),
                             jnp.asarray(rng.normal(size=(stored, 2)), jnp.float32))
    q = jnp.asarray(40 * rng.normal(size=(4, 16)), jnp.float32)
    target = decoder32(jnp.asarray(rng.normal(size=(4, 2)), jnp.float32))

    value, grads = _edge_grads(decoder32)(mem, q, target)
    assert np.isfinite(float(value))
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    if case == "empty":  # the prior answers: nothing to move
        for g in grads:
            np.testing.assert_array_equal(np.asarray(g), 0.0)
    else:
        assert np.any(np.asarray(grads[2]) != 0)  # the values steer the answer


def test_influence_finds_a_planted_bad_pair_and_removal_is_exact():
    """Poses are decoded from latents; one taught pair carries a wrong latent. Its dL/db is the
    largest, removing it lowers the held-out loss, and 'removed' equals a memory built without it."""
    rng = np.random.default_rng(6)
    n, p = 32, 10
    from robots.icub import constants as C

    mid = jnp.asarray(C.POSE_LIMITS_DEG.mean(1), jnp.float32)
    w = jnp.asarray(rng.normal(size=(2, 10)) * 8.0, jnp.float32)

    def decoder32(z):  # a linear generator: degrees move in proportion to the latent
        return mid + z @ w

    centres = rng.normal(size=(p, n)) * 3.0
    latents = rng.normal(size=(p, 2)).astype(np.float32)
    keys = jnp.asarray(centres, jnp.float32)
    queries = jnp.asarray(centres + 0.3 * rng.normal(size=(p, n)), jnp.float32)  # new images of the taught poses
    targets = decoder32(jnp.asarray(latents))
    bad = 3
    values = latents.copy()
    values[bad] = -values[bad] * 2 + 1.5
    cfg = M.MemoryConfig(1, n, 2, scale=60.0)
    out = jax.jit(functools.partial(GR.influence, cfg, decoder32, GR.icub_joint_error))(
        keys, jnp.asarray(values), queries, targets)
    assert int(np.argmax(out["bias"])) == bad
    assert float(out["removed"][bad]) < float(out["loss"])
    keep = np.array([i for i in range(p) if i != bad])
    mem = M.acquire_many(M.init(dataclasses.replace(cfg, capacity=p - 1)), keys[keep], jnp.asarray(values[keep]))
    ref = losses.imitation_loss(mem, decoder32, GR.icub_joint_error, queries, targets)
    # float32 on both sides: the answers within the attention bound of the 9 kept pairs (the removed
    # one adds an exact zero), through G (|d pose / d z| <= sum |w|, a few roundings of < 180 deg),
    # then the mean of 8 errors over ranges (each >= the smallest range)
    from eval.metrics import POSE_RANGE_DEG

    f32 = float(np.finfo(np.float32).eps)
    latent = attention_bound(np.asarray(queries), np.asarray(keys)[keep], values[keep], 60.0)
    pose = np.abs(np.asarray(w)).sum(0).max() * latent + 2 * 4 * f32 * 180.0
    bound = pose / POSE_RANGE_DEG.min() + 2 * f32 * 12 * abs(float(ref))
    assert abs(float(out["removed"][bad]) - float(ref)) <= bound, (float(out["removed"][bad]), float(ref), bound)
    assert out["keys"].shape == (p, n) and np.abs(np.asarray(out["values"][bad])).sum() > 0


def test_fit_learns_the_temperature_and_seeds_are_independent(decoder32):
    """Features a smooth function of the latent (random Fourier features): the held-out loss is
    lowest near d = 10. Adam on log d from d = 100, 30 and 300 lowers the training loss and brings
    every start into that basin; a seed run inside the vmapped batch equals the same seed run alone."""
    rng = np.random.default_rng(7)
    k, n = 24, 24
    latents = rng.normal(size=(k, 2)).astype(np.float32)
    om, ph = rng.normal(size=(2, n)) * 1.5, rng.uniform(0, 2 * np.pi, n)
    emb = 4.0 * np.cos(latents @ om + ph)
    feats = np.stack([[emb + 0.3 * rng.normal(size=(k, n)) for _ in range(2)]]).astype(np.float32)  # (1, 2, k, n)
    poses = np.asarray(decoder32(jnp.asarray(latents)))
    pool = trials.FeaturePool(feats, latents, poses, levels=("same", "mild"))
    steps, batch = 40, 4
    draws = trials.draw_games(pool, 3 * steps * batch, 14, 8, seed=1)
    data = GR.on_device(draws)
    args = (data.pool, data.condition, data.teach, data.test)
    loss = GR.batch_loss(GR.game_loss(GR.answer_fn(M.MemoryConfig(1, n, 2, scale=60.0)), decoder32,
                                      GR.icub_joint_error))
    sweep = {d: float(jax.jit(loss)({"log_scale": jnp.log(float(d))}, *args)) for d in (1, 10, 100, 300)}
    assert sweep[10] < sweep[1] and sweep[10] < 0.7 * sweep[100] < sweep[300]
    starts = jnp.log(jnp.asarray([100.0, 30.0, 300.0]))
    out = GR.fit(loss, {"log_scale": starts}, draws, steps, batch, optax.adam(0.1))
    curve = np.asarray(out["loss"])
    assert np.all(curve[:, -5:].mean(1) < 0.9 * curve[:, :5].mean(1))
    learned = np.exp(np.asarray(out["params"]["log_scale"]))
    assert np.all((learned > 2.0) & (learned < 30.0)), learned
    part = slice(steps * batch, 2 * steps * batch)
    alone = GR.fit(loss, {"log_scale": starts[1:2]}, draws.rows(part.start, part.stop), steps, batch,
                   optax.adam(0.1))
    # vmapped with other seeds, the same float32 steps may sum in another order: each of the steps
    # sums the batch's games (14 taught pairs + n features per logit) and the difference is carried
    # forward at most linearly
    rtol = 2 * np.finfo(np.float32).eps * steps * batch * (14 + n)
    np.testing.assert_allclose(np.asarray(alone["loss"][0]), curve[1], rtol=rtol, atol=0)


def test_within_pose_directions_recover_the_nuisance_subspace():
    """Features = pose part + condition part along 3 known directions: the top 3 within-pose
    directions span them, and I - U U^T removes the condition change."""
    rng = np.random.default_rng(8)
    n, k, b, l = 40, 30, 3, 3
    nuis = np.linalg.qr(rng.normal(size=(n, 3)))[0]
    pose = rng.normal(size=(k, n))
    cond = rng.normal(size=(b, l, 3)) * 5.0
    feats = pose[None, None] + (cond @ nuis.T)[:, :, None, :] + 0.01 * rng.normal(size=(b, l, k, n))
    u, var = GR.within_pose_directions(feats)
    cosines = np.linalg.svd(u[:, :3].T @ nuis, compute_uv=False)
    assert np.all(cosines > 0.999)
    assert var[2] > 100 * var[3]
    p = GR.nuisance_params(u, 3, 3)
    x = jnp.asarray(feats.reshape(-1, n), jnp.float32)
    moved = np.asarray(GR.transform(p, x)).reshape(b, l, k, n)
    spread = moved.std(axis=(0, 1)).mean()
    assert spread < 0.02 and feats.std(axis=(0, 1)).mean() > 1.0


def test_bad_loss_name_is_a_clear_error():
    with pytest.raises(InputError, match="loss must be one of"):
        GR.error_fn("huber")


def _fourier_games(decoder32, b=2, k=24, n=24, seed=7):
    """A pool whose features are a smooth function of the latent (the held-out loss is lowest near d = 10)."""
    rng = np.random.default_rng(seed)
    latents = rng.normal(size=(k, 2)).astype(np.float32)
    om, ph = rng.normal(size=(2, n)) * 1.5, rng.uniform(0, 2 * np.pi, n)
    emb = 4.0 * np.cos(latents @ om + ph)
    feats = np.stack([[emb + 0.3 * rng.normal(size=(k, n)) for _ in range(2)] for _ in range(b)]).astype(np.float32)
    return trials.FeaturePool(feats, latents, np.asarray(decoder32(jnp.asarray(latents))), levels=("same", "mild"),
                              role="validation")


def test_the_step_size_is_chosen_on_the_selection_games_and_is_the_best(decoder32):
    """Adam on log d from d = 100 and 300 for 40 steps: a step of 1e-4 leaves d where it started, 0.1
    brings it near 10, where the loss is lowest. ``choose_setting`` fits both on the training games,
    scores them only on the selection games (other draws), and takes 0.1, whose selection score is
    the lowest; the record holds every candidate's score."""
    from eval import tuning

    pool = _fourier_games(decoder32)
    steps, batch = 40, 4
    train = trials.draw_games(pool, 2 * steps * batch, 14, 8, seed=1)
    sel = trials.draw_games(pool, 16, 14, 8, seed=2)
    mcfg = M.MemoryConfig(1, 24, 2, scale=60.0)
    loss = GR.batch_loss(GR.game_loss(GR.answer_fn(mcfg), decoder32, GR.icub_joint_error))
    nmae_fn = jax.jit(GR.per_game_nmae(GR.answer_fn(mcfg), decoder32))
    seen = []

    def per_game(params, games):
        seen.append(games)
        return nmae_fn(params, games)

    def fit_one(lr):
        return GR.fit(loss, {"log_scale": jnp.log(jnp.asarray([100.0, 300.0]))}, train, steps, batch,
                      optax.adam(lr))["params"]

    lr, rec = tuning.choose_setting(fit_one, per_game, sel, {"lr0.0001": 1e-4, "lr0.1": 0.1}, lambda v: (v,), "t")
    assert seen and all(g is sel for g in seen)
    means = {n: s["mean"] for n, s in rec["scores"].items()}
    assert set(means) == {"lr0.0001", "lr0.1"} and rec["searched"] and rec["games"] == 16
    assert rec["conditions"] == 2 and rec["clusters"] == "base conditions"
    assert lr == 0.1 and rec["chosen"] == "lr0.1" == min(means, key=means.get)
    assert means["lr0.1"] < means["lr0.0001"] - 0.005  # not a tie: the margin is real
    # one value: no choice, nothing fitted or scored
    one, rec1 = tuning.choose_setting(None, None, sel, {"lr0.05": 0.05}, lambda v: (v,), "t")
    assert one == 0.05 and rec1 == {"grid": ["lr0.05"], "searched": False, "chosen": "lr0.05"}


def test_the_search_refuses_test_games_and_bad_grids_before_any_work():
    from eval import tuning

    rng = np.random.default_rng(9)
    pool = trials.FeaturePool(rng.normal(size=(2, 1, 8, 4)).astype(np.float32), np.zeros((8, 2), np.float32),
                              np.zeros((8, 10), np.float32), role="test")
    games = trials.draw_games(pool, 4, 3, 2, seed=0)

    def no_work(*a, **k):
        raise AssertionError("work began before the refusal")

    with pytest.raises(InputError, match="search: refuses a pool of test conditions"):
        tuning.choose_setting(no_work, no_work, games, {"a": 1.0, "b": 2.0}, lambda v: (v,), "search")
    for bad, match in (({"lr_scales": ()}, "--lr-scales"), ({"lr_projs": (1e-3, 0.0)}, "--lr-projs"),
                       ({"penalties": (-1.0,)}, "--penalties"), ({"search_seeds": 5}, "--search-seeds")):
        with pytest.raises(InputError, match=match):
            GR.run("/nonexistent/never", dataclasses.replace(GR.GradientsConfig(), **bad), log=no_work)
