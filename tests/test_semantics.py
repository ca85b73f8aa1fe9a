"""The experiment's semantics, tested directly rather than by comparing implementations:

* a game never tests a pose it taught (``trials.draw_games``, which the demo, the gradient study
  and the benches all use; the Fig. 8 protocol never queries with the image it taught; the demo's
  picture tests poses taught nothing about);
* whatever is *chosen* (the demo's default head and memory option set, the gradient study's
  learned temperature, key transform and number of removed directions) sees games under TRAINING
  conditions only: the condition ids of every game handed to selection or fitting name conditions
  of the ``train`` split; the held-out games (``test`` split) only reach evaluation.
"""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import trials
from eval.game import pool_conditions


def _pool(rng, b=2, k=12, n=6, levels=3):
    feats = rng.normal(size=(b, levels, k, n)).astype(np.float32)
    return trials.FeaturePool(feats, rng.normal(size=(k, 2)).astype(np.float32),
                              rng.uniform(0, 1, size=(k, 10)).astype(np.float32))


def _assert_disjoint_games(games: trials.Games, n_poses: int, n_conditions: int, n_teach: int, n_test: int):
    g = len(games.condition)
    assert games.teach.shape == (g, n_teach) and games.test.shape == (g, n_test)
    assert np.all((games.condition >= 0) & (games.condition < n_conditions))
    for teach, test in zip(games.teach, games.test):
        assert np.all((teach >= 0) & (teach < n_poses)) and np.all((test >= 0) & (test < n_poses))
        assert len(set(teach.tolist())) == n_teach, teach  # no pose taught twice
        assert len(set(test.tolist())) == n_test, test  # no pose tested twice
        assert not set(teach.tolist()) & set(test.tolist()), (teach, test)  # never taught and tested


@pytest.mark.parametrize("k, n_teach, n_test", [(12, 6, 4), (12, 11, 1), (12, 1, 11), (12, 8, 4), (40, 30, 10)])
def test_draw_games_never_tests_a_taught_pose(k, n_teach, n_test):
    """Every game, every seed, every split of the pool including the full one (teach + test = K)."""
    pool = _pool(np.random.default_rng(k + n_teach), b=3, k=k)
    for seed in range(5):
        games = trials.draw_games(pool, 50, n_teach, n_test, seed=seed)
        _assert_disjoint_games(games, k, 3, n_teach, n_test)
    # and the draws really vary (a constant draw would be disjoint and useless)
    assert len({tuple(t) for t in games.teach}) > 1
    assert len(set(games.condition.tolist())) > 1


def test_fit_draws_and_every_study_split_are_disjoint_games():
    """``eval.gradients.fit`` reshapes one big draw into (seeds, steps, batch) games: each remains a
    game of ``draw_games``, so each training step also never tests a pose it taught."""
    from eval import gradients as GR

    pool = _pool(np.random.default_rng(1), b=2, k=12)
    seeds, steps, batch, teach, test = 2, 3, 4, 7, 5
    draws = trials.draw_games(pool, seeds * steps * batch, teach, test, seed=9)
    data = GR.on_device(draws)
    t = np.asarray(data.teach).reshape(seeds, steps, batch, teach)
    s = np.asarray(data.test).reshape(seeds, steps, batch, test)
    for a, b in zip(t.reshape(-1, teach), s.reshape(-1, test)):
        assert not set(a.tolist()) & set(b.tolist())


def test_protocol_queries_never_use_the_taught_image():
    """Fig. 8: pose i's image 0 is taught at step i; every query is one of the OTHER images."""
    from eval import protocol

    rng = np.random.default_rng(2)
    p, images, n = 5, 4, 8
    feats = rng.normal(size=(p, images, n)).astype(np.float32)
    latents = rng.normal(size=(p, 2)).astype(np.float32)
    seen = []

    def record(*arrays):
        seen.append(tuple(np.asarray(x) for x in arrays))

    def recorder(keys, values, queries, valid):  # runs under jit: the arrays reach it by callback
        jax.debug.callback(record, keys, values, queries, valid)
        return jnp.zeros(queries.shape[:-1] + (2,))

    protocol.run_protocol(feats, latents, np.zeros((p, 10), np.float32), recorder,
                          lambda v: jnp.zeros(v.shape[:-1] + (10,)))
    assert len(seen) == p
    for step, (keys, values, queries, valid) in enumerate(seen):
        np.testing.assert_array_equal(valid, np.arange(p) <= step)
        np.testing.assert_array_equal(keys[valid], feats[: step + 1, 0])
        np.testing.assert_array_equal(values[valid], latents[: step + 1])
        np.testing.assert_array_equal(queries, np.swapaxes(feats[:, 1:], 0, 1))
        q = queries.reshape(-1, n)
        assert not any(np.any(np.all(q == k, axis=-1)) for k in feats[:, 0])  # no taught image is a query


