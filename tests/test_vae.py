"""The VAE generator G: its ELBO against references, decoding inside the joint limits, training that
learns (on a synthetic stand-in of the pose dataset), checkpoints, ONNX export, figures, bad inputs."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from oneshot import vae
from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.kinematics import pose_points
from scripts import cmd_train_vae
from train import vae as T
from tolerance import decoder_bound

LIMITS = C.POSE_LIMITS_DEG


@pytest.fixture(scope="module")
def cfg():
    return T.default_model_config()


@pytest.fixture(scope="module")
def poses():
    """6,000 synthetic poses (one smooth parameter per arm), made once: each call of
    ``synthetic_pose_dataset`` compiles its kinematics anew, so tests that need some poses slice these."""
    return T.synthetic_pose_dataset(6000, seed=1, arm_dim=1)


@pytest.fixture(scope="module")
def dataset_path(tmp_path_factory, poses):
    """The 6,000 poses on disk: 5,000 train / 1,000 test."""
    path = tmp_path_factory.mktemp("data") / "poses.npz"
    T.save_pose_dataset(path, poses)
    return path


@pytest.fixture(scope="module")
def trained(dataset_path, tmp_path_factory):
    """One run of ``oneshot train-vae`` (10 epochs, batch 32) with figures; the checkpoint folder."""
    out = tmp_path_factory.mktemp("ckpt")
    figs = tmp_path_factory.mktemp("figs")
    parser = argparse.ArgumentParser()
    cmd_train_vae.add_parser(parser.add_subparsers())
    args = parser.parse_args(
        ["train-vae", "--data", str(dataset_path), "--out", str(out), "--figures", str(figs), "--quiet"]
    )
    assert args.func(args) == 0
    return out, figs


# ---------------------------------------------------------------------------------------------
# The ELBO


def test_kl_equals_gaussian_kl_reference():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(64, 3)) * 2
    logvar = rng.normal(size=(64, 3)) * 1.5
    with jax.enable_x64(True):
        got = np.asarray(jax.vmap(vae.kl_divergence)(jnp.asarray(mu), jnp.asarray(logvar)))
    # General formula for KL(N(mu, S) || N(0, I)): 0.5 (tr S + mu.mu - k - ln det S).
    ref = []
    for m, lv in zip(mu, logvar):
        S = np.diag(np.exp(lv))
        ref.append(0.5 * (np.trace(S) + m @ m - len(m) - np.linalg.slogdet(S)[1]))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_kl_is_that_of_the_reparameterised_samples():
    """Monte Carlo E_q[log q(z) - log p(z)] over z = sample_latent(mu, logvar, eps) matches the
    analytic KL: the KL uses the very variance the reparameterisation samples with (the authors'
    code did not)."""
    mu = jnp.array([0.7, -1.3])
    logvar = jnp.array([-1.2, 0.8])
    eps = jax.random.normal(jax.random.key(3), (400_000, 2))
    z = jax.vmap(lambda e: vae.sample_latent(mu, logvar, e))(eps)
    var = jnp.exp(logvar)
    log_q = -0.5 * jnp.sum((z - mu) ** 2 / var + logvar + jnp.log(2 * jnp.pi), axis=-1)
    log_p = -0.5 * jnp.sum(z**2 + jnp.log(2 * jnp.pi), axis=-1)
    mc = float(jnp.mean(log_q - log_p))
    analytic = float(vae.kl_divergence(mu, logvar))
    assert abs(mc - analytic) < 0.01 * analytic + 0.005
    # The authors' variant (eps ~ N(0, 0.1^2), log sigma read as log sigma^2) is measurably different.
    z_bug = mu + jnp.exp(0.5 * logvar) * 0.1 * eps
    log_q_bug = -0.5 * jnp.sum((z_bug - mu) ** 2 / (0.01 * var) + jnp.log(0.01 * var) + jnp.log(2 * jnp.pi), axis=-1)
    mc_bug = float(jnp.mean(log_q_bug + 0.5 * jnp.sum(z_bug**2 + jnp.log(2 * jnp.pi), axis=-1)))
    assert abs(mc_bug - analytic) > 1.0


def test_example_loss_equals_numpy_reference(cfg):
    """In float64 (the parameters, the unit pose and the noise promoted exactly from float32), where
    the two sides differ by float64 rounding alone: a few eps64 of sums of at most 10 terms, held to
    1e-12, a bound no summation order of float64 comes near (float32 would need ~1e-5)."""
    params = vae.init_params(cfg, jax.random.key(0))
    rng = np.random.default_rng(1)
    x_deg = rng.uniform(LIMITS[:, 0], LIMITS[:, 1])
    eps = rng.normal(size=2)
    u = np.asarray(vae.to_unit(cfg, x_deg), np.float64)
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    with jax.enable_x64(True):
        loss, (mse, kl) = vae.example_loss(cfg, jax.tree.map(jnp.asarray, p), jnp.asarray(u), jnp.asarray(eps), 7.0, 0.5)
        assert loss.dtype == np.float64

    def mlp(ps, x):
        h = np.maximum(x @ ps["Dense_0"]["kernel"] + ps["Dense_0"]["bias"], 0)
        return h @ ps["Dense_1"]["kernel"] + ps["Dense_1"]["bias"]

    x_unit = u
    np.testing.assert_allclose(u, 2 * (x_deg - LIMITS[:, 0]) / (LIMITS[:, 1] - LIMITS[:, 0]) - 1,
                               rtol=0, atol=4 * np.finfo(np.float32).eps)
    # to_unit in float32: 4 roundings (x, the mid-point, their difference, the quotient), each at most
    # eps/2 of its size over the half-range; with these limits the sum is under 3 eps
    h = mlp(p["encoder"], x_unit)
    mu, logvar = h[:2], h[2:]
    z = mu + np.exp(logvar / 2) * eps
    x_hat = np.tanh(mlp(p["decoder"], z))
    ref_mse = np.mean((x_hat - x_unit) ** 2)
    ref_kl = -0.5 * np.sum(1 + logvar - mu**2 - np.exp(logvar))
    np.testing.assert_allclose([mse, kl, loss], [ref_mse, ref_kl, 7 * ref_mse + 0.5 * ref_kl], rtol=1e-12)


def test_loss_gradients_match_finite_differences(cfg):
    from jax.test_util import check_grads

    with jax.enable_x64(True):
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), vae.init_params(cfg, jax.random.key(2)))
        x = jnp.asarray(np.random.default_rng(2).uniform(-0.9, 0.9, size=(8, 10)))
        eps = jnp.asarray(np.random.default_rng(3).normal(size=(8, 2)))

        @jax.jit
        def f(p):
            return vae.batch_loss(cfg, p, x, eps)[0]

        check_grads(f, (params,), order=1, modes=("rev",), atol=1e-5, rtol=1e-5, eps=1e-6)


def test_training_loss_is_elbo_plus_prior_violation(cfg, poses):
    """The training step's fused decoder pass gives the negative ELBO of ``oneshot.vae`` plus the
    weighted coupled-limit violation of the poses decoded from the prior latents eps. In float64
    (inputs promoted exactly from float32), where the two programs' other summation orders over 64
    poses are worth a few eps64 of sums of positive terms: held to 1e-10."""
    tcfg = T.TrainConfig(recon_weight=30.0, kl_weight=0.7, constraint_weight=2.0)
    f64 = lambda t: jax.tree.map(lambda a: jnp.asarray(np.asarray(a, np.float64)), t)  # noqa: E731
    with jax.enable_x64(True):
        params = f64(jax.tree.map(lambda a: a * 3, vae.init_params(cfg, jax.random.key(11))))  # some violations
        x = f64(vae.to_unit(cfg, poses.joints_deg[:64]))
        eps = f64(jax.random.normal(jax.random.key(12), (64, 2)))
        loss, (elbo, mse, kl, viol) = T.training_loss(cfg, tcfg, params, x, eps)
        assert loss.dtype == np.float64
        ref_elbo, (ref_mse, ref_kl) = vae.batch_loss(cfg, params, x, eps, 30.0, 0.7)
        q = np.asarray(vae.decode(cfg, params, eps), np.float64)
        off, (_, _, _, v0) = T.training_loss(cfg, dataclasses.replace(tcfg, constraint_weight=0.0), params, x, eps)
        # NumPy copies: JAX arithmetic on these outside the float64 context would round to float32
        loss, elbo, mse, kl, viol, ref_elbo, ref_mse, ref_kl, off, v0 = (
            np.asarray(a) for a in (loss, elbo, mse, kl, viol, ref_elbo, ref_mse, ref_kl, off, v0))
    margins = np.concatenate([C.coupled_margins(q[:, :5]), C.coupled_margins(q[:, 5:])], axis=-1)
    ref_viol = np.mean(np.sum(np.maximum(-margins, 0), axis=-1))
    assert ref_viol > 1.0
    np.testing.assert_allclose([elbo, mse, kl, viol], [ref_elbo, ref_mse, ref_kl, ref_viol], rtol=1e-10)
    np.testing.assert_allclose(loss, ref_elbo + 2.0 * ref_viol, rtol=1e-10)
    np.testing.assert_allclose(off, ref_elbo, rtol=1e-10)
    assert v0 == 0


def test_training_randomness_shuffles_and_draws_standard_normals(cfg):
    tcfg = T.TrainConfig(epochs=3, batch_size=32)
    order, eps, eps_test, params0 = T.training_randomness(cfg, tcfg, 1000, 200, jax.random.key(13))
    order = np.asarray(order)
    assert order.shape == (3, 992) and eps.shape == (3, 31, 32, 2) and eps_test.shape == (3, 200, 2)
    for row in order:  # each epoch: distinct poses, in a fresh order
        assert len(np.unique(row)) == 992 and row.min() >= 0 and row.max() < 1000
    assert not np.array_equal(order[0], order[1])
    e = np.concatenate([np.asarray(eps).ravel(), np.asarray(eps_test).ravel()])
    assert abs(e.mean()) < 0.02 and abs(e.std() - 1) < 0.02
    assert abs(np.mean(e**4) - 3) < 0.15  # Gaussian kurtosis
    assert abs(np.mean(np.abs(e) < 1.959964) - 0.95) < 0.005
    k = np.asarray(params0["encoder"]["Dense_0"]["kernel"])
    assert k.shape == (10, 6) and 0.15 < k.std() < 0.5  # LeCun normal: std 1/sqrt(10)
    assert np.all(np.asarray(params0["decoder"]["Dense_1"]["bias"]) == 0)


def _reference_train(cfg, tcfg, n_train):
    """The training ``make_train`` compiles, written plainly: the randomness of
    ``training_randomness`` pre-sliced per epoch and batch, ``lax.scan`` over epochs and batches,
    optax's Adam state carried as optax makes it, the history stacked by the scans."""
    import optax
    from jax.flatten_util import ravel_pytree

    tx = optax.adam(tcfg.learning_rate)
    test_tcfg = dataclasses.replace(tcfg, constraint_weight=1.0)

    def train(key, x_train_deg, x_test_deg):
        x_train, x_test = vae.to_unit(cfg, x_train_deg), vae.to_unit(cfg, x_test_deg)
        order, eps, eps_test, params0 = T.training_randomness(cfg, tcfg, n_train, x_test.shape[0], key)
        flat, unravel = ravel_pytree(params0)
        loss = lambda f, x, e: T.training_loss(cfg, tcfg, unravel(f), x, e)[0]

        def step(carry, batch):
            flat, opt = carry
            value, g = jax.value_and_grad(loss)(flat, *batch)
            updates, opt = tx.update(g, opt, flat)
            return (optax.apply_updates(flat, updates), opt), value

        def epoch(carry, xs):
            idx, e, e_test = xs
            xb = x_train[idx].reshape(e.shape[0], e.shape[1], cfg.n_joints)
            carry, losses = jax.lax.scan(step, carry, (xb, e))
            _, test = T.training_loss(cfg, test_tcfg, unravel(carry[0]), x_test, e_test)
            return carry, (jnp.mean(losses), *test)

        (flat, _), hist = jax.lax.scan(epoch, (flat, tx.init(flat)), (order, eps, eps_test))
        return unravel(flat), dict(zip(T.HISTORY_NAMES, hist))

    return train


