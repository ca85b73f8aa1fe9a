"""A DINO-family ViT read out of its ONNX graph: its shape (``ViTSpec``) and its weights by their roles.

The JAX twin of F (``oneshot.extractor.jax_vit``) runs the same network as the ONNX file, so it
takes its weights from the file's initializers. Exporters name them differently (Hugging Face's
DINOv2 keeps ``backbone.encoder.layer.3.norm1.weight`` but leaves its matrices ``onnx::MatMul_1966``;
a ``torch.onnx`` export of DINO's own code gives ``blocks.3.attn.qkv.weight`` or nothing useful), so
each tensor is found by what it does in the graph rather than by its name:

- the patch embedding is the graph's one Conv (stride = kernel = the patch size);
- the CLS token is the (1, 1, D) tensor concatenated in front of the patch tokens, and the position
  embedding is what is added to that sequence: one (1, T, D) tensor, or the CLS and patch parts of
  it, the patch grid resized the way the graph's Resize node does it (DINOv2: bicubic, a = -0.75,
  half-pixel, from its 37 x 37 grid to the input's);
- from there the residual stream is followed block by block: a LayerNorm (the ``LayerNormalization``
  op or its ReduceMean/Sub/Pow/ReduceMean/Add/Sqrt/Div/Mul/Add expansion, whose Add gives eps),
  the query, key and value projections (three MatMuls, or one fused (D, 3D) MatMul as DINO's code
  has), told apart by where they enter the attention (query and key the score product, value the
  weighted sum), the heads from the Reshape that splits them, the logits' scale as the product of
  the scalars multiplied in on the way to the Softmax, the output projection, an optional
  LayerScale (a per-channel Mul before the residual Add), then the MLP and its GELU (Erf: exact,
  Tanh: the tanh form);
- the stream ends in the last LayerNorm; the output read is its tokens or their CLS row.

What does not fit raises ``InputError`` naming the file and the tensor or shape that is missing or
unexpected, before any image is run.

One concept: the ViT as its ONNX graph spells it. The graph helpers and the readers of each role
stay together because each reader is written against the others' outputs (a block starts where the
last residual Add ended, the heads come from the query's path that the attention reader traced).
"""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

import numpy as np

from oneshot.errors import InputError

PASS = {"Reshape", "Transpose", "Flatten", "Squeeze", "Unsqueeze", "Cast", "Identity"}
"""Ops that move values without changing them, walked through when tracing a tensor's role."""


@dataclasses.dataclass(frozen=True)
class ViTSpec:
    """The static shape of a ViT read from an ONNX graph (hashable: a static argument of ``jax.jit``).

    Attributes:
      patch: patch side p in pixels (the Conv's kernel and stride).
      channels: input channels (3).
      width: D, the token width.
      depth: number of blocks.
      heads: attention heads (D / heads each).
      mlp: the MLP's hidden width.
      eps: the LayerNorms' epsilon (one value; the graph's are checked to agree).
      scale: what the attention logits q.k are multiplied by (1/sqrt(D / heads) in DINO).
      gelu: "erf" (exact GELU) or "tanh" (its tanh approximation).
      layer_scale: each residual branch is scaled per channel (DINOv2's LayerScale).
      pos_grid: side of the stored patch position grid.
      resize: how the position grid is resized to the input's patch grid: None (added as stored, the
        graph takes one input size), or (mode, coordinate transformation, cubic coefficient a,
        exclude_outside) of the graph's Resize.
      resize_scale: the Resize's constant scale, or None when it resizes to the patch grid's size.
      output: "tokens" (the last LayerNorm's (T, D) tokens) or "cls" (their row 0).
      input_size: the graph's fixed input side, or None where it takes any size.
    """

    patch: int
    channels: int
    width: int
    depth: int
    heads: int
    mlp: int
    eps: float
    scale: float
    gelu: str
    layer_scale: bool
    pos_grid: int
    resize: tuple | None
    resize_scale: float | None
    output: str
    input_size: int | None = None

    def grid(self, size: int) -> int:
        """Side of the patch grid for a size x size input (the Conv drops a remainder)."""
        return size // self.patch

    def flops(self, size: int) -> int:
        """Floating-point operations (a multiply-add counts 2) of one size x size image: the patch
        embedding, and per block the four D x D projections, the two T x T products over D and the MLP."""
        g = self.grid(size)
        t, d = 1 + g * g, self.width
        block = 2 * t * d * 4 * d + 2 * 2 * t * t * d + 2 * 2 * t * d * self.mlp
        return 2 * g * g * self.channels * self.patch**2 * d + self.depth * block