def test_demo_picture_shows_poses_taught_nothing_about(monkeypatch, tmp_path):
    """The demo's game picture answers the first shown test poses after teaching every teach
    candidate of the same test condition: no pictured image is a taught key."""
    from eval import benchmark as B
    from eval import benchmark_run, demo
    import eval.figures
    import robots.icub.model
    from test_benchmark import synthetic_pool

    cfg = B.DemoSpec.quick()
    pool = synthetic_pool(cfg, "test", n=6, seed=3)
    taught = []

    def recording_method(config):
        def method(keys, values, queries, valid=None):
            taught.append(np.asarray(keys))
            return jnp.zeros(queries.shape[:-1] + (2,))
        return method

    class Robot:
        def __init__(self, **kw):
            pass

        def __call__(self, pose):
            return np.zeros((4, 4, 3), np.uint8)

        def close(self):
            pass

    monkeypatch.setattr(trials, "memory_method", recording_method)
    monkeypatch.setattr(robots.icub.model, "PoseRenderer", Robot)
    monkeypatch.setattr(eval.figures, "game_sheet", lambda *a: tmp_path / "game.png")
    images = np.zeros((len(pool.levels), cfg.picture_poses, 4, 4, 3), np.uint8)
    m = benchmark_run.Measured({}, "h", {"h": pool}, images, None, lambda v: jnp.zeros(v.shape[:-1] + (10,)))
    demo._picture(m, cfg, tmp_path / "g.png")
    assert taught
    shown = pool.section("shown").indices[:cfg.picture_poses]
    pictured = pool.features[0][:, shown][np.isfinite(pool.features[0][:, shown, 0])]
    for keys in taught:
        assert len(keys) == cfg.teach_poses
        assert not any(np.any(np.all(pictured == k, axis=-1)) for k in keys)


# ---------------------------------------------------------------------------------------------
# Selection sees selection conditions, fitting validation conditions, the report test conditions