def test_compiled_training_equals_the_plain_program_bit_for_bit(cfg, poses):
    """``make_train`` reads its poses and noise in place from one draw, carries the parameters and
    Adam's moments as one stacked array and counts Adam's steps by the loop (all to compile fewer,
    smaller kernels): the same float32 operations in the same order as the plain program, so the
    trained parameters and every history entry are equal bit for bit, not merely close."""
    tcfg = T.TrainConfig(epochs=3, batch_size=32)
    x_train, x_test = jnp.asarray(poses.joints_deg[:1000]), jnp.asarray(poses.joints_deg[1000:1200])  # 31 batches
    key = jax.random.key(7)
    got = T.compile_train(T.make_train(cfg, tcfg, 1000), key, x_train, x_test)(key, x_train, x_test)
    ref = jax.jit(_reference_train(cfg, tcfg, 1000))(key, x_train, x_test)
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree.leaves(ref)):
        assert a.shape == b.shape and a.dtype == b.dtype, path
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
    assert float(got[1]["train_loss"][0]) > float(got[1]["train_loss"][-1])  # it trained


@pytest.mark.parametrize("enc,dec,latent", [((6,), (6,), 2), ((8, 5), (4,), 3), ((), (7, 7, 2), 4)])
def test_param_template_is_the_flax_models_structure(enc, dec, latent):
    c = T.default_model_config(latent, enc, dec)
    flax_shapes = jax.eval_shape(lambda: vae._flax_init(c, jax.random.key(0)))
    assert jax.tree.structure(vae.param_template(c)) == jax.tree.structure(flax_shapes)
    assert jax.tree.leaves(vae.param_template(c)) == jax.tree.leaves(flax_shapes)


