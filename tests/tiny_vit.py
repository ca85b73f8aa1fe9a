"""Small random ViTs written as ONNX node by node, in the two shapes F meets, and their float64 reference.

- ``style="dinov2"``: as Hugging Face exports DINOv2 (the project's default F): separate query, key and
  value MatMuls split into heads by a Reshape whose shape is computed from the tensor's own, the
  scale 1/sqrt(d) applied as d^-1/4 to both query and key, LayerNorm spelled out op by op (eps
  1e-6), LayerScale, exact (Erf) GELU, and a position grid of another size bicubically resized to
  the input's patch grid (sizes computed from the input, so one file runs at several sizes).
- ``style="dino"``: as ``torch.onnx`` exports DINO's own code (the paper's ViT-S/8): one fused (D, 3D)
  qkv MatMul split by Reshape, Transpose and Gather, the scale multiplied into the logits, the
  ``LayerNormalization`` op, no LayerScale, the tanh GELU, and a position table of one input size
  added as stored; a second output gives the CLS row.

``reference`` runs the same weights in float64 NumPy, written from the formulas, not from the port.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnx.helper as oh

F32, I64 = onnx.TensorProto.FLOAT, onnx.TensorProto.INT64


class _Builder:
    def __init__(self):
        self.nodes, self.inits, self.count = [], [], 0

    def tensor(self, value, name=None, dtype=np.float32) -> str:
        a = np.asarray(value, dtype)
        self.count += 1
        name = name or f"c{self.count}"
        self.inits.append(onnx.numpy_helper.from_array(a, name))
        return name

    def op(self, op_type, *inputs, n_out=1, **attrs):
        self.count += 1
        outs = [f"{op_type.lower()}{self.count}_{i}" for i in range(n_out)]
        self.nodes.append(oh.make_node(op_type, list(inputs), outs, name=f"{op_type}_{self.count}", **attrs))
        return outs[0] if n_out == 1 else outs

    def layer_norm(self, x, w, style):
        if style == "dino":
            return self.op("LayerNormalization", x, self.tensor(w["scale"]), self.tensor(w["bias"]), epsilon=1e-6, axis=-1)
        mean = self.op("ReduceMean", x, axes=[-1])
        c = self.op("Sub", x, mean)
        var = self.op("ReduceMean", self.op("Pow", c, self.tensor(2.0)), axes=[-1])
        norm = self.op("Div", c, self.op("Sqrt", self.op("Add", var, self.tensor(1e-6))))
        return self.op("Add", self.op("Mul", norm, self.tensor(w["scale"])), self.tensor(w["bias"]))

    def dense(self, x, w):
        return self.op("Add", self.tensor(w["bias"]), self.op("MatMul", x, self.tensor(w["kernel"])))


def _weights(rng, size, patch, width, depth, mlp, pos_grid, layer_scale):
    def dense(n_in, n_out):
        return {"kernel": rng.standard_normal((n_in, n_out)) / np.sqrt(n_in), "bias": 0.1 * rng.standard_normal(n_out)}

    def norm():
        return {"scale": 1 + 0.2 * rng.standard_normal(width), "bias": 0.1 * rng.standard_normal(width)}

    w = {"conv": rng.standard_normal((width, 3, patch, patch)) / np.sqrt(3 * patch * patch),
         "conv_bias": 0.1 * rng.standard_normal(width), "cls": 0.5 * rng.standard_normal((1, 1, width)),
         "pos_cls": 0.5 * rng.standard_normal((1, 1, width)),
         "pos_patch": 0.5 * rng.standard_normal((1, pos_grid * pos_grid, width)), "norm": norm(), "blocks": []}
    for _ in range(depth):
        b = {"norm1": norm(), "q": dense(width, width), "k": dense(width, width), "v": dense(width, width),
             "proj": dense(width, width), "norm2": norm(), "fc1": dense(width, mlp), "fc2": dense(mlp, width)}
        if layer_scale:
            b.update(ls1=0.5 + rng.random(width), ls2=0.5 + rng.random(width))
        w["blocks"].append(b)
    return w


def _attention_dinov2(bld, h, b, heads, d):
    parts = {}
    for name, perm in (("k", [0, 2, 3, 1]), ("v", [0, 2, 1, 3]), ("q", [0, 2, 1, 3])):  # HF's order: key first
        y = bld.dense(h, b[name])
        shape = bld.op("Shape", y)
        dims = [bld.op("Unsqueeze", bld.op("Gather", shape, bld.tensor(i, dtype=np.int64), axis=0), bld.tensor([0], dtype=np.int64))
                for i in (0, 1)]
        split = bld.op("Concat", *dims, bld.tensor([heads], dtype=np.int64), bld.tensor([d], dtype=np.int64), axis=0)
        parts[name] = bld.op("Transpose", bld.op("Reshape", y, split), perm=perm)
    root = bld.tensor(d ** -0.25)
    scores = bld.op("MatMul", bld.op("Mul", parts["q"], root), bld.op("Mul", parts["k"], root))
    return bld.op("MatMul", bld.op("Softmax", scores, axis=-1), parts["v"])


def _attention_dino(bld, h, b, heads, d):
    qkv = {"kernel": np.concatenate([b[n]["kernel"] for n in "qkv"], 1), "bias": np.concatenate([b[n]["bias"] for n in "qkv"])}
    y = bld.op("Reshape", bld.dense(h, qkv), bld.tensor([0, 0, 3, heads, d], dtype=np.int64))
    y = bld.op("Transpose", y, perm=[2, 0, 3, 1, 4])
    q, k, v = (bld.op("Gather", y, bld.tensor(i, dtype=np.int64), axis=0) for i in range(3))
    scores = bld.op("Mul", bld.op("MatMul", q, bld.op("Transpose", k, perm=[0, 1, 3, 2])), bld.tensor(d ** -0.5))
    return bld.op("MatMul", bld.op("Softmax", scores, axis=-1), v)


def _gelu(bld, a, style):
    if style == "dino":  # 0.5 a (1 + tanh(sqrt(2/pi) (a + 0.044715 a^3)))
        inner = bld.op("Add", a, bld.op("Mul", bld.op("Pow", a, bld.tensor(3.0)), bld.tensor(0.044715)))
        t = bld.op("Tanh", bld.op("Mul", inner, bld.tensor(np.sqrt(2 / np.pi))))
        return bld.op("Mul", bld.op("Mul", a, bld.op("Add", t, bld.tensor(1.0))), bld.tensor(0.5))
    e = bld.op("Erf", bld.op("Div", a, bld.tensor(np.sqrt(2.0))))
    return bld.op("Mul", bld.op("Mul", a, bld.op("Add", e, bld.tensor(1.0))), bld.tensor(0.5))


def _block(bld, x, b, heads, width, style):
    h = bld.layer_norm(x, b["norm1"], style)
    attend = _attention_dino if style == "dino" else _attention_dinov2
    o = bld.op("Transpose", attend(bld, h, b, heads, width // heads), perm=[0, 2, 1, 3])
    a = bld.dense(bld.op("Reshape", o, bld.tensor([0, 0, width], dtype=np.int64)), b["proj"])
    if "ls1" in b:
        a = bld.op("Mul", a, bld.tensor(b["ls1"]))
    x = bld.op("Add", a, x) if style == "dinov2" else bld.op("Add", x, a)
    h = bld.layer_norm(x, b["norm2"], style)
    m = bld.dense(_gelu(bld, bld.dense(h, b["fc1"]), style), b["fc2"])
    if "ls2" in b:
        m = bld.op("Mul", m, bld.tensor(b["ls2"]))
    return bld.op("Add", m, x) if style == "dinov2" else bld.op("Add", x, m)


def _embed(bld, w, patch, width, pos_grid, style):
    """Tokens [B, 1 + g*g, D]: the patch Conv, the CLS token in front, the position embedding added."""
    i64 = dict(dtype=np.int64)
    c = bld.op("Conv", "pixels", bld.tensor(w["conv"]), bld.tensor(w["conv_bias"]), kernel_shape=[patch, patch],
               strides=[patch, patch])
    if style == "dinov2":
        flat = bld.op("Concat", bld.op("Slice", bld.op("Shape", c), bld.tensor([0], **i64), bld.tensor([2], **i64),
                                       bld.tensor([0], **i64)), bld.tensor([-1], **i64), axis=0)
    else:
        flat = bld.tensor([0, width, -1], **i64)
    tokens = bld.op("Transpose", bld.op("Reshape", c, flat), perm=[0, 2, 1])
    shape = bld.op("Shape", "pixels")
    batch = bld.op("Unsqueeze", bld.op("Gather", shape, bld.tensor(0, **i64), axis=0), bld.tensor([0], **i64))
    expand = bld.op("Concat", batch, bld.tensor([1, 1], **i64), axis=0)
    x = bld.op("Concat", bld.op("Expand", bld.tensor(w["cls"]), expand), tokens, axis=1)
    if style == "dino":
        return bld.op("Add", x, bld.tensor(np.concatenate([w["pos_cls"], w["pos_patch"]], 1)))
    grid = bld.op("Reshape", bld.tensor(w["pos_patch"]), bld.tensor([1, pos_grid, pos_grid, width], **i64))
    hw = bld.op("Div", bld.op("Slice", shape, bld.tensor([2], **i64), bld.tensor([4], **i64), bld.tensor([0], **i64)),
                bld.tensor([patch], **i64))
    sizes = bld.op("Concat", bld.tensor([1, width], **i64), hw, axis=0)
    resized = bld.op("Resize", bld.op("Transpose", grid, perm=[0, 3, 1, 2]), "", "", sizes, mode="cubic",
                     coordinate_transformation_mode="half_pixel", cubic_coeff_a=-0.75, nearest_mode="floor")
    pos = bld.op("Reshape", bld.op("Transpose", resized, perm=[0, 2, 3, 1]), bld.tensor([1, -1, width], **i64))
    return bld.op("Add", x, bld.op("Concat", bld.tensor(w["pos_cls"]), pos, axis=1))


def write_tiny_vit(path: Path, style: str = "dinov2", patch: int = 7, width: int = 32, depth: int = 2,
                   heads: int = 2, mlp: int = 64, pos_grid: int = 6, size: int | None = None, seed: int = 0) -> dict:
    """Write a random ViT as ONNX; return its weights (float64) for ``reference``.

    ``size`` fixes the graph's input side (the "dino" style's stored position table is for
    ``pos_grid`` patches, so it takes pos_grid x patch pixels); None leaves it symbolic.
    """
    rng = np.random.default_rng(seed)
    w = _weights(rng, size, patch, width, depth, mlp, pos_grid, layer_scale=style == "dinov2")
    bld = _Builder()
    x = _embed(bld, w, patch, width, pos_grid, style)
    for b in w["blocks"]:
        x = _block(bld, x, b, heads, width, style)
    tokens = bld.layer_norm(x, w["norm"], style)
    side = size or "S"
    outputs = [oh.make_tensor_value_info(tokens, F32, ["N", "T", width])]
    if style == "dino":
        outputs.append(oh.make_tensor_value_info(bld.op("Gather", tokens, bld.tensor(0, dtype=np.int64), axis=1), F32, ["N", width]))
    graph = oh.make_graph(bld.nodes, f"tiny-{style}", [oh.make_tensor_value_info("pixels", F32, ["N", 3, side, side])],
                          outputs, bld.inits)
    model = oh.make_model(graph, opset_imports=[oh.make_opsetid("", 17 if style == "dino" else 14)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    w.update(style=style, patch=patch, heads=heads, pos_grid=pos_grid)
    return w


def _ln(x, p):
    c = x - x.mean(-1, keepdims=True)
    return c / np.sqrt((c * c).mean(-1, keepdims=True) + 1e-6) * p["scale"] + p["bias"]


def _gelu64(a, style):
    import math

    erf = np.vectorize(math.erf)
    if style == "dino":
        return 0.5 * a * (1 + np.tanh(np.sqrt(2 / np.pi) * (a + 0.044715 * a**3)))
    return 0.5 * a * (1 + erf(a / np.sqrt(2)))


def reference(w: dict, pixels: np.ndarray, resize_matrix) -> np.ndarray:
    """The tiny ViT's tokens (B, T, D) in float64 for (B, 3, S, S) pixels; ``resize_matrix(n_in,
    n_out)`` gives the position grid's bicubic resize weights (the "dinov2" style)."""
    x = np.asarray(pixels, np.float64)
    p, width = w["patch"], w["conv"].shape[0]
    g = x.shape[2] // p
    blocks = x[:, :, : g * p, : g * p].reshape(len(x), 3, g, p, g, p).transpose(0, 2, 4, 1, 3, 5).reshape(len(x), g * g, -1)
    t = blocks @ w["conv"].reshape(width, -1).T + w["conv_bias"]
    grid = w["pos_patch"][0]
    if w["style"] == "dinov2":
        r = resize_matrix(w["pos_grid"], g)
        grid = np.einsum("ai,bj,ijd->abd", r, r, grid.reshape(w["pos_grid"], w["pos_grid"], width)).reshape(g * g, width)
    t = np.concatenate([np.broadcast_to(w["cls"], (len(x), 1, width)), t], 1) + np.concatenate([w["pos_cls"][0], grid])
    heads = w["heads"]
    for b in w["blocks"]:
        h = _ln(t, b["norm1"])
        q, k, v = ((h @ b[n]["kernel"] + b[n]["bias"]).reshape(*h.shape[:2], heads, -1) for n in "qkv")
        s = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
        a = np.exp(s - s.max(-1, keepdims=True))
        o = np.einsum("bhqk,bkhd->bqhd", a / a.sum(-1, keepdims=True), v).reshape(h.shape)
        t = t + (o @ b["proj"]["kernel"] + b["proj"]["bias"]) * b.get("ls1", 1.0)
        h = _gelu64(_ln(t, b["norm2"]) @ b["fc1"]["kernel"] + b["fc1"]["bias"], w["style"])
        t = t + (h @ b["fc2"]["kernel"] + b["fc2"]["bias"]) * b.get("ls2", 1.0)
    return _ln(t, w["norm"])