class _Recorder:
    """Stand-ins for the slow parts of ``benchmark_run.measure`` / ``gradients.run``: pools made
    here and remembered with what they were asked for; ``trials.evaluate`` calls recorded."""

    def __init__(self, rng, n=6):
        self.rng, self.n = rng, n
        self.spec_of = {}  # id(pool) -> PoolSpec (the gradient study's pools)
        self.pools = []  # (spec, head, pool)
        self.evaluations = []  # (role or split, games, method names)

    def load_pools(self, spec, world, extractor, generator, progress, keep, heads=None):
        from eval.game import HEADS

        out = {}
        for head in heads or HEADS:
            pool = _pool(self.rng, b=spec.n_conditions, k=spec.n_poses, n=self.n)
            self.spec_of[id(pool)] = spec
            self.pools.append((spec, head, pool))
            out[head] = pool
        images = np.zeros((spec.n_conditions, 3, keep, 4, 4, 3), np.uint8)
        return out, images, {"render_s": 0.0, "features_s": 0.0, "cached": True}

    def load_bench_pool(self, spec, role, world, extractor, generator, natural, progress=True, keep_images=0,
                        log=print, heads=None):
        from eval.game import HEADS
        from test_benchmark import synthetic_pool

        pools = {h: synthetic_pool(spec, role, n=self.n, seed=i) for i, h in enumerate(heads or HEADS)}
        for h, pool in pools.items():
            self.pools.append(((spec, role), h, pool))
        images = np.zeros((len(next(iter(pools.values())).levels), keep_images, 4, 4, 3), np.uint8)
        return pools, images, {"render_s": 0.0, "features_s": 0.0, "cached": True}

    def evaluate(self, games, methods, counts, generator, oracle=None, batch_games=None, taught=True,
                 placement=None, per_pose=(), extra_tests=None):
        pool = games.pool
        where = pool.role or self.spec_of[id(pool)].split
        self.evaluations.append((where, games, tuple(methods)))
        shape = (len(counts), len(pool.levels), len(games.condition))
        names = sorted(methods) or ["oracle"]
        res = {name: {m: np.full(shape, 0.1 + 0.01 * names.index(name))
                      for m in ("nmae8", "nmae10", "elbow_mm", "wrist_mm", "operational")}
               for name in names}
        out = {"novel": {n: res[n] for n in methods}, "taught": {n: res[n] for n in methods} if taught else {}}
        if oracle is not None:
            out["novel"]["oracle"] = res[names[0]]
        for name in extra_tests or {}:  # more test poses of the same games: laid out as "novel"
            out[name] = {n: res[n] for n in methods}
        return out

    def spec_of_split(self, split):
        """The pool (spec, head, pool) whose arrays equal those of games on the device."""
        def at(pool):  # the pool at the split's levels (the gradient study plays the reported ones)
            if not set(split.pool.levels) <= set(pool.levels):
                return None
            return pool.features[:, [pool.levels.index(lv) for lv in split.pool.levels]]

        hits = [(spec, head, pool) for spec, head, pool in self.pools
                if (f := at(pool)) is not None and f.shape == split.pool.features.shape
                and np.array_equal(f, np.asarray(split.pool.features), equal_nan=True)]
        assert len(hits) == 1
        return hits[0]


def _conditions_of(spec, games):
    """The base conditions (Condition objects) that the games' condition ids name in the spec's pool
    (a ``PoolSpec``, or a benchmark pool's (BenchmarkSpec, role))."""
    if isinstance(spec, tuple):
        from eval import benchmark as B

        conds = B.base_conditions(*spec)
        return [conds[int(c)] for c in np.asarray(games.condition)]
    conds = pool_conditions(spec)
    return [conds[int(c)][0] for c in np.asarray(games.condition)]


def _split_of(spec) -> str:
    """"train" or "test": the palette a pool's base conditions come from."""
    return ("test" if spec[1] == "test" else "train") if isinstance(spec, tuple) else spec.split


class _Generator:
    folder = Path("vae-fake")
    latent_dim = 2

    def __call__(self, v):
        return jnp.zeros(v.shape[:-1] + (10,))

    g = __call__

    def encode_mean(self, pose):
        return jnp.zeros(pose.shape[:-1] + (2,))

    def oracle(self, pose):
        return pose


def _fake_environment(monkeypatch, rec):
    """Everything slow replaced: dataset, generator, extractor, the world, the pools, evaluate."""
    import oneshot.extractor
    import robots.scene
    from eval import benchmark as B
    import eval.game

    generator = _Generator()

    class World:
        def __init__(self, config=None):
            self.config = config

        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def render(self, poses, cond, takes=None, ids=None):
            return np.zeros((len(poses), 4, 4, 3), np.uint8)

        def hands_in_view(self, poses, cond, takes=None, ids=None):
            return np.ones((len(poses), 2), bool)

    monkeypatch.setattr(eval.game, "ensure_dataset", lambda *a, **k: (Path("poses.npz"), False))
    monkeypatch.setattr(eval.game, "ensure_generator", lambda *a, **k: (generator, False))
    monkeypatch.setattr(oneshot.extractor, "load_extractor",
                        lambda *a, **k: SimpleNamespace(identity="fake-F", describe=lambda: {"name": "fake"}))
    monkeypatch.setattr(robots.scene, "World", World)
    monkeypatch.setattr(eval.game, "load_pools", rec.load_pools)
    monkeypatch.setattr(B, "load_pool", rec.load_bench_pool)
    monkeypatch.setattr(trials, "evaluate", rec.evaluate)
    return generator


