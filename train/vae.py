"""Training the VAE generator (``oneshot.vae``) on the natural-pose dataset, on the CPU in seconds.

The whole training is one jitted function (``make_train``): ``lax.scan`` over epochs, and inside each
epoch a reshuffle (``jax.random.permutation``) and ``lax.scan`` over the batches, with the test loss
evaluated at the end of every epoch. Progress is shown per epoch through ``jax.debug.callback`` (so the
run stays a single compiled call with no per-step or per-epoch Python dispatch).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array
from jax.flatten_util import ravel_pytree

from oneshot import vae
from oneshot.errors import InputError
from oneshot.io import read_npz, write_npz
from oneshot.provenance import run_info
from robots.icub import constants as C
from robots.icub.kinematics import pose_points

KIND_NAMES = ("left", "right", "symmetric", "different")
"""Sample kinds of the pose dataset: one arm moves (left / right), both mirrored, both independent."""


# ---------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of a training run.

    The authors' values, except ``recon_weight``: with a correct KL term the paper's 10 * MSE + KL
    collapses the posterior (KL near 0, test RMSE near that of predicting the mean pose), so the
    default weighs the reconstruction 10 times more (100 * MSE + KL); ``recon_weight=10`` gives the
    paper's weighting. ``constraint_weight`` is this project's addition (see ``make_train``).

    Attributes:
      epochs: passes over the training set.
      batch_size: poses per Adam step; the last partial batch of an epoch is dropped.
      learning_rate: Adam step size.
      recon_weight: weight of the mean squared error over joints (unit space) in the loss.
      kl_weight: weight of the KL term.
      constraint_weight: weight of the coupled-limit violation (degrees) of poses decoded from prior
        latents (see ``make_train``); 0 turns it off.
      test_fraction: share of the samples held out (1/6: the paper's 10,000 of 60,000).
      seed: seeds the split, the initialisation, the shuffles and the noise.
    """

    epochs: int = 10
    batch_size: int = 32
    learning_rate: float = dataclasses.field(default=0.005, metadata={"flag": "--lr"})
    recon_weight: float = 100.0
    kl_weight: float = 1.0
    constraint_weight: float = 10.0
    test_fraction: float = 1.0 / 6.0
    seed: int = 0

    def __post_init__(self):
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise InputError(f"train config: {name} = {v!r} must be a positive integer")
        for name in ("learning_rate", "recon_weight", "kl_weight", "constraint_weight"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"train config: {name} = {v!r} must be a finite number >= 0")
        if not 0.0 < self.test_fraction < 1.0:
            raise InputError(f"train config: test_fraction = {self.test_fraction} must lie in (0, 1)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def default_model_config(
    latent_dim: int = 2, encoder_widths: Sequence[int] = (6,), decoder_widths: Sequence[int] = (6,)
) -> vae.VAEConfig:
    """The paper's VAE over the 10 pose joints, decoding within iCub_SIM's limits."""
    return vae.VAEConfig(
        limits_deg=tuple(map(tuple, C.POSE_LIMITS_DEG)),
        latent_dim=latent_dim,
        encoder_widths=tuple(encoder_widths),
        decoder_widths=tuple(decoder_widths),
    )


# ---------------------------------------------------------------------------------------------
# Data


@dataclasses.dataclass(frozen=True)
class PoseDataset:
    """Natural arm poses.

    Attributes:
      joints_deg: (N, 10) float32, right arm joints 0-4 then left arm joints 0-4, degrees.
      kind: (N,) int8 index into ``kind_names``.
      kind_names: names of the kinds ("left", "right", "symmetric", "different").
      points_m: (N, 2, 4, 3) shoulder, elbow, wrist, hand of (right, left) arm in metres, or None.
    """

    joints_deg: np.ndarray
    kind: np.ndarray
    kind_names: tuple[str, ...]
    points_m: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.joints_deg)

    def take(self, idx: np.ndarray) -> "PoseDataset":
        pts = None if self.points_m is None else self.points_m[idx]
        return PoseDataset(self.joints_deg[idx], self.kind[idx], self.kind_names, pts)


