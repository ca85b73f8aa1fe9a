"""Rendering in worker processes beside F (``eval.render_pool``): a pool built with workers is the
serial pool to the last bit, an examiner out of view in a worker is the serial path's one-line
error, no worker outlives the pool, and a bad ``ONESHOT_RENDER_WORKERS`` is refused before any work."""

from __future__ import annotations

import multiprocessing
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import pytest

from eval import benchmark as B
from eval import render_pool
from eval.views import POSE_HEADS
from oneshot.errors import InputError
from robots.examiner.conditions import Condition
from robots.scene import World, WorldConfig

SPEC = B.BenchmarkSpec.quick()


class PixelF:
    """A stand-in for F (no ViT): the whole image's heads from its pixels, a crop's tokens from an
    8x8 grid of its pixels (CLS: their mean); every head of the real F's interface, deterministic."""

    identity = "pixel-F"

    def heads(self, images, specs):
        feats = np.stack([i[::20, ::20].astype(np.float32).ravel() / 255 for i in images])
        return {s: feats + k for k, s in enumerate(specs)}

    def tokens(self, images):
        x = np.stack(images).astype(np.float32) / 255
        idx = np.linspace(0, x.shape[1] - 1, 8).astype(int)
        grid = x[:, idx][:, :, idx].reshape(len(x), 64, 3)
        return np.concatenate([grid.mean(1, keepdims=True), grid], axis=1)


class ToyG:
    """A stand-in G: latent (..., 2) -> arms raised a little, both sides alike."""

    latent_dim = 2

    def g(self, v):
        arm = jnp.concatenate([jnp.tanh(v) * 20 - 40, jnp.full(v.shape[:-1] + (3,), 40.0)], -1)
        return jnp.concatenate([arm, arm], -1)

    def encode_mean(self, p):
        return jnp.zeros((len(p), 2))


@pytest.fixture(scope="module")
def world():
    with World(WorldConfig()) as w:
        yield w


def _build(world, workers: int, heads: dict, keep: int = 0):
    return B.build_pool(SPEC, "selection", world, PixelF(), ToyG(), np.zeros((0, 10)), progress=False,
                        keep_images=keep, heads=heads, workers=workers)


def test_a_pool_rendered_in_two_workers_is_the_serial_pool_to_the_last_bit(world):
    """Every head of every view (whole image, crop, colour crop, the pose view's BlazePose keys
    computed in the workers, the mirrored twins), the latents, poses and kept images: equal."""
    heads = {**B.pool_heads(SPEC, "selection"), **B.MIRRORED_HEADS}
    assert {"pose_dirs", "pose_xy", "crop_colours_pool4_relative", "cls_mirrored"} <= set(heads)
    serial, kept0, s0 = _build(world, 0, heads, keep=2)
    pooled, kept2, s2 = _build(world, 2, heads, keep=2)
    assert list(pooled) == list(serial) == list(heads)
    for h in heads:
        a, b = serial[h], pooled[h]
        assert a.features.dtype == b.features.dtype and np.array_equal(a.features, b.features, equal_nan=True), h
        assert np.isfinite(a.features).any(), h  # something was measured, not NaN == NaN only
        assert np.array_equal(a.latents, b.latents) and np.array_equal(a.poses, b.poses)
        assert a.levels == b.levels and a.sections == b.sections
    assert np.any(serial["pose_dirs"].features[np.isfinite(serial["pose_dirs"].features)] != 0)  # people found
    assert kept0.shape[1] == 2 and kept0.any() and np.array_equal(kept0, kept2)
    assert s0["wait_s"] == 0 and s0["pose_s"] > 0 and s0["render_s"] > 0
    assert s2["render_s"] > 0 and s2["pose_s"] > 0 and s2["features_s"] > 0 and s2["wait_s"] > 0  # in workers
    assert s2["crop_s"] > 0 and s0["crop_s"] == 0  # the crops found in the workers, not here
    assert not multiprocessing.active_children()  # the workers are gone


