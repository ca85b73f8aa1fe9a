"""F's int8 option (``ExtractorConfig(quantize="int8")``): made once into the model cache, its own
identity, features close to float32's, and bad input said before any work.

The fidelity bound. ``scripts/bench_int8.py`` measured int8 against float32 on 64 eye images of the
examiner on held-out conditions at every level of change (``docs/bench/extractor_int8_cpu.json``):
the smallest cosine was 0.99824 for the CLS token and 0.99660 for the pooled relative head (1 -
cosine 0.0018 and 0.0034). The test asks 0.99 of both on the world's images here, 5.7 and 2.9 times
the measured worst distance, and, so that the bound means something for what F is for, that int8's
distance from float32 stays under a twentieth of the distance (1 - cosine) between the float32
features of two different images.
"""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnx.helper as oh
import onnx.numpy_helper as onh
import onnxruntime as ort
import pytest

from oneshot.errors import InputError
from oneshot.extractor import (
    INT8_RECIPE,
    PREPROCESSING,
    ExtractorConfig,
    fold_constant_resizes,
    head,
    load_extractor,
)
from oneshot.extractor import model as M
from oneshot.features_cache import FeatureCache

COSINE_BOUND = 0.99
"""Smallest cosine of int8's CLS and pooled relative features with float32's (module docstring)."""


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory):
    """A private ONESHOT_CACHE for this module: the cut and its int8 twin are made here once."""
    from tests.helpers import private_cache

    with private_cache(tmp_path_factory.mktemp("oneshot-cache")) as root:
        yield root


@pytest.fixture(scope="module")
def pair(cache_root):
    """(float32, int8) extractors of DINOv2-S/14 with the pooled relative head, batch 4."""
    return (load_extractor("dinov2-s14", pool=4, relative=True, batch_size=4),
            load_extractor("dinov2-s14", pool=4, relative=True, batch_size=4, quantize="int8"))


@pytest.fixture(scope="module")
def images():
    """Five eye images of the examiner: canonical poses, held-out conditions, several levels."""
    from robots.examiner.conditions import perturb, sample_conditions
    from robots.scene import CANONICAL_POSES, World, WorldConfig

    rng = np.random.default_rng(0)
    base = sample_conditions("test", 2, seed=0)
    conds = [base[0], perturb(base[0], "mild", rng), perturb(base[1], "strong", rng), base[1],
             perturb(base[1], "crowd", rng)]
    with World(WorldConfig()) as world:
        return np.stack([world.render(CANONICAL_POSES[i : i + 1], c)[0] for i, c in enumerate(conds)])


def _cos(a, b):
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.sum(a * b, -1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))


def test_int8_is_made_once_into_the_cache_and_has_its_own_identity(pair, cache_root, monkeypatch):
    f32, i8 = pair
    models = cache_root / "models"
    made = sorted(p.name for p in models.glob("*-int8.*"))
    assert made == [f"dinov2-s14-encoder-{f32.sha256[:16]}-int8.json", f"dinov2-s14-encoder-{f32.sha256[:16]}-int8.onnx"]
    record = json.loads((models / made[0]).read_text())
    assert record["source_sha256"] == f32.sha256 and record["recipe"] == INT8_RECIPE.to_json()
    assert record["sha256"] == i8.quantized_sha256 and record["folded"] == ["/backbone/embeddings/Resize_output_0"]
    assert i8.session_path == models / made[1] and i8.path == f32.path
    # float32's identity is the one it always had (its cached features and pools keep their names) ...
    facts = {"model_sha256": f32.sha256, "output": f32.output_name, "input_size": 224, "pool": 4, "relative": True,
             "colour": "bgr", "preprocessing": PREPROCESSING}
    import hashlib

    assert f32.identity == hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest()[:32]
    assert ExtractorConfig().quantize == "none" and f32.describe()["quantize"] == "none"
    # ... and int8's is another
    assert i8.identity != f32.identity and i8.describe()["quantized_sha256"] == i8.quantized_sha256

    def never(*a, **k):
        raise AssertionError("the int8 model was made again")

    monkeypatch.setattr(M, "quantize_model", never)
    again = load_extractor("dinov2-s14", quantize="int8")
    assert again.quantized_sha256 == i8.quantized_sha256
    # a damaged file is made again (its SHA-256 no longer matches the record)
    with open(i8.session_path, "r+b") as f:
        f.seek(1000)
        f.write(b"\0" * 16)
    monkeypatch.undo()
    rebuilt = load_extractor("dinov2-s14", quantize="int8")
    assert rebuilt.quantized_sha256 == i8.quantized_sha256  # quantising is deterministic
    assert not list(models.glob(".*.tmp*"))  # written atomically: no temporary file left


