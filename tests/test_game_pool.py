"""Feature pools from the simulated world: only images reach F, and an examiner out of view is a
clear error, not a silent game."""


import jax.numpy as jnp
import numpy as np
import pytest

from eval import game
from oneshot.errors import InputError
from robots.examiner.conditions import Condition
from robots.scene import World, WorldConfig
from tests import figcheck


class PixelF:
    """A stand-in for F: the image itself, shrunk (so the test needs no ViT)."""

    def __init__(self):
        self.seen = []

    def heads(self, images, specs):
        self.seen.extend(type(i) for i in images)
        feats = np.stack([i[::20, ::20].astype(np.float32).ravel() / 255 for i in images])
        return {s: feats for s in specs}


class ToyG:
    latent_dim = 2

    def g(self, v):
        arm = jnp.concatenate([jnp.tanh(v) * 20 - 40, jnp.full(v.shape[:-1] + (3,), 40.0)], -1)
        return jnp.concatenate([arm, arm], -1)


def test_pool_holds_only_image_features_and_times_its_parts():
    spec = game.PoolSpec(n_poses=4, split="test", n_conditions=1, seed=3)
    f = PixelF()
    with World(WorldConfig(threads=1)) as world:
        pools, kept, conds, seconds = game.build_pools(spec, world, f, ToyG(), {"px": 0}, progress=False,
                                                       keep_images=2)
    pool = pools["px"]
    assert pool.features.shape == (1, 3, 4, 12 * 16 * 3)
    assert all(t is np.ndarray for t in f.seen) and len(f.seen) == 12
    assert kept.shape[:3] == (1, 3, 2)
    # The kept pictures: 2 poses x 3 levels of one condition, each showing the scene, all different.
    pictures = list(kept.reshape((-1,) + kept.shape[3:]))
    for img in pictures:
        figcheck.check_image(img, min_ink=0.05, min_hues=1, name="kept picture")
    figcheck.check_panels(pictures, count=6, name="kept pictures")
    assert seconds["render_s"] > 0 and seconds["features_s"] >= 0
    # Different poses give different features; conditions are the variants of one base.
    assert np.abs(pool.features[0, 0, 0] - pool.features[0, 0, 1]).max() > 0


def test_examiner_out_of_view_is_a_clear_error(monkeypatch):
    away = Condition(split="test", distance_m=1.0, lateral_m=1.0, camera_tilt_deg=(0.0, 10.0, 0.0))
    monkeypatch.setattr("robots.examiner.conditions.sample_conditions", lambda split, n, seed=0: [away] * n)
    monkeypatch.setattr("robots.examiner.conditions.perturb", lambda c, level, rng: c)
    spec = game.PoolSpec(n_poses=2, split="test", n_conditions=1)
    with World(WorldConfig(threads=1)) as world:
        with pytest.raises(InputError, match="examiner is out of the robot's view"):
            game.build_pools(spec, world, PixelF(), ToyG(), {"px": 0}, progress=False)


def test_corrupt_pool_cache_is_said_and_rebuilt(tmp_path, monkeypatch, capsys):
    from pathlib import Path
    from types import SimpleNamespace

    from eval import trials

    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path))
    spec = game.PoolSpec(n_poses=3, split="test", n_conditions=1)
    world = SimpleNamespace(config=WorldConfig(threads=1))
    extractor = SimpleNamespace(identity="fake-F")
    generator = SimpleNamespace(folder=Path("vae-fake"))
    calls = []

    def fake_build(spec, world, extractor, generator, heads, progress, keep):
        calls.append(1)
        pools = {n: trials.FeaturePool(np.ones((1, 3, 3, 4), np.float32), np.zeros((3, 2), np.float32),
                                       np.zeros((3, 10), np.float32)) for n in heads}
        return pools, np.zeros((1, 3, keep, 2, 2, 3), np.uint8), None, {"render_s": 0.0, "features_s": 0.0}

    monkeypatch.setattr(game, "build_pools", fake_build)
    key = game.pool_cache_key(spec, "fake-F", Path("vae-fake"), world.config)
    path = tmp_path / "pools" / f"pool-{key}.npz"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"this is not an npz file")
    pools, _, info = game.load_pools(spec, world, extractor, generator, False, 0, game.HEADS)
    assert calls == [1] and not info["cached"]
    assert "unreadable" in capsys.readouterr().out
    # The rebuilt file is whole and is reused next time.
    pools2, _, info2 = game.load_pools(spec, world, extractor, generator, False, 0, game.HEADS)
    assert calls == [1] and info2["cached"]
    np.testing.assert_array_equal(pools2["cls"].features, pools["cls"].features)
