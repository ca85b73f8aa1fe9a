"""The benchmark's machinery on synthetic pools (no rendering, no F): the spec's checks, the three
disjoint condition sets, sectioned pools, stratified games, the sealed selection and its rule, and the
report's clustered summary. ``test_cli_outputs`` runs the real thing end to end (``--quick``)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from eval import benchmark as B
from eval.views import split_views
from eval import selection as S
from eval import trials
from eval.benchmark_run import summarise, held_out_results
from eval.benchmark_table import print_table
from oneshot.errors import InputError

SPEC = B.BenchmarkSpec.quick()


class LinearG:
    """A stand-in G: latent (..., 2) -> 10 joint angles inside iCub's limits, and its exact oracle."""

    latent_dim = 2

    def __init__(self):
        from robots.icub import constants as C

        lim = np.asarray(C.POSE_LIMITS_DEG, np.float32)
        self.mid, self.half = (lim[:, 0] + lim[:, 1]) / 2, (lim[:, 1] - lim[:, 0]) / 2
        self.a = np.random.default_rng(0).normal(size=(2, 10)).astype(np.float32) * 0.3

    def __call__(self, v):
        return jnp.asarray(self.mid) + jnp.asarray(self.half) * jnp.tanh(v @ jnp.asarray(self.a))

    g = property(lambda self: self)

    def oracle(self, pose):
        return pose


def synthetic_pool(spec: B.BenchmarkSpec, role: str, n: int = 16, noise: float = 0.05, seed: int = 0):
    """Features linear in the latent plus a per-condition offset and per-level noise, NaN where the
    pool renders nothing (as a real benchmark pool)."""
    rng = np.random.default_rng(seed)
    plan, levels = B.pool_plan(spec, role), B.pool_levels(spec)
    k = plan[-1].stop
    latents = rng.normal(size=(k, 2)).astype(np.float32)
    w = np.random.default_rng(100).normal(size=(2, n))  # one F for every pool
    b = getattr(spec, f"{role}_conditions")
    f = latents @ w + rng.normal(size=(b, 1, 1, n)) * 0.3 + rng.normal(size=(b, len(levels), k, n)) * noise
    pool = trials.FeaturePool(f.astype(np.float32), latents, np.asarray(LinearG()(latents)), levels)
    rendered = trials._rendered(levels, tuple(plan), k)
    f = np.where(rendered[None, :, :, None], pool.features, np.nan).astype(np.float32)
    return trials.FeaturePool(f, latents, pool.poses, levels, tuple(plan), role)


def test_spec_refuses_what_cannot_be_met_with_one_line_errors():
    for change, field in [({"test_conditions": 0}, "test_conditions"), ({"selection_conditions": 1}, ">= 2"),
                          ({"tests_per_game": 4}, "tests_per_game"), ({"counts": (1, 7)}, "counts"),
                          ({"levels": ("same", "windy")}, "levels"), ({"teach_poses": 0}, "teach_poses"),
                          ({"select_candidates": 5}, "select_candidates = 5, expected >= select_teach_poses")]:
        with pytest.raises(InputError, match=field) as e:
            dataclasses.replace(SPEC, **change).validate()
        assert "\n" not in str(e.value)
    for preset in (B.BenchmarkSpec.full(), B.BenchmarkSpec.demo(), SPEC):
        preset.validate()
    full, demo = B.BenchmarkSpec.full(), B.BenchmarkSpec.demo()
    assert full.test_conditions >= 16 and demo.test_conditions >= 8 and full.selection_conditions >= 4
    assert full.selection_conditions * full.select_games_per_condition >= 64
    assert demo.selection_conditions * demo.select_games_per_condition >= 64
    assert len({p.digest() for p in (full, demo, SPEC)}) == 3 and full.digest() == B.BenchmarkSpec().digest()
    # the full preset's selection games of a condition are distinct memories: each draws its taught
    # poses from at least twice as many candidates
    assert full.select_candidates >= 2 * full.select_teach_poses
    assert B.DemoSpec().select_candidates >= 2 * B.DemoSpec().select_teach_poses  # the demo's games differ too


def test_the_default_is_chosen_among_heads_every_command_can_run():
    """``selection.default_candidates``: the colour crop's and the pose view's heads are reported but
    are candidates for the default only when the spec says so (the live system takes no picture of
    the person alone and runs no detector into its memory); the whole image's and the crop's heads,
    and heads a probe adds, always are. The flag is in the spec's JSON (its digest) only when on,
    and needs the colour view."""
    from eval.views import COLOUR_HEADS, CROP_HEADS, POSE_HEADS
    from eval.game import HEADS

    pools = {h: object() for h in (*HEADS, *CROP_HEADS, *COLOUR_HEADS, *POSE_HEADS, "joined_w1")}
    full = B.BenchmarkSpec.full()
    assert set(S.default_candidates(pools, full)) == {*HEADS, *CROP_HEADS, "joined_w1"}
    assert set(S.default_candidates(pools, dataclasses.replace(full, colour_candidates=True))) == (
        {*HEADS, *CROP_HEADS, *COLOUR_HEADS, "joined_w1"})
    assert set(S.default_candidates(pools, dataclasses.replace(full, pose_candidates=True))) == (
        {*HEADS, *CROP_HEADS, *POSE_HEADS, "joined_w1"})
    assert "colour_candidates" not in full.to_json() and full.to_json()["version"] == B.VERSION
    assert dataclasses.replace(full, colour_candidates=True).to_json()["colour_candidates"] is True
    with pytest.raises(InputError, match="colour_candidates = True, expected colours = True too"):
        dataclasses.replace(full, colours=False, colour_candidates=True).validate()