class _Graph:
    """Producers, consumers and constant values of an ONNX graph, for tracing roles."""

    def __init__(self, model, path: Path):
        from onnx import numpy_helper

        self.path, self.graph = path, model.graph
        self._init = {t.name: t for t in model.graph.initializer}
        self._arrays: dict[str, np.ndarray] = {}
        self.producer, self.consumers = {}, collections.defaultdict(list)
        for node in model.graph.node:
            for name in node.input:
                self.consumers[name].append(node)
            for name in node.output:
                self.producer[name] = node
            if node.op_type == "Constant" and node.attribute and node.attribute[0].name == "value":
                self._arrays[node.output[0]] = numpy_helper.to_array(node.attribute[0].t)
        self._to_array = numpy_helper.to_array

    def fail(self, what: str) -> InputError:
        return InputError(f"{self.path}: not a ViT of the supported (DINO) family: {what}")

    def array(self, name: str) -> np.ndarray | None:
        """The value of a tensor that is a constant (an initializer or a Constant node), else None."""
        if name not in self._arrays and name in self._init:
            self._arrays[name] = self._to_array(self._init[name])
        return self._arrays.get(name)

    def weight(self, name: str, shape: tuple, role: str) -> np.ndarray:
        """A constant tensor of the given shape (None: any size) for ``role``, as float32."""
        a = self.array(name)
        if a is None:
            raise self.fail(f"{role}: tensor {name!r} is computed, expected a stored weight")
        if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
            want = "x".join("?" if s is None else str(s) for s in shape)
            raise self.fail(f"{role}: tensor {name!r} has shape {list(a.shape)}, expected {want}")
        return np.asarray(a, np.float32)

    def scalar(self, name: str) -> float | None:
        a = self.array(name)
        return float(a.reshape(())) if a is not None and a.size == 1 else None

    def attrs(self, node) -> dict:
        import onnx

        return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}

    def one(self, tensor: str, ops: tuple, role: str, passing=frozenset()):
        """The node of one of ``ops`` that consumes ``tensor`` (through ``passing`` ops)."""
        seen, todo = set(), [tensor]
        while todo:
            name = todo.pop()
            for node in self.consumers.get(name, ()):
                if node.op_type in ops:
                    return node
                if node.op_type in passing and node.output[0] not in seen:
                    seen.add(node.output[0])
                    todo.append(node.output[0])
        raise self.fail(f"{role}: no {'/'.join(ops)} node reads {tensor!r}")

    def other(self, node, tensor: str) -> str:
        """The input of a two-input node that is not ``tensor``."""
        rest = [i for i in node.input if i != tensor]
        if len(rest) != 1:
            raise self.fail(f"{node.op_type} node {node.name!r}: expected two inputs, one of them {tensor!r}")
        return rest[0]

    def shape_values(self, name: str) -> list:
        """The entries of a shape tensor that are constants (None where computed at run time)."""
        a = self.array(name)
        if a is not None:
            return [int(v) for v in a.ravel()]
        node = self.producer.get(name)
        if node is not None and node.op_type == "Concat":
            out = []
            for part in node.input:
                out.extend(self.shape_values(part))
            return out
        if node is not None and node.op_type in ("Unsqueeze", "Cast", "Identity"):
            return self.shape_values(node.input[0])
        return [None]


