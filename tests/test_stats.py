"""The cluster bootstrap against data whose true interval is known: a random-effects model.

y_cg = mu + b_c + e_cg, b_c ~ N(0, sb^2), e_cg ~ N(0, se^2), C clusters x n games. The mean of the
cluster means has sampling variance V = (sb^2 + se^2 / n) / C. Given one data set, the two-stage
bootstrap's variance is exactly (1/C) [ (1/C) sum_c (ybar_c - ybar)^2 + (1/C) sum_c s_c^2 / n_c ]
(s_c^2 the within-cluster variance, ddof 0): a drawn slot is a uniformly drawn cluster (the first
term), then the mean of n_c games resampled from it (the second). Under the model, (1/C) sum_c
(ybar_c - ybar)^2 = (C-1)/C tau^2 X1 / (C-1) with tau^2 = sb^2 + se^2/n, X1 ~ chi2(C-1), and
sum_c n s_c^2 = se^2 X2, X2 ~ chi2(C(n-1)), both independent of the mean; so R = Var* / V has a
known distribution, and the 95% percentile interval (about the mean +- 1.96 sqrt(Var*)) covers mu
with probability E[P(|Z| <= 1.96 sqrt(R))]: 0.93 for C = 20 (a little below 0.95: the percentile
bootstrap under-covers with few clusters), and its half-width is 1.96 sqrt(V) E[sqrt(R)] on average.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from eval.metrics import mean_ci
from eval.stats import ClusterInterval, bootstrap_weights, cluster_bootstrap, summarise
from oneshot.errors import InputError

Z95 = 1.959963984540054  # the standard normal's 0.975 quantile
C, N, MU, SB, SE = 20, 8, 0.25, 0.03, 0.01  # sb >> se: conditions differ far more than games
DATASETS, N_BOOT = 1000, 2000


def _random_effects(datasets: int, c: int, n: int, sb: float, se: float, seed: int):
    """(values (datasets, c n), clusters (c n,)) from the model, every data set independent."""
    rng = np.random.default_rng(seed)
    y = MU + rng.normal(0.0, sb, (datasets, c, 1)) + rng.normal(0.0, se, (datasets, c, n))
    return y.reshape(datasets, c * n), np.repeat(np.arange(c), n)


def _expected(c: int, n: int, sb: float, se: float, draws: int = 400_000) -> tuple[float, float]:
    """(coverage of the 95% interval, E[sqrt(R)]) from the distribution of R = Var* / V above;
    the Monte Carlo error of both is below 1e-3 (draws of bounded or chi-like terms)."""
    rng = np.random.default_rng(123)
    tau2 = sb**2 + se**2 / n
    x1, x2 = rng.chisquare(c - 1, draws), rng.chisquare(c * (n - 1), draws)
    r = ((c - 1) / c * tau2 * x1 / (c - 1) + se**2 * x2 / (n**2 * c)) / c / (tau2 / c)
    erf = np.frompyfunc(math.erf, 1, 1)
    return float(np.mean(erf(Z95 * np.sqrt(r / 2.0)).astype(float))), float(np.mean(np.sqrt(r)))


@pytest.fixture(scope="module")
def simulated():
    values, clusters = _random_effects(DATASETS, C, N, SB, SE, seed=1)
    # One call for all data sets: the resamples are shared by them (the same weights for every
    # leading index). Their Monte Carlo error common to all data sets is the error of the
    # weights' covariance averaged over the data sets' C-dim directions: about sqrt(2 / (B C))
    # relative on the variance, half that on the width (0.35% here), next to the spread between
    # data sets; it enters the tolerances below.
    return values, clusters, cluster_bootstrap(values, clusters, n_boot=N_BOOT, seed=0)


def test_coverage_is_the_derived_coverage_within_the_binomial_band(simulated):
    values, clusters, ci = simulated
    p0, _ = _expected(C, N, SB, SE)
    assert 0.90 < p0 < 0.95  # the percentile bootstrap with 20 clusters: a little under 95%
    covered = (ci.lo <= MU) & (MU <= ci.hi)
    sd = math.sqrt(p0 * (1 - p0) / DATASETS)  # binomial sd of the observed frequency
    assert abs(covered.mean() - p0) <= 4 * sd + 1e-3, (covered.mean(), p0, sd)


def test_half_width_matches_the_true_sampling_sd(simulated):
    values, clusters, ci = simulated
    true_half = Z95 * math.sqrt((SB**2 + SE**2 / N) / C)
    ratio = (ci.hi - ci.lo) / 2.0 / true_half  # per data set
    _, e_sqrt_r = _expected(C, N, SB, SE)
    se_mean = math.sqrt(ratio.var(ddof=1) / DATASETS + (0.5 * math.sqrt(2.0 / (N_BOOT * C))) ** 2)
    assert abs(ratio.mean() - e_sqrt_r) <= 4 * se_mean + 1e-3, (ratio.mean(), e_sqrt_r, se_mean)
    # and so the half-width is 1.96 true sd up to the bootstrap's derived bias (3% narrower at C = 20)
    assert abs(ratio.mean() - 1.0) <= abs(e_sqrt_r - 1.0) + 4 * se_mean + 1e-3
    # the point estimate is the mean of cluster means; its spread between data sets is sqrt(V)
    np.testing.assert_allclose(ci.mean, values.mean(-1), rtol=1e-12)
    sd_means = ci.mean.std(ddof=1) / math.sqrt((SB**2 + SE**2 / N) / C)
    assert abs(sd_means - 1.0) <= 4 / math.sqrt(2 * (DATASETS - 1))  # sd of a sample sd
    # between_sd estimates tau = sqrt(sb^2 + se^2/n), unbiased in the square
    tau2 = SB**2 + SE**2 / N
    assert abs(np.mean(ci.between_sd**2) / tau2 - 1.0) <= 4 * math.sqrt(2 / (C - 1) / DATASETS)


def test_naive_interval_over_games_is_much_too_narrow(simulated):
    """Treating the C n games as independent (``mean_ci``) takes the variance as
    (sb^2 + se^2) / (C n) instead of (sb^2 + se^2 / n) / C: 0.37 of the width here, and it covers
    mu about half the time, while the cluster interval is near its derived coverage."""
    values, clusters, ci = simulated
    true_half = Z95 * math.sqrt((SB**2 + SE**2 / N) / C)
    mean, half = mean_ci(values, axis=-1)
    naive_ratio = math.sqrt((SE**2 + SB**2 * N * (C - 1) / (C * N - 1)) / (C * N) / ((SB**2 + SE**2 / N) / C))
    assert naive_ratio < 0.4
    ratio = half / true_half  # E[sample sd] <= sd: the mean ratio is at most naive_ratio, up to noise
    assert ratio.mean() <= naive_ratio + 4 * ratio.std(ddof=1) / math.sqrt(DATASETS)
    naive_cover = np.mean(np.abs(mean - MU) <= half)
    cluster_cover = np.mean((ci.lo <= MU) & (MU <= ci.hi))
    # P(|Z| <= 1.96 x 0.37) = 0.53 had the naive sd no spread; far below 95%
    assert naive_cover < 0.7 and cluster_cover - naive_cover > 0.25


def test_bootstrap_variance_is_the_two_stage_formula_for_unbalanced_clusters():
    """Given one data set, the variance of v @ W.T over many resamples equals the exact
    conditional variance: two stages add the within-cluster term, one stage (within=False) does
    not. Without spread between clusters the two differ by a factor about 2."""
    rng = np.random.default_rng(4)
    sizes = np.array([3, 5, 8, 2, 6, 4, 7, 5])
    clusters = np.repeat(np.array([9, 2, 5, 11, 0, 3, 7, 1]), sizes)  # any ids, any order of sizes
    clusters = clusters[rng.permutation(len(clusters))]
    v = rng.normal(0.0, 1.0, len(clusters))  # sb = 0: only within-cluster noise
    ids = np.unique(clusters)
    groups = [v[clusters == i] for i in ids]
    cm = np.array([g.mean() for g in groups])
    c = len(ids)
    stage1 = np.mean((cm - cm.mean()) ** 2) / c
    stage2 = np.mean([g.var() / len(g) for g in groups]) / c
    b = 40_000
    for within, var in ((True, stage1 + stage2), (False, stage1)):
        w = bootstrap_weights(clusters, b, seed=1, within=within)
        np.testing.assert_allclose(w.sum(1), 1.0, rtol=0, atol=len(v) * np.finfo(float).eps)
        stats = v @ w.T
        # the statistic is near normal: its sample variance has relative sd sqrt(2 / b)
        assert abs(stats.var() / var - 1.0) <= 5 * math.sqrt(2.0 / b), (within, stats.var(), var)
        assert abs(stats.mean() - cm.mean()) <= 5 * math.sqrt(var / b)
    assert stage2 > 0.5 * stage1  # the data make the two variances differ


def test_bootstrap_weights_kept_between_calls_are_the_drawn_ones():
    """The weights are kept for the next call with the same arguments: the kept ones equal a fresh
    draw, are read-only, and other arguments get
    their own (ids of another dtype too)."""
    from eval import stats

    clusters = np.repeat(np.arange(5), 3)
    first = bootstrap_weights(clusters, 300, seed=4)
    stats._weights.cache_clear()
    fresh = bootstrap_weights(list(clusters), 300, seed=4)
    np.testing.assert_array_equal(first, fresh)
    assert bootstrap_weights(clusters, 300, seed=4) is fresh  # kept
    with pytest.raises(ValueError):
        first[0, 0] = 1.0
    assert not np.array_equal(bootstrap_weights(clusters, 300, seed=5), first)
    assert bootstrap_weights(clusters.astype(np.int32), 300, seed=4).shape == first.shape
    assert not np.array_equal(bootstrap_weights(clusters, 300, seed=4, within=False), first)


def test_point_estimate_weighs_clusters_equally_and_leading_axes_are_independent():
    rng = np.random.default_rng(5)
    clusters = np.array([0, 0, 0, 0, 1, 2, 2])
    v = rng.normal(size=(3, 2, 7))
    ci = cluster_bootstrap(v, clusters, n_boot=500, seed=3)
    cm = np.stack([v[..., clusters == k].mean(-1) for k in range(3)], -1)
    np.testing.assert_allclose(ci.cluster_means, cm, rtol=1e-12)
    np.testing.assert_allclose(ci.mean, cm.mean(-1), rtol=1e-12)
    assert not np.allclose(ci.mean, v.mean(-1))  # not the pooled mean over games
    np.testing.assert_allclose(ci.between_sd, cm.std(-1, ddof=1), rtol=1e-12)
    assert (ci.n_clusters, ci.n_games, ci.level, ci.n_boot) == (3, 7, 0.95, 500)
    np.testing.assert_array_equal(ci.cluster_ids, [0, 1, 2])
    assert ci.mean.shape == ci.lo.shape == ci.hi.shape == (3, 2) and np.all(ci.lo <= ci.hi)
    one = cluster_bootstrap(v[1, 0], clusters, n_boot=500, seed=3)  # the same resamples
    assert one.lo == ci.lo[1, 0] and one.hi == ci.hi[1, 0]
    # a wider level gives a wider interval on the same resamples
    wide = cluster_bootstrap(v, clusters, n_boot=500, level=0.99, seed=3)
    assert np.all(wide.lo <= ci.lo) and np.all(wide.hi >= ci.hi)


def test_deterministic_under_the_seed():
    values, clusters = _random_effects(4, 5, 3, SB, SE, seed=8)
    a = cluster_bootstrap(values, clusters, n_boot=300, seed=11)
    b = cluster_bootstrap(values, clusters, n_boot=300, seed=11)
    other = cluster_bootstrap(values, clusters, n_boot=300, seed=12)
    assert isinstance(a, ClusterInterval)
    for field in ("mean", "lo", "hi", "between_sd", "cluster_means"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.lo, other.lo) and np.array_equal(a.mean, other.mean)
    with pytest.raises(Exception):
        a.mean = 0.0  # frozen


@pytest.mark.parametrize("values, clusters, kwargs, field", [
    (np.ones(5), np.zeros(5, int), {}, "at least 2"),
    (np.ones(5), np.arange(4), {}, "clusters"),
    (np.ones((2, 5)), np.arange(10).reshape(2, 5), {}, "clusters"),
    (np.ones(4), np.array([0.0, 0.0, 1.0, 1.0]), {}, "integer"),
    (np.array([1.0, np.nan, 2.0, 3.0]), np.array([0, 0, 1, 1]), {}, "finite"),
    (np.array([1.0, np.inf, 2.0, 3.0]), np.array([0, 0, 1, 1]), {}, "finite"),
    (np.ones(4), np.array([0, 0, 1, 1]), {"level": 1.0}, "level"),
    (np.ones(4), np.array([0, 0, 1, 1]), {"n_boot": 0}, "n_boot"),
    (np.ones(0), np.zeros(0, int), {}, "values"),
])
def test_bad_input_is_an_input_error(values, clusters, kwargs, field):
    with pytest.raises(InputError, match=field):
        cluster_bootstrap(values, clusters, **kwargs)


def test_summarise_an_evaluate_result_per_level_and_count():
    rng = np.random.default_rng(9)
    counts, levels, g = [1, 5], ("same", "mild", "strong"), 12
    clusters = rng.integers(0, 4, g)
    clusters[:4] = np.arange(4)
    result = {"nmae8": rng.uniform(0.0, 0.2, (2, 3, g)), "joint_err": rng.uniform(0.0, 0.2, (2, 3, 10, g))}
    s = summarise(result, clusters, levels, counts, n_boot=400, seed=2)
    for metric, v in result.items():
        ci = cluster_bootstrap(v, clusters, n_boot=400, seed=2)
        for li, lvl in enumerate(levels):
            cell = s[metric][lvl]
            assert cell["n_clusters"] == 4 and cell["n_games"] == g
            for key, arr in (("mean", ci.mean), ("lo", ci.lo), ("hi", ci.hi), ("between_sd", ci.between_sd)):
                np.testing.assert_array_equal(np.asarray(cell[key]), arr[:, li])
    assert np.shape(s["joint_err"]["mild"]["mean"]) == (2, 10)
    assert isinstance(s["nmae8"]["same"]["lo"][0], float)  # JSON-ready
    single = summarise(result, np.zeros(g, int), levels, counts)
    assert single["nmae8"]["same"]["lo"] is None and single["nmae8"]["same"]["n_clusters"] == 1
    np.testing.assert_allclose(single["nmae8"]["same"]["mean"], result["nmae8"][:, 0].mean(-1), rtol=1e-12)
    with pytest.raises(InputError, match="levels"):
        summarise(result, clusters, levels[:2], counts)
    with pytest.raises(InputError, match="finite"):
        summarise({"nmae8": np.full((2, 3, g), np.nan)}, np.zeros(g, int), levels, counts)


# The crossed bootstrap: conditions and test poses, two random factors ---------------------------

def _crossed_expected(c: int, p: int, sa: float, sb: float, draws: int = 200_000) -> tuple[float, float]:
    """(coverage of the crossed and of the conditions-only 95% interval) in the model
    y_cgt = mu + a_c + b_p(t) + e (every game tests all P poses, e negligible): given the data the
    crossed resample's variance is sa'^2 / C + sb'^2 / P with sa'^2 = (1/C) sum (a_c - abar)^2 =
    sa^2 X1 / C, X1 ~ chi2(C-1), and sb'^2 likewise with X2 ~ chi2(P-1); the conditions-only one
    has the first term alone. The truth's variance is V = sa^2 / C + sb^2 / P, so each interval
    covers mu with probability E[P(|Z| <= 1.96 sqrt(Var* / V))]."""
    erf = np.vectorize(math.erf)
    rng = np.random.default_rng(0)
    x1, x2 = rng.chisquare(c - 1, draws), rng.chisquare(p - 1, draws)
    v = sa**2 / c + sb**2 / p
    crossed = (sa**2 * x1 / c**2 + sb**2 * x2 / p**2) / v
    alone = (sa**2 * x1 / c**2) / v
    cover = lambda r: float(np.mean(erf(Z95 * np.sqrt(r) / math.sqrt(2))))  # P(|Z| <= 1.96 sqrt(r))
    return cover(crossed), cover(alone)


def test_crossed_bootstrap_covers_the_pose_draw_that_the_conditions_alone_miss():
    """Poses shared by every condition, as in the benchmark: with sb (the poses' spread) as large
    as sa the conditions-only interval covers mu far less often than 95%, and the crossed one at
    its derived coverage (within the binomial band, plus 0.02 for the noise and second stage the
    derivation leaves out: se^2 / (C n P) is under 0.1% of V here)."""
    from eval.stats import crossed_bootstrap

    c, n, p, sa, sb, se, datasets = 16, 4, 12, 0.02, 0.04, 0.005, 400
    rng = np.random.default_rng(11)
    clusters = np.repeat(np.arange(c), n)
    poses = np.tile(np.arange(p), (c * n, 1))  # (G, T): every game tests every pose
    a = rng.normal(0, sa, (datasets, 1, c))[..., clusters]  # (D, 1, G)
    b = rng.normal(0, sb, (datasets, p, 1))  # (D, T, 1)
    values = MU + a + b + rng.normal(0, se, (datasets, p, c * n))  # (D, T, G)
    lo, hi = crossed_bootstrap(values, poses, clusters, n_boot=1000, seed=0)
    alone = cluster_bootstrap(values.mean(-2), clusters, n_boot=1000, seed=0)
    p_crossed, p_alone = _crossed_expected(c, p, sa, sb)
    band = 4 * math.sqrt(p_crossed * (1 - p_crossed) / datasets)
    covered = np.mean((lo <= MU) & (MU <= hi))
    covered_alone = np.mean((alone.lo <= MU) & (MU <= alone.hi))
    assert p_alone < 0.6 < 0.85 < p_crossed  # the derivation: the pose draw is most of the variance
    assert abs(covered - p_crossed) <= band + 0.02, (covered, p_crossed)
    assert abs(covered_alone - p_alone) <= 4 * math.sqrt(p_alone * (1 - p_alone) / datasets) + 0.02
    # centred where the conditions-only interval is: the crossed interval only widens it
    assert np.all(lo <= alone.mean) and np.all(alone.mean <= hi)


def test_crossed_bootstrap_with_games_testing_some_poses_and_bad_input():
    """Games that test 3 of 8 poses each (ids in any order): without a pose effect the interval is
    about the conditions-only one; shapes that disagree are one-line errors."""
    from eval.stats import crossed_bootstrap

    rng = np.random.default_rng(5)
    c, n, t = 10, 6, 3
    clusters = np.repeat(np.arange(c), n)
    poses = np.stack([rng.choice(np.arange(100, 108), t, replace=False) for _ in range(c * n)])
    values = 0.1 + rng.normal(0, 0.02, c)[clusters][None] + rng.normal(0, 0.002, (t, c * n))  # (T, G)
    lo, hi = crossed_bootstrap(values, poses, clusters, n_boot=4000, seed=1)
    ci = cluster_bootstrap(values.mean(0), clusters, n_boot=4000, seed=1)
    assert abs((hi - lo) / (ci.hi - ci.lo) - 1) < 0.1
    for bad, match in ((values[:, :5], "disagree"), (values[:1], "disagree"),):
        with pytest.raises(InputError, match=match):
            crossed_bootstrap(bad, poses, clusters)
    with pytest.raises(InputError, match="2 distinct poses"):
        crossed_bootstrap(values, np.zeros_like(poses), clusters)