# ---------------------------------------------------------------------------------------------
# Decoding inside the limits


def test_unit_space_round_trip(cfg):
    q = np.random.default_rng(4).uniform(LIMITS[:, 0], LIMITS[:, 1], size=(100, 10))
    u = np.asarray(vae.to_unit(cfg, q))
    assert u.min() >= -1 and u.max() <= 1
    np.testing.assert_allclose(np.asarray(vae.from_unit(cfg, u)), q, atol=2e-5)
    np.testing.assert_allclose(np.asarray(vae.from_unit(cfg, np.array([-1.0, 1.0])[:, None].repeat(10, 1))), LIMITS.T, atol=1e-5)


def test_decoder_stays_within_limits_even_for_huge_latents(cfg):
    params = vae.init_params(cfg, jax.random.key(5))
    params = jax.tree.map(lambda a: a * 30.0, params)  # saturate the tanh
    z = np.concatenate(
        [
            np.random.default_rng(5).normal(size=(5000, 2)) * 1e6,
            np.array([[1e30, -1e30], [-1e30, 1e30], [0.0, 0.0], [3e38, -3e38], [np.inf, -np.inf]]),
        ]
    ).astype(np.float32)
    q = np.asarray(jax.jit(lambda z: vae.decode(cfg, params, z))(z))
    assert np.all(np.isfinite(q))
    assert np.all(q >= LIMITS[:, 0]) and np.all(q <= LIMITS[:, 1])  # compared in float64
    assert np.all(C.within_limits(q[:, :5], tol=0, coupled=False) & C.within_limits(q[:, 5:], tol=0, coupled=False))
    # Saturated outputs reach the limits themselves (the whole range is usable).
    assert np.isclose(q.min(axis=0), LIMITS[:, 0], atol=1e-3).any()
    assert np.isclose(q.max(axis=0), LIMITS[:, 1], atol=1e-3).any()


