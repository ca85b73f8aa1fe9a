"""F in JAX: the ONNX file's ViT as a Flax (linen) network, so that the whole loop from pixels to joints
is one jittable, differentiable program that runs wherever JAX runs (the GPU among them, where
onnxruntime's CPU session cannot go).

The network and its weights come from the ONNX file (``oneshot.extractor.onnx_vit.read_vit``); it
returns the same tokens as ``Extractor.tokens`` on the same preprocessed pixels, so the same heads
(CLS, pooled grid, relative) apply. ``vit_tokens(params, pixels, spec, dtype)`` is the pure function
(jit it with ``spec``, ``dtype`` and ``attention`` static, or take ``tokens_fn``); ``JaxViT`` holds
one file's parameters on a device and runs preprocessed blobs in fixed batches (one compilation).

Precision. ``dtype="float32"`` multiplies at full float32 precision (``Precision.HIGHEST``: on a GPU
the default would be TF32, whose 10-bit mantissa is far from onnxruntime) and keeps every tensor in
float32. ``"bfloat16"`` keeps the tensors between operations in bfloat16: the residual stream, the
products' operands and results (each product accumulated in float32 inside, then rounded once),
q, k, v and the attention's output; LayerNorm's statistics, the softmax and GELU are computed in
float32 inside their fused kernels, and the last LayerNorm gives float32 tokens. ViT-S is narrow
(D = 384): much of its time is element-wise passes over stored tensors, so halving their bytes is
what makes it fast. On DINOv2-S/14 (four synthetic examiner images, on the CPU,
``tests/test_extractor_jax.py``) its worst CLS cosine against onnxruntime is 0.99997, the pooled
and relative heads' 0.99994 or more.

Attention. ``"xla"`` spells it out (the (T, T) logits in float32, softmax, product); ``"cudnn"``
is cuDNN's fused (flash) attention through ``jax.nn.dot_product_attention``, which never stores the
logits (bfloat16 only, NVIDIA GPUs); ``"auto"`` (the default) takes cuDNN for bfloat16 on an
NVIDIA GPU of compute capability 8.0 or more and XLA otherwise.

``preprocess_batch`` is the project's preprocessing (``oneshot.extractor.preprocess``: OpenCV's
fixed-point bilinear crop and resize, then ImageNet mean/std) written in JAX for a batch of images of
one size, equal to the host's bit for bit.

One concept: F's ViT in JAX (its network, its precision and attention choices, and the host-side
runner), kept in one file so that the numerics that must equal onnxruntime's are read in one place.
"""

from __future__ import annotations

import functools
import logging
import threading
from pathlib import Path
from typing import Any, Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from oneshot.errors import InputError
from oneshot.extractor.onnx_vit import ViTSpec, read_vit
from oneshot.extractor.preprocess import IMAGENET_MEAN, IMAGENET_STD, _linear_taps

log = logging.getLogger("oneshot.extractor")

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float64": jnp.float64}
"""The network's dtypes. ``float64`` (every tensor, product and sum in float64; needs
``jax.enable_x64``) is for checks, not for F: the gradient from pixels through this port is held
to finite differences in float64 (``tests/test_pixels.py``)."""


def _wide(dtype):
    """The dtype sums, LayerNorms, logits and the GELU are computed in: float64 for a float64
    network, else float32 (for bfloat16 too)."""
    return jnp.float64 if dtype == jnp.float64 else jnp.float32


def _precision(dtype):
    """Full precision for float32 and float64 products (on a GPU float32 would else run as TF32)."""
    return None if dtype == jnp.bfloat16 else lax.Precision.HIGHEST
ATTENTION = ("auto", "xla", "cudnn")


# -- the position grid's resize, as the graph's Resize node computes it --------------------------------

def _source_coordinates(n_in: int, n_out: int, coord: str, scale: float | None) -> np.ndarray:
    """Where output pixels 0..n_out-1 sample the input, in float32 as onnxruntime computes them."""
    f = np.float32
    s = f(scale) if scale is not None else f(n_out) / f(n_in)
    x = np.arange(n_out, dtype=np.float32)
    if coord == "half_pixel" or (coord == "pytorch_half_pixel" and n_out > 1):
        return (x + f(0.5)) / s - f(0.5)
    if coord == "pytorch_half_pixel":
        return np.zeros(n_out, np.float32)
    if coord == "align_corners":
        return x * (f(n_in - 1) / f(n_out - 1)) if n_out > 1 else np.zeros(n_out, np.float32)
    return x / s  # asymmetric


