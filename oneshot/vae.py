"""The generator G: a small VAE of arm poses whose decoder maps a latent v to joint angles.

The paper's model (Lúčny, §3): n_joints -> 6 -> (mean, log-variance) of a 2-d latent -> 6 -> n_joints,
ReLU inside, tanh out. Two things differ from the authors' Keras code, on purpose:

- the ELBO is correct: z = mu + sigma * eps with eps ~ N(0, 1), and the KL term is that of the same
  N(mu, sigma^2) against N(0, 1) (their code drew eps ~ N(0, 0.1^2) and read log sigma as log sigma^2);
- the tanh output is mapped onto each joint's own range, ``lower + (tanh + 1) / 2 * (upper - lower)``,
  instead of onto +-180 deg, so every latent decodes to a pose inside the box limits.

Poses are in degrees at every boundary; inside, each joint is normalised to [-1, 1] over its range
("unit" space). The model configuration (``VAEConfig``) is static and hashable; the parameters are a
plain pytree ``{"encoder": ..., "decoder": ...}`` of Flax ``Dense`` parameters.

Checkpoints are a folder: ``params.npz`` (the flattened pytree), ``config.json`` (enough to rebuild
the model) and, written by training, ``metrics.json``. ``load_generator`` turns one into G.

One concept: the generator G (its network, ELBO, checkpoint folder and ONNX decoder). It stays one file
because the checkpoint and the ONNX graph both follow the network's exact layers (``Dense_i`` names,
tanh onto each joint's range), so a change to the network changes all three together.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util
from jax import Array

from oneshot.errors import InputError
from oneshot.io import read_npz, write_bytes, write_json, write_npz

CHECKPOINT_FORMAT = "oneshot-vae"
CHECKPOINT_VERSION = 1
PARAMS_FILE = "params.npz"
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.json"
ONNX_FILE = "decoder.onnx"

Params = dict[str, Any]


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Static description of the VAE; hashable, so it can be a static argument of ``jax.jit``.

    Attributes:
      limits_deg: one (lower, upper) pair per joint, degrees; the decoder's output range.
      latent_dim: size of the latent v.
      encoder_widths: hidden layer widths of the encoder (the paper: (6,)).
      decoder_widths: hidden layer widths of the decoder G (the paper: (6,)).
    """

    limits_deg: tuple[tuple[float, float], ...]
    latent_dim: int = 2
    encoder_widths: tuple[int, ...] = (6,)
    decoder_widths: tuple[int, ...] = (6,)

    def __post_init__(self):
        try:
            limits = tuple((float(lo), float(hi)) for lo, hi in self.limits_deg)
        except (TypeError, ValueError):
            raise InputError("VAE config: limits_deg must be a list of (lower, upper) pairs in degrees") from None
        if not limits:
            raise InputError("VAE config: limits_deg is empty; need one (lower, upper) pair per joint")
        for j, (lo, hi) in enumerate(limits):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f"VAE config: limits_deg[{j}] = ({lo}, {hi}) must be finite with lower < upper")
        object.__setattr__(self, "limits_deg", limits)
        for name in ("encoder_widths", "decoder_widths"):
            widths = getattr(self, name)
            if isinstance(widths, (int, np.integer)):
                widths = (widths,)
            try:
                widths = tuple(int(w) for w in widths)
            except (TypeError, ValueError):
                raise InputError(f"VAE config: {name} must be a list of positive integers") from None
            if any(w < 1 for w in widths):
                raise InputError(f"VAE config: {name} = {widths} must hold positive integers")
            object.__setattr__(self, name, widths)
        if isinstance(self.latent_dim, bool) or int(self.latent_dim) != self.latent_dim or self.latent_dim < 1:
            raise InputError(f"VAE config: latent_dim = {self.latent_dim!r} must be a positive integer")
        object.__setattr__(self, "latent_dim", int(self.latent_dim))

    @property
    def n_joints(self) -> int:
        return len(self.limits_deg)

    @property
    def lower_deg(self) -> np.ndarray:
        return np.array([lo for lo, _ in self.limits_deg])

    @property
    def upper_deg(self) -> np.ndarray:
        return np.array([hi for _, hi in self.limits_deg])

    @property
    def bounds_f32(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) as float32 rounded inward: float32 values inside them are inside the limits."""
        lo = self.lower_deg.astype(np.float32)
        hi = self.upper_deg.astype(np.float32)
        lo = np.where(lo < self.lower_deg, np.nextafter(lo, np.float32(np.inf)), lo)
        hi = np.where(hi > self.upper_deg, np.nextafter(hi, np.float32(-np.inf)), hi)
        return lo.astype(np.float32), hi.astype(np.float32)

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_joints": self.n_joints,
            "latent_dim": self.latent_dim,
            "encoder_widths": list(self.encoder_widths),
            "decoder_widths": list(self.decoder_widths),
            "limits_deg": [list(p) for p in self.limits_deg],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "VAE config") -> "VAEConfig":
        if not isinstance(d, Mapping):
            raise InputError(f"{where}: expected a JSON object, got {type(d).__name__}")
        known = {"n_joints", "latent_dim", "encoder_widths", "decoder_widths", "limits_deg"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise InputError(f"{where}: unknown field(s) {unknown}; expected {sorted(known)}")
        if "limits_deg" not in d:
            raise InputError(f"{where}: missing field 'limits_deg'")
        kwargs = {k: d[k] for k in ("latent_dim", "encoder_widths", "decoder_widths") if k in d}
        cfg = cls(limits_deg=d["limits_deg"], **kwargs)
        if "n_joints" in d and d["n_joints"] != cfg.n_joints:
            raise InputError(f"{where}: n_joints = {d['n_joints']} but limits_deg has {cfg.n_joints} pairs")
        return cfg


class MLP(nn.Module):
    """Dense layers with ReLU between them and a linear last layer."""

    widths: tuple[int, ...]
    out: int

    @nn.compact
    def __call__(self, x: Array) -> Array:
        for w in self.widths:
            x = nn.relu(nn.Dense(w)(x))
        return nn.Dense(self.out)(x)


def _encoder(cfg: VAEConfig) -> MLP:
    return MLP(cfg.encoder_widths, 2 * cfg.latent_dim)


def _decoder(cfg: VAEConfig) -> MLP:
    return MLP(cfg.decoder_widths, cfg.n_joints)


def _flax_init(cfg: VAEConfig, key: Array) -> Params:
    k_enc, k_dec = jax.random.split(key)
    enc = _encoder(cfg).init(k_enc, jnp.zeros((cfg.n_joints,), jnp.float32))["params"]
    dec = _decoder(cfg).init(k_dec, jnp.zeros((cfg.latent_dim,), jnp.float32))["params"]
    return {"encoder": enc, "decoder": dec}


def param_template(cfg: VAEConfig) -> Params:
    """The parameter pytree's structure as ``jax.ShapeDtypeStruct`` leaves: Flax ``Dense`` layers
    ``Dense_i`` with a (fan_in, fan_out) kernel and a (fan_out,) bias, float32 (what ``_flax_init``
    makes; written out rather than traced through Flax, which took 30-140 ms a call)."""

    def mlp(n_in: int, widths: tuple[int, ...], n_out: int) -> dict[str, Any]:
        sizes = (n_in, *widths, n_out)
        return {
            f"Dense_{i}": {
                "bias": jax.ShapeDtypeStruct((sizes[i + 1],), jnp.float32),
                "kernel": jax.ShapeDtypeStruct((sizes[i], sizes[i + 1]), jnp.float32),
            }
            for i in range(len(sizes) - 1)
        }

    return {
        "encoder": mlp(cfg.n_joints, cfg.encoder_widths, 2 * cfg.latent_dim),
        "decoder": mlp(cfg.latent_dim, cfg.decoder_widths, cfg.n_joints),
    }


def n_init_noise(cfg: VAEConfig) -> int:
    """How many standard normal numbers ``params_from_normal`` needs (one per kernel weight)."""
    return sum(
        math.prod(leaf.shape)
        for path, leaf in jax.tree_util.tree_leaves_with_path(param_template(cfg))
        if path[-1].key == "kernel"
    )


def params_from_normal(cfg: VAEConfig, noise: Array) -> Params:
    """Parameters from standard normal noise: LeCun-normal kernels N(0, 1 / fan_in), zero biases.

    Args:
      noise: (n_init_noise(cfg),) standard normal numbers.

    Returns:
      ``{"encoder": ..., "decoder": ...}``, each a Flax ``Dense`` parameter dict.
    """
    offset = 0

    def fill(path, leaf):
        nonlocal offset
        if path[-1].key != "kernel":
            return jnp.zeros(leaf.shape, jnp.float32)
        n = math.prod(leaf.shape)
        w = noise[offset : offset + n].reshape(leaf.shape) / math.sqrt(leaf.shape[0])
        offset += n
        return w.astype(jnp.float32)

    return jax.tree_util.tree_map_with_path(fill, param_template(cfg))


def init_params(cfg: VAEConfig, key: Array) -> Params:
    """Fresh parameters: LeCun-normal kernels, zero biases (see ``params_from_normal``).

    Returns:
      ``{"encoder": ..., "decoder": ...}``, each a Flax ``Dense`` parameter dict.
    """
    return params_from_normal(cfg, jax.random.normal(key, (n_init_noise(cfg),)))


def to_unit(cfg: VAEConfig, pose_deg: Array) -> Array:
    """Joint angles to the unit space: (..., n_joints) degrees -> (..., n_joints), [-1, 1] inside limits."""
    mid = jnp.asarray((cfg.lower_deg + cfg.upper_deg) / 2, jnp.float32)
    half = jnp.asarray((cfg.upper_deg - cfg.lower_deg) / 2, jnp.float32)
    return (jnp.asarray(pose_deg, jnp.float32) - mid) / half


def from_unit(cfg: VAEConfig, u: Array) -> Array:
    """Inverse of ``to_unit``: (..., n_joints) unit values -> degrees; [-1, 1] maps inside the limits
    (clipped to ``cfg.bounds_f32``, so that float32 rounding never lands a hair outside)."""
    mid = jnp.asarray((cfg.lower_deg + cfg.upper_deg) / 2, jnp.float32)
    half = jnp.asarray((cfg.upper_deg - cfg.lower_deg) / 2, jnp.float32)
    lo, hi = cfg.bounds_f32
    return jnp.clip(mid + half * u, jnp.asarray(lo), jnp.asarray(hi))


def encode(cfg: VAEConfig, params: Params, x_unit: Array) -> tuple[Array, Array]:
    """Encoder: a pose in unit space -> the posterior's mean and log-variance.

    Args:
      x_unit: (..., n_joints) pose in unit space (see ``to_unit``).

    Returns:
      (mu (..., latent_dim), log sigma^2 (..., latent_dim)).
    """
    h = _encoder(cfg).apply({"params": params["encoder"]}, x_unit)
    return h[..., : cfg.latent_dim], h[..., cfg.latent_dim :]


LATENT_BOUND = 1e6
"""The decoder clips latents to +-LATENT_BOUND, so that no float (infinities included) overflows it."""


def decode_unit(cfg: VAEConfig, params: Params, z: Array) -> Array:
    """Decoder in unit space: latent (..., latent_dim) -> tanh output (..., n_joints) in [-1, 1]."""
    z = jnp.clip(z, -LATENT_BOUND, LATENT_BOUND)
    return jnp.tanh(_decoder(cfg).apply({"params": params["decoder"]}, z))


def decode(cfg: VAEConfig, params: Params, z: Array) -> Array:
    """The generator G: latent v (..., latent_dim) -> pose (..., n_joints) in degrees, within limits.

    ``params`` needs only its ``"decoder"`` entry.
    """
    return from_unit(cfg, decode_unit(cfg, params, z))


def kl_divergence(mu: Array, logvar: Array) -> Array:
    """KL(N(mu, diag sigma^2) || N(0, I)) of one posterior, with logvar = log sigma^2.

    Args:
      mu, logvar: (latent_dim,).

    Returns:
      () nats: 0.5 * sum(mu^2 + sigma^2 - 1 - log sigma^2).
    """
    return 0.5 * jnp.sum(jnp.square(mu) + jnp.exp(logvar) - 1.0 - logvar, axis=-1)


def sample_latent(mu: Array, logvar: Array, eps: Array) -> Array:
    """Reparameterisation z = mu + sigma * eps, sigma = exp(logvar / 2), eps ~ N(0, I); all (latent_dim,)."""
    return mu + jnp.exp(0.5 * logvar) * eps


def example_loss(
    cfg: VAEConfig,
    params: Params,
    x_unit: Array,
    eps: Array,
    recon_weight: float = 10.0,
    kl_weight: float = 1.0,
) -> tuple[Array, tuple[Array, Array]]:
    """Negative ELBO of one pose, the paper's weighting: recon_weight * MSE + kl_weight * KL.

    Args:
      x_unit: (n_joints,) pose in unit space.
      eps: (latent_dim,) standard normal noise for the reparameterisation.
      recon_weight, kl_weight: weights of the mean squared error over joints (unit space) and the KL.

    Returns:
      (loss (), (mse (), kl ())).
    """
    mu, logvar = encode(cfg, params, x_unit)
    z = sample_latent(mu, logvar, eps)
    x_hat = decode_unit(cfg, params, z)
    mse = jnp.mean(jnp.square(x_hat - x_unit))
    kl = kl_divergence(mu, logvar)
    return recon_weight * mse + kl_weight * kl, (mse, kl)


def batch_loss(
    cfg: VAEConfig,
    params: Params,
    x_unit: Array,
    eps: Array,
    recon_weight: float = 10.0,
    kl_weight: float = 1.0,
) -> tuple[Array, tuple[Array, Array]]:
    """Mean of ``example_loss`` over a batch: x_unit (B, n_joints), eps (B, latent_dim) -> scalars."""
    per = jax.vmap(lambda x, e: example_loss(cfg, params, x, e, recon_weight, kl_weight))(x_unit, eps)
    return jax.tree.map(jnp.mean, per)


# ---------------------------------------------------------------------------------------------
# Checkpoints


def flatten_params(params: Params) -> dict[str, np.ndarray]:
    """Pytree of dicts -> {"encoder/Dense_0/kernel": array, ...} (NumPy), in the sorted order of the
    key paths, whatever the dicts' own order: the order of the arrays in ``params.npz``."""
    flat = traverse_util.flatten_dict(params)
    return {"/".join(map(str, path)): np.asarray(flat[path]) for path in sorted(flat)}


