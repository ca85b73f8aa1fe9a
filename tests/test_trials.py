"""Vectorised trials: equal to the same games one by one, baselines and metrics against references."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import metrics, trials
from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.kinematics import pose_points
from scripts.bench_trials import synthetic_pool
from tolerance import game_metric_rtol


@pytest.fixture(scope="module")
def setup():
    pool, generator = synthetic_pool(80, n_conditions=3, seed=3)
    games = trials.draw_games(pool, 6, 30, 10, seed=4)
    return pool, generator, games


def test_metrics_against_numpy():
    """In float64, where the metrics and NumPy differ by float64 rounding alone (means of at most
    10 terms, the arm points through 5 joint transforms): held to 1e-12 of values of order 1 and
    1e-9 mm. The float32 metrics of the games are held to their own derived bound elsewhere
    (``tolerance.game_metric_rtol``)."""
    rng = np.random.default_rng(0)
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    a, b = rng.uniform(lo, hi, (50, 10)), rng.uniform(lo, hi, (50, 10))
    with jax.enable_x64(True):
        m = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(a), jnp.asarray(b)).items()}
        same = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(a), jnp.asarray(a)).items()}
        pa, pb = np.asarray(pose_points(jnp.asarray(a))), np.asarray(pose_points(jnp.asarray(b)))
    assert m["nmae8"].dtype == np.float64 and pa.dtype == np.float64
    per_joint = np.abs(a - b) / (hi - lo)
    ref = per_joint[:, [0, 1, 2, 3, 5, 6, 7, 8]].mean(-1)  # NMAE8: all but the prosups
    np.testing.assert_allclose(m["nmae8"], ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["nmae10"], per_joint.mean(-1), rtol=0, atol=1e-12)
    np.testing.assert_allclose(m["joint_err"], per_joint, rtol=0, atol=1e-12)
    wrist = np.linalg.norm(pa[:, :, 2] - pb[:, :, 2], axis=-1).mean(-1) * 1000
    np.testing.assert_allclose(m["wrist_mm"], wrist, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(m["operational"], (ref <= 0.05).astype(m["operational"].dtype))
    assert float(same["nmae8"].max()) == 0.0 and float(same["wrist_mm"].max()) < 1e-9


STEPWISE_GAMES = 2
"""Games the stepwise (live-system) loop plays in the float64 check (the other ways play all 6)."""


def test_vectorised_games_equal_games_one_by_one(setup):
    """The same games vectorised, one jitted game at a time and as the live system plays them
    (stepwise ACQUIRE/USE): equal in float64 to float64 rounding, and in float32 within the float32
    rounding bound (other CPUs sum in other orders, so float32 results are not bit-equal)."""
    pool, generator, games = setup
    k = 30

    for dtype in (np.float32, np.float64):
        with jax.enable_x64(dtype == np.float64):
            p = trials.FeaturePool(pool.features.astype(dtype), pool.latents.astype(dtype), pool.poses.astype(dtype))
            config = dataclasses.replace(trials.paper_config(), dtype=np.dtype(dtype).name)
            g = games.on(p)
            vec = trials.evaluate(g, {"paper": trials.memory_method(config)}, [k], generator,
                                  taught=False)["novel"]["paper"]
            others = {"one by one": trials.evaluate_one_by_one(g, trials.memory_method(config), k, generator)}
            if dtype == np.float64:  # the stepwise loop is slow: once, where the check is sharp, on 2 games
                others["stepwise"] = trials.play_stepwise(g.rows(0, STEPWISE_GAMES), config, k, generator)
            rtol = 2 * game_metric_rtol(pool, games, k, float(np.finfo(dtype).eps))  # both sides round
            for name in ("nmae8", "nmae10", "joint_err", "wrist_mm", "elbow_mm"):
                assert vec[name].dtype == dtype
                for how, other in others.items():
                    games_of = vec[name][0][..., :other[name].shape[-1]]  # the games are last
                    np.testing.assert_allclose(games_of, other[name], rtol=rtol, err_msg=f"{dtype.__name__} {name} {how}")
                assert others["one by one"][name].shape == vec[name][0].shape  # every game, one by one
    assert rtol < 1e-9  # float64: a discriminating check (a different game differs by ~1e-1)


def test_per_joint_error_keeps_the_games_last_in_batches_oracle_and_taught(setup):
    """"joint_err" is (counts, L, 10, G): batches of games join on the games axis, the taught
    poses' masked mean and the oracle's broadcast keep it, and its moving joints average to NMAE8."""
    pool, generator, games = setup
    method = {"paper": trials.memory_method(trials.paper_config())}
    oracle = lambda p: p + 1.0  # noqa: E731 (1 degree off on every joint)
    whole = trials.evaluate(games, method, [1, 30], generator, oracle=oracle)
    batched = trials.evaluate(games, method, [1, 30], generator, oracle=oracle, batch_games=4)
    moving = list(metrics.MOVING_JOINTS)
    n_levels = len(pool.levels)
    for part, name in (("novel", "paper"), ("taught", "paper"), ("novel", "oracle")):
        r, b = whole[part][name], batched[part][name]
        assert r["joint_err"].shape == (2, n_levels, 10, len(games)) and r["nmae8"].shape == (2, n_levels, len(games))
        # float32 means of 8 (or 10) errors <= 1 over at most 30 poses, in another order
        tol = 4 * 40 * np.finfo(np.float32).eps
        np.testing.assert_allclose(r["joint_err"][:, :, moving].mean(2), r["nmae8"], rtol=0, atol=tol)
        np.testing.assert_allclose(r["joint_err"].mean(2), r["nmae10"], rtol=0, atol=tol)
        for m in r:
            np.testing.assert_allclose(b[m], r[m], rtol=0, atol=tol * (1000 if m.endswith("_mm") else 1))
    assert whole["novel"]["paper"]["joint_err"].std(-1).max() > 1e-3  # the games differ: a swap would show
    np.testing.assert_allclose(whole["novel"]["oracle"]["joint_err"][1, 2, :, 0], 1.0 / metrics.POSE_RANGE_DEG,
                               rtol=4 * np.finfo(np.float32).eps * 180)  # 1 degree in float32 poses < 180


def test_learning_curve_improves_and_taught_poses_are_recalled(setup):
    pool, generator, games = setup
    methods = {"nearest": trials.nearest_neighbour,
               "centred_cosine": trials.memory_method(trials.candidate_configs()["centred_cosine_t0.02"])}
    out = trials.evaluate(games, methods, [1, 30], generator)
    curve = out["novel"]["centred_cosine"]["nmae8"].mean(axis=(1, 2))
    assert curve[-1] < 0.4 * curve[0], curve
    # The attention beats the raw nearest neighbour once it has pairs.
    cc = out["novel"]["centred_cosine"]["nmae8"][-1].mean()
    assert cc < out["novel"]["nearest"]["nmae8"][-1].mean()
    # One-shot: a taught pose seen again in the same condition is answered with its own pose, and
    # none is forgotten as more are taught. (The raw dot product's argmax is not self-retrieving:
    # a key of larger norm can win, so "nearest" misses some of its own pairs.)
    assert out["taught"]["centred_cosine"]["nmae8"][:, 0].max() < 1e-3
    assert out["taught"]["nearest"]["nmae8"][0, 0].max() < 1e-6


def test_mlp_baseline_learns_its_pairs(setup):
    pool, generator, games = setup
    out = trials.evaluate(games, {"mlp": trials.mlp_method(steps=200)}, [30], generator)
    assert out["taught"]["mlp"]["nmae8"][0, 0].mean() < 0.5 * out["novel"]["mlp"]["nmae8"][0, 0].mean() + 0.01


def test_extra_test_sets_answer_as_games_of_their_own(setup):
    """More test poses of the same games (``extra_tests``; the MLP fits once for all of them) are
    answered to the bit as games that test them alone, by a fitting method and a memory."""
    pool, generator, games = setup
    other = trials.Games(pool, games.condition, games.teach, games.test[:, ::-1])
    methods = {"mlp": trials.mlp_method(steps=20), "cosine": trials.baseline_methods()["cosine"]}
    both = trials.evaluate(games, methods, [30], generator, taught=False, extra_tests={"other": other.test})
    for name, g in (("novel", games), ("other", other)):
        alone = trials.evaluate(g, methods, [30], generator, taught=False)["novel"]
        for m in methods:
            for metric, v in alone[m].items():
                np.testing.assert_array_equal(both[name][m][metric], v)
    with pytest.raises(InputError, match="may not be called"):
        trials.evaluate(games, methods, [30], generator, extra_tests={"taught": other.test})


def test_bad_pools_and_games_are_clear_errors(setup):
    pool, _, _ = setup
    with pytest.raises(InputError, match="needs 70 \\+ 20 poses but the pool has 80"):
        trials.draw_games(pool, 2, 70, 20)
    with pytest.raises(InputError, match="must be \\(B, L, K, n\\)"):
        trials.FeaturePool(np.zeros((3, 80, 4)), pool.latents, pool.poses)
    bad = pool.features.copy()
    bad[0, 0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        trials.FeaturePool(bad, pool.latents, pool.poses)


SPAN_METHODS = {
    "paper": trials.memory_method(trials.paper_config(256)),
    "cosine": trials.memory_method(dataclasses.replace(trials.paper_config(256), similarity="cosine", temperature=0.05)),
    "centred_cosine": trials.memory_method(dataclasses.replace(trials.paper_config(256), similarity="cosine",
                                                               temperature=0.1, center_keys=True)),
    "centred_dot_top4": trials.memory_method(dataclasses.replace(trials.paper_config(256), scale=3.0,
                                                                 center_keys=True, top_k=4)),
    "centred_queries": trials.memory_method(dataclasses.replace(trials.paper_config(256), similarity="cosine",
                                                                temperature=0.1, center_queries=True)),
    "nearest": trials.nearest_neighbour,
    "mean": trials.mean_latent,
}


def test_games_on_the_conditions_spans_equal_games_on_the_features():
    """Methods that see only inner products play on each condition's span (r = 3 levels x 40 poses
    = 120 dimensions instead of 256) and answer as on the features: in float64, vectorised on the
    span against one jitted game at a time on the full features, within the game bound of a logit
    of n + r terms (the basis adds one n-term sum a coordinate and Householder QR's O(r eps) loss
    of orthogonality); the MLP, which standardises each feature, is not given the span."""
    pool32, generator = synthetic_pool(40, n_conditions=2, key_dim=256, seed=5)
    with jax.enable_x64(True):
        pool = trials.FeaturePool(*(np.asarray(a, np.float64) for a in (pool32.features, pool32.latents, pool32.poses)))
        span = trials.condition_span(pool)
        assert span.features.shape == (2, 3, 40, 120)
        c = pool.features[1].reshape(-1, 256)
        s = span.features[1].reshape(-1, 120)
        np.testing.assert_allclose(s @ s.T, c @ c.T, rtol=0, atol=1e-10 * np.abs(c).sum(1).max() ** 2)
        games = trials.draw_games(pool, 4, 12, 6, seed=2)
        k = 12
        rtol = 2 * game_metric_rtol(pool, games, k, float(np.finfo(np.float64).eps) * (1 + 120 / 256) * 120)
        assert rtol < 1e-8  # discriminating: another game differs by ~1e-1
        for name, method in SPAN_METHODS.items():
            cfg = dataclasses.replace(method.config, dtype="float64") if isinstance(method, trials.MemoryMethod) else None
            m = trials.memory_method(cfg) if cfg is not None else method
            assert trials.inner_product_only(m)
            vec = trials.evaluate(games, {name: m}, [4, k], generator, taught=False)["novel"][name]
            one = trials.evaluate_one_by_one(games, m, k, generator)
            for metric in ("nmae8", "joint_err", "wrist_mm"):
                np.testing.assert_allclose(vec[metric][1], one[metric], rtol=rtol, atol=rtol, err_msg=f"{name} {metric}")
        assert not trials.inner_product_only(trials.mlp_method())


def test_small_heads_keep_their_features():
    """Where the span would save less than half (a CLS head of 384 against a 252-feature pool), the
    pool is played as it is, so its numbers stay bit for bit those of the features."""
    pool, _ = synthetic_pool(80, n_conditions=2, key_dim=384, seed=1)  # 3 x 80 = 240 > 384 / 2
    assert trials.condition_span(pool) is pool


def test_scoring_any_number_of_poses_is_one_program_and_blocks_change_nothing(setup):
    """Poses are scored in blocks of one size: batches of 1 and of 700 games (1 block and 5 of
    ``SCORE_BUCKET`` poses, the last padded) add one program of G and the kinematics, and every
    game's scores equal scoring it as it is (``blocks=False``: no padding, one block). In float64,
    where the two programs' other vector widths (their summation orders) are worth at most a few
    hundred roundings of eps64 along one pose's path (G's fan-ins, the kinematics' chain of 7
    rotations); another game's row would differ by more than 1e-3."""
    pool, generator, games = setup
    rng = np.random.default_rng(9)
    rtol = 2 * 1000 * float(np.finfo(np.float64).eps)
    with jax.enable_x64(True):
        poses = np.asarray(pool.poses, np.float64)
        before, played, sizes = trials.pose_scores._cache_size(), [], []
        for n in (1, 700):
            test = np.asarray(games.test)[rng.integers(0, len(games), n)]
            latents = rng.normal(size=(n, len(pool.levels), test.shape[1], 2))
            target, points = poses[test], trials.arm_points(poses)[test]
            played.append((n, latents, target, points, trials.score(latents, target, generator, target_points=points)))
            sizes.append(trials.pose_scores._cache_size())
        assert played[-1][1][..., 0].size > 4 * trials.SCORE_BUCKET
        # one block size for both batches: at most one program (none when an earlier test made it)
        assert sizes[0] - before <= 1 and sizes[1] == sizes[0]
        for n, latents, target, points, blocked in played:
            for g in (0, n - 1):
                alone = trials.score(latents[g:g + 1], target[g:g + 1], generator, target_points=points[g:g + 1],
                                     blocks=False)
                for m in alone:
                    assert blocked[m].dtype == np.float64 or m == "operational"  # a 0/1 flag
                    np.testing.assert_allclose(blocked[m][..., g:g + 1], alone[m], rtol=rtol, atol=0,
                                               err_msg=f"{m} game {g} of {n}")


