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


# Several held-out conditions, clustered ------------------------------------------------------

def _per_condition(method, n_conditions=6, p=6, seed=2):
    """One run_protocol result per condition of a synthetic pool: image 0 (level 0) taught, the
    other levels tested (3 images a pose), each condition's features shifted by its own offset."""
    pool, generator = synthetic_pool(p, n_conditions=n_conditions, seed=seed)
    return [protocol.run_protocol(pool.features[c].transpose(1, 0, 2), pool.latents, pool.poses, method,
                                  generator, threshold=0.05) for c in range(n_conditions)]


def test_summary_is_the_mean_over_conditions_with_their_cluster_bootstrap_interval():
    from eval.stats import cluster_bootstrap

    per = _per_condition(trials.memory_method(trials.candidate_configs()["centred_cosine_t0.02"]))
    s = protocol.summarise(per)
    c, p = len(per), 6
    for name, curve in protocol.CURVES.items():
        v = np.stack([curve(r) for r in per], -1)
        row = s[name]
        assert row["n_conditions"] == c and np.shape(row["per_condition"])[0] == c
        np.testing.assert_allclose(row["per_condition"], np.moveaxis(v, -1, 0))
        np.testing.assert_allclose(row["mean"], v.mean(-1))
        np.testing.assert_allclose(row["between_sd"], v.std(-1, ddof=1))
        ci = cluster_bootstrap(v, np.arange(c))  # the unit is the condition: one value each
        np.testing.assert_allclose(row["lo"], ci.lo)
        np.testing.assert_allclose(row["hi"], ci.hi)
        assert np.all(np.asarray(row["lo"]) <= np.asarray(row["mean"]) + 1e-12)
        assert np.all(np.asarray(row["mean"]) <= np.asarray(row["hi"]) + 1e-12)
    # the curves by their definitions, on one condition
    r = per[1]
    np.testing.assert_allclose(s["operational"]["per_condition"][1], r["operational_per_step"] / p)
    np.testing.assert_allclose(s["nmae8_taught"]["per_condition"][1][2], r["nmae8"][2, :3].mean())
    # conditions differ here (their offsets), so the interval has width somewhere
    assert np.any(np.asarray(s["nmae8"]["hi"]) - np.asarray(s["nmae8"]["lo"]) > 1e-3)


def test_the_memory_beats_the_mean_guess_over_conditions_and_one_condition_has_no_interval():
    memory = protocol.summarise(_per_condition(trials.memory_method(trials.candidate_configs()["centred_cosine_t0.02"])))
    mean = protocol.summarise(_per_condition(trials.mean_latent))
    # Measured on this synthetic pool (6 conditions): after the last step the memory's mean NMAE8
    # over the six poses is 10.4% [10.1, 10.6], the mean guess's 24.6%; the memory keeps 0.67 of
    # its taught poses operational under every condition, the mean guess none.
    assert memory["nmae8"]["hi"][-1] < 0.12 < 0.2 < mean["nmae8"]["lo"][-1]
    assert memory["operational_taught"]["lo"][-1] >= 0.6 and mean["operational_taught"]["hi"][-1] <= 0.2
    # one pair taught: every method answers its latent, so step 1 is the same for both (the softmax of
    # one valid slot is exactly 1 and the mean of one value is that value: the same latent bit for
    # bit, hence the same NMAE8; the tolerance only covers the means over poses, summed alike)
    np.testing.assert_allclose(np.asarray(memory["nmae8"]["per_condition"])[:, 0],
                               np.asarray(mean["nmae8"]["per_condition"])[:, 0], rtol=1e-5)
    one = protocol.summarise(_per_condition(trials.mean_latent)[:1])
    assert one["nmae8"]["lo"] is None and one["nmae8"]["hi"] is None and one["nmae8"]["between_sd"] is None
    assert one["nmae8"]["n_conditions"] == 1


def test_conditions_are_the_benchmark_s_held_out_ones_each_with_its_own_poses_and_variants():
    from eval.benchmark import BenchmarkSpec, DemoSpec, base_conditions

    cfg = protocol.ProtocolConfig(conditions=8)
    conds = protocol.protocol_conditions(cfg)
    assert [c[0] for c in conds] == base_conditions(DemoSpec(), "test")  # the demo's 8 held-out
    assert len(protocol.protocol_conditions(protocol.ProtocolConfig())) == BenchmarkSpec().test_conditions
    selection = base_conditions(BenchmarkSpec(), "selection")
    for c in conds:
        assert len(c) == cfg.images_per_pose and all(x.split == "test" for x in c)
        assert len(set(c)) == len(c)  # every test image under a mild variant, not the taught condition
        assert c[0] not in selection
    train = protocol.protocol_conditions(protocol.ProtocolConfig(conditions=4, split="train"))
    assert [c[0] for c in train] == selection
    assert protocol.protocol_conditions(cfg) == conds  # reproducible
    a, b = protocol.condition_latents(cfg, 0, 2), protocol.condition_latents(cfg, 1, 2)
    assert a.shape == (10, 2) and not np.allclose(a, b)
    np.testing.assert_array_equal(a, protocol.condition_latents(cfg, 0, 2))


def test_bad_condition_counts_are_one_line_errors_before_any_work(capsys, monkeypatch):
    from helpers import cli_error

    def no_work(*a, **k):
        raise AssertionError("the protocol started before checking its settings")

    monkeypatch.setattr(protocol, "run", no_work)
    for argv, want in [(["--conditions", "0"], "--conditions 0: expected 1 to 16"),
                       (["--conditions", "17"], "--conditions 17: expected 1 to 16"),
                       (["--split", "train", "--conditions", "5"], "--conditions 5: expected 1 to 4"),
                       (["--poses", "1"], "at least 2 poses")]:
        assert want in cli_error(capsys, ["protocol", *argv, "--out", "/tmp/unused"])


def test_the_curve_figure_shows_each_method_with_its_band_and_reads(tmp_path, monkeypatch):
    import figcheck

    curves = {"paper: CLS, dot, d = n^(1/3)": protocol.summarise(_per_condition(trials.mean_latent)),
              "default": protocol.summarise(_per_condition(
                  trials.memory_method(trials.candidate_configs()["centred_cosine_t0.02"])))}
    figs = figcheck.captured_figures(monkeypatch, write=False)
    protocol.curve_figure(curves, tmp_path / "protocol.png")
    (fig,) = figs
    assert len(fig.axes) == 4
    for ax in fig.axes:
        assert len(ax.collections) == 2  # a band per method
        assert ax.get_xlabel() in ("", "after teaching step (poses taught)")
    assert "mean over 6 held-out people x rooms" in fig._suptitle.get_text()
    assert figcheck.overlapping_texts(fig) == []
    assert figcheck.hidden_by_legends(fig) == []
    one = {k: protocol.summarise(_per_condition(trials.mean_latent)[:1]) for k in ("a", "b")}
    protocol.curve_figure(one, tmp_path / "one.png")
    assert all(len(ax.collections) == 0 for ax in figs[1].axes)  # no band without an interval