def _parse_layer_norm(g: _Graph, x: str, role: str):
    """(scale, bias, eps, output tensor) of the LayerNorm that reads the residual stream ``x``."""
    node = g.one(x, ("LayerNormalization", "ReduceMean"), role)
    if node.op_type == "LayerNormalization":
        a = g.attrs(node)
        if a.get("axis", -1) not in (-1, 2):
            raise g.fail(f"{role}: LayerNormalization {node.name!r} over axis {a['axis']}, expected the last")
        n = g.array(node.input[1]).size if g.array(node.input[1]) is not None else None
        scale = g.weight(node.input[1], (n,), f"{role} scale")
        bias = g.weight(node.input[2], (n,), f"{role} bias") if len(node.input) > 2 and node.input[2] else np.zeros(n, np.float32)
        return scale, bias, float(a.get("epsilon", 1e-5)), node.output[0]
    sub = g.one(node.output[0], ("Sub",), role)
    var = g.one(g.one(sub.output[0], ("Pow", "Mul"), role).output[0], ("ReduceMean",), role)
    add = g.one(var.output[0], ("Add",), role)
    eps = g.scalar(g.other(add, var.output[0]))
    div = g.one(g.one(add.output[0], ("Sqrt",), role).output[0], ("Div",), role)
    mul = g.one(div.output[0], ("Mul",), role)
    out = g.one(mul.output[0], ("Add",), role)
    if eps is None:
        raise g.fail(f"{role}: the variance's Add {add.name!r} adds no constant eps")
    scale = g.weight(g.other(mul, div.output[0]), (None,), f"{role} scale")
    bias = g.weight(g.other(out, mul.output[0]), scale.shape, f"{role} bias")
    return scale, bias, eps, out.output[0]


def _dense(g: _Graph, x: str, shape: tuple, role: str, node=None):
    """(kernel, bias, output) of a MatMul by a stored (in, out) matrix reading ``x``, with its bias Add."""
    node = node or g.one(x, ("MatMul", "Gemm"), role, PASS)
    kernel = g.weight(node.input[1], shape, f"{role} weight")
    if node.op_type == "Gemm":
        a = g.attrs(node)
        kernel = kernel.T if a.get("transB", 0) else kernel
        bias = g.weight(node.input[2], (kernel.shape[1],), f"{role} bias") if len(node.input) > 2 else None
        return kernel, bias if bias is not None else np.zeros(kernel.shape[1], np.float32), node.output[0]
    after = [c for c in g.consumers.get(node.output[0], ()) if c.op_type == "Add"]
    if len(after) == 1:
        b = g.array(g.other(after[0], node.output[0]))
        if b is not None and b.shape == (kernel.shape[1],):
            return kernel, np.asarray(b, np.float32), after[0].output[0]
    return kernel, np.zeros(kernel.shape[1], np.float32), node.output[0]


def _residual(g: _Graph, branch: str, stream: str, width: int, role: str):
    """(layer scale or None, the new residual stream) where ``branch`` is added back onto ``stream``."""
    node = g.one(branch, ("Mul", "Add"), role)
    gamma = None
    if node.op_type == "Mul":
        gamma = g.weight(g.other(node, branch), (width,), f"{role} LayerScale")
        branch, node = node.output[0], g.one(node.output[0], ("Add",), role)
    if g.other(node, branch) != stream:
        raise g.fail(f"{role}: Add {node.name!r} does not add the branch back onto the residual stream")
    return gamma, node.output[0]


def _trace_to_attention(g: _Graph, tensor: str, role: str) -> list[tuple]:
    """Where a projection's output enters the attention: [(MatMul node, input index, product of the
    scalars multiplied in on the way, part index after a Gather/Split of a fused projection, the
    first Reshape's constant shape entries)]."""
    ends, todo = [], [(tensor, 1.0, None, None)]
    while todo:
        name, factor, part, shape = todo.pop()
        for node in g.consumers.get(name, ()):
            op, outs = node.op_type, [(o, part) for o in node.output[:1]]
            f, s = factor, shape
            if op == "MatMul" and all(g.array(i) is None for i in node.input):
                ends.append((node, list(node.input).index(name), factor, part, shape))
                continue
            if op in ("Mul", "Div"):
                c = g.scalar(g.other(node, name))
                if c is None or (op == "Div" and node.input[0] != name):
                    raise g.fail(f"{role}: {op} {node.name!r} on the way to the attention is not by a constant scalar")
                f = factor * c if op == "Mul" else factor / c
            elif op == "Gather":
                outs = [(node.output[0], int(g.scalar(node.input[1])))]
            elif op == "Split":
                outs = [(o, i) for i, o in enumerate(node.output)]
            elif op == "Reshape":
                s = shape or g.shape_values(node.input[1])
            elif op == "Add" and g.array(g.other(node, name)) is None:
                continue
            elif op not in PASS | {"Add", "Squeeze", "Slice"}:
                continue  # Shape and friends: what reads the tensor's size, not its values
            todo.extend((o, f, p, s) for o, p in outs)
    return ends