def test_selection_games_of_one_condition_teach_sets_of_their_own():
    """Each selection game teaches select_teach_poses of the pool's select_candidates; two games of a
    condition share about teach^2 / candidates of them (hypergeometric), not all (version 1)."""
    spec = dataclasses.replace(B.BenchmarkSpec.full(), selection_conditions=2)
    pool = synthetic_pool(spec, "selection")
    teach = pool.section("teach")
    assert teach.stop - teach.start == spec.select_candidates
    g = B.draw_games(pool, "shown", spec.select_teach_poses, spec.tests_per_game, spec.select_games_per_condition,
                     spec.seed + 5)
    assert g.teach.shape == (2 * spec.select_games_per_condition, spec.select_teach_poses)
    sets = [set(t.tolist()) for t, c in zip(g.teach, g.condition) if c == 0]
    shared = [len(a & b) for i, a in enumerate(sets) for b in sets[i + 1:]]
    expected = spec.select_teach_poses ** 2 / spec.select_candidates  # 13.3 of 40
    # the mean of 120 pairs' overlaps: the hypergeometric sd is about 2.2, so 4 sd of the mean is < 2
    assert abs(np.mean(shared) - expected) < 2 and max(shared) < spec.select_teach_poses


def test_three_condition_sets_are_disjoint_and_only_test_is_held_out():
    spec = dataclasses.replace(B.BenchmarkSpec.full(), adapter_conditions=64)  # and the key adapter's set
    sets = {role: B.base_conditions(spec, role) for role in B.ROLE_SEEDS}
    assert [len(sets[r]) for r in ("selection", "validation", "test", "adapter")] == [4, 4, 16, 64]
    assert {c.split for r in ("selection", "validation", "adapter") for c in sets[r]} == {"train"}
    assert {c.split for c in sets["test"]} == {"test"}
    everything = [c for cs in sets.values() for c in cs]
    assert len(set(everything)) == len(everything)  # no base condition in two sets
    assert B.base_conditions(spec, "test") == sets["test"]  # a pure function of the spec
    with pytest.raises(InputError, match="role"):
        B.base_conditions(spec, "train")
    assert B.BenchmarkSpec.full().to_json() == {k: v for k, v in spec.to_json().items() if k != "adapter_conditions"}
    for bad in (1, -2, 1.5):
        with pytest.raises(InputError, match="adapter_conditions"):
            dataclasses.replace(spec, adapter_conditions=bad).validate()


def test_pool_levels_change_the_condition_except_same_and_retake():
    base = B.base_conditions(SPEC, "test")[0]
    conds = B.level_conditions(SPEC, base, 0)
    assert list(conds) == ["same", "retake", *SPEC.levels[1:]]
    assert conds["same"] == conds["retake"] == base
    assert all(conds[lv] != base for lv in SPEC.levels[1:])


def test_sectioned_pool_allows_nan_only_where_nothing_was_rendered():
    pool = synthetic_pool(SPEC, "test")
    r = pool.rendered()
    teach = pool.section("teach")
    assert r[:, teach.indices].sum(0).tolist() == [2] * len(teach.indices)  # same and retake
    assert np.all(r[pool.levels.index("retake"), pool.section("shown").indices] == 0)
    bad = pool.features.copy()
    bad[0, 0, 0, 0] = np.nan  # a rendered teach feature
    with pytest.raises(InputError, match="NaN"):
        trials.FeaturePool(bad, pool.latents, pool.poses, pool.levels, pool.sections, "test")
    with pytest.raises(InputError, match="role"):
        trials.FeaturePool(pool.features, pool.latents, pool.poses, pool.levels, pool.sections, "tset")
    with pytest.raises(InputError, match="no section 'natural'"):
        synthetic_pool(SPEC, "selection").section("natural")


def test_games_are_stratified_over_conditions_and_never_test_a_taught_pose():
    pool = synthetic_pool(SPEC, "test")
    for kind in ("shown", "natural"):
        g = B.draw_games(pool, kind, 6, 3, per_condition=5, seed=1)
        assert np.bincount(g.condition).tolist() == [5] * SPEC.test_conditions
        assert np.isin(g.teach, pool.section("teach").indices).all()
        assert np.isin(g.test, pool.section(kind).indices).all()
        assert len({tuple(t) for t in g.teach}) > 1  # games differ
    with pytest.raises(InputError, match="7 taught"):
        B.draw_games(pool, "shown", 7, 3, 1, 0)


def test_selection_and_fitting_refuse_test_conditions():
    g = LinearG()
    test_pools = {"cls": synthetic_pool(SPEC, "test")}
    with pytest.raises(InputError, match="select_default: refuses a pool of test conditions"):
        S.select_default(test_pools, SPEC, g)
    with pytest.raises(InputError, match="validate_mlp: refuses"):
        S.validate_mlp(test_pools, SPEC, g, grid=S.MLP_GRID[:1])
    config = trials.paper_config(16)
    for directions, ranks in ((test_pools, {"cls": synthetic_pool(SPEC, "selection")}),
                              ({"cls": synthetic_pool(SPEC, "validation")}, test_pools)):
        with pytest.raises(InputError, match="choose_nuisance: refuses"):
            S.choose_nuisance(directions, ranks, SPEC, g, config)
    for pools, copies in ((test_pools, [synthetic_pool(SPEC, "selection")]), ({"cls": synthetic_pool(SPEC, "selection")},
                                                                               [synthetic_pool(SPEC, "test")])):
        with pytest.raises(InputError, match="choose_augment: refuses"):
            S.choose_augment(pools, {"cls": copies}, SPEC, g, config)



def test_the_gradient_studies_fitting_and_choices_refuse_test_conditions(monkeypatch):
    """Every function of the gradient study that fits (``differentiable.fit``) or chooses (the
    rank, ``key_space.select_rank``; Adam's step sizes and the pull, ``tuning.choose_setting``; the
    temperature and projection studies' training and selection games) refuses games of test conditions before any work."""
    from eval import differentiable as D
    from eval import gradients as GR
    from eval import key_space as KS

    pool = synthetic_pool(SPEC, "test")
    games = trials.draw_games(pool, 4, 3, 2, seed=0)
    ok = trials.draw_games(synthetic_pool(SPEC, "selection"), 4, 3, 2, seed=0)

    def no_work(*a, **k):
        raise AssertionError("work began before the refusal")

    monkeypatch.setattr(GR, "answer_fn", no_work)
    with pytest.raises(InputError, match="differentiable.fit: refuses a pool of test conditions"):
        D.fit(no_work, {"log_scale": jnp.zeros(1)}, games, 4, 1, None)
    with pytest.raises(InputError, match="key_space.select_rank: refuses"):
        KS.select_rank(no_work, np.zeros((2, 1, 3, 16)), games, (1,))
    from eval import tuning as TU

    with pytest.raises(InputError, match="tuning.choose_setting: refuses"):  # the step sizes and the pull
        TU.choose_setting(no_work, no_work, games, {"a": 1.0, "b": 2.0}, lambda v: (v,), "tuning.choose_setting")
    for study, extra in ((GR.temperature_study, ()), (GR.projection_study, (np.zeros((2, 1, 3, 16)), print))):
        for train, sel, which in ((games, ok, "train"), (ok, games, "sel")):
            with pytest.raises(InputError, match=rf"{study.__name__} \({which}\): refuses"):
                study(None, None, None, train, ok, sel, None, *extra)