def test_score_with_the_pool_s_arm_points_equals_score_on_the_poses(setup):
    """``evaluate`` scores against arm points gathered from the pool's poses (computed once per
    pool, not once per level and game): the same numbers as computing them from the true poses,
    and the points given are the ones used (points of other poses change the Cartesian errors)."""
    pool, generator, games = setup
    rng = np.random.default_rng(5)
    latents = jnp.asarray(rng.normal(size=(len(games), len(pool.levels), 10, 2)).astype(np.float32))
    target = jnp.asarray(pool.poses)[jnp.asarray(games.test)]
    points = trials.arm_points(jnp.asarray(pool.poses))[jnp.asarray(games.test)]
    assert points.shape == (len(games), 10) + trials.pose_points_shape
    np.testing.assert_allclose(np.asarray(points), np.asarray(pose_points(target)), rtol=0,
                               atol=8 * np.finfo(np.float32).eps)  # metres, |x| < 1, a few roundings
    plain = trials.score(latents, target, generator)
    given = trials.score(latents, target, generator, target_points=points)
    for m in plain:  # the same kinematics of the same poses: equal up to the metres' rounding above
        np.testing.assert_allclose(given[m], plain[m], rtol=0, atol=1e-3 if m.endswith("_mm") else 0)
    other = trials.score(latents, target, generator, target_points=points[:, ::-1])
    assert np.abs(other["wrist_mm"] - plain["wrist_mm"]).max() > 1.0
    np.testing.assert_array_equal(other["nmae8"], plain["nmae8"])  # joint errors use the poses


def test_a_pool_s_span_is_made_once_and_kept_only_while_the_pool_lives(monkeypatch):
    """``evaluate`` plays inner-product methods on a pool's span, made once per pool object (the
    demo evaluates one pool many times) and forgotten with the pool (the memo holds it weakly)."""
    import gc

    from eval import pools

    made = []
    monkeypatch.setattr(trials, "condition_span", lambda p: made.append(p) or pools.condition_span(p))
    pool, generator = synthetic_pool(40, n_conditions=2, key_dim=64, seed=6)
    games = trials.draw_games(pool, 4, 10, 5, seed=7)
    first = trials.evaluate(games, {"paper": trials.memory_method(trials.paper_config(64))}, [10], generator)
    again = trials.evaluate(games, {"nearest": trials.nearest_neighbour}, [10], generator)
    assert len(made) == 1 and made[0] is pool and id(pool) in trials._SPANS
    assert np.isfinite(first["novel"]["paper"]["nmae8"]).all() and np.isfinite(again["novel"]["nearest"]["nmae8"]).all()
    key = id(pool)
    del pool, games, made[:]
    gc.collect()
    assert key not in trials._SPANS