def resize_matrix(n_in: int, n_out: int, resize: tuple, scale: float | None = None) -> np.ndarray:
    """(n_out, n_in) float64 weights of ONNX's 1-d Resize along one axis (cubic: 4 taps with
    coefficient a, edge taps clamped or, with exclude_outside, dropped and the rest renormalised;
    linear: 2 taps, the coordinate clamped into the input)."""
    mode, coord, a, exclude = resize
    x = _source_coordinates(n_in, n_out, coord, scale).astype(np.float64)
    m = np.zeros((n_out, n_in))
    for o, xo in enumerate(x):
        if mode == "linear":
            xo = min(max(xo, 0.0), n_in - 1.0)
            i0 = int(np.floor(xo))
            m[o, i0] += 1.0 - (xo - i0)
            m[o, min(i0 + 1, n_in - 1)] += xo - i0
            continue
        i0 = int(np.floor(xo))
        s = xo - i0
        c = [((a * (s + 1) - 5 * a) * (s + 1) + 8 * a) * (s + 1) - 4 * a,
             ((a + 2) * s - (a + 3)) * s * s + 1,
             ((a + 2) * (1 - s) - (a + 3)) * (1 - s) * (1 - s) + 1,
             ((a * (2 - s) - 5 * a) * (2 - s) + 8 * a) * (2 - s) - 4 * a]
        taps = [i0 - 1 + k for k in range(4)]
        if exclude:
            keep = [0 <= t < n_in for t in taps]
            total = sum(w for w, k in zip(c, keep) if k)
            c = [w / total if k else 0.0 for w, k in zip(c, keep)]
        for t, w in zip(taps, c):
            m[o, min(max(t, 0), n_in - 1)] += w
    return m


# -- the network ------------------------------------------------------------------------------------------

def _dot(x, w, dtype, out=None):
    """x @ w with operands in ``dtype`` and an ``out`` result (default :func:`_wide`; full precision
    for float32 and float64; bfloat16 operands are accumulated in float32 inside the product
    whatever ``out`` is)."""
    out = _wide(dtype) if out is None else out
    return jnp.matmul(x.astype(dtype), w.astype(dtype), precision=_precision(dtype), preferred_element_type=out)


def _dense(x, kernel, bias, dtype):
    """x @ kernel + bias in ``dtype``: float32 at full precision; bfloat16 operands, product and sum
    (the product accumulated in float32, then rounded once to bfloat16 and the bias added)."""
    return _dot(x, kernel, dtype, dtype) + bias.astype(dtype)


def _gelu(x, approximate: bool, dtype):
    """GELU of float32 ``x``: the tanh form where the graph has it; else, for a float32 network,
    ``jax.nn.gelu``'s exact form (0.5 x erfc(-x / sqrt 2)), and for bfloat16 0.5 x (1 + erf(x / sqrt 2))
    through ``lax.erf``, whose rational approximation costs a fraction of erfc's (an exp, a division
    and two polynomials a value): in erfc form this one fused loop took 26% of the bfloat16 ViT's
    time on an H200 at batch 1,024. The two differ by far less than bfloat16's rounding of the result."""
    if approximate or dtype != jnp.bfloat16:
        return jax.nn.gelu(x, approximate=approximate)
    return jnp.float32(0.5) * x * (jnp.float32(1) + lax.erf(x * jnp.float32(np.sqrt(0.5))))


class DenseParams(nn.Module):
    """The kernel (in, out) and bias (out,) of one matrix product, applied by the caller."""

    shape: tuple[int, int]

    @nn.compact
    def __call__(self):
        return (self.param("kernel", nn.initializers.lecun_normal(), self.shape),
                self.param("bias", nn.initializers.zeros, self.shape[1:]))


def _standardise(x, eps: float, dtype):
    """(x - mean) / sqrt(var + eps) over the last axis, computed in float32 (float64 for a float64
    network) whatever the input's dtype, given in ``dtype``: LayerNorm without its affine."""
    wide = _wide(dtype)
    x = x.astype(wide)
    c = x - x.mean(-1, keepdims=True)
    return (c / jnp.sqrt((c * c).mean(-1, keepdims=True) + wide(eps))).astype(dtype)