PLANTED = np.linalg.qr(np.random.default_rng(7).normal(size=(64, 3)))[0]
"""Three orthonormal directions (64, 3) along which the planted nuisance moves the features."""


def nuisance_pool(spec, role, seed, amplitude=2.0):
    """:func:`synthetic_pool` plus a shift of every (condition, level) along :data:`PLANTED`: what
    a room or a wardrobe does to every pose's features alike."""
    pool = synthetic_pool(spec, role, n=64, seed=seed)
    b, n_levels = np.shape(pool.features)[:2]
    shift = np.random.default_rng(seed + 50).normal(size=(b, n_levels, 1, 3)) * amplitude @ PLANTED.T
    return dataclasses.replace(pool, features=(pool.features + shift).astype(np.float32))


def copies_of(pool, copies: int, seed: int, amplitude=2.0):
    """Augmented copies of a :func:`nuisance_pool`'s teach candidates: each copy one more random
    shift along :data:`PLANTED` (one look, the same for every image, as ``oneshot.augment`` draws
    them), NaN where a copy pool holds nothing (every section but the teach candidates at ``same``)."""
    rng = np.random.default_rng(seed)
    sec = pool.section("teach")
    out = []
    for _ in range(copies):
        f = np.full(np.shape(pool.features), np.nan, np.float32)
        look = (rng.normal(size=3) * amplitude) @ PLANTED.T
        f[:, 0, sec.start:sec.stop] = pool.features[:, 0, sec.start:sec.stop] + look
        plan = tuple(dataclasses.replace(x, levels=("same",) if x.name == "teach" else ()) for x in pool.sections)
        out.append(dataclasses.replace(pool, features=f, sections=plan))
    return out


@pytest.mark.slow
def test_augmented_copies_that_span_the_nuisance_are_chosen_on_selection_and_help_held_out():
    """Where the copies' looks move the features as a new room or wardrobe does (along the planted
    directions), the selection takes them, and on held-out conditions the default taught each pair
    with its copies beats the default taught the pair once at every changed level (and is the same
    games: its paired difference is reported)."""
    g = LinearG()
    spec = dataclasses.replace(SPEC, select_games_per_condition=8, select_candidates=SPEC.select_teach_poses)
    config = trials.candidate_configs(64)["cosine_t0.05"]
    sel = nuisance_pool(spec, "selection", 1, amplitude=8.0)  # a nuisance larger than the poses' spread
    choice = S.choose_augment({"cls": sel}, {"cls": copies_of(sel, 4, 1, 8.0)}, spec, g, config)["cls"]
    assert choice.chosen == "augmented" and set(choice.scores) == {"raw", "augmented"}
    test = {"cls": nuisance_pool(spec, "test", 3, amplitude=8.0)}
    mlps = {"cls": (S.MLP_GRID[0], None)}
    out = held_out_results(test, spec, g, config, mlps, augmented={"cls": copies_of(test["cls"], 4, 2, 8.0)})
    summary = summarise(out, test, seed=0)
    shown = summary["shown"]["heads"]["cls"]
    changed = summary["shown"]["levels"][1:]
    copied, once = ([shown["novel"][m]["nmae8"][lv]["mean"][-1] for lv in changed] for m in ("default_augmented", "default"))
    assert all(a < b for a, b in zip(copied, once)), (copied, once)
    d = shown["augmented_minus_default"]
    assert d["all"]["hi"] < 0 and set(d) == set(changed) | {"same", "all"}


def test_the_key_adapter_learned_on_many_people_spans_the_nuisance_and_helps_held_out():
    """The adapter's directions, from the shown poses of many training people x rooms (a set of its
    own), span the planted nuisance; its rank is chosen on validation conditions (at least the 3
    planted); on held-out conditions the default with them removed beats the raw default at every
    changed level, and its learning curve over training people has a point per count."""
    from eval.adapter import fit_adapters, people_counts

    g = LinearG()
    spec = dataclasses.replace(SPEC, select_games_per_condition=8, select_candidates=SPEC.select_teach_poses,
                               adapter_conditions=16)
    assert people_counts(16) == [4, 8, 16] and people_counts(20) == [4, 8, 16, 20]
    config = trials.candidate_configs(64)["centred_dot_d1"]
    adapter, val = {"cls": nuisance_pool(spec, "adapter", 5)}, {"cls": nuisance_pool(spec, "validation", 2)}
    assert adapter["cls"].features.shape[0] == 16 and [x.name for x in adapter["cls"].sections] == ["shown"]
    fitted = fit_adapters(adapter, val, spec, g, config)["cls"]
    assert sorted(fitted) == [4, 8, 16]
    u, choice = fitted[16]
    assert u.shape[1] >= 3 and choice.chosen == f"r{u.shape[1]}"
    assert np.linalg.norm(u.T @ PLANTED, axis=0).min() > 0.95  # each planted direction inside span(U)
    test = {"cls": nuisance_pool(spec, "test", 3)}
    out = held_out_results(test, spec, g, config, {"cls": (S.MLP_GRID[0], None)}, adapters={"cls": fitted})
    summary = summarise(out, test, seed=0)
    shown = summary["shown"]["heads"]["cls"]
    changed = summary["shown"]["levels"][1:]
    adapted, raw = ([shown["novel"][m]["nmae8"][lv]["mean"][-1] for lv in changed] for m in ("default_adapted", "default"))
    assert all(a < b for a, b in zip(adapted, raw)), (adapted, raw)
    assert sorted(shown["adapter_curve"]) == [4, 8, 16]
    assert shown["adapter_curve"][16]["mild"]["mean"] == shown["novel"]["default_adapted"]["nmae8"]["mild"]["mean"][-1]
    assert shown["adapted_minus_default"]["all"]["hi"] < 0
    with pytest.raises(InputError, match="choose_nuisance: refuses"):  # its rank is never chosen on test conditions
        fit_adapters(adapter, test, spec, g, config)