# ---------------------------------------------------------------------------------------------
# Training that learns; the checkpoint it writes


def test_training_learns_and_decodes_legal_poses(trained):
    out, _ = trained
    m = json.loads((out / "metrics.json").read_text())
    assert m["n_train"] == 5000 and m["n_test"] == 1000
    # Far below predicting the mean pose, and below the authors' decoder's 17.6 deg.
    assert m["test_rmse_deg"] < 0.6 * m["mean_predictor_rmse_deg"]
    assert m["test_rmse_deg"] < 17.6
    assert set(m["test_rmse_deg_per_kind"]) == set(T.KIND_NAMES)
    assert max(m["test_rmse_deg_per_kind"].values()) < 17.6
    assert set(m["test_rmse_deg_per_joint"]) == set(C.POSE_JOINTS)
    assert m["prior_within_limits"] == 1.0
    assert m["prior_within_limits_and_coupled"] >= 0.99
    # test_kl itself is checked against a float64 recomputation from the checkpoint in test_facts.py
    hist = m["history"]
    assert len(hist["train_loss"]) == 10
    assert hist["test_loss"][-1] < hist["test_loss"][0]
    assert m["train_seconds"] == pytest.approx(m["compile_seconds"] + m["run_seconds"])


def test_metrics_rmse_matches_reconstruction_recomputed(trained, dataset_path):
    out, _ = trained
    cfg, params = vae.load_checkpoint(out)
    ds = T.load_pose_dataset(dataset_path)
    _, test = T.split_dataset(ds, 1 / 6, seed=0)
    mu, _ = vae.encode(cfg, params, vae.to_unit(cfg, test.joints_deg))
    q = np.asarray(vae.make_generator(cfg, params)(mu), np.float64)
    rmse = np.sqrt(np.mean((q - test.joints_deg) ** 2))
    m = json.loads((out / "metrics.json").read_text())
    assert rmse == pytest.approx(m["test_rmse_deg"], rel=1e-4)