def _to_softmax(g: _Graph, node) -> float | None:
    """The product of the scalars between a score MatMul and its Softmax; None if it reaches none."""
    factor, name = 1.0, node.output[0]
    for _ in range(8):
        nxt = [c for c in g.consumers.get(name, ()) if c.op_type in ("Mul", "Div", "Softmax", "Cast")]
        if len(nxt) != 1:
            return None
        if nxt[0].op_type == "Softmax":
            return factor
        if nxt[0].op_type in ("Mul", "Div"):
            c = g.scalar(g.other(nxt[0], name))
            if c is None:
                return None
            factor = factor * c if nxt[0].op_type == "Mul" else factor / c
        name = nxt[0].output[0]
    return None


def _heads(g: _Graph, shape, width: int, fused: bool, role: str) -> int:
    """The head count from the first Reshape on the query's way: [..., heads, head width], or
    [..., 3, heads, head width] where a fused projection is split into q, k, v by it."""
    shape = shape or [None]
    for tail in ([shape[-3:]] if fused else []) + [shape[-2:]]:
        if None not in tail and (len(tail) == 2 or tail[0] == 3) and tail[-1] * tail[-2] == width:
            return int(tail[-2])
    raise g.fail(f"{role}: the Reshape into heads has shape {shape}, expected [..., heads, head width] "
                 f"with heads x head width = {width}")


def _attention(g: _Graph, h: str, width: int, role: str):
    """{query, key, value, proj: {kernel, bias}}, heads, the logits' scale and the context tensor's
    projection output, for the attention that reads the LayerNorm output ``h``."""
    mats = [n for n in g.consumers.get(h, ()) if n.op_type in ("MatMul", "Gemm") and g.array(n.input[1]) is not None]
    fused = len(mats) == 1
    if len(mats) not in (1, 3):
        raise g.fail(f"{role}: {len(mats)} stored-weight MatMuls read the LayerNorm {h!r}, expected 3 "
                     "(query, key, value) or 1 (fused)")
    roles, params, facts = {}, {}, {}
    for node in mats:
        kernel, bias, out = _dense(g, h, (width, 3 * width if fused else width), role, node)
        for mm, index, factor, part, shape in _trace_to_attention(g, out, role):
            softmax = _to_softmax(g, mm)
            name = ("query" if index == 0 else "key") if softmax is not None else ("value" if index == 1 else None)
            if name is None:
                continue
            cols = slice(part * width, (part + 1) * width) if fused else slice(None)
            if fused and part is None:
                raise g.fail(f"{role}: the fused projection reaches the attention without a Gather/Split into q, k, v")
            roles[name] = (factor, softmax, shape)
            params[name] = {"kernel": kernel[:, cols], "bias": bias[cols]}
            if name == "value":
                facts["context"] = mm
    missing = [r for r in ("query", "key", "value") if r not in params]
    if missing:
        raise g.fail(f"{role}: found no {', '.join(missing)} projection entering the attention's MatMuls")
    fv = roles["value"][0]
    params["value"] = {k: v * np.float32(fv) for k, v in params["value"].items()}  # a scalar on v's way: folded
    scale = roles["query"][0] * roles["key"][0] * roles["query"][1]
    heads = _heads(g, roles["query"][2], width, fused, role)
    kernel, bias, out = _dense(g, facts["context"].output[0], (width, width), f"{role} output projection")
    params["proj"] = {"kernel": kernel, "bias": bias}
    return params, heads, float(scale), out