def test_without_directions_removes_exactly_the_span_of_u():
    """x - (x U) U^T against NumPy in float64: nothing left along U, the rest untouched; no
    direction, the pool itself; unrendered (NaN) rows stay NaN and touch no other row."""
    from eval.key_space import without_directions

    pool = synthetic_pool(SPEC, "validation", n=64, seed=4)
    f = np.asarray(pool.features, np.float64)
    got = np.asarray(without_directions(pool, PLANTED.astype(np.float32)).features, np.float64)
    want = f - (f @ PLANTED) @ PLANTED.T
    ok = np.isfinite(f).all(-1)
    assert np.array_equal(np.isfinite(got).all(-1), ok)
    # float32: x U sums 64 products, then 3 more, of values |x| |u|: eps32 * (64 + 3) * max|x| * 2
    tol = float(np.finfo(np.float32).eps) * 67 * 2 * np.abs(f[ok]).max()
    np.testing.assert_allclose(got[ok], want[ok], rtol=0, atol=tol)
    assert np.abs(got[ok] @ PLANTED).max() <= 4 * tol
    assert without_directions(pool, np.zeros((64, 0), np.float32)) is pool


def test_nuisance_directions_are_found_on_validation_and_help_on_held_out_conditions():
    """Directions estimated on validation conditions span the planted nuisance; the number removed
    is chosen on selection conditions (at least the 3 planted); on held-out conditions the default
    with them removed beats the default on the raw features at every changed level."""
    g = LinearG()
    # every candidate taught (version 1's layout): the planted shift, not the draw of 6 of 12, decides
    spec = dataclasses.replace(SPEC, select_games_per_condition=8, select_candidates=SPEC.select_teach_poses)
    config = trials.candidate_configs(64)["centred_dot_d1"]
    val, sel = {"cls": nuisance_pool(spec, "validation", 2)}, {"cls": nuisance_pool(spec, "selection", 1)}
    (u, choice), = S.choose_nuisance(val, sel, spec, g, config).values()
    r = u.shape[1]
    assert choice.chosen == f"r{r}" and r >= 3 and set(choice.scores) == {f"r{k}" for k in S.NUISANCE_RANKS}
    captured = np.linalg.norm(u.T @ PLANTED, axis=0)  # each planted direction's length inside span(U)
    assert captured.min() > 0.95, captured
    test = {"cls": nuisance_pool(spec, "test", 3)}
    mlps = {"cls": (S.MLP_GRID[0], None)}  # the MLP's own validation is tested above
    out = held_out_results(test, spec, g, config, mlps, nuisance={"cls": (u, choice)})
    summary = summarise(out, test, seed=0)
    for kind in ("shown", "natural"):
        novel = summary[kind]["heads"]["cls"]["novel"]
        changed = summary[kind]["levels"][1:]
        removed, raw = ([novel[m]["nmae8"][lv]["mean"][-1] for lv in changed] for m in ("default_nuisance", "default"))
        if kind == "shown":  # poses like the taught ones: better at every changed level
            assert all(a < b for a, b in zip(removed, raw)), (removed, raw)
        else:  # the synthetic natural poses lie far from the taught ones (NMAE8 ~18%): not worse
            assert np.mean(removed) <= np.mean(raw), (removed, raw)
        assert "default_nuisance" in summary[kind]["heads"]["cls"]["taught_retake"]
    d = summary["shown"]["heads"]["cls"]["nuisance_minus_default"]  # the paired difference, its interval
    assert set(d) == {*summary["shown"]["levels"], "all"} and d["all"]["lo"] <= d["all"]["mean"] <= d["all"]["hi"] < 0
    # the project's default is that row: recorded with its rank, starred in the table (and only it)
    chosen = {"cls": (u, choice)}
    record = S.chosen_record("cls", S.Choice("cls/centred_dot_d1", "cls/centred_dot_d1", (), {}, {}, 8, 1), chosen)
    assert (record["memory"], record["nuisance_rank"], record["row"]) == ("centred_dot_d1", r, "default_nuisance")
    assert S.project_row("cls", {"cls": (u[:, :0], choice)}) == S.project_row("cls", None) == "default"
    lines = []
    print_table(summary, spec, "cls", lines.append, row=S.project_row("cls", chosen))
    starred = [line.split()[0] for line in lines if line.split()[1:2] == ["*"]]
    assert set(starred) == {"cls/default_nuisance"} and len(starred) == 4, starred  # 2 kinds: its row, its crossed row
    assert "* the project's default: cls/default_nuisance" in "\n".join(lines)