def test_checkpoint_round_trip(trained, cfg, tmp_path):
    out, _ = trained
    loaded_cfg, params = vae.load_checkpoint(out)
    assert loaded_cfg == cfg
    raw = json.loads((out / "config.json").read_text())
    assert raw["train"]["recon_weight"] == 100.0 and raw["train"]["batch_size"] == 32
    G = vae.load_generator(out)
    z = jax.random.normal(jax.random.key(7), (3, 4, 2))
    q = jax.jit(G)(z)
    assert q.shape == (3, 4, 10)
    # jit(G) and the plain decode: float32 both, maybe fused otherwise; within the derived bound
    bound = decoder_bound(params["decoder"], np.asarray(z), (LIMITS[:, 1] - LIMITS[:, 0]) / 2)
    assert np.all(np.abs(np.asarray(q, np.float64) - np.asarray(vae.decode(cfg, params, z), np.float64)) <= bound)
    # Saving the loaded parameters again and loading them gives the same G, bit for bit.
    vae.save_checkpoint(tmp_path, loaded_cfg, params)
    G2 = vae.load_generator(tmp_path)
    np.testing.assert_array_equal(np.asarray(jax.jit(G2)(z)), np.asarray(q))
    with pytest.raises(InputError, match=r"\(\.\.\., 2\)"):
        G(jnp.zeros((5, 3)))


def _copy_ckpt(src, dst):
    for name in ("config.json", "params.npz"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda c: c["model"].update(latent_dim=3), r"Dense_0/kernel has shape \(2, 6\).*implies \(3, 6\)"),
        (lambda c: c["model"].update(decoder_widths=[8]), r"has shape .* implies"),
        (lambda c: c["model"].update(limits_deg=c["model"]["limits_deg"][:9]), r"n_joints = 10 but limits_deg has 9"),
        (lambda c: c["model"].update(colour="red"), r"unknown field"),
        (lambda c: c["model"].pop("limits_deg"), r"missing field 'limits_deg'"),
        (lambda c: c.update(format="keras"), r"not a VAE checkpoint"),
        (lambda c: c.update(version=99), r"version 99"),
    ],
)
def test_checkpoint_config_mismatch_is_an_input_error(trained, tmp_path, change, message):
    d = _copy_ckpt(trained[0], tmp_path)
    cfg = json.loads((d / "config.json").read_text())
    change(cfg)
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(InputError, match=message):
        vae.load_generator(d)