def test_benchmark_chooses_on_selection_fits_on_validation_and_reports_on_test(monkeypatch, tmp_path):
    from eval import benchmark as B
    from eval import benchmark_run, selection

    rec = _Recorder(np.random.default_rng(4))
    generator = _fake_environment(monkeypatch, rec)
    fake_f = SimpleNamespace(identity="fake-F", describe=lambda: {"model": "fake"})
    monkeypatch.setattr(benchmark_run, "models", lambda *a: (generator, fake_f, np.zeros((8, 10))))
    m = benchmark_run.measure(B.BenchmarkSpec.quick(), progress=False, log=lambda s: None, evaluate=rec.evaluate)
    candidates = set(trials.candidate_configs())
    grid = {f"mlp_h{g.hidden}_s{g.steps}_lr{g.lr:g}" for g in selection.MLP_GRID}
    by_role = {role: [set(e[2]) for e in rec.evaluations if e[0] == role] for role in ("selection", "validation", "test")}
    assert len(rec.evaluations) == sum(map(len, by_role.values()))  # every evaluation has a benchmark role
    # on selection pools: the candidates, and the default with r nuisance directions removed (r chosen)
    assert {frozenset(ms) for ms in by_role["selection"]} == {frozenset(candidates), frozenset({"default"})}
    # on validation pools: the MLP's grid, and the default with the key adapter's r directions removed
    # (the adapter's directions come from the adapter pool, which no game is played on)
    assert {frozenset(ms) for ms in by_role["validation"]} == {frozenset(grid), frozenset({"default"})}
    assert by_role["test"] and not set().union(*by_role["test"]) & (candidates | grid)
    for role, games, _ in rec.evaluations:  # the games' conditions are the pool's, one set per role
        assert np.asarray(games.condition).max() < len(B.base_conditions(B.BenchmarkSpec.quick(), role))
    assert m.metrics["default"]["memory"] in candidates and m.pools["cls"].role == "test"


def test_gradient_study_selects_and_fits_on_training_conditions_only(monkeypatch, tmp_path):
    """The studies get (train, held, sel) splits: ``train`` (fitting) and ``sel`` (choosing r, the
    training-side sweep) must come from the training pool, ``held`` from the test pool."""
    from eval import gradients as GR
    import eval.figures_gradients as F

    from eval import benchmark_run

    rec = _Recorder(np.random.default_rng(5))
    generator = _fake_environment(monkeypatch, rec)
    monkeypatch.setattr(benchmark_run, "models", lambda *a: (generator, None, np.zeros((8, 10))))
    calls = []
    level = {"mean": 0.1, "lo": 0.1, "hi": 0.1, "ci95": 0.0}

    def temperature_study(mcfg, generator, error, train, held, sel, cfg):
        calls.append(("temperature", train, held, sel, None))
        return {"losses": {cfg.loss: {"lr": 0.05, "learned_scale": [1.0], "held_out": {"all": level},
                                      "held_out_minus_fixed": {"all": level}}}}

    def projection_study(mcfg, generator, error, train, held, sel, cfg, train_features, log):
        calls.append(("projection", train, held, sel, train_features))
        return {part: {"same": level, "all": level} for part in ("raw", "nuisance", "learned")}

    def influence_check(config, generator, error, data, chunk=8):
        calls.append(("influence", None, data, None, None))
        g, p = np.asarray(data.teach).shape
        return {"bias": np.zeros((g, p)), "delta": np.zeros((g, p)),
                "summary": {"p_lower_removing_most_harmful": 0.5, "p_lower_removing_random": 0.5}}

    monkeypatch.setattr(GR, "temperature_study", temperature_study)
    monkeypatch.setattr(GR, "projection_study", projection_study)
    monkeypatch.setattr(GR, "influence_check", influence_check)
    monkeypatch.setattr(GR, "_jacobians", lambda *a, **k: {})
    for name in ("temperature_figure", "projection_figure", "influence_figure"):
        monkeypatch.setattr(F, name, lambda *a, **k: tmp_path / "fig.png")
    GR.run(tmp_path / "grad", GR.GradientsConfig.small(), progress=False, log=lambda s: None)

    studies = [c for c in calls if c[0] in ("temperature", "projection")]
    assert len(studies) == 4  # paper and default, two studies each
    for kind, train, held, sel, train_features in studies:
        for split, want in ((train, "train"), (sel, "train"), (held, "test")):
            spec, _, _ = rec.spec_of_split(split)
            assert _split_of(spec) == want, (kind, want, spec)
            games = SimpleNamespace(condition=np.asarray(split.condition))
            assert all(c.split == want for c in _conditions_of(spec, games)), (kind, want)
        # the fitting games are indexed into the training pool
        spec, _, pool = rec.spec_of_split(train)
        assert np.asarray(train.condition).max() < spec.n_conditions
        if train_features is not None:  # the within-pose directions come from the training pool
            np.testing.assert_array_equal(train_features, pool.features)
    # the default, which the study reuses, is the project's (eval/defaults.py: the full benchmark's
    # choice on its selection conditions, tests/test_play.py holds it to that run's record); the study
    # plays no selection of option sets of its own, on any pool
    candidates = set(trials.candidate_configs())
    assert not [e for e in rec.evaluations if set(e[2]) == candidates]
    from eval import defaults
    from eval.selection import project_default

    assert project_default() == (defaults.HEAD, trials.candidate_configs()[defaults.MEMORY])
    assert [c for c in calls if c[0] == "influence"]
    for call in calls:
        if call[0] == "influence":  # the influence check measures held-out games
            assert _split_of(rec.spec_of_split(call[2])[0]) == "test"