def test_choice_rule_takes_the_simpler_of_tied_candidates_and_the_best_when_separated():
    rng = np.random.default_rng(0)
    clusters = np.repeat(np.arange(8), 8)
    common = rng.normal(size=64) * 0.01
    simple, fancy = 0.10 + common + rng.normal(size=64) * 5e-3, 0.0995 + common + rng.normal(size=64) * 5e-3
    rank = {"simple": (0,), "fancy": (2,), "bad": (0,)}.get
    c = S.choose({"simple": simple, "fancy": fancy, "bad": simple + 0.05}, clusters, rank)
    assert c.best == "fancy" and c.ties == ("simple",) and c.chosen == "simple"
    assert c.margin["runner_up"] == "bad" and c.margin["lo"] > 0.04
    c = S.choose({"simple": simple, "fancy": simple - 0.02}, clusters, rank)
    assert c.chosen == c.best == "fancy" and not c.ties and c.margin["lo"] > 0.015
    # not shown worse is not shown as good: a candidate 0.4 pt worse on average whose per-condition
    # noise (2 pt) makes its interval reach 0 but also +-0.5 pt is no tie, and the best is taken
    noisy = simple + 0.004 + np.repeat(rng.normal(size=8), 8) * 0.02
    d = S._interval(noisy - simple, clusters, 0)
    assert d["lo"] < 0 < d["hi"] and d["hi"] - d["lo"] > 2 * S.EQUIVALENCE
    c = S.choose({"noisy_simple": noisy, "fancy": simple}, clusters, {"noisy_simple": (0,), "fancy": (2,)}.get)
    assert c.chosen == c.best == "fancy" and not c.ties
    old = S.choose({"noisy_simple": noisy, "fancy": simple}, clusters, {"noisy_simple": (0,), "fancy": (2,)}.get,
                   equivalence=None)  # the previous round's rule takes the noisy simple one
    assert old.ties == ("noisy_simple",) and old.chosen == "noisy_simple"
    # means closer than two CPUs reproduce tie whatever the interval: the simpler is taken whichever
    # of the two is ahead by 0.01 pt, and at 0.1 pt ahead the better one is
    level = noisy - np.mean(noisy - simple)  # the same mean as "fancy", its wide interval kept
    for ahead in (+1e-4, -1e-4):
        c = S.choose({"noisy_simple": level + ahead, "fancy": simple}, clusters,
                     {"noisy_simple": (0,), "fancy": (2,)}.get)
        assert c.chosen == "noisy_simple" and (c.ties or c.best == "noisy_simple")
    c = S.choose({"noisy_simple": level + 1e-3, "fancy": simple}, clusters,
                 {"noisy_simple": (0,), "fancy": (2,)}.get)
    assert c.chosen == c.best == "fancy" and not c.ties


def test_report_on_synthetic_pools_is_finite_clustered_and_learns():
    g = LinearG()
    # every candidate taught, as these synthetic pools were drawn for (the report is the test, not the draw)
    spec = dataclasses.replace(SPEC, select_games_per_condition=8, select_candidates=SPEC.select_teach_poses)
    sel = {"cls": synthetic_pool(spec, "selection", seed=1)}
    head, config, choice = S.select_default(sel, spec, g)
    assert head == "cls" and choice.games == 16 and choice.conditions == 2
    # the report is checked on the best candidate: on these synthetic pools (NMAE8 near 5%) several
    # option sets are within the 0.5 pt equivalence margin and the rule takes the simplest, a soft
    # cosine that is no test of whether the features carry the pose
    config = trials.candidate_configs(int(np.shape(sel["cls"].features)[-1]))[choice.best.split("/", 1)[1]]
    mlps = S.validate_mlp({"cls": synthetic_pool(spec, "validation", seed=2)}, spec, g, grid=S.MLP_GRID[:2])
    pools = {"cls": synthetic_pool(spec, "test", seed=3)}
    summary = summarise(held_out_results(pools, spec, g, config, mlps), pools, seed=0)
    for kind in ("shown", "natural"):
        s = summary[kind]
        assert s["levels"] == ["same", *spec.levels[1:]] and s["conditions"] == 3
        novel = s["heads"]["cls"]["novel"]
        d, mean = novel["default"]["nmae8"], novel["mean"]["nmae8"]
        for lv in s["levels"]:
            assert np.all(np.isfinite(d[lv]["mean"])) and d[lv]["lo"][-1] <= d[lv]["mean"][-1] <= d[lv]["hi"][-1]
            assert d[lv]["mean"][-1] < 0.9 * mean[lv]["mean"][-1]  # features carry the pose
            assert d[lv]["mean"][-1] < d[lv]["mean"][0]  # more pairs, a better map
        assert len(novel["mlp"]["nmae8"]["same"]["mean"]) == 1 and novel["mlp"]["per_condition"]["same"] and len(d["same"]["mean"]) == len(spec.counts)
        assert len(novel["default"]["per_condition"]["mild"]) == 3
        assert s["oracle"]["nmae8"]["same"]["mean"][-1] == 0.0
    taught = summary["shown"]["heads"]["cls"]["taught_retake"]["default"]["nmae8"]["retake"]
    assert np.all(np.isfinite(taught["mean"]))
    again = summary["natural"]["heads"]["cls"]["taught_retake"]["default"]["nmae8"]["retake"]
    assert np.all(np.isfinite(again["mean"]))  # the natural games' taught poses, seen again too


def test_cli_refuses_a_spec_that_cannot_be_met_before_any_work(capsys, monkeypatch):
    from helpers import cli_error

    from eval import benchmark_run

    monkeypatch.setattr(benchmark_run, "measure", lambda *a, **k: pytest.fail("started work on a bad spec"))
    for argv, message in [(["--test-conditions", "0"], "test_conditions = 0, expected an integer >= 1"),
                          (["--levels", "same", "windy"], "levels = ['same', 'windy'], expected 'same' first"),
                          (["--quick", "--tests-per-game", "5"], "tests_per_game = 5, expected <= shown_tests"),
                          (["--quick", "--counts", "1", "60"], "counts = [1, 60], expected pair counts in 1..teach_poses")]:
        line = cli_error(capsys, ["benchmark", *argv])
        assert line.startswith("oneshot benchmark: error: benchmark spec ") and message in line, line


def test_a_bad_compile_thread_count_is_said_before_any_work(monkeypatch):
    from eval import benchmark_run

    monkeypatch.setenv("ONESHOT_COMPILE_THREADS", "many")
    monkeypatch.setattr(benchmark_run, "models", lambda *a, **k: pytest.fail("started work"))
    with pytest.raises(InputError, match="ONESHOT_COMPILE_THREADS='many': expected a positive integer"):
        benchmark_run.measure(SPEC, progress=False, log=lambda *_: None)