def _fold_in(scale, shift, kernel, bias):
    """The product after an affine, (n * scale + shift) W + b, as n W' + b': W' = scale W (per input
    row), b' = b + shift W, in the parameters' precision."""
    return scale[:, None] * kernel, bias + jnp.matmul(shift, kernel, precision=lax.Precision.HIGHEST)


class NormParams(nn.Module):
    """A LayerNorm's scale and shift (n,), applied by the caller."""

    width: int

    @nn.compact
    def __call__(self):
        return (self.param("scale", nn.initializers.ones, (self.width,)),
                self.param("bias", nn.initializers.zeros, (self.width,)))


class LayerNorm(nn.Module):
    """LayerNorm over the last axis, as the graph spells it: (x - mean) / sqrt(var + eps), computed in
    float32 whatever the input's dtype, the result given in ``dtype``."""

    eps: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        bias = self.param("bias", nn.initializers.zeros, (x.shape[-1],))
        wide = _wide(self.dtype)
        y = _standardise(x, self.eps, wide) * scale.astype(wide) + bias.astype(wide)
        return y.astype(self.dtype)


class Block(nn.Module):
    """One pre-norm transformer block: x + ls1 * attn(norm1(x)), then + ls2 * mlp(norm2(.)), every
    tensor between the LayerNorms and the residual adds in ``dtype``.

    Computed with every per-channel affine folded into a neighbouring product, inside the program
    and in the parameters' precision (the same network in exact arithmetic, the same parameters
    as the graph's): each LayerNorm's scale and shift into the products that read it (q, k, v; fc1),
    each layer scale into the product before it (proj; fc2). The LayerNorms are then standardisations
    alone and the residual adds have no multiply. With the three q, k, v products (``_attend``) this
    made the bfloat16 network 1.10x faster on an H100 (19,055 -> 20,882 images/s at batch 4,096,
    ``scripts/probe_vit_speed.py``, ``docs/bench/vitspeed_h100_fold.txt``)."""

    spec: ViTSpec
    dtype: Any
    attention: str = "xla"

    def _layer_scale(self, name, kernel, bias):
        """The product before a layer scale with the scale folded in (as it is without one)."""
        if not self.spec.layer_scale:
            return kernel, bias
        ls = self.param(name, nn.initializers.ones, (self.spec.width,))
        return kernel * ls, bias * ls

    def _attend(self, h, scale, shift):
        s, dt = self.spec, self.dtype
        d = s.width
        (wq, bq), (wk, bk), (wv, bv) = (_fold_in(scale, shift, *DenseParams((d, d), name=n)())
                                        for n in ("query", "key", "value"))
        # q, k and v from three products, each straight into the (batch, token, head, feature)
        # layout both attentions read: one (D, 3D) product would need a pass that splits it (9% of
        # the bfloat16 network's time on an H100). Two biases are not added, the same network in
        # exact arithmetic: k's adds q . b_k to every logit of a query, which the softmax cancels;
        # v's adds b_v to every output row (the weights sum to one), which is b_v W_proj after the
        # output product, folded into its bias. This alone: 1.04x on an H100 at batch 4,096 in
        # bfloat16; three products with all three biases were 0.98x.
        del bk
        shape = (*h.shape[:2], s.heads, -1)
        q = _dense(h, wq, bq, dt).reshape(shape)
        k, v = (_dot(h, w, dt, dt).reshape(shape) for w in (wk, wv))
        if self.attention == "cudnn":
            o = jax.nn.dot_product_attention(q, k, v, scale=s.scale, implementation="cudnn")
        else:
            precision = _precision(dt)
            logits = jnp.einsum("bqhd,bkhd->bhqk", q * jnp.asarray(s.scale, dt), k,
                                precision=precision, preferred_element_type=_wide(dt))
            p = jax.nn.softmax(logits, axis=-1)
            o = jnp.einsum("bhqk,bkhd->bqhd", p.astype(dt), v, precision=precision, preferred_element_type=dt)
        kernel, bias = DenseParams((d, d), name="proj")()
        bias = bias + jnp.matmul(bv, kernel, precision=lax.Precision.HIGHEST)
        return _dense(o.reshape(h.shape), *self._layer_scale("ls1", kernel, bias), dt)

    def _mlp(self, h, scale, shift):
        s, dt = self.spec, self.dtype
        k1, b1 = _fold_in(scale, shift, *DenseParams((s.width, s.mlp), name="fc1")())
        k2, b2 = self._layer_scale("ls2", *DenseParams((s.mlp, s.width), name="fc2")())
        g = _gelu(_dense(h, k1, b1, dt).astype(_wide(dt)), s.gelu == "tanh", dt)
        return _dense(g.astype(dt), k2, b2, dt)

    @nn.compact
    def __call__(self, x):
        s, dt = self.spec, self.dtype
        x = x + self._attend(_standardise(x, s.eps, dt), *NormParams(s.width, name="norm1")())
        return x + self._mlp(_standardise(x, s.eps, dt), *NormParams(s.width, name="norm2")())