def test_checkpoint_bad_params_are_input_errors(trained, tmp_path):
    d = _copy_ckpt(trained[0], tmp_path)
    with np.load(d / "params.npz") as f:
        flat = {k: f[k] for k in f.files}
    np.savez(d / "params.npz", **{k: v for k, v in flat.items() if k != "decoder/Dense_1/bias"})
    with pytest.raises(InputError, match=r"missing \['decoder/Dense_1/bias'\]"):
        vae.load_checkpoint(d)
    flat["decoder/Dense_1/bias"] = flat["decoder/Dense_1/bias"] * np.nan
    np.savez(d / "params.npz", **flat)
    with pytest.raises(InputError, match="not all finite"):
        vae.load_checkpoint(d)
    (d / "config.json").unlink()
    with pytest.raises(InputError, match="config.json: no such file"):
        vae.load_checkpoint(d)


def test_params_file_layout_is_fixed_member_for_member(tmp_path):
    """``params.npz`` holds one ``<key path>.npy`` member per parameter, in the sorted order of the key
    paths (Dense_10 before Dense_2), each member exactly the parameter's ``.npy`` bytes; a file laid
    out so by NumPy alone loads to the same parameters."""
    import io
    import zipfile

    cfg = vae.VAEConfig(limits_deg=((-1.0, 1.0),) * 3, latent_dim=2, encoder_widths=(4,), decoder_widths=(5,) * 10)
    params = jax.device_get(vae.init_params(cfg, jax.random.key(3)))
    paths = sorted((part, layer, leaf) for part in params for layer in params[part] for leaf in params[part][layer])
    assert ("decoder", "Dense_10", "bias") in paths and len(paths) == 2 * (2 + 11)
    vae.save_checkpoint(tmp_path / "a", cfg, params)

    def npy(array):
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.asanyarray(array), allow_pickle=False)
        return buf.getvalue()

    with zipfile.ZipFile(tmp_path / "a" / vae.PARAMS_FILE) as z:
        members = [(i.filename, z.read(i.filename)) for i in z.infolist()]
    assert members == [("/".join(p) + ".npy", npy(params[p[0]][p[1]][p[2]])) for p in paths]
    # Sorted level by level, whatever the dicts' own order ("a" before "a-b", though "a-b/y" < "a/x").
    one = np.ones(1, np.float32)
    assert list(vae.flatten_params({"a-b": {"y": one}, "a": {"x": one, "Dense_2": one, "Dense_10": one}})) == [
        "a/Dense_10", "a/Dense_2", "a/x", "a-b/y"]
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / vae.CONFIG_FILE).write_bytes((tmp_path / "a" / vae.CONFIG_FILE).read_bytes())
    np.savez(tmp_path / "b" / vae.PARAMS_FILE, **{"/".join(p): params[p[0]][p[1]][p[2]] for p in reversed(paths)})
    _, loaded = vae.load_checkpoint(tmp_path / "b")
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(params)
    for p in paths:
        got = loaded[p[0]][p[1]][p[2]]
        assert got.dtype == jnp.float32 and np.array_equal(np.asarray(got), params[p[0]][p[1]][p[2]])


# ---------------------------------------------------------------------------------------------
# ONNX export


def test_onnx_decoder_equals_jax_decoder(trained):
    import onnxruntime as ort

    out, _ = trained
    cfg, params = vae.load_checkpoint(out)
    z = np.random.default_rng(8).normal(size=(2000, 2)) * 3
    z = np.concatenate([z, [[40.0, -40.0], [1e9, -np.inf]]]).astype(np.float32)
    ref = np.asarray(vae.decode(cfg, params, z))
    sess = ort.InferenceSession(str(out / vae.ONNX_FILE), providers=["CPUExecutionProvider"])
    got = sess.run(["pose_deg"], {"latent": z})[0]
    half = (LIMITS[:, 1] - LIMITS[:, 0]) / 2
    # ONNX Runtime and JAX evaluate the same float32 decoder: within its derived rounding bound
    # (the latents as G clips them), a few thousandths of a degree
    bound = decoder_bound(params["decoder"], np.clip(z, -vae.LATENT_BOUND, vae.LATENT_BOUND), half)
    assert np.all(np.abs(got.astype(np.float64) - ref) <= bound) and bound.max() < 0.01
    net = cv2.dnn.readNetFromONNX(str(out / vae.ONNX_FILE))  # the paper ran its decoder in OpenCV
    net.setInput(z[:16])
    assert np.all(np.abs(net.forward().astype(np.float64) - ref[:16]) <= bound[:16])