def test_a_corrupt_cached_pool_is_said_and_rebuilt(tmp_path, monkeypatch):
    from pathlib import Path
    from types import SimpleNamespace

    from robots.scene import WorldConfig

    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path))
    world = SimpleNamespace(config=WorldConfig(threads=1))
    extractor, generator = SimpleNamespace(identity="fake-F"), SimpleNamespace(folder=Path("vae-fake"))
    built = []

    def fake_build(spec, role, *a, heads=B.HEADS, **k):
        built.append(role)
        return {h: synthetic_pool(spec, role, seed=i) for i, h in enumerate(heads)}, np.zeros((6, 0, 2, 2, 3), np.uint8), \
            {"render_s": 0.0, "features_s": 0.0}

    monkeypatch.setattr(B, "build_pool", fake_build)
    spec = dataclasses.replace(SPEC, mirror=False, colours=False, pose=False, augment=0)  # the whole image and the crop: two views
    natural = np.zeros((8, 10), np.float32)
    path = B._cache_path(spec, "test", extractor, generator, world, natural)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not an npz")
    said = []
    pools, _, info = B.load_pool(spec, "test", world, extractor, generator, natural, False, log=said.append)
    views = len(split_views(B.POOL_HEADS))  # each view's heads are built and cached apart
    assert built == ["test"] * views and not info["cached"] and "unreadable" in said[0] and str(path) in said[0]
    again, _, info = B.load_pool(spec, "test", world, extractor, generator, natural, False, log=said.append)
    assert built == ["test"] * views and info["cached"] and set(again) == set(B.POOL_HEADS) and again["cls"].sections == pools["cls"].sections
    np.testing.assert_array_equal(again["cls"].features, pools["cls"].features)
    # a spec that changes only the games (not what a pool holds) reuses the same pool
    assert B._cache_path(dataclasses.replace(spec, counts=(1, 2), games_per_condition=3), "test", extractor,
                         generator, world, natural) == path


def test_the_feature_model_comes_from_the_spec_and_a_bad_one_is_said_before_any_work(tmp_path, capsys, monkeypatch):
    """``--extractor`` (the paper's ViT-S/8 where a user has its ONNX, any ONNX image model by path)
    is loaded first: a missing file is one line naming it, before the dataset or a pool is built."""
    from helpers import cli_error

    import eval.game
    import oneshot.extractor
    from eval import benchmark_run

    monkeypatch.setattr(eval.game, "ensure_dataset", lambda *a, **k: pytest.fail("built the dataset before F"))
    missing = tmp_path / "vits8.onnx"
    line = cli_error(capsys, ["benchmark", "--quick", "--extractor", str(missing)])
    assert line.startswith("oneshot benchmark: error: ") and str(missing) in line, line
    asked = []

    def fake_load(name=None, **k):
        asked.append(name)
        raise RuntimeError("stop")

    monkeypatch.setattr(oneshot.extractor, "load_extractor", fake_load)
    for spec in (SPEC, dataclasses.replace(SPEC, extractor=str(missing))):
        with pytest.raises(RuntimeError, match="stop"):
            benchmark_run.models(spec, False, lambda s: None)
    assert asked == ["dinov2-s14", str(missing)]
    assert B.BenchmarkSpec().extractor == "dinov2-s14" and "extractor" in B.BenchmarkSpec().to_json()


def test_a_cached_pool_without_the_images_asked_for_is_rebuilt(tmp_path, monkeypatch):
    """A view cached by a run that kept no images (the benchmark) is rebuilt, and said, when a run
    asks for pictures (the demo), never answered with an empty picture array."""
    from pathlib import Path
    from types import SimpleNamespace

    from robots.scene import WorldConfig

    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path))
    world = SimpleNamespace(config=WorldConfig(threads=1))
    extractor, generator = SimpleNamespace(identity="fake-F"), SimpleNamespace(folder=Path("vae-fake"))
    built = []

    def fake_build(spec, role, world, extractor, generator, natural, progress=True, keep_images=0, heads=B.HEADS):
        built.append(keep_images)
        return {h: synthetic_pool(spec, role, seed=i) for i, h in enumerate(heads)}, \
            np.zeros((6, keep_images, 2, 2, 3), np.uint8), {"render_s": 0.0, "features_s": 0.0}

    monkeypatch.setattr(B, "build_pool", fake_build)
    spec = dataclasses.replace(SPEC, mirror=False, colours=False, pose=False)
    natural, heads, said = np.zeros((8, 10), np.float32), {"cls": B.HEADS["cls"]}, []
    _, kept, info = B.load_pool(spec, "test", world, extractor, generator, natural, False, keep_images=0, heads=heads)
    assert kept.shape[1] == 0 and not info["cached"] and len(built) == 1
    _, kept, info = B.load_pool(spec, "test", world, extractor, generator, natural, False, keep_images=2,
                                log=said.append, heads=heads)
    assert kept.shape[1] == 2 and not info["cached"] and len(built) == 2 and "keeps 0 images" in said[0]
    _, kept, info = B.load_pool(spec, "test", world, extractor, generator, natural, False, keep_images=1, heads=heads)
    assert kept.shape[1] == 1 and info["cached"] and len(built) == 2  # fewer than cached: read, not rebuilt


def test_views_missing_together_are_built_from_one_rendering(tmp_path, monkeypatch):
    """With no view cached, one build (one rendering of the images) makes every view's pool, each
    written to its own file; the next load reads them all."""
    from pathlib import Path
    from types import SimpleNamespace

    from robots.scene import WorldConfig

    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path))
    world = SimpleNamespace(config=WorldConfig(threads=1))
    extractor, generator = SimpleNamespace(identity="fake-F"), SimpleNamespace(folder=Path("vae-fake"))
    built = []

    def fake_build(spec, role, *a, heads=B.HEADS, **k):
        built.append(tuple(heads))
        return {h: synthetic_pool(spec, role, seed=i) for i, h in enumerate(heads)}, np.zeros((6, 2, 2, 2, 3), np.uint8), \
            {"render_s": 1.0, "features_s": 2.0}

    monkeypatch.setattr(B, "build_pool", fake_build)
    natural = np.zeros((8, 10), np.float32)
    heads = B.pool_heads(SPEC, "test")  # eight views: the whole image, the crop, the colour crop, the pose, two
    assert len(split_views(heads)) == 8  # mirrored, and the augmented copies of the two crops
    copies = B.augmented_heads({**B.POOL_HEADS, **B.COLOUR_HEADS}, B.augment_config(SPEC))
    assert set(copies) == {"crop_pool4_relative_aug0", "crop_pool8_relative_aug0", "crop_colours_pool4_relative_aug0"}
    assert set(heads) == set(B.POOL_HEADS) | set(B.MIRRORED_HEADS) | set(B.COLOUR_HEADS) | set(B.POSE_HEADS) | set(copies)
    # the copies on selection conditions too (choose_augment), not on validation ones; no mirrored twins
    assert set(B.pool_heads(SPEC, "selection")) == set(B.POOL_HEADS) | set(B.COLOUR_HEADS) | set(B.POSE_HEADS) | set(copies)
    assert set(B.pool_heads(SPEC, "validation")) == set(B.POOL_HEADS) | set(B.COLOUR_HEADS) | set(B.POSE_HEADS)
    pools, kept, info = B.load_pool(SPEC, "test", world, extractor, generator, natural, False, keep_images=2)
    assert built == [tuple(heads)] and not info["cached"]  # one build for every view
    assert info["render_s"] == 1.0 and info["features_s"] == 2.0 and kept.shape[1] == 2
    for vheads in split_views(heads).values():
        assert B._cache_path(SPEC, "test", extractor, generator, world, natural, vheads).exists()
    again, kept2, info = B.load_pool(SPEC, "test", world, extractor, generator, natural, False, keep_images=2)
    assert len(built) == 1 and info["cached"] and set(again) == set(heads)
    assert again["cls_mirrored"].sections == B.head_plan(B.pool_plan(SPEC, "test"), heads["cls_mirrored"])
    np.testing.assert_array_equal(kept2, kept)
    for h in heads:
        np.testing.assert_array_equal(again[h].features, pools[h].features)


