"""F in JAX against onnxruntime: the graph reader, the port's tokens and heads, its preprocessing, the
CPU fallback and bad input.

Two small random ViTs written node by node (``tiny_vit``: DINOv2's export and DINO's, patch 7 and 8)
run in a fraction of a second; the real DINOv2-S/14 runs on four synthetic examiner images (about
ten seconds on two cores, most of it compiling).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from oneshot.errors import InputError
from oneshot.extractor import PREPROCESSING, head, load_extractor, preprocess
from oneshot.extractor import jax_vit
from oneshot.extractor.jax_vit import JaxViT, preprocess_batch, resize_matrix, tokens_fn
from oneshot.extractor.onnx_vit import read_vit

from test_extractor import _tiny_vit, examiner
from tiny_vit import reference, write_tiny_vit
from tolerance import vit_bound

EPS32 = float(np.finfo(np.float32).eps)
ROOT = Path(__file__).resolve().parents[1]

# (style, patch, position grid, the graph's fixed input side or None, input sides tested): DINOv2's
# export at a downscaled grid (6 -> 4 patches, as 37 -> 16), with a remainder the Conv drops (30 px)
# and upscaled (6 -> 8); DINO's at its one size.
TINY = {"dinov2": (7, 6, None, (28, 30, 56)), "dino": (8, 4, 32, (32,))}


def _tiny(tmp_path, style):
    patch, grid, size, _ = TINY[style]
    path = tmp_path / f"tiny-{style}.onnx"
    return path, write_tiny_vit(path, style, patch=patch, pos_grid=grid, size=size)


def _blob(size, n=3):
    return np.stack([preprocess(examiner(i, ("base", "dim-warm", "other-clothes")[i % 3]), size) for i in range(n)])


def _onnxruntime(path, blob, output=None):
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return session.run([output] if output else None, {"pixels": blob})[0]


def _tiny_bound(tokens, w, sides):
    """The project's float32 bound of a ViT's output (``tolerance.vit_bound``: the probabilistic
    bound of Higham and Mary, lam sqrt(K) eps32 times the image's largest |token|, K the roundings
    on the path from input to output: depth (3 width + head width + T + mlp)) for the tiny shape."""
    width = w["conv"].shape[0]
    return vit_bound(tokens, depth=len(w["blocks"]), width=width, head_dim=width // w["heads"],
                     mlp=w["blocks"][0]["fc1"]["kernel"].shape[1], sides=sides)


# ------------------------------------------------------------------------------------------------
# The graph reader


@pytest.mark.parametrize("style", list(TINY))
def test_read_vit_recovers_the_graphs_shape_and_weights(tmp_path, style):
    path, w = _tiny(tmp_path, style)
    spec, params = read_vit(path)
    d = 32 // 2
    assert (spec.patch, spec.width, spec.depth, spec.heads, spec.mlp, spec.pos_grid) == (TINY[style][0], 32, 2, 2, 64, TINY[style][1])
    assert spec.eps == float(np.float32(1e-6)) and spec.gelu == ("tanh" if style == "dino" else "erf")
    assert spec.layer_scale == (style == "dinov2") and spec.output == "tokens"
    assert spec.resize == (None if style == "dino" else ("cubic", "half_pixel", -0.75, 0))
    # the scale, d^-1/2, is stored as one float32 (DINO) or two of d^-1/4 (DINOv2): <= 2 roundings of eps32 / 2
    assert abs(spec.scale - d**-0.5) <= EPS32 * d**-0.5
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731 - the builder's float64 weights as the file stores them
    np.testing.assert_array_equal(params["patch"]["kernel"], f32(w["conv"]).reshape(32, -1).T)
    np.testing.assert_array_equal(params["pos_patch"], f32(w["pos_patch"][0]))
    np.testing.assert_array_equal(params["cls"], f32(w["cls"]).ravel())
    for i, b in enumerate(w["blocks"]):
        got = params[f"block_{i}"]
        for ours, theirs in (("query", "q"), ("key", "k"), ("value", "v"), ("proj", "proj"), ("fc1", "fc1"), ("fc2", "fc2")):
            np.testing.assert_array_equal(got[ours]["kernel"], f32(b[theirs]["kernel"]))
            np.testing.assert_array_equal(got[ours]["bias"], f32(b[theirs]["bias"]))
        assert ("ls1" in got) == (style == "dinov2")


def test_read_vit_takes_the_cls_row_output(tmp_path):
    path, _ = _tiny(tmp_path, "dino")
    cls_output = onnx.load(str(path)).graph.output[1].name
    spec, _ = read_vit(path, cls_output)
    assert spec.output == "cls"
    blob = _blob(32)
    got = JaxViT(path, cls_output, batch_size=4)(blob)
    want = _onnxruntime(path, blob, cls_output)
    assert got.shape == (3, 32)
    assert np.all(np.abs(got - want).max(1) <= _tiny_bound(want[:, None], _tiny(tmp_path, "dino")[1], 2))


# ------------------------------------------------------------------------------------------------
# The tiny ViTs: JAX and onnxruntime against float64


@pytest.mark.parametrize("style,size", [(s, n) for s, t in TINY.items() for n in t[3]])
def test_tiny_vit_equals_onnxruntime_and_float64(tmp_path, style, size):
    """Both float32 runs lie within the derived bound of the float64 reference (one side rounds), and
    of each other (both round); a change of 1e-3 in one LayerNorm weight moves the output past it."""
    path, w = _tiny(tmp_path, style)
    blob = _blob(size)
    spec, params = read_vit(path)
    want = reference(w, blob, lambda n_in, n_out: resize_matrix(n_in, n_out, spec.resize or ("cubic", "half_pixel", -0.75, 0)))
    theirs = _onnxruntime(path, blob)
    ours = np.asarray(tokens_fn(spec)(params, blob))
    assert ours.shape == theirs.shape == want.shape == (3, 1 + (size // spec.patch) ** 2, 32)
    one, two = _tiny_bound(want, w, 1), _tiny_bound(want, w, 2)
    err = {name: np.abs(x - want).max(axis=(1, 2)) for name, x in (("onnxruntime", theirs), ("jax", ours))}
    err["jax-onnxruntime"] = np.abs(ours - theirs).max(axis=(1, 2))
    print(f"\n{style} {size} px: max |error| / bound: " + ", ".join(
        f"{k} {float((e / (two if '-' in k else one)).max()):.3f}" for k, e in err.items()))
    assert np.all(err["onnxruntime"] <= one) and np.all(err["jax"] <= one) and np.all(err["jax-onnxruntime"] <= two)
    changed = {**params, "norm": {**params["norm"], "scale": params["norm"]["scale"] * np.float32(1 + 1e-3)}}
    moved = np.abs(np.asarray(tokens_fn(spec)(changed, blob)) - theirs).max(axis=(1, 2))
    assert np.all(moved > two), (moved, two)


def _head_bound(tokens, token_bound, relative):
    """How far one head of two token sets within ``token_bound`` of each other may differ: a cell
    averages patch tokens (it moves by at most their bound; less the image's mean, twice that),
    and each side's float32 average of P patches rounds by at most eps32 (P + 2) max |token|."""
    patches = tokens.shape[1] - 1
    rounding = EPS32 * (patches + 2) * np.abs(tokens).max(axis=(1, 2))
    return (2 if relative else 1) * token_bound + 2 * rounding


def test_tiny_vit_through_the_extractor_gives_the_onnx_heads(tmp_path):
    path, w = _tiny(tmp_path, "dinov2")
    images = [examiner(i, "base") for i in range(3)]
    onnx_ex = load_extractor(str(path), input_size=28, batch_size=2)
    jax_ex = load_extractor(str(path), input_size=28, batch_size=2, backend="jax")
    tokens = onnx_ex.tokens(images)
    bound = _tiny_bound(tokens, w, 2)
    assert np.all(np.abs(jax_ex.tokens(images) - tokens).max(axis=(1, 2)) <= bound)
    got, want = (ex.heads(images, [0, 2, (2, True)]) for ex in (jax_ex, onnx_ex))
    for spec in want:
        relative = isinstance(spec, tuple)
        assert np.all(np.abs(got[spec] - want[spec]).max(1) <= _head_bound(tokens, bound, relative)), spec
    assert jax_ex.images_run == 6 and jax_ex.describe()["backend"] == "jax"


def test_tiny_vit_in_bfloat16_keeps_the_direction(tmp_path):
    path, w = _tiny(tmp_path, "dinov2")
    spec, params = read_vit(path)
    blob = _blob(28)
    want = _onnxruntime(path, blob)
    got = np.asarray(tokens_fn(spec, "bfloat16")(params, blob))
    for pool, rel in ((0, False), (2, False), (2, True)):
        a, b = head(got, pool, rel), head(want, pool, rel)
        cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
        print(f"\ntiny bfloat16 head {pool}{' relative' if rel else ''}: worst cosine {cos.min():.6f}")
        assert cos.min() >= 0.999


# ------------------------------------------------------------------------------------------------
# DINOv2-S/14, the default F


DINO_IMAGES = [(0, "base"), (3, "dim-warm"), (5, "other-clothes"), (6, "bright-cool-side")]
HEADS = [0, 2, 4, (4, True)]


@pytest.fixture(scope="module")
def dinov2():
    """The default F under onnxruntime, its heads on four examiner images, and the images."""
    images = [examiner(p, a) for p, a in DINO_IMAGES]
    ex = load_extractor("dinov2-s14", batch_size=4)
    return ex, images, ex.heads(images, HEADS)


def _relative(got, want):
    """Per image, max |difference| over the largest |feature| of the reference."""
    return np.abs(got - want).max(1) / np.abs(want).max(1)


def test_dinov2_in_jax_float32_equals_onnxruntime(dinov2):
    """The issue's requirement, 1e-4 of the largest feature, for the CLS and pooled heads."""
    ex, images, want = dinov2
    jax_ex = load_extractor("dinov2-s14", batch_size=4, backend="jax")
    assert jax_ex.identity != ex.identity and jax_ex.sha256 == ex.sha256
    got = jax_ex.heads(images, HEADS)
    worst = {spec: float(_relative(got[spec], want[spec]).max()) for spec in HEADS}
    print("\nDINOv2-S/14 float32, JAX vs onnxruntime, worst max|diff| / max|feature|: "
          + ", ".join(f"{k}: {v:.2e}" for k, v in worst.items()))
    assert max(worst.values()) <= 1e-4, worst


def test_dinov2_in_jax_bfloat16_keeps_the_direction(dinov2):
    ex, images, want = dinov2
    got = load_extractor("dinov2-s14", batch_size=4, backend="jax", dtype="bfloat16").heads(images, HEADS)
    worst = {}
    for spec in HEADS:
        a, b = got[spec], want[spec]
        worst[spec] = float(((a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)).min())
    print("\nDINOv2-S/14 bfloat16, JAX vs onnxruntime float32, worst cosine: "
          + ", ".join(f"{k}: {v:.6f}" for k, v in worst.items()))
    assert min(worst.values()) >= 0.999, worst


def test_the_onnx_backend_keeps_its_cache_names(dinov2):
    """The identity under onnxruntime hashes the same facts as before the backend existed, so the
    feature and pool caches already on disk are found; another backend or dtype names others."""
    ex = dinov2[0]
    facts = {"model_sha256": ex.sha256, "output": ex.output_name, "input_size": ex.input_size, "pool": 0,
             "relative": False, "colour": "bgr", "preprocessing": PREPROCESSING}
    assert ex.identity == hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest()[:32]
    with pytest.raises(InputError, match="dtype bfloat16: onnxruntime runs float32"):
        load_extractor("dinov2-s14", dtype="bfloat16")
    with pytest.raises(InputError, match="backend: expected one of onnx, jax, got 'torch'"):
        load_extractor("dinov2-s14", backend="torch")


# ------------------------------------------------------------------------------------------------
# Preprocessing in JAX


@pytest.mark.parametrize("shape", [(240, 320), (320, 240), (224, 224), (481, 333), (50, 500), (1, 1)])
def test_preprocessing_in_jax_equals_the_host_bit_for_bit(shape):
    import jax

    images = np.random.default_rng(sum(shape)).integers(0, 256, (2,) + shape + (3,), dtype=np.uint8)
    run = jax.jit(preprocess_batch, static_argnums=(1, 2))
    for rgb in (False, True):
        np.testing.assert_array_equal(np.asarray(run(images, 224, rgb)), np.stack([preprocess(i, 224, rgb) for i in images]))


# ------------------------------------------------------------------------------------------------
# No accelerator; bad input


def test_no_accelerator_is_said_once(tmp_path, caplog):
    path, _ = _tiny(tmp_path, "dino")
    jax_vit._said_cpu.clear()
    with caplog.at_level(logging.WARNING, logger="oneshot.extractor"):
        for _ in range(2):
            assert JaxViT(path).device.platform == "cpu"
    said = [r.getMessage() for r in caplog.records if "running on the CPU" in r.getMessage()]
    assert len(said) == 1, said


def test_a_platform_that_cannot_start_falls_back_to_the_cpu(tmp_path):
    """JAX_PLATFORMS names a GPU this machine lacks: the features come from the CPU, said in one line."""
    path, _ = _tiny(tmp_path, "dino")
    code = ("import numpy as np; from oneshot.extractor import load_extractor; "
            f"ex = load_extractor({str(path)!r}, backend='jax'); "
            "print(ex([np.zeros((40, 40, 3), np.uint8)]).shape, ex.jax.device.platform)")
    env = {**os.environ, "JAX_PLATFORMS": "cuda", "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["(1,", "32)", "cpu"], run.stdout
    said = [line for line in run.stderr.splitlines() if "running on the CPU" in line]
    assert len(said) == 1, run.stderr


def _edited(src: Path, dst: Path, edit) -> Path:
    model = onnx.load(str(src))
    edit(model.graph)
    onnx.save(model, str(dst))
    return dst


def _node(graph, op_type):
    return next(n for n in graph.node if n.op_type == op_type)


def test_a_graph_that_is_not_a_vit_names_what_is_missing(tmp_path):
    path, _ = _tiny(tmp_path, "dinov2")
    not_vit = tmp_path / "not_vit.onnx"
    _tiny_vit(not_vit)  # an image model (Conv -> tokens) whose CLS is the mean patch token: no blocks
    with pytest.raises(InputError, match=rf"{not_vit}: not a ViT .*CLS token: tensor '[^']+' is computed, expected a stored weight"):
        load_extractor(str(not_vit), backend="jax")

    def no_erf(graph):
        _node(graph, "Erf").op_type = "Relu"
    relu = _edited(path, tmp_path / "relu.onnx", no_erf)
    with pytest.raises(InputError, match=r"block 0 MLP: op Relu '\w+' between fc1 and fc2, expected a GELU"):
        read_vit(relu)

    def overlapping(graph):
        conv = _node(graph, "Conv")
        del conv.attribute[:]
        conv.attribute.extend([onnx.helper.make_attribute("kernel_shape", [7, 7]), onnx.helper.make_attribute("strides", [4, 4])])
    with pytest.raises(InputError, match=r"patch embedding Conv .*kernel 7x7, strides \[4, 4\]"):
        read_vit(_edited(path, tmp_path / "overlap.onnx", overlapping))

    def wide_cls(graph):
        t = next(t for t in graph.initializer if list(t.dims) == [1, 1, 32] and t.name in _node(graph, "Expand").input)
        t.CopyFrom(onnx.numpy_helper.from_array(np.zeros((1, 1, 48), np.float32), t.name))
    with pytest.raises(InputError, match=r"CLS token: tensor '\w+' has shape \[1, 1, 48\], expected 1x1x32"):
        read_vit(_edited(path, tmp_path / "wide.onnx", wide_cls))
    with pytest.raises(InputError, match="not a readable ONNX model"):
        bad = tmp_path / "bad.onnx"
        bad.write_bytes(b"not onnx")
        read_vit(bad)


# ------------------------------------------------------------------------------------------------
# The commands that run F


def test_features_command_runs_the_jax_backend(tmp_path, capsys):
    from oneshot.io import write_png
    from scripts.cli import main

    path, w = _tiny(tmp_path, "dinov2")
    files = [str(write_png(tmp_path / f"im{i}.png", examiner(i, "base"))) for i in range(2)]
    common = [*files, "--extractor", str(path), "--input-size", "28", "--pool", "2", "--no-cache"]
    for backend in ("onnx", "jax"):
        assert main(["features", *common, "--backend", backend, "--out", str(tmp_path / f"{backend}.npz")]) == 0
    with np.load(tmp_path / "onnx.npz") as a, np.load(tmp_path / "jax.npz") as b:
        assert str(a["extractor"]) != str(b["extractor"])  # cached apart
        tokens = load_extractor(str(path), input_size=28).tokens([examiner(i, "base") for i in range(2)])
        assert np.all(np.abs(a["features"] - b["features"]).max(1) <= _head_bound(tokens, _tiny_bound(tokens, w, 2), False))
    capsys.readouterr()
    assert main(["features", *common, "--dtype", "bfloat16"]) == 2
    assert capsys.readouterr().err.strip() == ("oneshot features: error: dtype bfloat16: onnxruntime runs float32; "
                                               "bfloat16 needs backend jax")


def test_the_benchmark_s_runs_keep_their_digests_and_pass_the_backend_on():
    import dataclasses

    from eval.benchmark import BenchmarkSpec, DemoSpec
    from eval.protocol import ProtocolConfig
    from scripts.cmd_trials import TrialsConfig

    spec = BenchmarkSpec()
    assert "backend" not in spec.to_json() and "dtype" not in spec.to_json()
    jax_spec = dataclasses.replace(spec, backend="jax", dtype="bfloat16")
    assert jax_spec.to_json()["backend"] == "jax" and jax_spec.digest() != spec.digest()
    assert "quantize" not in spec.to_json()  # the digests of float32 runs stay theirs
    int8 = dataclasses.replace(spec, quantize="int8").validate()
    assert int8.to_json()["quantize"] == "int8" and int8.digest() not in (spec.digest(), jax_spec.digest())
    with pytest.raises(InputError, match="quantize = 'int8' with backend = 'jax'; expected backend 'onnx'"):
        dataclasses.replace(jax_spec, quantize="int8").validate()
    assert TrialsConfig(backend="jax").demo_config() == dataclasses.replace(DemoSpec(), backend="jax")
    assert ProtocolConfig().backend == "onnx"


def test_the_benchmark_script_times_the_jax_twin(tmp_path):
    from scripts import bench_extractor

    path, _ = _tiny(tmp_path, "dino")
    out = tmp_path / "bench.json"
    argv = ["--model", str(path), "--images", "3", "--repeats", "1", "--batch-sizes", "1", "--jax",
            "--jax-batch-sizes", "2,4", "--float32-max-batch", "2", "--matmul-size", "64", "--target-s", "0.01",
            "--out", str(out)]
    assert bench_extractor.main(argv) == 0
    data = json.loads(out.read_text())
    rows = {(r["config"].split()[0], r["dtype"], r["batch"]): r for r in data["jax_rows"]}
    # float32 only up to --float32-max-batch; the accuracy pass (3 images through the batch-2 function) shared
    assert set(rows) == {("onnxruntime", "float32", 2), ("onnxruntime", "float32", 4), ("jax", "float32", 2),
                         ("jax", "bfloat16", 2), ("jax", "bfloat16", 4)}
    assert rows["jax", "float32", 2]["accuracy"] <= 1e-4
    assert rows["jax", "bfloat16", 2]["accuracy"] == rows["jax", "bfloat16", 4]["accuracy"] >= 0.999
    assert data["jax"]["gflop_per_image"] == read_vit(path)[0].flops(32) / 1e9
    assert data["jax"]["attention"] == {"float32": "xla", "bfloat16": "xla"}  # auto, on the CPU
    assert set(data["jax"]["matmul_tflop_s"]) == {"float32", "bfloat16", "bfloat16 (bfloat16 result)"}
    assert all(r["images_per_s"] > 0 and r["compile_s"] > 0 for k, r in rows.items() if k[0] == "jax")


def test_attention_auto_takes_cudnn_only_for_bfloat16_on_an_nvidia_gpu():
    from types import SimpleNamespace

    from oneshot.extractor.jax_vit import resolve_attention

    gpu = SimpleNamespace(platform="gpu", compute_capability="9.0")
    assert resolve_attention("auto", "bfloat16", gpu) == "cudnn"
    assert resolve_attention("auto", "float32", gpu) == "xla"
    assert resolve_attention("auto", "bfloat16", SimpleNamespace(platform="gpu", compute_capability="7.5")) == "xla"
    assert resolve_attention("auto", "bfloat16", SimpleNamespace(platform="cpu")) == "xla"
    assert resolve_attention("xla", "bfloat16", gpu) == "xla"
    with pytest.raises(InputError, match="cuDNN's fused attention takes bfloat16"):
        resolve_attention("cudnn", "float32", gpu)
    with pytest.raises(InputError, match="attention 'flash': expected one of auto, xla, cudnn"):
        resolve_attention("flash", "bfloat16")


def test_f_compiles_ahead_while_the_caller_works_and_its_first_batch_compiles_nothing(tmp_path):
    """``load_extractor(backend="jax")`` starts F's compilation in a background thread
    (``JaxViT.compile_ahead``); the first batch waits for it and compiles no program of its own, and
    its features equal those of a network compiled at its first call."""
    from oneshot.compilation import CompileCounter

    path = tmp_path / "vit.onnx"
    write_tiny_vit(path, "dinov2", patch=14, width=32, depth=2, heads=2, mlp=64, pos_grid=16)
    images = list(np.random.default_rng(0).integers(0, 256, (3, 240, 320, 3), dtype=np.uint8))
    with CompileCounter() as ahead:
        ex = load_extractor(str(path), backend="jax", pool=2, relative=True, batch_size=4)
        ex.jax._ahead.join()  # the thread's own program, for the count below
    with CompileCounter() as first:
        got = ex(images)
    assert ahead.requested >= 1 and first.requested == 0, (ahead.describe(), first.describe())
    plain = JaxViT(path, dtype="float32", batch_size=4)  # compiled at its first call
    want = head(plain(np.stack([preprocess(i, ex.input_size) for i in images])), 2, True)
    np.testing.assert_array_equal(got, want)