def test_onnx_export_of_deeper_decoder(tmp_path):
    import onnxruntime as ort

    cfg = T.default_model_config(latent_dim=3, decoder_widths=(8, 5))
    params = vae.init_params(cfg, jax.random.key(9))
    path = vae.export_decoder_onnx(cfg, params, tmp_path / "d.onnx")
    z = np.random.default_rng(9).normal(size=(50, 3)).astype(np.float32)
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"latent": z})[0]
    half = (np.asarray(cfg.upper_deg) - np.asarray(cfg.lower_deg)) / 2
    bound = decoder_bound(params["decoder"], z, half)
    assert np.all(np.abs(got.astype(np.float64) - np.asarray(vae.decode(cfg, params, z), np.float64)) <= bound)


# ---------------------------------------------------------------------------------------------
# Bad datasets


def _write(path, **cols):
    np.savez(path, **cols)
    return path


@functools.cache
def _small_dataset():
    """20 synthetic poses, made once per module (each call of synthetic_pose_dataset compiles its
    kinematics anew)."""
    return T.synthetic_pose_dataset(20, seed=2)


def _good_columns():
    """The columns of a good 20-pose dataset, fresh copies (tests edit them in place)."""
    ds = _small_dataset()
    return dict(joints_deg=ds.joints_deg.copy(), kind=ds.kind.copy(), kind_names=np.array(ds.kind_names),
                points_m=ds.points_m.copy())


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda c: c.pop("joints_deg"), r"missing column 'joints_deg'"),
        (lambda c: c.pop("kind"), r"missing column 'kind'"),
        (lambda c: c.update(joints_deg=c["joints_deg"][:, :9]), r"joints_deg has shape \(20, 9\), expected \(N, 10\)"),
        (lambda c: c["joints_deg"].__setitem__((3, 4), np.nan), r"NaN/inf values \(first at row 3, joint 4\)"),
        (lambda c: c["joints_deg"].__setitem__((5, 1), 170.0), r"row 5 joint 1 = 170.000 deg lies outside"),
        (lambda c: c.update(joints_deg=c["joints_deg"].astype(np.int32)), r"expected floats"),
        (lambda c: c.update(kind=c["kind"][:-1]), r"kind has shape \(19,\)"),
        (lambda c: c["kind"].__setitem__(0, 7), r"kind values span \[0, 7\]"),
        (lambda c: c.update(points_m=c["points_m"][:, :1]), r"points_m has shape"),
    ],
)
def test_bad_dataset_is_an_input_error(tmp_path, edit, message):
    cols = _good_columns()
    edit(cols)
    path = _write(tmp_path / "bad.npz", **cols)
    with pytest.raises(InputError, match=message) as e:
        T.load_pose_dataset(path)
    assert str(path) in str(e.value)


def test_unreadable_dataset_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        T.load_pose_dataset(tmp_path / "none.npz")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(InputError, match="not a readable .npz"):
        T.load_pose_dataset(tmp_path / "text.npz")


def test_cli_reports_bad_dataset(tmp_path):
    cols = _good_columns()
    cols["joints_deg"][0, 0] = np.inf
    path = _write(tmp_path / "bad.npz", **cols)
    parser = argparse.ArgumentParser()
    cmd_train_vae.add_parser(parser.add_subparsers())
    args = parser.parse_args(["train-vae", "--data", str(path), "--out", str(tmp_path / "o"), "--quiet"])
    with pytest.raises(InputError, match="NaN/inf"):
        args.func(args)
    assert not (tmp_path / "o").exists()


def test_synthetic_dataset_is_legal_and_balanced():
    ds = T.synthetic_pose_dataset(400, seed=3)
    assert np.all(T.pose_within_limits(ds.joints_deg))
    np.testing.assert_array_equal(np.bincount(ds.kind), [100] * 4)
    sym = ds.kind == T.KIND_NAMES.index("symmetric")
    np.testing.assert_array_equal(ds.joints_deg[sym, :5], ds.joints_deg[sym, 5:])
    # the dataset's float32 points against the chain in float64: within one side's float32 rounding
    # of a kinematic chain (tests/test_icub_kinematics.chain_bound), whatever the CPU's vector code
    from test_icub_kinematics import chain_bound

    with jax.enable_x64(True):
        exact = np.asarray(pose_points(jnp.asarray(ds.joints_deg[7], jnp.float64)))
    assert exact.dtype == np.float64
    np.testing.assert_allclose(ds.points_m[7], exact, rtol=0, atol=chain_bound(np.float32))