class MirrorG(LinearG):
    """A stand-in G whose mirror image is G of the latent with its second number negated:
    mirror_pose(G(v)) = G(v * (1, -1)); ``encode_mean`` is G's exact inverse (its map is full rank)."""

    def __init__(self):
        super().__init__()
        a = self.a.copy()
        a[:, 5:] = a[:, :5] * np.array([[1.0], [-1.0]], np.float32)  # the left arm mirrors the right
        self.a = a

    def encode_mean(self, pose):
        z = np.arctanh(np.clip((np.asarray(pose, np.float64) - self.mid) / self.half, -1 + 1e-7, 1 - 1e-7))
        return np.linalg.lstsq(self.a.T.astype(np.float64), z.T, rcond=None)[0].T.astype(np.float32)


def test_each_pair_taught_mirrored_too_is_the_memory_of_both_and_helps_where_features_mirror():
    from eval.pools import with_mirrored
    from robots.icub.kinematics import mirror_pose

    g, rng = MirrorG(), np.random.default_rng(7)
    plan, levels = B.pool_plan(SPEC, "test"), B.pool_levels(SPEC)
    k, b, n = plan[-1].stop, SPEC.test_conditions, 24
    latents = rng.normal(size=(k, 2)).astype(np.float32)
    poses = np.asarray(g(latents))
    w = rng.normal(size=(10, n)) / 30  # F of what is seen: linear in the pose, so mirrored images
    offset = rng.normal(size=(b, 1, 1, n)) * 0.3  # carry the mirrored pose
    noise = lambda: rng.normal(size=(b, len(levels), k, n)) * 0.02  # noqa: E731
    f = (poses @ w + offset + noise()).astype(np.float32)
    f_m = (np.asarray(mirror_pose(poses)) @ w + offset + noise()).astype(np.float32)
    rendered = trials._rendered(levels, tuple(plan), k)
    pool = trials.FeaturePool(np.where(rendered[None, :, :, None], f, np.nan).astype(np.float32), latents, poses,
                              levels, tuple(plan), "test")
    m_plan = B.head_plan(plan, B.MIRRORED_HEADS["cls_mirrored"])
    m_rendered = trials._rendered(levels, m_plan, k)
    mirrored = trials.FeaturePool(np.where(m_rendered[None, :, :, None], f_m, np.nan).astype(np.float32), latents,
                                  poses, levels, m_plan, "test")
    games = B.draw_games(pool, "shown", SPEC.teach_poses, SPEC.tests_per_game, 4, seed=1)
    twice = with_mirrored(games, mirrored, g.encode_mean)
    p = SPEC.teach_poses
    assert twice.teach.shape == (len(games), 2 * p) and np.array_equal(twice.teach[:, ::2], games.teach)
    taught_m = twice.teach[:, 1::2]
    np.testing.assert_array_equal(twice.pool.features[:, 0][:, taught_m[0]], mirrored.features[:, 0][:, games.teach[0]])
    # the mirrored pairs' values are the latents of the mirrored poses (here v * (1, -1)), within G's
    # float32 rounding of the poses carried through its inverse: eps32 |p| / half / (1 - u^2), then
    # the least-squares map's condition number
    u = (poses[games.teach] - g.mid) / g.half
    slack = (np.finfo(np.float32).eps * np.abs(poses).max() / g.half.min() / np.min(1 - u ** 2)
             * np.linalg.cond(g.a.astype(np.float64)) * 4)
    np.testing.assert_allclose(twice.pool.latents[taught_m], latents[games.teach] * np.array([1, -1]), rtol=0, atol=slack)
    # one memory of both: a game's answers are those of the memory of its pairs and their mirrors,
    # given explicitly in the same order (a weighted mean of 2P values: within 2P roundings of max |v|,
    # plus the largest difference between the encoded and the exact mirrored latents)
    from oneshot.game import play

    config = dataclasses.replace(trials.candidate_configs(n)["cosine_t0.05"], key_dim=n)
    method = trials.memory_method(config)
    c, t, q = int(games.condition[0]), games.teach[0], games.test[0]
    got = np.asarray(play(twice.pool.features, twice.pool.latents, twice.teach[0], q, method, 2 * p, c))
    keys = np.stack([f[c, 0, t], f_m[c, 0, t]], 1).reshape(2 * p, n)
    values = np.stack([latents[t], latents[t] * np.array([1, -1], np.float32)], 1).reshape(2 * p, 2)
    want = np.asarray(method(jnp.asarray(keys), jnp.asarray(values), jnp.asarray(f[c][:, q])))
    tested = [levels.index(lv) for lv in pool.section("shown").levels]
    bound = 2 * p * np.finfo(np.float32).eps * np.abs(values).max() + np.abs(twice.pool.latents[twice.teach[0]] - values).max()
    assert np.max(np.abs(got[tested] - want[tested])) <= bound
    # the quality claim: where features mirror, teaching each pair mirrored too beats teaching it once
    shown_once = trials.evaluate(games, {"d": method}, [1, p], g, taught=False)["novel"]["d"]["nmae8"]
    mirrored_too = trials.evaluate(twice, {"d": method}, [2, 2 * p], g, taught=False)["novel"]["d"]["nmae8"]
    once, both = shown_once[:, tested], mirrored_too[:, tested]
    assert np.all(np.isfinite(both))
    assert np.mean(both[0]) < 0.8 * np.mean(once[0])  # one pair: its mirror is a second pose
    assert np.mean(both[-1]) < np.mean(once[-1])
    print("NMAE8 taught once / mirrored too:", np.mean(once, (1, 2)), np.mean(both, (1, 2)))