def unflatten_params(flat: Mapping[str, Any]) -> Params:
    """Inverse of ``flatten_params``; leaves become float32 ``jax.Array``s."""
    return traverse_util.unflatten_dict({tuple(k.split("/")): jnp.asarray(v, jnp.float32) for k, v in flat.items()})


def param_shapes(cfg: VAEConfig) -> dict[str, tuple[int, ...]]:
    """The flattened parameter names and shapes a config implies."""
    leaves = jax.tree_util.tree_leaves_with_path(param_template(cfg))
    return {"/".join(k.key for k in path): tuple(leaf.shape) for path, leaf in leaves}


def save_checkpoint(
    out_dir: str | os.PathLike,
    cfg: VAEConfig,
    params: Params,
    extra_config: Mapping[str, Any] | None = None,
    metrics: Mapping[str, Any] | None = None,
) -> Path:
    """Write ``params.npz``, ``config.json`` (model config + ``extra_config``) and ``metrics.json``.

    Returns:
      The checkpoint folder.
    """
    out = Path(out_dir)
    write_npz(out / PARAMS_FILE, **flatten_params(jax.device_get(params)))
    config = {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "model": cfg.to_dict()}
    if extra_config:
        config.update(dict(extra_config))
    write_json(out / CONFIG_FILE, config)
    if metrics is not None:
        write_json(out / METRICS_FILE, dict(metrics))
    return out