GELU_OPS = {"Div", "Mul", "Add", "Erf", "Pow", "Tanh", "Sigmoid", "Gelu", "Cast", "Sqrt"}


def _mlp(g: _Graph, h: str, width: int, role: str):
    """{fc1, fc2: {kernel, bias}}, the hidden width, the GELU's form and fc2's output."""
    k1, b1, a = _dense(g, h, (width, None), f"{role} fc1")
    seen, todo, fc2 = {}, [a], set()
    while todo:
        for node in g.consumers.get(todo.pop(), ()):
            if node.op_type in ("MatMul", "Gemm") and g.array(node.input[1]) is not None:
                fc2.add(node.name)
                fc2_node = node
            elif node.op_type not in GELU_OPS:
                raise g.fail(f"{role}: op {node.op_type} {node.name!r} between fc1 and fc2, expected a GELU")
            elif node.output[0] not in seen:
                seen[node.output[0]] = node
                todo.append(node.output[0])
    if len(fc2) != 1:
        raise g.fail(f"{role}: {len(fc2)} MatMuls by stored weights after fc1 {a!r}, expected one (fc2)")
    fc2, seen = fc2_node, list(seen.values())
    ops = {n.op_type for n in seen}
    gelu = [n for n in seen if n.op_type == "Gelu"]
    if gelu:
        form = "tanh" if g.attrs(gelu[0]).get("approximate", b"none") in (b"tanh", "tanh") else "erf"
    elif "Erf" in ops:
        form = "erf"
    elif "Tanh" in ops:
        form = "tanh"
    else:
        raise g.fail(f"{role}: activation of ops {sorted(ops)} between fc1 and fc2, expected a GELU (Erf or Tanh)")
    k2, b2, out = _dense(g, a, (k1.shape[1], width), f"{role} fc2", fc2)
    return {"fc1": {"kernel": k1, "bias": b1}, "fc2": {"kernel": k2, "bias": b2}}, k1.shape[1], form, out


def _block(g: _Graph, x: str, width: int, i: int):
    """One block's parameters, its facts (heads, scale, mlp, gelu, eps, layer scale) and the stream after it."""
    role = f"block {i}"
    s1, b1, eps1, h = _parse_layer_norm(g, x, f"{role} norm1")
    attn, heads, scale, a = _attention(g, h, width, f"{role} attention")
    ls1, x = _residual(g, a, x, width, f"{role} attention")
    s2, b2, eps2, h = _parse_layer_norm(g, x, f"{role} norm2")
    mlp, hidden, gelu, m = _mlp(g, h, width, f"{role} MLP")
    ls2, x = _residual(g, m, x, width, f"{role} MLP")
    if (ls1 is None) != (ls2 is None):
        raise g.fail(f"{role}: LayerScale on one residual branch only")
    params = {"norm1": {"scale": s1, "bias": b1}, **attn, "norm2": {"scale": s2, "bias": b2}, **mlp}
    if ls1 is not None:
        params.update(ls1=ls1, ls2=ls2)
    facts = dict(heads=heads, scale=scale, mlp=hidden, gelu=gelu, eps=(eps1, eps2), layer_scale=ls1 is not None)
    return params, facts, x


def _embedding(g: _Graph):
    """The patch Conv's {kernel, bias}, the CLS token, the patch side, channels, width, and the Concat
    of CLS and patch tokens."""
    convs = [n for n in g.graph.node if n.op_type == "Conv"]
    if len(convs) != 1:
        raise g.fail(f"expected one patch-embedding Conv, found {len(convs)}")
    conv = convs[0]
    w = g.weight(conv.input[1], (None, None, None, None), "patch embedding")
    width, channels, p, q = w.shape
    a = g.attrs(conv)
    if p != q or list(a.get("strides", [1, 1])) != [p, p] or any(a.get("pads", [0])) or a.get("group", 1) != 1:
        raise g.fail(f"patch embedding Conv {conv.name!r}: kernel {p}x{q}, strides {a.get('strides')}, "
                     f"pads {a.get('pads')}; expected a square kernel with stride = kernel and no padding")
    bias = g.weight(conv.input[2], (width,), "patch embedding bias") if len(conv.input) > 2 else np.zeros(width, np.float32)
    concat = g.one(conv.output[0], ("Concat",), "patch tokens", PASS)
    if g.attrs(concat).get("axis") not in (1, -2) or len(concat.input) != 2:
        raise g.fail(f"Concat {concat.name!r} after the patch embedding: expected CLS + patches along axis 1")
    name = concat.input[0]
    while name in g.producer and g.producer[name].op_type in ("Expand", "Tile", "Cast", "Identity"):
        name = g.producer[name].input[0]
    cls = g.weight(name, (1, 1, width), "CLS token")
    patch = {"kernel": w.reshape(width, -1).T.copy(), "bias": bias}
    return patch, cls.reshape(width), p, channels, width, concat