def patches(pixels, p: int):
    """(B, C, S, S) -> (B, g*g, C*p*p): the patches the stride-p Conv reads, row-major (a remainder of
    S dropped, as the Conv drops it), each flattened in the Conv weight's (C, p, p) order."""
    b, c, s, _ = pixels.shape
    g = s // p
    x = pixels[:, :, : g * p, : g * p].reshape(b, c, g, p, g, p)
    return x.transpose(0, 2, 4, 1, 3, 5).reshape(b, g * g, c * p * p)


class ViT(nn.Module):
    """The ViT of a ``ViTSpec``: patch embedding, CLS token, position embedding (resized as the graph
    does), the blocks and the last LayerNorm. ``__call__(pixels)`` takes (B, C, S, S) float32
    preprocessed pixels and gives (B, T, D) tokens, or (B, D) where the graph's output is the CLS row."""

    spec: ViTSpec
    dtype: Any = jnp.float32
    attention: str = "xla"

    def _position(self, g: int):
        s = self.spec
        cls = self.param("pos_cls", nn.initializers.zeros, (s.width,))
        grid = self.param("pos_patch", nn.initializers.zeros, (s.pos_grid**2, s.width))
        if s.resize is None:
            if g != s.pos_grid:
                raise InputError(f"input of {g * s.patch} px: this graph adds a position embedding for "
                                 f"{s.pos_grid}x{s.pos_grid} patches only ({s.pos_grid * s.patch} px)")
        else:
            r = jnp.asarray(resize_matrix(s.pos_grid, g, s.resize, s.resize_scale), _wide(self.dtype))
            grid = jnp.einsum("ai,bj,ijd->abd", r, r, grid.reshape(s.pos_grid, s.pos_grid, s.width).astype(r.dtype),
                              precision=lax.Precision.HIGHEST).reshape(g * g, s.width)
        return jnp.concatenate([cls[None], grid])

    @nn.compact
    def __call__(self, pixels):
        s = self.spec
        if pixels.ndim != 4 or pixels.shape[1] != s.channels or pixels.shape[2] != pixels.shape[3]:
            raise InputError(f"pixels: shape {pixels.shape}, expected (batch, {s.channels}, S, S)")
        g = s.grid(pixels.shape[2])
        dt = self.dtype
        kernel, bias = DenseParams((s.channels * s.patch**2, s.width), name="patch")()
        x = _dense(patches(pixels.astype(dt), s.patch), kernel, bias, dt).astype(_wide(dt))
        cls = self.param("cls", nn.initializers.zeros, (s.width,)).astype(x.dtype)
        x = jnp.concatenate([jnp.broadcast_to(cls, (x.shape[0], 1, s.width)), x], axis=1) + self._position(g)
        x = x.astype(dt)  # the residual stream in ``dtype`` (float32 under bfloat16 ran 4% slower on an H200)
        for i in range(s.depth):
            x = Block(s, dt, self.attention, name=f"block_{i}")(x)
        x = LayerNorm(s.eps, _wide(dt), name="norm")(x)
        return x[:, 0] if s.output == "cls" else x