def load_config(ckpt_dir: str | os.PathLike) -> tuple[VAEConfig, dict[str, Any]]:
    """Read and check ``config.json``: returns (model config, the whole JSON object)."""
    path = Path(ckpt_dir) / CONFIG_FILE
    if not path.is_file():
        raise InputError(f"{path}: no such file (a VAE checkpoint folder holds {CONFIG_FILE} and {PARAMS_FILE})")
    try:
        raw = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(raw, dict) or raw.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a VAE checkpoint config (expected \"format\": \"{CHECKPOINT_FORMAT}\")")
    if raw.get("version") != CHECKPOINT_VERSION:
        raise InputError(f"{path}: checkpoint version {raw.get('version')!r}, this code reads {CHECKPOINT_VERSION}")
    if "model" not in raw:
        raise InputError(f"{path}: missing field 'model'")
    return VAEConfig.from_dict(raw["model"], where=f"{path}: model"), raw


def load_checkpoint(ckpt_dir: str | os.PathLike) -> tuple[VAEConfig, Params]:
    """Read a checkpoint folder and check that its parameters match its config.

    Returns:
      (model config, parameters as float32 ``jax.Array``s).

    Raises:
      InputError: a missing or malformed file, a parameter missing, extra, of the wrong shape or
        not finite for the config.
    """
    cfg, _ = load_config(ckpt_dir)
    path = Path(ckpt_dir) / PARAMS_FILE
    flat = read_npz(path)
    expected = param_shapes(cfg)
    missing = sorted(set(expected) - set(flat))
    extra = sorted(set(flat) - set(expected))
    if missing or extra:
        raise InputError(f"{path}: parameters do not match {CONFIG_FILE}: missing {missing}, unexpected {extra}")
    for k, shape in expected.items():
        if flat[k].shape != shape:
            raise InputError(
                f"{path}: parameter {k} has shape {flat[k].shape}, {CONFIG_FILE} implies {shape} "
                f"(latent_dim={cfg.latent_dim}, n_joints={cfg.n_joints})"
            )
        if not np.issubdtype(flat[k].dtype, np.floating) or not np.all(np.isfinite(flat[k])):
            raise InputError(f"{path}: parameter {k} is not all finite floats")
    return cfg, unflatten_params(flat)