def _ancestors(g: _Graph, name: str) -> list:
    """The nodes whose values ``name`` is computed from (not those it only takes a size from)."""
    seen, todo, nodes = set(), [name], []
    while todo:
        node = g.producer.get(todo.pop())
        if node is None or id(node) in seen:
            continue
        seen.add(id(node))
        nodes.append(node)
        if node.op_type != "Shape":
            todo.extend(i for i in node.input if i)
    return nodes


def _position(g: _Graph, concat, width: int):
    """(CLS position (D,), patch positions (G*G, D), G, resize facts, resize scale, the embedding's Add)."""
    add = g.one(concat.output[0], ("Add",), "position embedding")
    name = g.other(add, concat.output[0])
    stored = g.array(name)
    if stored is not None:
        pos = g.weight(name, (1, None, width), "position embedding")
        side = int(round(np.sqrt(pos.shape[1] - 1)))
        if side * side != pos.shape[1] - 1:
            raise g.fail(f"position embedding {name!r} has {pos.shape[1]} rows, expected 1 + a square grid")
        return pos[0, 0], pos[0, 1:], side, None, None, add
    nodes = _ancestors(g, name)
    arrays = {i: g.array(i) for n in nodes for i in n.input if g.array(i) is not None}
    tables = {i: a for i, a in arrays.items() if a.ndim == 3 and a.shape[0] == 1 and a.shape[2] == width}
    one = [i for i, a in tables.items() if a.shape[1] == 1]
    many = [i for i, a in tables.items() if a.shape[1] > 1]
    if len(one) == 1 and len(many) == 1:
        cls_pos, grid = tables[one[0]][0, 0], tables[many[0]][0]
    elif not one and len(many) == 1:
        cls_pos, grid = tables[many[0]][0, 0], tables[many[0]][0, 1:]
    else:
        raise g.fail(f"position embedding: expected a (1, 1+N, {width}) table or (1, 1, {width}) and (1, N, {width}) "
                     f"ones feeding Add {add.name!r}, found {[list(a.shape) for a in tables.values()]}")
    side = int(round(np.sqrt(grid.shape[0])))
    if side * side != grid.shape[0]:
        raise g.fail(f"position embedding: {grid.shape[0]} patch positions, expected a square grid")
    resizes = [n for n in nodes if n.op_type == "Resize"]
    if len(resizes) > 1:
        raise g.fail(f"position embedding: {len(resizes)} Resize nodes, expected at most one")
    resize, scale = (_resize_facts(g, resizes[0]) if resizes else (None, None))
    return np.asarray(cls_pos, np.float32), np.asarray(grid, np.float32), side, resize, scale, add


def _resize_facts(g: _Graph, node):
    a = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs(node).items()}
    mode, coord = a.get("mode", "nearest"), a.get("coordinate_transformation_mode", "half_pixel")
    if mode not in ("cubic", "linear") or coord not in ("half_pixel", "pytorch_half_pixel", "align_corners", "asymmetric"):
        raise g.fail(f"position embedding Resize {node.name!r}: mode {mode!r}, coordinates {coord!r}; expected "
                     "cubic or linear with half_pixel, pytorch_half_pixel, align_corners or asymmetric")
    if a.get("antialias", 0):
        raise g.fail(f"position embedding Resize {node.name!r}: antialias is not supported")
    scale = None
    if len(node.input) < 4 or not node.input[3]:
        scales = g.array(node.input[2]) if len(node.input) > 2 and node.input[2] else None
        if scales is None or scales.size != 4 or scales[2] != scales[3]:
            raise g.fail(f"position embedding Resize {node.name!r}: scales {scales}, expected constant and equal on H and W")
        scale = float(scales[3])
    return (mode, coord, float(a.get("cubic_coeff_a", -0.75)), int(a.get("exclude_outside", 0))), scale