def vit_tokens(params, pixels, spec: ViTSpec, dtype: str = "float32", attention: str = "xla"):
    """The ViT's output for preprocessed pixels: a pure function of (params, pixels).

    Args:
      params: the parameters ``read_vit`` gives (numpy or JAX arrays).
      pixels: (B, C, S, S) float32, as ``oneshot.extractor.preprocess`` makes them.
      spec: the network's shape (static under jit).
      dtype: "float32" or "bfloat16", the matrix products' operands (static); "float64" for checks
        (under ``jax.enable_x64``: every tensor in float64, float64 tokens).
      attention: "xla" (einsum and softmax) or "cudnn" (cuDNN's fused attention; GPU, bfloat16);
        "auto" is resolved by ``tokens_fn``, not here.

    Returns:
      (B, T, D) float32 tokens (token 0 the CLS token), or (B, D) where the graph gives the CLS row.
    """
    return ViT(spec, DTYPES[dtype], attention).apply({"params": params}, pixels)


def resolve_attention(attention: str, dtype: str, device=None) -> str:
    """"xla" or "cudnn" for ``attention`` ("auto": cuDNN's fused attention for bfloat16 on an NVIDIA
    GPU of compute capability 8.0 or more, where cuDNN has it, else XLA's), on ``device`` (JAX's
    first by default)."""
    if attention not in ATTENTION:
        raise InputError(f"attention {attention!r}: expected one of {', '.join(ATTENTION)}")
    if attention == "cudnn" and dtype != "bfloat16":
        raise InputError(f"attention cudnn: cuDNN's fused attention takes bfloat16, not {dtype}; use xla")
    if attention != "auto":
        return attention
    if dtype != "bfloat16":
        return "xla"
    try:
        device = device or jax.devices()[0]
        capability = float(getattr(device, "compute_capability", "0") or 0)
    except (RuntimeError, ValueError, TypeError):
        return "xla"
    return "cudnn" if device.platform == "gpu" and capability >= 8.0 else "xla"


def tokens_fn(spec: ViTSpec, dtype: str = "float32", attention: str = "auto", device=None) -> Callable:
    """``tokens(params, pixels)``, jitted, for one network shape, dtype and attention (``"auto"``
    resolved for ``device`` by ``resolve_attention``)."""
    if dtype not in DTYPES:
        raise InputError(f"dtype {dtype!r}: expected one of {', '.join(DTYPES)}")
    attention = resolve_attention(attention, dtype, device)
    return jax.jit(functools.partial(vit_tokens, spec=spec, dtype=dtype, attention=attention))


_said_cpu: list[str] = []


def compute_device():
    """The device F's JAX backend runs on: JAX's default, or the CPU where no accelerator can be used
    (said once a process in one log line; never an error)."""
    try:
        device = jax.devices()[0]
        why = f"JAX's default backend is {device.platform}"
    except Exception as e:  # noqa: BLE001 - a platform asked for (JAX_PLATFORMS) that cannot start: a
        # RuntimeError where its plugin fails, an AssertionError where no device of it is visible
        why = str(e).strip().splitlines()[0][:160] if str(e).strip() else f"JAX could not start ({type(e).__name__})"
        jax.config.update("jax_platforms", "cpu")
        device = jax.devices("cpu")[0]
    if device.platform == "cpu" and not _said_cpu:
        _said_cpu.append(why)
        log.warning("F (--backend jax): no accelerator JAX can use (%s); running on the CPU", why)
    return device


