"""The embedded default generators (train/embedded): found, copied whole into an empty cache with
no training, sound as generators, and named by the same digest a training run would get."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from eval import game
from oneshot import vae
from robots.icub import constants as C
from train.dataset import DatasetConfig


@pytest.mark.parametrize("config", [DatasetConfig(), DatasetConfig.quick()], ids=["default", "quick"])
def test_each_default_dataset_has_its_embedded_generator(config):
    from train.dataset import default_path

    name = f"vae-{game.generator_digest(default_path(config))}"
    folder = game.EMBEDDED_MODELS / name
    cfg, params = vae.load_checkpoint(folder)
    m = json.loads((folder / "metrics.json").read_text())
    # a generator worth shipping: it reconstructs held-out poses far better than their mean, and
    # its prior stays inside iCub's limits
    assert m["test_rmse_deg"] < 0.75 * m["mean_predictor_rmse_deg"] and m["prior_within_limits"] >= 0.999
    g = vae.make_generator(cfg, params)
    poses = np.asarray(g(jax.random.normal(jax.random.PRNGKey(0), (2000, cfg.latent_dim))), np.float64)
    lim = np.asarray(C.POSE_LIMITS_DEG, np.float64)
    assert np.all(poses >= lim[:, 0] - 1e-3) and np.all(poses <= lim[:, 1] + 1e-3)
    # the moving joints do move (shoulder roll least: about 3.6 deg sd in the default generator, which
    # reconstructs it worst, 19 deg RMSE)
    assert np.all(poses.std(0)[[0, 1, 2, 3, 5, 6, 7, 8]] > 2.0)


def test_empty_cache_gets_the_embedded_generator_without_training(tmp_path, monkeypatch):
    from train import vae as train_vae
    from train.dataset import default_path

    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path))
    monkeypatch.setattr(train_vae, "run_train_vae", lambda *a, **k: pytest.fail("trained instead of embedded"))
    path = default_path(DatasetConfig.quick())
    said = []
    g, trained = game.ensure_generator(path, progress=False, log=said.append)
    name = f"vae-{game.generator_digest(path)}"
    assert not trained and g.folder == tmp_path / "models" / name and "embedded" in said[0]
    for f in ("config.json", "params.npz", "metrics.json"):
        assert (g.folder / f).read_bytes() == (game.EMBEDDED_MODELS / name / f).read_bytes()
    z = jnp.zeros((1, g.latent_dim))
    cfg, params = vae.load_checkpoint(game.EMBEDDED_MODELS / name)
    np.testing.assert_array_equal(np.asarray(g(z)), np.asarray(vae.make_generator(cfg, params)(z)))
    # an unreadable cached copy is replaced by the embedded one, never trusted
    (g.folder / "params.npz").write_bytes(b"not a checkpoint")
    g2, trained = game.ensure_generator(path, progress=False, log=said.append)
    assert not trained and (g2.folder / "params.npz").read_bytes() == (game.EMBEDDED_MODELS / name / "params.npz").read_bytes()
    assert not [p for p in Path(tmp_path / "models").iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.parametrize("config", [DatasetConfig(), DatasetConfig.quick()], ids=["default", "quick"])
def test_the_shipped_held_out_poses_are_the_generator_s_own_test_set(config):
    """The held-out poses beside each embedded generator are the ones its metrics were measured on:
    its reconstruction RMSE on them equals metrics.json's, to float32 rounding of the encoder and
    decoder (derived: layers x widest layer x eps x the largest |angle|), and they keep iCub's limits."""
    from train.dataset import default_path

    folder = game.EMBEDDED_MODELS / f"vae-{game.generator_digest(default_path(config))}"
    cfg, params = vae.load_checkpoint(folder)
    m = json.loads((folder / "metrics.json").read_text())
    with np.load(folder / game.HELD_OUT_FILE) as z:
        x = z["joints_deg"]
    assert x.shape == (m["n_test"], 10) and x.dtype == np.float32
    lim = np.asarray(C.POSE_LIMITS_DEG, np.float64)
    assert np.all(x >= lim[:, 0] - 1e-3) and np.all(x <= lim[:, 1] + 1e-3)
    g = game.VAEGenerator(cfg, params, folder)
    r = np.asarray(g.g(g.encode_mean(jnp.asarray(x))), np.float64)
    rmse = float(np.sqrt(np.mean((r - x) ** 2)))
    widths = (*cfg.encoder_widths, *cfg.decoder_widths, 10)
    layers = len(cfg.encoder_widths) + len(cfg.decoder_widths) + 2
    tol = layers * max(widths) * np.finfo(np.float32).eps * float(np.abs(x).max())
    assert abs(rmse - m["test_rmse_deg"]) <= tol, (rmse, m["test_rmse_deg"], tol)


def test_the_benchmark_tests_the_shipped_natural_poses_and_says_so(tmp_path):
    from eval.benchmark_run import natural_poses

    name = "vae-338e7c1bc616"
    src = game.EMBEDDED_MODELS / name
    folder = tmp_path / name
    folder.mkdir()
    (folder / vae.PARAMS_FILE).write_bytes((src / vae.PARAMS_FILE).read_bytes())
    gen = type("G", (), {"folder": folder})()
    with np.load(src / game.HELD_OUT_FILE) as z:
        shipped = z["joints_deg"]
    said = []
    assert np.array_equal(natural_poses(gen, shipped.copy(), said.append), shipped) and "the same" in said[-1]
    other = shipped.copy()
    other[[3, 70, 900]] += 1.0  # another machine's inverse kinematics
    assert np.array_equal(natural_poses(gen, other, said.append), shipped) and "differs in 3 of 10000" in said[-1]
    # a generator trained here (other parameters) tests its own dataset's held-out part
    (folder / vae.PARAMS_FILE).write_bytes(b"retrained")
    assert natural_poses(gen, other, said.append) is other and "this machine's dataset" in said[-1]
