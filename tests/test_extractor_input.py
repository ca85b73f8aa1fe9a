"""F on untrusted input: image sizes, the published ImageNet constants, NaN from the model, bad cache entries.

A tiny ONNX model stands in for the ViT, so every test here runs in well under a second of model time.
"""

from __future__ import annotations

import re
import tracemalloc

import cv2
import numpy as np
import onnx
import onnx.helper as oh
import pytest

from oneshot import extractor as X
from oneshot.errors import InputError
from oneshot.extractor import load_extractor, preprocess, resize_crop
from oneshot.features_cache import FeatureCache, image_key
from oneshot.io import write_png

# Published ImageNet statistics (torchvision's transforms.Normalize for ImageNet-trained models),
# written here so that a wrong constant in the module is caught.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
EPS32 = float(np.finfo(np.float32).eps)

SIZE = 32  # the tiny model's input side


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ONESHOT_CACHE", str(tmp_path / "cache"))


def _tiny_model(path):
    """[N, 3, 32, 32] -> 'mean' (N, 3), the channel means; 'logmean' (N, 3), their logarithm (NaN for a
    dark image, whose normalised channel means are negative)."""
    nodes = [oh.make_node("ReduceMean", ["pixels"], ["mean"], axes=[2, 3], keepdims=0),
             oh.make_node("Log", ["mean"], ["logmean"])]
    graph = oh.make_graph(
        nodes, "tiny", [oh.make_tensor_value_info("pixels", onnx.TensorProto.FLOAT, ["N", 3, SIZE, SIZE])],
        [oh.make_tensor_value_info("mean", onnx.TensorProto.FLOAT, ["N", 3]),
         oh.make_tensor_value_info("logmean", onnx.TensorProto.FLOAT, ["N", 3])])
    model = oh.make_model(graph, opset_imports=[oh.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


def _images(rng, k, low, high, shape=(48, 64)):
    return [rng.integers(low, high, shape + (3,), dtype=np.uint8) for _ in range(k)]


# ------------------------------------------------------------------------------------------------
# Image size: crop first, refuse the absurd


def _resize_then_crop(img, size):
    """What blobFromImage does to the pixels: the short side resized to ``size``, the centre kept."""
    h, w = img.shape[:2]
    f = max(np.float32(size) / np.float32(w), np.float32(size) / np.float32(h))
    r = cv2.resize(img, (0, 0), fx=float(f), fy=float(f), interpolation=cv2.INTER_LINEAR)
    y0, x0 = (r.shape[0] - size) // 2, (r.shape[1] - size) // 2
    return r[y0 : y0 + size, x0 : x0 + size]


@pytest.mark.parametrize("shape", [(12, 240), (240, 12), (1, 20), (20, 1), (2, 3), (448, 600), (449, 900), (896, 1200),
                                   (300, 5999), (3000, 4000), (223, 224), (1000, 50)])
def test_crop_first_gives_the_pixels_of_resize_then_crop(shape):
    rng = np.random.default_rng(sum(shape))
    img = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
    for size in (224, 256, 7):
        np.testing.assert_array_equal(resize_crop(img, size), _resize_then_crop(img, size))
    blob = cv2.dnn.blobFromImage(img, 1 / 255, (224, 224), swapRB=True, crop=True)[0]
    ref = ((blob.transpose(1, 2, 0) - X.IMAGENET_MEAN) / X.IMAGENET_STD).transpose(2, 0, 1)
    np.testing.assert_array_equal(preprocess(img), ref)
    for view in (img[::2, 1:], img[:, ::2]):  # not contiguous: the same as its contiguous copy
        if min(view.shape[:2]) >= 1 and max(view.shape[:2]) <= 20 * min(view.shape[:2]):
            np.testing.assert_array_equal(resize_crop(view, 224), _resize_then_crop(np.ascontiguousarray(view), 224))


def test_crop_first_costs_the_output_not_the_resized_image():
    # Resizing 1 x 4000 to a short side of 224 first makes 224 x 896000 x 3 bytes (602 MB); cropping
    # first allocates a few arrays of the output's size: at most 8 int32 ones of S x S x 3.
    img = np.random.default_rng(0).integers(0, 256, (1, 4000, 3), dtype=np.uint8)
    tracemalloc.start()
    try:
        out = resize_crop(img, 224)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert out.shape == (224, 224, 3)
    assert peak <= 8 * 4 * 224 * 224 * 3, peak
    # and the same pixels as resizing first, at an output small enough to afford that (7 x 28000)
    np.testing.assert_array_equal(resize_crop(img, 7), _resize_then_crop(img, 7))


@pytest.mark.parametrize("shape,what", [
    ((10, 210), r"size 210x10 pixels \(width x height\), an aspect ratio of 21:1; expected at most 20:1"),
    ((1, 4000), r"size 4000x1 pixels \(width x height\), an aspect ratio of 4000:1; expected at most 20:1"),
    ((4000, 1), r"size 1x4000 pixels \(width x height\), an aspect ratio of 4000:1"),
    ((10001, 10001), r"size 10001x10001 pixels \(width x height\), 100020001 pixels in all; expected at most 100000000 \(100 megapixels\)"),
], ids=["21:1", "1x4000", "4000x1", "100-megapixels"])
def test_absurd_images_are_refused_naming_their_size(shape, what, tmp_path):
    img = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), shape + (3,))  # no memory for the large one
    with pytest.raises(InputError, match=r"^image: " + what):
        preprocess(img)
    ex = load_extractor(str(_tiny_model(tmp_path / "tiny.onnx")), output_name="mean")
    with pytest.raises(InputError, match=r"^image 1: " + what):
        ex([np.zeros((SIZE, SIZE, 3), np.uint8), img])
    assert ex.images_run == 0