class JaxViT:
    """One ONNX file's ViT in JAX, its parameters on a device, run on preprocessed blobs in batches of
    one fixed size (the last one padded), so that a run compiles once.

    Attributes:
      spec: the network's shape.
      dtype: "float32" or "bfloat16".
      device: where it runs (``compute_device``).
      attention: "xla" or "cudnn", as ``resolve_attention`` chose it.
      params: the parameters, on ``device``.
    """

    def __init__(self, path: str | Path, output_name: str | None = None, dtype: str = "float32",
                 batch_size: int = 16, attention: str = "auto"):
        self.spec, params = read_vit(path, output_name)
        self.dtype, self.batch_size, self.device = dtype, int(batch_size), compute_device()
        self.attention = resolve_attention(attention, dtype, self.device)
        self._tokens = tokens_fn(self.spec, dtype, self.attention)
        self.params = jax.device_put(params, self.device)
        self._ahead: threading.Thread | None = None

    def compile_ahead(self, size: int) -> None:
        """Compile the network for a batch of (3, size, size) pixels in a background thread, so that its
        compilation overlaps what the caller does before the first batch (the benchmark: the dataset,
        the world and the render workers' first images; on a GPU F's float32 program takes tens of
        seconds to compile). The first call waits for it; a failure here is left to that call, which
        compiles as it would have."""
        pixels = jax.ShapeDtypeStruct((self.batch_size, 3, size, size), jnp.float32,
                                      sharding=jax.sharding.SingleDeviceSharding(self.device))

        def work():
            try:
                self._tokens.lower(self.params, pixels).compile()
            except Exception as e:  # noqa: BLE001 - said by the first call, which compiles anew
                log.debug("F compile ahead failed: %s", e)

        # not a daemon: a process that ends before its first batch waits for the compilation rather than
        # tear down a thread inside XLA (an interpreter that exits kills daemon threads mid-call)
        self._ahead = threading.Thread(target=work, name="F compile ahead", daemon=False)
        self._ahead.start()

    def check_size(self, size: int, path) -> None:
        """InputError unless the graph's position embedding covers a size x size input."""
        s = self.spec
        if s.resize is None and s.grid(size) != s.pos_grid:
            raise InputError(f"input_size {size}: {path} adds a position embedding for {s.pos_grid}x{s.pos_grid} "
                             f"patches only ({s.pos_grid * s.patch} px)")

    def __call__(self, blob: np.ndarray) -> np.ndarray:
        """The output for (B, C, S, S) float32 pixels, as a float32 NumPy array."""
        if self._ahead is not None:
            self._ahead.join()
            self._ahead = None
        outs, step = [], self.batch_size
        for start in range(0, blob.shape[0], step):
            chunk = blob[start : start + step]
            real = chunk.shape[0]
            if real < step:
                chunk = np.concatenate([chunk, np.zeros((step - real,) + chunk.shape[1:], chunk.dtype)])
            out = self._tokens(self.params, jax.device_put(np.ascontiguousarray(chunk, np.float32), self.device))
            outs.append(np.asarray(out)[:real])
        return np.concatenate(outs) if outs else np.zeros((0,), np.float32)


# -- preprocessing -------------------------------------------------------------------------------------

def preprocess_batch(images, size: int, rgb: bool = False):
    """``oneshot.extractor.preprocess`` of a batch of images of one size, in JAX: OpenCV's fixed-point
    bilinear scale of the short side to ``size`` and centre crop (the taps and 11-bit weights made
    on the host by the same code, the integer arithmetic here), then RGB order, 1/255 and ImageNet
    mean/std.

    Args:
      images: (N, H, W, 3) uint8, BGR (RGB when ``rgb``), NumPy or JAX.
      size: S, the model's input side.
      rgb: the images are already RGB.

    Returns:
      (N, 3, S, S) float32, the host's pixels, bit for bit.
    """
    n, h, w, c = np.shape(images)
    if c != 3 or jnp.asarray(images).dtype != jnp.uint8:
        raise InputError(f"images: shape {np.shape(images)}, dtype {jnp.asarray(images).dtype}; expected (N, H, W, 3) uint8")
    x = jnp.asarray(images).astype(jnp.int32)
    if (h, w) != (size, size):
        factor = max(np.float32(size) / np.float32(w), np.float32(size) / np.float32(h))
        x0 = (int(np.rint(w * float(factor))) - size) // 2
        y0 = (int(np.rint(h * float(factor))) - size) // 2
        xs0, xs1, a0, a1 = _linear_taps(w, factor, x0, size, clamp=True)
        ys0, ys1, b0, b1 = _linear_taps(h, factor, y0, size, clamp=False)

        def across(rows):  # the horizontal pass, into int32 >> 4
            return (rows[:, :, xs0] * a0[:, None] + rows[:, :, xs1] * a1[:, None]) >> 4

        top, bottom = across(x[:, ys0]), across(x[:, ys1])
        x = (((top * b0[:, None, None]) >> 16) + ((bottom * b1[:, None, None]) >> 16) + 2) >> 2
    if not rgb:
        x = x[..., ::-1]
    # the 256 values a channel can take, normalised on the host as ``preprocess`` does it, then looked
    # up: compiled, the product and difference would fuse into one multiply-add and the division by
    # a constant into a product with its reciprocal, each rounding differently from the host
    table = (np.arange(256, dtype=np.float32)[:, None] * np.float32(1.0 / 255.0) - IMAGENET_MEAN) / IMAGENET_STD
    return jnp.asarray(table)[x, jnp.arange(3)].transpose(0, 3, 1, 2)