def make_generator(cfg: VAEConfig, params: Params) -> Callable[[Array], Array]:
    """G with the decoder parameters closed over: latent (..., latent_dim) -> pose (..., n_joints) degrees.

    Pure and jittable. A latent whose last axis is not ``latent_dim`` raises InputError (at trace time).
    """
    dec = {"decoder": params["decoder"]}

    def G(z: Array) -> Array:
        z = jnp.asarray(z, jnp.float32)
        if z.ndim < 1 or z.shape[-1] != cfg.latent_dim:
            raise InputError(f"G: latent must have shape (..., {cfg.latent_dim}), got {tuple(z.shape)}")
        return decode(cfg, dec, z)

    return G


def load_generator(ckpt_dir: str | os.PathLike) -> Callable[[Array], Array]:
    """The generator G of a checkpoint folder: latent (..., latent_dim) -> pose (..., n_joints) degrees.

    Pure and jittable; see ``make_generator``. The config is available as ``G.config``.
    """
    cfg, params = load_checkpoint(ckpt_dir)
    G = make_generator(cfg, params)
    G.config = cfg  # type: ignore[attr-defined]
    return G


# ---------------------------------------------------------------------------------------------
# ONNX export


def decoder_onnx_model(cfg: VAEConfig, params: Params, opset: int = 17):
    """The decoder G as an ONNX graph built from Clip/MatMul/Add/Relu/Tanh/Mul/Max/Min nodes.

    Input ``latent`` float32 [batch, latent_dim]; output ``pose_deg`` float32 [batch, n_joints].

    Returns:
      An ``onnx.ModelProto`` (checked).
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    dec = flatten_params(jax.device_get(params["decoder"]))
    n_layers = len(cfg.decoder_widths) + 1
    inits = [
        numpy_helper.from_array(np.array(-LATENT_BOUND, np.float32), "latent_min"),
        numpy_helper.from_array(np.array(LATENT_BOUND, np.float32), "latent_max"),
    ]
    nodes = [helper.make_node("Clip", ["latent", "latent_min", "latent_max"], ["latent_clipped"])]
    x = "latent_clipped"
    for i in range(n_layers):
        w, b = f"dense{i}_kernel", f"dense{i}_bias"
        inits.append(numpy_helper.from_array(dec[f"Dense_{i}/kernel"].astype(np.float32), w))
        inits.append(numpy_helper.from_array(dec[f"Dense_{i}/bias"].astype(np.float32), b))
        nodes.append(helper.make_node("MatMul", [x, w], [f"dense{i}_mm"]))
        nodes.append(helper.make_node("Add", [f"dense{i}_mm", b], [f"dense{i}_out"]))
        x = f"dense{i}_out"
        if i < n_layers - 1:
            nodes.append(helper.make_node("Relu", [x], [f"relu{i}"]))
            x = f"relu{i}"
    nodes.append(helper.make_node("Tanh", [x], ["unit"]))
    mid = ((cfg.lower_deg + cfg.upper_deg) / 2).astype(np.float32)
    half = ((cfg.upper_deg - cfg.lower_deg) / 2).astype(np.float32)
    inits.append(numpy_helper.from_array(half, "half_range_deg"))
    inits.append(numpy_helper.from_array(mid, "mid_deg"))
    nodes.append(helper.make_node("Mul", ["unit", "half_range_deg"], ["scaled"]))
    nodes.append(helper.make_node("Add", ["scaled", "mid_deg"], ["unclipped_deg"]))
    lo, hi = cfg.bounds_f32
    inits.append(numpy_helper.from_array(lo, "lower_deg"))
    inits.append(numpy_helper.from_array(hi, "upper_deg"))
    nodes.append(helper.make_node("Max", ["unclipped_deg", "lower_deg"], ["above_lower_deg"]))
    nodes.append(helper.make_node("Min", ["above_lower_deg", "upper_deg"], ["pose_deg"]))
    graph = helper.make_graph(
        nodes,
        "oneshot_vae_decoder",
        [helper.make_tensor_value_info("latent", TensorProto.FLOAT, ["batch", cfg.latent_dim])],
        [helper.make_tensor_value_info("pose_deg", TensorProto.FLOAT, ["batch", cfg.n_joints])],
        inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="oneshot", ir_version=8
    )
    model.doc_string = (
        "oneshot VAE decoder G: latent -> joint angles in degrees within limits "
        + json.dumps(cfg.to_dict())
    )
    onnx.checker.check_model(model)
    return model


def export_decoder_onnx(cfg: VAEConfig, params: Params, path: str | os.PathLike, opset: int = 17) -> Path:
    """Write the decoder G as an ONNX file (atomically); see ``decoder_onnx_model``."""
    return write_bytes(path, decoder_onnx_model(cfg, params, opset).SerializeToString())