def test_int8_features_are_close_to_float32_and_cached_apart(pair, images, tmp_path, capsys):
    f32, i8 = pair
    t32, t8 = f32.tokens(list(images)), i8.tokens(list(images))
    cls, rel = _cos(head(t32, 0), head(t8, 0)), _cos(head(t32, 4, True), head(t8, 4, True))
    a = head(t32, 4, True)
    between = [1 - _cos(a[i], a[j]) for i in range(len(a)) for j in range(len(a)) if i < j]
    print(f"\nint8 against float32 on {len(images)} images: CLS cosine min {cls.min():.5f}, pooled relative "
          f"min {rel.min():.5f}; between different images (float32, pooled relative): 1 - cosine >= {min(between):.4f}")
    assert cls.min() >= COSINE_BOUND and rel.min() >= COSINE_BOUND
    assert (1 - rel).max() < min(between) / 20
    assert not np.array_equal(t32, t8)  # it is another model

    # each image runs alone: its features do not depend on the other images of a call, nor on the
    # call's size (one image runs on every core, several at a time on one core each)
    alone = np.stack([i8.tokens(im) for im in images[:2]])
    np.testing.assert_allclose(t8[:2], alone, rtol=0, atol=1e-5 * np.abs(alone).max())
    np.testing.assert_array_equal(i8.tokens([images[0], images[4], images[3]])[0], t8[0])

    cache = FeatureCache(tmp_path / "features")
    q32, q8 = f32(list(images[:2]), cache=cache), i8(list(images[:2]), cache=cache)
    np.testing.assert_array_equal(q8, head(t8[:2], 4, True))  # not float32's entries for the same images
    np.testing.assert_array_equal(q32, head(t32[:2], 4, True))
    before = i8.images_run
    np.testing.assert_array_equal(i8(list(images[:2]), cache=cache), q8)
    assert i8.images_run == before  # from the cache


def test_unknown_quantize_is_one_line_before_any_work(cache_root, monkeypatch, tmp_path, capsys):
    from helpers import cli_error

    def never(*a, **k):
        raise AssertionError("work started before the input was checked")

    monkeypatch.setattr("oneshot.extractor.session.resolve_model", never)
    for bad in ("int4", "INT8", "", None):
        with pytest.raises(InputError, match="quantize: expected one of none, int8") as e:
            load_extractor("dinov2-s14", quantize=bad)
        assert "\n" not in str(e.value)
    with pytest.raises(InputError, match="quantize int8: runs under onnxruntime only"):
        load_extractor("dinov2-s14", quantize="int8", backend="jax")
    line = cli_error(capsys, ["features", "--quantize", "int4", str(tmp_path / "missing.png")])
    assert line == "oneshot features: error: quantize: expected one of none, int8, got 'int4'"
    config = tmp_path / "settings.json"
    config.write_text(json.dumps({"quantize": "int2"}))
    line = cli_error(capsys, ["features", "--config", str(config), str(tmp_path / "missing.png")])
    assert "quantize: expected one of none, int8, got 'int2'" in line


def _resize_graph(path):
    """[N, 3, 8, 8] image -> the image plus a grid (1, 3, 4, 4) resized to the image's 8x8 (as DINOv2
    resizes its position grid), and a Resize of the image itself (which must stay)."""
    grid = onh.from_array(np.random.default_rng(1).standard_normal((1, 3, 4, 4)).astype(np.float32), "grid")
    nodes = [
        oh.make_node("Shape", ["image"], ["shape"]),
        oh.make_node("Constant", [], ["hw_idx"], value=onh.from_array(np.array([2, 3], np.int64))),
        oh.make_node("Gather", ["shape", "hw_idx"], ["hw"]),
        oh.make_node("Constant", [], ["nc"], value=onh.from_array(np.array([1, 3], np.int64))),
        oh.make_node("Concat", ["nc", "hw"], ["sizes"], axis=0),
        oh.make_node("Resize", ["grid", "", "", "sizes"], ["pos"], mode="cubic"),
        oh.make_node("Add", ["image", "pos"], ["with_pos"]),
        oh.make_node("Constant", [], ["scales"], value=onh.from_array(np.array([1, 1, 0.5, 0.5], np.float32))),
        oh.make_node("Resize", ["with_pos", "", "scales"], ["out"], mode="linear"),
    ]
    graph = oh.make_graph(nodes, "resizes", [oh.make_tensor_value_info("image", onnx.TensorProto.FLOAT, ["N", 3, 8, 8])],
                          [oh.make_tensor_value_info("out", onnx.TensorProto.FLOAT, ["N", 3, 4, 4])], [grid])
    model = oh.make_model(graph, opset_imports=[oh.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return model


def test_fold_replaces_only_resizes_that_do_not_read_the_pixels(tmp_path):
    model = _resize_graph(tmp_path / "m.onnx")
    folded = onnx.ModelProto()
    folded.CopyFrom(model)
    assert fold_constant_resizes(folded, (3, 8, 8)) == ["pos"]
    onnx.checker.check_model(folded)
    ops = [n.op_type for n in folded.graph.node]
    assert ops == ["Add", "Constant", "Resize"]  # the grid's Resize and the shape arithmetic are gone
    assert {i.name for i in folded.graph.initializer} == {"pos"}
    x = np.random.default_rng(2).standard_normal((3, 3, 8, 8)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]  # noqa: E731
    np.testing.assert_array_equal(run(folded), run(model))