def test_hands_out_of_view_tests_the_very_images_the_test_pool_renders(monkeypatch):
    """``hands_out_of_view`` asks the world about the same poses, conditions, takes and pose ids
    that ``build_pool`` renders for the shown and natural test poses, and counts an image as out of
    view when either hand is."""
    from types import SimpleNamespace

    from eval import benchmark_run

    g = SimpleNamespace(latent_dim=2, g=LinearG(), encode_mean=lambda p: jnp.zeros((len(p), 2)))
    natural = np.random.default_rng(3).uniform(-30, 30, size=(40, 10)).astype(np.float32)
    rendered = []

    def fake_render(world, extractor, poses, condition, take, heads, where, keep, seconds, bar, ids, colours=None):
        rendered.append((poses.tobytes(), repr(condition), take, ids.tobytes()))
        return {h: np.zeros((len(poses), 1), np.float32) for h in heads}

    monkeypatch.setattr(B, "_render_and_extract", fake_render)
    world = SimpleNamespace(config=SimpleNamespace(height=2, width=2))
    B.build_pool(SPEC, "test", world, None, g, natural, progress=False, heads={"cls": B.HEADS["cls"]}, workers=0)
    asked = []

    def hands_in_view(poses, condition, takes, ids):
        assert np.all(takes == takes[0])
        asked.append((poses.tobytes(), repr(condition), int(takes[0]), ids.tobytes()))
        return np.stack([np.arange(len(poses)) % 4 != 0, np.arange(len(poses)) % 4 != 1], axis=1)

    world.hands_in_view = hands_in_view
    out = benchmark_run.hands_out_of_view(SPEC, world, g, natural)
    names = {s.name: s for s in B.pool_plan(SPEC, "test")}
    want = {r for r in rendered if any(r[0] == g_poses for g_poses in
            (B.pool_poses(SPEC, "test", g, natural)[1][names[k].start:names[k].stop].tobytes() for k in out))}
    assert set(asked) == want and len(asked) == len(want) > 0
    for kind, levels in out.items():
        n = names[kind].stop - names[kind].start
        assert set(levels) == set(names[kind].levels)
        assert all(v == pytest.approx(np.mean(np.arange(n) % 4 < 2)) for v in levels.values())


def test_joined_keys_weigh_the_two_cosines_and_keep_the_pools_nans():
    """``scripts.probe_joined_keys.join``: the joined key's inner product is cos_a + w cos_b, and
    a (level, pose) that either part did not render stays NaN."""
    from scripts.probe_joined_keys import add_joined, join, joined_name

    a, b = synthetic_pool(SPEC, "selection", n=16, seed=1), synthetic_pool(SPEC, "selection", n=12, seed=2)
    j = join(a, b, 2.0)
    fa, fb, fj = (np.asarray(p.features, np.float64) for p in (a, b, j))
    ok = np.isfinite(fa[..., 0])
    x, y = fj[ok][:5], fj[ok][5:10]
    cos = lambda u, v: np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    want = cos(fa[ok][:5], fa[ok][5:10]) + 2.0 * cos(fb[ok][:5], fb[ok][5:10])
    np.testing.assert_allclose(np.sum(x * y, -1), want, rtol=0, atol=3 * 28 * np.finfo(np.float32).eps)
    assert np.array_equal(np.isnan(fj[..., 0]), ~ok) and fj.shape[-1] == 28 and j.sections == a.sections
    pools = add_joined({"selection": {"crop_pool4_relative": a, "pose_dirs": b}}, (0.5, 1.0))
    assert set(pools["selection"]) == {"crop_pool4_relative", "pose_dirs", joined_name(0.5), joined_name(1.0)}


def test_the_adapter_trained_through_the_memory_starts_from_the_closed_form_and_learns_what_it_missed():
    """Started from a closed form that removes one of the three planted directions, the adapter
    trained through the memory on the training people's games removes more of the nuisance: on
    held-out conditions it beats its start at the changed levels; its step and pull are chosen on
    validation conditions; a test pool is refused before any work."""
    from eval.adapter import LEARN_EXTRA, learn_adapter, transformed
    from eval.key_space import without_directions

    g = LinearG()
    spec = dataclasses.replace(SPEC, shown_tests=12, natural_tests=12, tests_per_game=3, select_games_per_condition=8,
                               select_candidates=SPEC.select_teach_poses, adapter_conditions=16)
    config = trials.candidate_configs(64)["centred_dot_d1"]
    adapter, val = nuisance_pool(spec, "adapter", 5), nuisance_pool(spec, "validation", 2)
    u = PLANTED[:, :1].astype(np.float32)
    params, record = learn_adapter(adapter, val, u, spec, g, config, steps=20)
    assert params["A"].shape == (64, 1 + LEARN_EXTRA) and record["chosen"] in record["grid"]
    test = nuisance_pool(spec, "test", 3)
    start, learned = without_directions(test, u), transformed(test, params)
    games = B.draw_games(test, "shown", spec.teach_poses, spec.tests_per_game, 4, 0)
    method = {"d": trials.memory_method(config)}
    before, after = (trials.evaluate(games.on(p), method, [spec.teach_poses], g, taught=False)["novel"]["d"]["nmae8"]
                     for p in (start, learned))
    changed = [test.levels.index(lv) for lv in test.section("shown").levels[1:]]
    assert np.mean(np.asarray(after)[0, changed]) < np.mean(np.asarray(before)[0, changed])
    with pytest.raises(InputError, match="learn_adapter: refuses"):
        learn_adapter(adapter, test, u, spec, g, config, steps=2)