def load_pose_dataset(path: str | os.PathLike, limits_deg: np.ndarray = C.POSE_LIMITS_DEG, tol_deg: float = 1e-3) -> PoseDataset:
    """Read and check a pose dataset ``.npz`` (columns ``joints_deg``, ``kind``, ``kind_names``,
    optional ``points_m``).

    Args:
      path: the ``.npz`` file.
      limits_deg: (10, 2) joint limits every pose must respect (within ``tol_deg``).

    Returns:
      A ``PoseDataset``.

    Raises:
      InputError: a missing file or column, a wrong shape or dtype, NaN/inf, a kind out of range,
        or a pose outside the joint limits; the message names the file and field.
    """
    path = Path(path)
    cols = read_npz(path)
    for name in ("joints_deg", "kind", "kind_names"):
        if name not in cols:
            raise InputError(f"{path}: missing column '{name}' (has {sorted(cols)})")
    q = cols["joints_deg"]
    n_joints = len(limits_deg)
    if q.ndim != 2 or q.shape[1] != n_joints or q.shape[0] < 2:
        raise InputError(f"{path}: joints_deg has shape {q.shape}, expected (N, {n_joints}) with N >= 2")
    if not np.issubdtype(q.dtype, np.floating):
        raise InputError(f"{path}: joints_deg has dtype {q.dtype}, expected floats (degrees)")
    bad = ~np.isfinite(q)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise InputError(f"{path}: joints_deg has {int(bad.sum())} NaN/inf values (first at row {r}, joint {c})")
    lim = np.asarray(limits_deg, np.float64)
    out = (q < lim[:, 0] - tol_deg) | (q > lim[:, 1] + tol_deg)
    if out.any():
        r, c = np.argwhere(out)[0]
        raise InputError(
            f"{path}: joints_deg row {r} joint {c} = {q[r, c]:.3f} deg lies outside its limits "
            f"[{lim[c, 0]}, {lim[c, 1]}] ({int(out.any(axis=1).sum())} rows out of limits)"
        )
    names = cols["kind_names"]
    if names.ndim != 1 or names.dtype.kind not in "US" or len(names) == 0:
        raise InputError(f"{path}: kind_names must be a 1-d array of strings, got {names.dtype} {names.shape}")
    kind = cols["kind"]
    if kind.shape != (len(q),) or not np.issubdtype(kind.dtype, np.integer):
        raise InputError(f"{path}: kind has shape {kind.shape} dtype {kind.dtype}, expected ({len(q)},) integers")
    if kind.min() < 0 or kind.max() >= len(names):
        raise InputError(f"{path}: kind values span [{kind.min()}, {kind.max()}], expected [0, {len(names) - 1}]")
    pts = cols.get("points_m")
    if pts is not None:
        if pts.shape != (len(q), 2, 4, 3):
            raise InputError(f"{path}: points_m has shape {pts.shape}, expected ({len(q)}, 2, 4, 3)")
        if not np.all(np.isfinite(pts)):
            raise InputError(f"{path}: points_m has NaN/inf values")
        pts = pts.astype(np.float32)
    return PoseDataset(q.astype(np.float32), kind.astype(np.int8), tuple(str(s) for s in names), pts)


def synthetic_pose_dataset(n: int = 60_000, seed: int = 0, arm_dim: int = 2) -> PoseDataset:
    """A stand-in for the IK pose dataset: every arm pose lies on a smooth ``arm_dim``-parameter
    family inside the joint limits and the coupled shoulder limits; the idle arm rests at the IK seed.

    The four kinds come in equal shares (left only, right only, symmetric, different), as the paper
    draws them. Each arm joint j is ``lower + range * (0.5 + 0.35 * sin(pi * (A u)_j + phase_j))`` of
    parameters u in [0, 1]^arm_dim, with a fixed mixing matrix A; poses breaking a coupled limit are
    redrawn.

    Returns:
      A ``PoseDataset`` of n poses with ``points_m`` from the kinematics.
    """
    if n < 4:
        raise InputError(f"synthetic dataset: n = {n} must be at least 4")
    rng = np.random.default_rng(seed)
    fam = np.random.default_rng(1234)
    mix = fam.uniform(-1.2, 1.2, size=(arm_dim, C.N_POSE_PER_ARM))
    phase = fam.uniform(-np.pi, np.pi, size=C.N_POSE_PER_ARM)
    lim = C.LIMITS_DEG[: C.N_POSE_PER_ARM]

    def arms(m: int) -> np.ndarray:
        out = np.empty((0, C.N_POSE_PER_ARM))
        while len(out) < m:
            u = rng.uniform(0, 1, size=(2 * m, arm_dim))
            q = lim[:, 0] + (lim[:, 1] - lim[:, 0]) * (0.5 + 0.35 * np.sin(np.pi * u @ mix + phase))
            out = np.concatenate([out, q[C.within_limits(q)]])
        return out[:m]

    kind = np.arange(n) % len(KIND_NAMES)
    rng.shuffle(kind)
    seed_arm = C.IK_SEED_DEG[: C.N_POSE_PER_ARM]
    right = np.tile(seed_arm, (n, 1))
    left = np.tile(seed_arm, (n, 1))
    a, b = arms(n), arms(n)
    k_left, k_right, k_sym, k_diff = (kind == i for i in range(4))
    left[k_left] = a[k_left]
    right[k_right] = a[k_right]
    right[k_sym] = a[k_sym]
    left[k_sym] = a[k_sym]
    right[k_diff] = a[k_diff]
    left[k_diff] = b[k_diff]
    q = np.concatenate([right, left], axis=1).astype(np.float32)
    pts = np.asarray(jax.jit(jax.vmap(pose_points))(q))
    return PoseDataset(q, kind.astype(np.int8), KIND_NAMES, pts)