def test_cli_refuses_an_absurd_image_file_by_name_before_the_model(tmp_path, capsys):
    from scripts.cli import main

    thin = write_png(tmp_path / "thin.png", np.zeros((1, 4000, 3), np.uint8))
    assert thin.stat().st_size < 20_000  # a small file...
    model = _tiny_model(tmp_path / "tiny.onnx")
    assert main(["features", str(thin), "--extractor", str(model), "--output-name", "mean", "--no-cache"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"oneshot features: error: {thin}: size 4000x1 pixels (width x height), an aspect ratio of 4000:1; expected at most 20:1"


# ------------------------------------------------------------------------------------------------
# The published ImageNet constants


def test_preprocessing_normalises_with_the_published_imagenet_mean_and_std():
    rng = np.random.default_rng(3)
    for shape in ((240, 320), (224, 224), (100, 150)):
        img = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
        blob = cv2.dnn.blobFromImage(img, 1 / 255, (224, 224), swapRB=True, crop=True)[0]
        pixels = np.rint(blob.astype(np.float64) * 255)  # the uint8 values blobFromImage scaled
        mean = np.array(IMAGENET_MEAN)[:, None, None]
        std = np.array(IMAGENET_STD)[:, None, None]
        ref = (pixels / 255 - mean) / std  # float64
        # float32 error of (p * (1/255) - mean) / std, every constant and step rounded: at most
        # 2 eps absolute before the division (|p/255 - mean| <= 1), so 2 eps / min(std), plus
        # eps * max|result| for the rounding of std and of the quotient
        tol = EPS32 * (2 / min(IMAGENET_STD) + np.abs(ref).max())
        np.testing.assert_allclose(preprocess(img), ref, rtol=0, atol=tol)


# ------------------------------------------------------------------------------------------------
# NaN from the model


def test_cli_exits_2_naming_the_image_whose_features_are_not_finite(tmp_path, capsys):
    from scripts.cli import main

    rng = np.random.default_rng(4)
    bright = write_png(tmp_path / "bright.png", _images(rng, 1, 200, 256)[0])
    dark = write_png(tmp_path / "dark.png", _images(rng, 1, 0, 30)[0])
    model = _tiny_model(tmp_path / "tiny.onnx")
    out = tmp_path / "f.npz"
    argv = ["features", str(bright), str(dark), "--extractor", str(model), "--output-name", "logmean", "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"oneshot features: error: {dark}: the extractor {model} gives non-finite features (NaN or inf)")
    assert "\n" not in err and not out.exists()
    assert main(argv[:2] + argv[3:]) == 0 and out.exists()  # the bright one alone is fine
    # and the cache kept no NaN: the dark image runs the model again
    ex = load_extractor(str(model), output_name="logmean")
    cache = FeatureCache(tmp_path / "features")
    image = cv2.imread(str(dark))
    assert np.isnan(ex(image, cache=cache)).all() and np.isnan(ex(image, cache=cache)).all()
    assert ex.images_run == 2 and len(cache) == 0


# ------------------------------------------------------------------------------------------------
# Cached features are checked before they are served


@pytest.mark.parametrize("entry,problem", [
    (np.array([np.nan, 0.0, 1.0], np.float32), r"holds NaN or inf; expected finite numbers"),
    (np.array([np.inf, 0.0, 1.0], np.float64), r"holds NaN or inf; expected finite numbers"),
    (np.zeros(5, np.float32), r"has shape \(5,\); expected \(3,\)"),
    (np.zeros((1, 3), np.float32), r"has shape \(1, 3\); expected \(3,\)"),
    (np.array([1, 2, 3]), r"has dtype int64; expected float32"),
    (b"not an npz", r"is not a readable feature file \(\w+\)"),
], ids=["nan", "inf", "length", "2-d", "int", "unreadable"])
def test_a_bad_cache_entry_is_said_and_recomputed(tmp_path, entry, problem):
    ex = load_extractor(str(_tiny_model(tmp_path / "tiny.onnx")), output_name="mean")
    images = _images(np.random.default_rng(5), 2, 0, 256)
    folder = tmp_path / "features"
    first = ex(images, cache=FeatureCache(folder))
    assert ex.images_run == 2
    path = folder / ex.identity / f"{image_key(images[0])}.npz"
    if isinstance(entry, bytes):
        path.write_bytes(entry)
    else:
        np.savez(path, feature=entry)
    cache = FeatureCache(folder)
    with pytest.warns(UserWarning, match=re.escape(f"{path}: cached feature ") + problem + "; recomputing it"):
        again = ex(images, cache=cache)
    np.testing.assert_array_equal(again, first)
    assert ex.images_run == 3 and cache.bad == 1 and cache.hits == 1
    later = FeatureCache(folder)  # the entry was replaced by the recomputed feature
    np.testing.assert_array_equal(ex(images, cache=later), first)
    assert ex.images_run == 3 and later.hits == 2 and later.bad == 0


def test_cache_never_stores_a_non_finite_feature_and_checks_what_it_holds(tmp_path):
    cache = FeatureCache(tmp_path / "f")
    assert cache.put("id", "k", np.array([1.0, np.nan])) is False
    assert cache.get("id", "k") is None and not (tmp_path / "f" / "id" / "k.npz").exists()
    assert cache.put("id", "k", np.array([1.0, 2.0])) is True
    with pytest.warns(UserWarning, match=r"feature cache entry id/k: cached feature has shape \(2,\); expected \(3,\)"):
        assert cache.get("id", "k", size=3) is None
    assert cache.bad == 1