# ---------------------------------------------------------------------------------------------
# Figures


def test_stick_figure_draws_the_kinematics_front_view():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval import figures_vae as F

    pose = np.array([-60.0, 40, 10, 60, 0, -20, 80, 30, 30, 0])
    fig, ax = plt.subplots()
    F.draw_stick_figure(ax, pose)
    pts = np.asarray(pose_points(jnp.asarray(pose, jnp.float32)))
    arms = [np.column_stack(line.get_data()) for line in ax.lines if line.get_marker() == "o"]
    assert len(arms) == 2
    for drawn, side in zip(arms, range(2)):
        np.testing.assert_allclose(drawn, np.column_stack([-pts[side, :, 1], pts[side, :, 2]]), atol=1e-6)
    plt.close(fig)
    # The robot's right shoulder (y > 0) appears on the viewer's left.
    assert F.front_view(pts[0, 0])[0] < 0 < F.front_view(pts[1, 0])[0]


def test_latent_grid():
    from eval import figures_vae as F

    z = F.latent_grid(3, 2.0, latent_dim=3)
    np.testing.assert_array_equal(z[0], [-2, 2, 0])
    np.testing.assert_array_equal(z[-1], [2, -2, 0])
    assert z.shape == (9, 3)


def test_figures_are_written(trained):
    _, figs = trained
    names = sorted(p.name for p in figs.iterdir())
    assert names == ["vae_pose_grid.png", "vae_training_curve.png", "vae_wrist_over_latent.png"]
    for name in names:
        img = cv2.imread(str(figs / name))
        assert img is not None and img.shape[0] > 200 and img.std() > 10


def test_no_onnx_into_an_old_checkpoint_removes_its_stale_decoder(tmp_path):
    """``train-vae --no-onnx`` into a folder of an earlier run used to keep that run's decoder.onnx
    (and latent_sizes.json), which no longer matched the new params.npz."""
    out = tmp_path / "ckpt"
    out.mkdir()
    (out / vae.ONNX_FILE).write_bytes(b"an earlier run's decoder")
    (out / "latent_sizes.json").write_text("{}")
    (out / "notes.txt").write_text("the user's own file")
    lines = []
    T.run_train_vae(T.synthetic_pose_dataset(240, seed=2, arm_dim=1), out, T.default_model_config(),
                    T.TrainConfig(epochs=1, batch_size=32), onnx=False, progress=False, log=lines.append)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "metrics.json", "notes.txt", "params.npz"]
    assert any(f"removed {out / vae.ONNX_FILE}" in l for l in lines), lines
    assert any(f"removed {out / 'latent_sizes.json'}" in l for l in lines), lines


def test_cli_checks_the_output_folders_before_training(tmp_path, monkeypatch):
    def no_training(*a, **k):
        raise AssertionError("training started before the output paths were checked")

    monkeypatch.setattr(T, "train_vae", no_training)
    data = T.save_pose_dataset(tmp_path / "d.npz", _small_dataset())
    afile = tmp_path / "afile"
    afile.write_text("x")
    parser = argparse.ArgumentParser()
    cmd_train_vae.add_parser(parser.add_subparsers())
    for argv, message in [
        (["--out", str(afile)], r"--out .*afile: is a file, expected a folder"),
        (["--out", str(tmp_path / "o"), "--figures", str(afile)], r"--figures .*afile: is a file"),
        (["--out", "/proc/oneshot-ckpt"], r"--out /proc/oneshot-ckpt: cannot write in /proc"),
    ]:
        args = parser.parse_args(["train-vae", "--data", str(data), "--quiet", *argv])
        with pytest.raises(InputError, match=message):
            args.func(args)
    args = parser.parse_args(["train-vae", "--data", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o")])
    with pytest.raises(InputError, match="--data .*none.npz: no such dataset file"):
        args.func(args)