def save_pose_dataset(path: str | os.PathLike, ds: PoseDataset) -> Path:
    """Write a ``PoseDataset`` in the dataset file layout that ``load_pose_dataset`` reads."""
    cols = dict(joints_deg=ds.joints_deg, kind=ds.kind, kind_names=np.array(ds.kind_names))
    if ds.points_m is not None:
        cols["points_m"] = ds.points_m
    return write_npz(path, **cols)


def split_dataset(ds: PoseDataset, test_fraction: float = 1.0 / 6.0, seed: int = 0) -> tuple[PoseDataset, PoseDataset]:
    """A seeded random split into (train, test); 60,000 samples give the paper's 50,000 / 10,000."""
    n = len(ds)
    n_test = int(round(n * test_fraction))
    if not 1 <= n_test < n:
        raise InputError(f"dataset of {n} poses cannot be split with test_fraction {test_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    return ds.take(np.sort(perm[n_test:])), ds.take(np.sort(perm[:n_test]))


# ---------------------------------------------------------------------------------------------
# Training


def _normal_from_bits(bits: Array) -> Array:
    """uint32 random bits (n,) -> standard normal float32 (n,), through the inverse error function."""
    u = jax.lax.bitcast_convert_type((bits >> 9) | jnp.uint32(0x3F800000), jnp.float32) - 1.0
    u = 2.0 * (u + 2.0**-24) - 1.0
    return jnp.sqrt(2.0).astype(jnp.float32) * jax.lax.erf_inv(u)


def pose_coupled_margins(pose_deg: Array) -> Array:
    """Coupled shoulder-limit margins of both arms: (..., 10) degrees -> (..., 14) degrees (>= 0 holds)."""
    arms = pose_deg.reshape(pose_deg.shape[:-1] + (2, C.N_POSE_PER_ARM))  # right, left
    m = C.coupled_margins(arms, xp=jnp)
    return m.reshape(m.shape[:-2] + (-1,))


def training_randomness(
    cfg: vae.VAEConfig, tcfg: TrainConfig, n_train: int, n_test: int, key: Array
) -> tuple[Array, Array, Array, vae.Params]:
    """Every random number a training run uses, drawn in one call (which keeps the compiled program
    small): the shuffles, the reparameterisation noise and the initial parameters.

    Returns:
      order (epochs, n_batches * batch_size) int32: the training poses of each epoch's batches, in order;
      eps (epochs, n_batches, batch_size, latent_dim): the noise of each training step;
      eps_test (epochs, n_test, latent_dim): the noise of each epoch's test loss;
      the initial parameters (see ``oneshot.vae.params_from_normal``).
    """
    bs = tcfg.batch_size
    n_batches = n_train // bs
    n_order, n_eps = tcfg.epochs * n_train, tcfg.epochs * (n_batches * bs + n_test) * cfg.latent_dim
    bits = jax.random.bits(key, (n_order + n_eps + vae.n_init_noise(cfg),))
    order = jnp.argsort(bits[:n_order].reshape(tcfg.epochs, n_train), axis=-1)[:, : n_batches * bs]
    normal = _normal_from_bits(bits[n_order:])
    eps = normal[: tcfg.epochs * n_batches * bs * cfg.latent_dim]
    eps = eps.reshape(tcfg.epochs, n_batches, bs, cfg.latent_dim)
    eps_test = normal[eps.size : n_eps].reshape(tcfg.epochs, n_test, cfg.latent_dim)
    return order.astype(jnp.int32), eps, eps_test, vae.params_from_normal(cfg, normal[n_eps:])


def training_loss(
    cfg: vae.VAEConfig,
    tcfg: TrainConfig,
    params: vae.Params,
    x_unit: Array,
    eps: Array,
    margin_fn: Callable[[Array], Array] | None = pose_coupled_margins,
) -> tuple[Array, tuple[Array, Array, Array, Array]]:
    """The loss a training step minimises, on a batch: the negative ELBO (``oneshot.vae.batch_loss``)
    + constraint_weight * mean(sum(relu(-margin_fn(G(eps))))), the constraint violation (degrees) of
    the poses decoded from the prior latents eps.

    The reconstruction and the prior latents eps go through the decoder together, in one pass.

    Args:
      x_unit: (B, n_joints) poses in unit space.
      eps: (B, latent_dim) standard normal noise, both for the reparameterisation and as prior latents.

    Returns:
      (loss, (negative ELBO, MSE, KL, violation in degrees)), all scalars.
    """
    mu, logvar = vae.encode(cfg, params, x_unit)
    z = jax.vmap(vae.sample_latent)(mu, logvar, eps)
    use_c = margin_fn is not None and tcfg.constraint_weight > 0
    u = vae.decode_unit(cfg, params, jnp.concatenate([z, eps]) if use_c else z)
    b = x_unit.shape[0]
    mse = jnp.mean(jnp.square(u[:b] - x_unit))
    kl = jnp.mean(jax.vmap(vae.kl_divergence)(mu, logvar))
    elbo = tcfg.recon_weight * mse + tcfg.kl_weight * kl
    if not use_c:
        return elbo, (elbo, mse, kl, jnp.zeros(()))
    viol = jnp.mean(jnp.sum(jax.nn.relu(-margin_fn(vae.from_unit(cfg, u[b:]))), axis=-1))
    return elbo + tcfg.constraint_weight * viol, (elbo, mse, kl, viol)


def make_train(
    cfg: vae.VAEConfig,
    tcfg: TrainConfig,
    n_train: int,
    progress: Callable[[int, float, float], None] | None = None,
    margin_fn: Callable[[Array], Array] | None = pose_coupled_margins,
) -> Callable[[Array, Array, Array], tuple[vae.Params, dict[str, Array]]]:
    """Build the pure training function ``train(key, x_train_deg, x_test_deg) -> (params, history)``.

    The loss of a batch is the negative ELBO (``oneshot.vae.batch_loss``) plus, when
    ``tcfg.constraint_weight > 0``, ``constraint_weight * mean(sum(relu(-margin_fn(G(eps)))))``: the
    constraint violation in degrees of the poses decoded from the batch's own reparameterisation
    noise eps ~ N(0, I), that is from latents drawn from the prior.

    Args:
      cfg: the model.
      tcfg: the hyper-parameters.
      n_train: number of training poses (static: it fixes the batches per epoch).
      progress: called as ``progress(epoch, train_loss, test_loss)`` after each epoch through
        ``jax.debug.callback``; None for a callback-free function.
      margin_fn: pose (..., n_joints) degrees -> (..., m) constraint margins in degrees, >= 0 where a
        constraint holds (default: the iCub coupled shoulder limits of both arms).

    Returns:
      ``train(key, x_train_deg (n_train, n_joints), x_test_deg (n_test, n_joints))`` returning the
      trained parameters and a history of (epochs,) arrays: ``train_loss`` (mean batch loss during the
      epoch, constraint term included), and at the epoch's end on the test set ``test_loss`` (negative
      ELBO), ``test_mse`` (unit space), ``test_kl`` (nats) and ``test_violation`` (mean degrees over
      prior latents; 0 without ``margin_fn``).
    """
    bs = tcfg.batch_size
    n_batches = n_train // bs
    if n_batches < 1:
        raise InputError(f"training set of {n_train} poses is smaller than one batch of {bs}")
    tx = optax.adam(tcfg.learning_rate)

    def loss_fn(params, x, eps):
        loss, (elbo, mse, kl, _) = training_loss(cfg, tcfg, params, x, eps, margin_fn)
        return loss, (elbo, mse, kl)

    # The test-set measure always includes the violation (weight 1; only the ELBO is reported as loss).
    test_tcfg = dataclasses.replace(tcfg, constraint_weight=1.0)

    def train(key, x_train_deg, x_test_deg):
        x_train = vae.to_unit(cfg, x_train_deg)
        x_test = vae.to_unit(cfg, x_test_deg)
        n_test = x_test.shape[0]
        order, eps, eps_test, params0 = training_randomness(cfg, tcfg, n_train, n_test, key)
        flat, unravel = ravel_pytree(params0)
        opt_state = tx.init(flat)
        grad_fn = jax.value_and_grad(lambda f, x, e: loss_fn(unravel(f), x, e), has_aux=True)

        def step(carry, batch):
            flat, opt_state = carry
            (loss, _), grads = grad_fn(flat, *batch)
            updates, opt_state = tx.update(grads, opt_state, flat)
            return (optax.apply_updates(flat, updates), opt_state), loss

        def epoch(carry, xs):
            i, idx, e, e_test = xs
            xb = x_train[idx].reshape(n_batches, bs, cfg.n_joints)
            carry, losses = jax.lax.scan(step, carry, (xb, e))
            _, test = training_loss(cfg, test_tcfg, unravel(carry[0]), x_test, e_test, margin_fn)
            train_loss = jnp.mean(losses)
            if progress is not None:
                jax.debug.callback(progress, i, train_loss, test[0])
            return carry, (train_loss, *test)

        xs = (jnp.arange(tcfg.epochs), order, eps, eps_test)
        (flat, _), hist = jax.lax.scan(epoch, (flat, opt_state), xs)
        names = ("train_loss", "test_loss", "test_mse", "test_kl", "test_violation")
        return unravel(flat), dict(zip(names, hist))

    return train


TRAIN_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""XLA options for the training program: the CPU's older loop emitters compile this program about
30% faster (2 cores, jaxlib 0.10) and run it as fast; the results are the same."""


def compile_train(train: Callable, *args) -> Callable:
    """Lower and compile ``train`` for ``args`` with ``TRAIN_COMPILER_OPTIONS`` (or without them,
    on an XLA that does not know them)."""
    lowered = jax.jit(train, compiler_options=TRAIN_COMPILER_OPTIONS).lower(*args)
    try:
        return lowered.compile()
    except Exception as e:  # an XLA without these options: compile with its defaults
        if "compile option" not in str(e):
            raise
        return jax.jit(train).lower(*args).compile()


@dataclasses.dataclass
class TrainResult:
    """What ``train_vae`` returns: parameters, per-epoch history (NumPy) and timings (s)."""

    cfg: vae.VAEConfig
    tcfg: TrainConfig
    params: vae.Params
    history: dict[str, np.ndarray]
    compile_seconds: float
    run_seconds: float

    @property
    def seconds(self) -> float:
        return self.compile_seconds + self.run_seconds


class _TqdmProgress:
    def __init__(self, epochs: int):
        self.epochs = epochs
        self.bar = None

    def open(self):
        from tqdm import tqdm

        self.bar = tqdm(total=self.epochs, desc="train-vae", unit="epoch")

    def __call__(self, epoch, train_loss, test_loss):
        if self.bar is not None:
            self.bar.set_postfix(train=f"{float(train_loss):.4f}", test=f"{float(test_loss):.4f}")
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def train_vae(
    train_ds: PoseDataset,
    test_ds: PoseDataset,
    cfg: vae.VAEConfig,
    tcfg: TrainConfig,
    progress: bool = False,
) -> TrainResult:
    """Train the VAE: one compiled call (timed apart from its compilation).

    Args:
      train_ds, test_ds: the split (see ``split_dataset``).
      cfg, tcfg: model and hyper-parameters.
      progress: show a per-epoch progress bar (tqdm on stderr).

    Returns:
      A ``TrainResult``.
    """
    bar = _TqdmProgress(tcfg.epochs)
    train = make_train(cfg, tcfg, len(train_ds), bar if progress else None)
    key = jax.random.key(tcfg.seed)
    x_tr = jnp.asarray(train_ds.joints_deg)
    x_te = jnp.asarray(test_ds.joints_deg)
    t0 = time.perf_counter()
    compiled = compile_train(train, key, x_tr, x_te)
    t1 = time.perf_counter()
    if progress:
        bar.open()
    params, hist = compiled(key, x_tr, x_te)
    params = jax.block_until_ready(params)
    t2 = time.perf_counter()
    bar.close()
    hist = {k: np.asarray(v) for k, v in hist.items()}
    return TrainResult(cfg, tcfg, params, hist, t1 - t0, t2 - t1)


# ---------------------------------------------------------------------------------------------
# Evaluation


def pose_within_limits(pose_deg: np.ndarray, limits_deg: np.ndarray = C.POSE_LIMITS_DEG, coupled: bool = True) -> np.ndarray:
    """(N, 10) degrees -> (N,) bool: both arms inside the box limits and (optionally) the coupled
    shoulder limits."""
    q = np.asarray(pose_deg, np.float64)
    lim = np.asarray(limits_deg)
    ok = np.all((q >= lim[:, 0] - 1e-6) & (q <= lim[:, 1] + 1e-6), axis=-1)
    if coupled:
        n = C.N_POSE_PER_ARM
        ok &= C.within_limits(q[:, :n], coupled=True) & C.within_limits(q[:, n:], coupled=True)
    return ok


def reconstruct(cfg: vae.VAEConfig, params: vae.Params, pose_deg: Array) -> tuple[Array, Array]:
    """Deterministic reconstruction through the posterior mean: (N, n_joints) deg -> (mu (N, latent_dim), pose (N, n_joints) deg)."""
    mu, _ = vae.encode(cfg, params, vae.to_unit(cfg, pose_deg))
    return mu, vae.decode(cfg, params, mu)


def evaluate(
    cfg: vae.VAEConfig,
    tcfg: TrainConfig,
    params: vae.Params,
    test_ds: PoseDataset,
    n_prior: int = 100_000,
    seed: int = 0,
) -> dict[str, Any]:
    """Test-set quality of a trained VAE.

    Returns:
      A JSON-ready dict: ``test_rmse_deg`` (reconstruction through the posterior mean, all joints),
      ``test_rmse_deg_per_joint`` (by joint name), ``test_rmse_deg_per_kind``, ``test_mae_deg``,
      ``test_kl`` (mean nats per pose), ``test_loss`` (the training loss, sampled noise),
      ``mean_predictor_rmse_deg`` (predicting the test mean, for scale), and the fractions of prior
      latents z ~ N(0, I) decoding within the box limits, and within the box and the coupled limits of
      both arms (``prior_within_limits``, ``prior_within_limits_and_coupled``), plus the same for
      z ~ U[-1, 1]^latent_dim (the authors' measure), and the test poses' own coupled fraction.
    """
    @jax.jit
    def measure(params, x, key):
        k_eps, k_prior, k_unif = jax.random.split(key, 3)
        _, x_hat = reconstruct(cfg, params, x)
        eps = jax.random.normal(k_eps, (x.shape[0], cfg.latent_dim))
        loss, (mse, kl) = vae.batch_loss(cfg, params, vae.to_unit(cfg, x), eps, tcfg.recon_weight, tcfg.kl_weight)
        z_prior = jax.random.normal(k_prior, (n_prior, cfg.latent_dim))
        z_unif = jax.random.uniform(k_unif, (n_prior, cfg.latent_dim), minval=-1.0, maxval=1.0)
        return x_hat, loss, mse, kl, vae.decode(cfg, params, z_prior), vae.decode(cfg, params, z_unif)

    out = jax.device_get(measure(params, jnp.asarray(test_ds.joints_deg), jax.random.key(seed)))
    x_hat, loss, mse, kl, pose_prior, pose_unif = out
    err = np.asarray(x_hat, np.float64) - test_ds.joints_deg.astype(np.float64)
    joint_names = C.POSE_JOINTS if cfg.n_joints == len(C.POSE_JOINTS) else tuple(f"j{i}" for i in range(cfg.n_joints))
    per_kind = {}
    for i, name in enumerate(test_ds.kind_names):
        m = test_ds.kind == i
        if m.any():
            per_kind[name] = float(np.sqrt(np.mean(err[m] ** 2)))
    centred = test_ds.joints_deg - test_ds.joints_deg.mean(axis=0)
    limits = np.array(cfg.limits_deg)
    return {
        "n_test": len(test_ds),
        "test_rmse_deg": float(np.sqrt(np.mean(err**2))),
        "test_mae_deg": float(np.mean(np.abs(err))),
        "test_rmse_deg_per_joint": {n: float(v) for n, v in zip(joint_names, np.sqrt(np.mean(err**2, axis=0)))},
        "test_rmse_deg_per_kind": per_kind,
        "test_kl": float(kl),
        "test_mse_unit": float(mse),
        "test_loss": float(loss),
        "mean_predictor_rmse_deg": float(np.sqrt(np.mean(centred.astype(np.float64) ** 2))),
        "n_prior": n_prior,
        "prior_within_limits": float(np.mean(pose_within_limits(pose_prior, limits, coupled=False))),
        "prior_within_limits_and_coupled": float(np.mean(pose_within_limits(pose_prior, limits))),
        "uniform_within_limits_and_coupled": float(np.mean(pose_within_limits(pose_unif, limits))),
        "test_data_within_limits_and_coupled": float(np.mean(pose_within_limits(test_ds.joints_deg, limits))),
    }


def latent_size_table(
    train_ds: PoseDataset,
    test_ds: PoseDataset,
    sizes: Sequence[int] = (2, 3, 4),
    tcfg: TrainConfig = TrainConfig(),
    widths: Sequence[int] = (6,),
) -> list[dict[str, Any]]:
    """Train one VAE per latent size and measure it.

    Returns:
      One row per size: ``latent_dim``, ``test_rmse_deg``, ``prior_within_limits_and_coupled``,
      ``train_seconds`` (compile + run), ``compile_seconds``, ``run_seconds``.
    """
    rows = []
    for d in sizes:
        cfg = default_model_config(latent_dim=int(d), encoder_widths=widths, decoder_widths=widths)
        res = train_vae(train_ds, test_ds, cfg, tcfg)
        m = evaluate(cfg, tcfg, res.params, test_ds, n_prior=20_000)
        rows.append(
            {
                "latent_dim": int(d),
                "test_rmse_deg": m["test_rmse_deg"],
                "prior_within_limits_and_coupled": m["prior_within_limits_and_coupled"],
                "train_seconds": res.seconds,
                "compile_seconds": res.compile_seconds,
                "run_seconds": res.run_seconds,
            }
        )
    return rows


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A plain-text table of dict rows (floats with 4 significant digits)."""

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    cells = [[fmt(r[c]) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The whole run behind ``oneshot train-vae``


FIGURE_FILES = ("vae_training_curve.png", "vae_pose_grid.png", "vae_wrist_over_latent.png")
"""The PNG figures ``write_figures`` writes."""

LATENT_SIZES_FILE = "latent_sizes.json"

CHECKPOINT_FILES = (vae.PARAMS_FILE, vae.CONFIG_FILE, vae.METRICS_FILE, vae.ONNX_FILE, LATENT_SIZES_FILE)
"""Everything ``run_train_vae`` may write into a checkpoint folder."""


def write_figures(
    figures_dir: str | os.PathLike,
    cfg: vae.VAEConfig,
    params: vae.Params,
    history: Mapping[str, np.ndarray],
    test_ds: PoseDataset,
    pose_drawer: Callable | None = None,
) -> list[Path]:
    """Write the training curve (Fig. 4), the decoded pose grid (Fig. 5) and the wrist over the latent
    plane (Fig. 6) as PNG files; returns their paths.

    Args:
      pose_drawer: how Fig. 5 draws a pose, ``draw(ax, pose_deg)`` (default: a stick figure from the
        kinematics; ``eval.figures_vae.image_drawer(render)`` adapts a robot renderer).
    """
    from eval import figures_vae as F

    d = Path(figures_dir)
    G = jax.jit(vae.make_generator(cfg, params))
    mu, _ = jax.jit(lambda p, x: reconstruct(cfg, p, x))(params, jnp.asarray(test_ds.joints_deg))
    pts = test_ds.points_m if test_ds.points_m is not None else F.pose_points_np(test_ds.joints_deg)
    curve, grid, wrist = FIGURE_FILES
    return [
        F.plot_training_curve(history, d / curve),
        F.plot_pose_grid(
            lambda z: np.asarray(G(z)), d / grid, cfg.latent_dim, draw=pose_drawer or F.draw_stick_figure
        ),
        F.plot_wrist_over_latent(np.asarray(mu), pts, d / wrist),
    ]


def run_train_vae(
    data: str | os.PathLike | PoseDataset,
    out_dir: str | os.PathLike,
    cfg: vae.VAEConfig | None = None,
    tcfg: TrainConfig = TrainConfig(),
    figures_dir: str | os.PathLike | None = None,
    latent_sizes: Sequence[int] | None = None,
    onnx: bool = True,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train, evaluate and save a VAE checkpoint (``params.npz``, ``config.json``, ``metrics.json``,
    optionally ``decoder.onnx``, figures and a latent-size table ``latent_sizes.json``).

    The output folders are checked before any work. Files of an earlier run in ``out_dir`` that this
    run does not write again (``decoder.onnx`` without ``onnx``, ``latent_sizes.json`` without
    ``latent_sizes``) would no longer match the new parameters: they are removed, and said.

    Args:
      data: a dataset ``.npz`` path (see ``load_pose_dataset``) or a ``PoseDataset``.
      out_dir: the checkpoint folder.
      cfg: the model (default ``default_model_config()``).
      tcfg: the hyper-parameters.
      figures_dir: where to write the PNG figures, or None.
      latent_sizes: latent sizes to tabulate (one extra training each), or None.

    Returns:
      The metrics written to ``metrics.json``.
    """
    from oneshot.io import check_output_dir, write_json

    check_output_dir(out_dir, "checkpoint folder", CHECKPOINT_FILES)
    if figures_dir is not None:
        check_output_dir(figures_dir, "figures folder", FIGURE_FILES)
    ds = data if isinstance(data, PoseDataset) else load_pose_dataset(data)
    cfg = cfg or default_model_config()
    train_ds, test_ds = split_dataset(ds, tcfg.test_fraction, tcfg.seed)
    log(f"train-vae: {len(train_ds)} train / {len(test_ds)} test poses, latent {cfg.latent_dim}, "
        f"{tcfg.epochs} epochs, batch {tcfg.batch_size}")
    res = train_vae(train_ds, test_ds, cfg, tcfg, progress=progress)
    metrics = {
        "train_seconds": res.seconds,
        "compile_seconds": res.compile_seconds,
        "run_seconds": res.run_seconds,
        "n_train": len(train_ds),
        **evaluate(cfg, tcfg, res.params, test_ds, seed=tcfg.seed),
        "history": {k: v.tolist() for k, v in res.history.items()},
        "device": jax.devices()[0].device_kind,
    }
    metrics["run"] = run_info(tcfg, cfg)
    data_info = {"n_samples": len(ds), "kind_names": list(ds.kind_names)}
    if not isinstance(data, PoseDataset):
        data_info["path"] = str(Path(data).resolve())
    out = vae.save_checkpoint(out_dir, cfg, res.params, {"train": tcfg.to_dict(), "data": data_info}, metrics)
    if onnx:
        vae.export_decoder_onnx(cfg, res.params, out / vae.ONNX_FILE)
    stale = [] if onnx else [vae.ONNX_FILE]
    stale += [] if latent_sizes else [LATENT_SIZES_FILE]
    for name in stale:
        if (out / name).is_file():
            (out / name).unlink()
            log(f"train-vae: removed {out / name} (from an earlier run; it does not match the new parameters)")
    log(
        f"train-vae: {res.seconds:.2f} s ({res.compile_seconds:.2f} s compiling); test RMSE "
        f"{metrics['test_rmse_deg']:.2f} deg (mean predictor {metrics['mean_predictor_rmse_deg']:.2f}); "
        f"KL {metrics['test_kl']:.2f}; prior latents within limits and coupled limits "
        f"{100 * metrics['prior_within_limits_and_coupled']:.2f}%"
    )
    log(f"train-vae: wrote {out}")
    if figures_dir is not None:
        from eval.figures_vae import image_drawer
        from robots.icub.model import PoseRenderer

        robot = PoseRenderer(camera="front", width=200, height=200)
        drawer = image_drawer(lambda pose: robot(pose, bgr=False))
        for p in write_figures(figures_dir, cfg, res.params, res.history, test_ds, pose_drawer=drawer):
            log(f"train-vae: wrote {p}")
        robot.close()
    if latent_sizes:
        rows = latent_size_table(
            train_ds, test_ds, latent_sizes, tcfg, widths=cfg.encoder_widths
        )
        write_json(out / LATENT_SIZES_FILE, {"rows": rows, "train": tcfg.to_dict(), "n_train": len(train_ds)})
        log(format_table(rows, ["latent_dim", "test_rmse_deg", "prior_within_limits_and_coupled", "train_seconds"]))
    return metrics