def _reads_weights(g: _Graph, tensor: str) -> bool:
    return any(n.op_type in ("MatMul", "Gemm") and g.array(n.input[1]) is not None for n in g.consumers.get(tensor, ()))


def _output(g: _Graph, name: str, tokens: str) -> str:
    """"tokens" when ``name`` is the last LayerNorm's output, "cls" when it is their row 0."""
    if name == tokens:
        return "tokens"
    node = g.producer.get(name)
    if node is not None and node.op_type == "Gather" and node.input[0] == tokens:
        if g.attrs(node).get("axis", 0) == 1 and g.scalar(node.input[1]) == 0:
            return "cls"
    raise g.fail(f"output {name!r} is neither the last LayerNorm's tokens ({tokens!r}) nor their CLS row")


def read_vit(path: str | Path, output_name: str | None = None) -> tuple[ViTSpec, dict]:
    """The ViT in an ONNX file: its ``ViTSpec`` and its parameters (nested dicts of float32 arrays,
    in the layout of ``oneshot.extractor.jax_vit.ViT``).

    Args:
      path: the ONNX file.
      output_name: the graph output F reads (None: the graph's first output).

    Raises:
      InputError: the file is not a ViT of the supported family; the message names the tensor, node
        or shape that does not fit.
    """
    import onnx

    path = Path(path)
    try:
        model = onnx.load(str(path))
    except Exception as e:
        raise InputError(f"{path}: not a readable ONNX model ({type(e).__name__})") from None
    g = _Graph(model, path)
    inputs = [i for i in model.graph.input if i.name not in g._init]
    if len(inputs) != 1:
        raise g.fail(f"{len(inputs)} graph inputs, expected one image input")
    dims = [d.dim_value if d.HasField("dim_value") else None for d in inputs[0].type.tensor_type.shape.dim]
    patch, cls, p, channels, width, concat = _embedding(g)
    cls_pos, grid, side, resize, resize_scale, add = _position(g, concat, width)
    params, facts, x = {"patch": patch, "cls": cls, "pos_cls": cls_pos, "pos_patch": grid}, [], add.output[0]
    while True:
        scale, bias, eps, h = _parse_layer_norm(g, x, "final norm" if facts else "block 0 norm1")
        if not _reads_weights(g, h):
            break
        params[f"block_{len(facts)}"], fact, x = _block(g, x, width, len(facts))
        facts.append(fact)
    if not facts:
        raise g.fail("no transformer block (LayerNorm -> attention -> MLP) after the position embedding")
    params["norm"] = {"scale": scale, "bias": bias}
    for key in ("heads", "scale", "mlp", "gelu", "layer_scale"):
        odd = [i for i, f in enumerate(facts) if f[key] != facts[0][key]]
        if odd:
            raise g.fail(f"block {odd[0]}: {key} {facts[odd[0]][key]} differs from block 0's {facts[0][key]}")
    epsilons = {e for f in facts for e in f["eps"]} | {eps}
    if len(epsilons) != 1:
        raise g.fail(f"LayerNorm epsilons differ ({sorted(epsilons)}), expected one value")
    out = _output(g, output_name or model.graph.output[0].name, h)
    f0 = facts[0]
    spec = ViTSpec(patch=p, channels=channels, width=width, depth=len(facts), heads=f0["heads"], mlp=f0["mlp"],
                   eps=eps, scale=f0["scale"], gelu=f0["gelu"], layer_scale=f0["layer_scale"], pos_grid=side,
                   resize=resize, resize_scale=resize_scale, output=out,
                   input_size=dims[2] if len(dims) == 4 and dims[2] else None)
    return spec, params