def test_crops_found_beforehand_are_the_ones_f_reads_and_nobody_in_view_stays_the_serial_error(world, monkeypatch):
    """``eval.views.find_crops`` (what a worker sends back) gives ``features`` every crop it needs:
    the same heads to the last bit with the finding switched off here; where nobody is in view it
    leaves the crop out, and ``features`` raises the serial path's error itself."""
    from eval import views

    heads = {h: s for h, s in {**B.pool_heads(SPEC, "selection"), **B.MIRRORED_HEADS}.items()
             if views.view_of(s).startswith("crop")}
    assert {"crop_pool4_relative", "crop_colours_pool4_relative", "crop_pool4_relative_mirrored"} <= set(heads)
    cond = B.base_conditions(SPEC, "selection")[0]
    images, empty = world.render(np.zeros((2, 10)), cond), world.empty([cond])[0]
    colours = views.reference_colours(world, cond)
    found = views.find_crops(images, empty, heads, "test image", colours)
    assert set(found) == {"crop", "crop_colours", "flipped"} and set(found["flipped"]) == {"crop"}
    want = views.features(PixelF(), images, empty, heads, "test image", colours)
    monkeypatch.setattr(views, "person_crops", lambda *a, **k: pytest.fail("a crop found twice"))
    got = views.features(PixelF(), images, empty, heads, "test image", colours, found)
    assert list(got) == list(heads) and all(np.array_equal(got[h], want[h]) for h in heads)
    monkeypatch.undo()
    nobody = np.repeat(empty[None], 2, axis=0)
    assert views.find_crops(nobody, empty, heads, "test image", colours) == {"flipped": {}}
    with pytest.raises(InputError) as serial:
        views.features(PixelF(), nobody, empty, heads, "test image", colours)
    with pytest.raises(InputError) as after:
        views.features(PixelF(), nobody, empty, heads, "test image", colours, {"flipped": {}})
    assert str(after.value) == str(serial.value) and "\n" not in str(serial.value)


def test_an_examiner_out_of_view_in_a_worker_is_the_serial_one_line_error(world, monkeypatch):
    """The second base condition's examiner stands out of view: both paths stop with the same
    error, naming the condition, level and poses, after the first condition's batches."""
    away = Condition(split="train", distance_m=1.0, lateral_m=1.0, camera_tilt_deg=(0.0, 10.0, 0.0))
    first = B.base_conditions(SPEC, "selection")[0]
    monkeypatch.setattr(B, "base_conditions", lambda spec, role: [first, away])
    monkeypatch.setattr(B, "level_conditions", lambda spec, base, b: {lv: base for lv in B.pool_levels(spec)})
    heads = {"cls": B.HEADS["cls"], **POSE_HEADS}
    errors = []
    for workers in (0, 2):
        with pytest.raises(InputError) as e:
            _build(world, workers, heads)
        errors.append(e.value)
    assert str(errors[0]) == str(errors[1]) and "\n" not in str(errors[1])
    assert str(errors[1]).startswith("the examiner is out of the robot's view (selection condition 1, level same, "
                                     "teach poses, poses 0..11: image ")
    assert errors[1].__cause__ is None  # not the worker's traceback
    assert not multiprocessing.active_children()


def test_a_worker_that_cannot_make_its_world_says_why_and_the_pool_closes():
    """An error in a worker (here its World's config, refused there) reaches the main process as
    the same one-line error, and no worker is left behind."""
    import dataclasses

    config = dataclasses.replace(WorldConfig())
    object.__setattr__(config, "camera", "nose")  # refused when the worker remakes the config
    with pytest.raises(InputError, match="^camera 'nose': expected one of") as e:
        with render_pool.RenderPool(config, 1) as pool:
            pool.result(pool.submit(None))
    assert e.value.__cause__ is None
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("value", ["two", "-1", "1.5", "1000"])
def test_a_bad_worker_count_is_refused_before_any_rendering(value, monkeypatch):
    monkeypatch.setenv(render_pool.ENV, value)
    nothing = SimpleNamespace(config=None, render=None, empty=None)  # any use of them fails
    with pytest.raises(InputError) as e:
        B.build_pool(SPEC, "selection", nothing, None, None, np.zeros((0, 10)), progress=False)
    assert str(e.value) == (f"ONESHOT_RENDER_WORKERS={value!r}: expected a whole number of render worker "
                            "processes, 0..256 (0: render in the main process)")


def test_the_benchmark_command_says_a_bad_worker_count_in_one_line_before_any_work(tmp_path, capsys, monkeypatch):
    from eval import benchmark_run
    from tests.helpers import cli_error

    def no_work(*a, **k):
        raise AssertionError("the benchmark started its work")

    monkeypatch.setattr(benchmark_run, "models", no_work)
    monkeypatch.setenv(render_pool.ENV, "many")
    line = cli_error(capsys, ["benchmark", "--quick", "--out", str(tmp_path / "out")])
    assert line.endswith("ONESHOT_RENDER_WORKERS='many': expected a whole number of render worker processes, "
                         "0..256 (0: render in the main process)")


def test_the_default_worker_count_follows_the_cores_and_the_variable_overrides_it(monkeypatch):
    assert [render_pool.default_workers(n) for n in (1, 2, 3, 4, 16, 64)] == [0, 0, 1, 2, 12, 12]
    assert render_pool.render_workers({}) == render_pool.default_workers()
    assert render_pool.render_workers({render_pool.ENV: " 3 "}) == 3
    assert render_pool.render_workers({render_pool.ENV: "0"}) == 0
    assert render_pool.render_workers({render_pool.ENV: ""}) == render_pool.default_workers()