# ---------------------------------------------------------------------------------------------
# The reported numbers mean what the tables say


def test_arm_point_nmae_leaves_out_the_forearm_rotation_and_ci_is_the_normal_95_interval():
    """NMAE8 (``nmae8``, the headline) averages the pose numbers that move the elbow or wrist: all
    but the prosup of each arm (numbers 4 and 9, which only turn the hands); turning the prosups
    changes NMAE10, not NMAE8 nor the elbow and wrist errors. ``mean_ci`` is the mean and 1.96
    sample standard deviations (n - 1) over sqrt(n)."""
    from eval import metrics
    from robots.icub import constants as C

    rng = np.random.default_rng(6)
    lo, hi = C.POSE_LIMITS_DEG[:, 0], C.POSE_LIMITS_DEG[:, 1]
    a, b = rng.uniform(lo, hi, (40, 10)), rng.uniform(lo, hi, (40, 10))
    m = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(a), jnp.asarray(b)).items()}
    moving = [0, 1, 2, 3, 5, 6, 7, 8]
    ref = np.mean(np.abs(a - b)[:, moving] / (hi - lo)[moving], axis=-1)
    # float32: 10 terms <= 1 per pose
    np.testing.assert_allclose(m["nmae8"], ref, rtol=0, atol=10 * np.finfo(np.float32).eps)
    turned = a.copy()
    turned[:, [4, 9]] = rng.uniform(lo[[4, 9]], hi[[4, 9]], (40, 2))
    t = {k: np.asarray(v) for k, v in metrics.pose_metrics(jnp.asarray(turned), jnp.asarray(b)).items()}
    np.testing.assert_allclose(t["nmae8"], m["nmae8"], rtol=0, atol=10 * np.finfo(np.float32).eps)
    # two float32 chains of 10 links (a few roundings each) over a 710 mm reach
    tol_mm = 2 * 8 * 10 * np.finfo(np.float32).eps * 710.0
    np.testing.assert_allclose(t["elbow_mm"], m["elbow_mm"], rtol=0, atol=tol_mm)
    np.testing.assert_allclose(t["wrist_mm"], m["wrist_mm"], rtol=0, atol=tol_mm)
    assert np.all(np.abs(t["nmae10"] - m["nmae10"]) > 0)

    mean, half = metrics.mean_ci([1.0, 2.0, 3.0, 4.0])
    assert mean == 2.5 and np.isclose(half, 1.96 * np.sqrt(5.0 / 3.0) / 2.0, rtol=1e-15, atol=0)
    values = rng.normal(size=(3, 50))
    mean, half = metrics.mean_ci(values, axis=-1)
    np.testing.assert_allclose(mean, values.mean(-1), rtol=1e-15)
    np.testing.assert_allclose(half, 1.96 * values.std(-1, ddof=1) / np.sqrt(50), rtol=1e-15)
    assert np.isnan(metrics.mean_ci([0.3])[1])  # one game: no interval
