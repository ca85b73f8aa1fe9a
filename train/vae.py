"""Training the VAE generator (``oneshot.vae``) on the natural-pose dataset, on the CPU in seconds.

The whole training is one jitted function (``make_train``): every random number drawn up front
(``_draws``: one permutation of the training poses per epoch, one flat vector of standard normals),
then ``lax.fori_loop`` over epochs and, inside each, over the batches, with the test loss evaluated
at the end of every epoch. Progress is shown per epoch through ``jax.debug.callback`` (so the run
stays a single compiled call with no per-step or per-epoch Python dispatch).

Most of the time to first result is XLA compiling this program on the CPU (LLVM, kernel by kernel),
so the program is written to compile few, small kernels without changing a bit of the result: the
steps read their noise in place from the one normal vector (no per-epoch copies, each of which
carried its own inlined erf_inv), the parameters and Adam's two moments are one stacked carry that
each step rewrites in one fused pass, and Adam's step count is the loop's. ``compile_train`` names
the compiler options; ``oneshot.compilation`` keeps the compiled program across processes.

One concept, training the VAE, from the hyper-parameters and the loss to the compiled program and the
run that writes a checkpoint. The pose dataset lives in ``train.poses`` and the test-set measures in
``train.vae_metrics`` (both re-exported here); figures and tables of a run are written outside train/
(``eval.figures_vae``), through ``run_train_vae``'s ``report``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array
from jax.flatten_util import ravel_pytree

from oneshot import vae
from oneshot.errors import InputError
from oneshot.provenance import run_info
from robots.icub import constants as C
from train.dataset import KIND_NAMES  # noqa: F401 (re-exported)
from train.poses import PoseDataset, load_pose_dataset, split_dataset
from train.poses import save_pose_dataset, synthetic_pose_dataset  # noqa: F401 (re-exported)
from train.vae_metrics import evaluate, pose_within_limits, reconstruct  # noqa: F401 (re-exported)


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


def _draws(cfg: vae.VAEConfig, tcfg: TrainConfig, n_train: int, n_test: int, key: Array) -> tuple[Array, Array]:
    """The random numbers of a training run, in the layout the compiled program reads them from.

    Returns:
      order (epochs, n_train) int32: a fresh permutation of the training poses per epoch;
      normal (epochs * (n_batches * batch_size + n_test) * latent_dim + n_init_noise,): standard
        normals laid out as [training steps' noise, epoch by epoch and batch by batch | each epoch's
        test-loss noise | the initial parameters' noise].
    """
    n_batches = n_train // tcfg.batch_size
    n_order = tcfg.epochs * n_train
    n_eps = tcfg.epochs * (n_batches * tcfg.batch_size + n_test) * cfg.latent_dim
    bits = jax.random.bits(key, (n_order + n_eps + vae.n_init_noise(cfg),))
    order = jnp.argsort(bits[:n_order].reshape(tcfg.epochs, n_train), axis=-1)
    return order.astype(jnp.int32), _normal_from_bits(bits[n_order:])


def training_randomness(
    cfg: vae.VAEConfig, tcfg: TrainConfig, n_train: int, n_test: int, key: Array
) -> tuple[Array, Array, Array, vae.Params]:
    """Every random number a training run uses, drawn in one call: the shuffles, the
    reparameterisation noise and the initial parameters (the very numbers ``make_train`` uses).

    Returns:
      order (epochs, n_batches * batch_size) int32: the training poses of each epoch's batches, in order;
      eps (epochs, n_batches, batch_size, latent_dim): the noise of each training step;
      eps_test (epochs, n_test, latent_dim): the noise of each epoch's test loss;
      the initial parameters (see ``oneshot.vae.params_from_normal``).
    """
    bs = tcfg.batch_size
    n_batches = n_train // bs
    order, normal = _draws(cfg, tcfg, n_train, n_test, key)
    n_step = tcfg.epochs * n_batches * bs * cfg.latent_dim
    n_eps = n_step + tcfg.epochs * n_test * cfg.latent_dim
    eps = normal[:n_step].reshape(tcfg.epochs, n_batches, bs, cfg.latent_dim)
    eps_test = normal[n_step:n_eps].reshape(tcfg.epochs, n_test, cfg.latent_dim)
    return order[:, : n_batches * bs], eps, eps_test, vae.params_from_normal(cfg, normal[n_eps:])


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
    n_batches = n_train // tcfg.batch_size
    if n_batches < 1:
        raise InputError(f"training set of {n_train} poses is smaller than one batch of {tcfg.batch_size}")
    tx = optax.adam(tcfg.learning_rate)

    def train(key, x_train_deg, x_test_deg):
        x_train = vae.to_unit(cfg, x_train_deg)
        x_test = vae.to_unit(cfg, x_test_deg)
        n_test = x_test.shape[0]
        order, normal = _draws(cfg, tcfg, n_train, n_test, key)
        n_eps = tcfg.epochs * (n_batches * tcfg.batch_size + n_test) * cfg.latent_dim
        flat, unravel = ravel_pytree(vae.params_from_normal(cfg, normal[n_eps:]))
        adam0 = tx.init(flat)
        state = jnp.stack([flat, *(optax.tree_utils.tree_get(adam0, k) for k in ("mu", "nu"))])
        epoch = _epoch_fn(cfg, tcfg, tx, adam0, unravel, (x_train, x_test), (order, normal), progress, margin_fn)
        # The per-step losses buffer is filled once, not once per epoch: each epoch overwrites all of it.
        losses = jnp.zeros(n_batches, jnp.float32)
        hist = jnp.zeros((len(HISTORY_NAMES), tcfg.epochs), jnp.float32)
        state, _, hist = jax.lax.fori_loop(0, tcfg.epochs, epoch, (state, losses, hist))
        return unravel(state[0]), dict(zip(HISTORY_NAMES, hist))

    return train


HISTORY_NAMES = ("train_loss", "test_loss", "test_mse", "test_kl", "test_violation")
"""The per-epoch measures ``make_train``'s training function returns, in this order."""


def _epoch_fn(cfg, tcfg, tx, adam0, unravel, data, draws, progress, margin_fn) -> Callable:
    """One epoch of ``make_train``'s program, for ``lax.fori_loop`` over the epochs.

    ``epoch(i, (state, hist))`` runs epoch i's Adam steps over its batches, then measures the test set
    and writes (mean train loss, test ELBO, MSE, KL, violation) into column i of ``hist``. ``state``
    stacks the flat parameters and Adam's two moments, (3, n_params): one array that each step
    rewrites in one pass; Adam's step count is the global step number, and ``adam0`` (the initial
    Adam state) gives its structure. ``data`` is (x_train, x_test) in unit space and ``draws`` the
    (order, normal) of ``_draws``: each step reads its poses and noise straight from them (a gather
    and a dynamic slice), so the program holds one copy of the random numbers.
    """
    (x_train, x_test), (order, normal) = data, draws
    bs, latent, n_test = tcfg.batch_size, cfg.latent_dim, x_test.shape[0]
    n_batches = x_train.shape[0] // bs
    test_offset = tcfg.epochs * n_batches * bs * latent

    def loss_fn(params, x, eps):
        loss, (elbo, mse, kl, _) = training_loss(cfg, tcfg, params, x, eps, margin_fn)
        return loss, (elbo, mse, kl)

    # The test-set measure always includes the violation (weight 1; only the ELBO is reported as loss).
    test_tcfg = dataclasses.replace(tcfg, constraint_weight=1.0)
    grad_fn = jax.value_and_grad(lambda f, x, e: loss_fn(unravel(f), x, e), has_aux=True)

    def epoch(i, carry):
        def step(b, carry):
            state, losses = carry
            x = jax.lax.dynamic_slice_in_dim(xs, b * bs, bs)
            e = jax.lax.dynamic_slice_in_dim(normal, (i * n_batches + b) * (bs * latent), bs * latent)
            (loss, _), grads = grad_fn(state[0], x, e.reshape(bs, latent))
            adam = optax.tree_utils.tree_set(adam0, count=i * n_batches + b, mu=state[1], nu=state[2])
            updates, adam = tx.update(grads, adam, state[0])
            mu, nu = (optax.tree_utils.tree_get(adam, k) for k in ("mu", "nu"))
            return jnp.stack([optax.apply_updates(state[0], updates), mu, nu]), jax.lax.dynamic_update_index_in_dim(losses, loss, b, 0)

        state, losses, hist = carry
        xs = x_train[jax.lax.dynamic_index_in_dim(order, i, keepdims=False)[: n_batches * bs]]
        state, losses = jax.lax.fori_loop(0, n_batches, step, (state, losses))
        e_test = jax.lax.dynamic_slice_in_dim(normal, test_offset + i * (n_test * latent), n_test * latent)
        _, test = training_loss(cfg, test_tcfg, unravel(state[0]), x_test, e_test.reshape(n_test, latent), margin_fn)
        train_loss = jnp.mean(losses)
        if progress is not None:
            jax.debug.callback(progress, i, train_loss, test[0])
        return state, losses, jax.lax.dynamic_update_index_in_dim(hist, jnp.stack([train_loss, *test]), i, 1)

    return epoch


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


# ---------------------------------------------------------------------------------------------
# The whole run behind ``oneshot train-vae``


LATENT_SIZES_FILE = "latent_sizes.json"

CHECKPOINT_FILES = (vae.PARAMS_FILE, vae.CONFIG_FILE, vae.METRICS_FILE, vae.ONNX_FILE, LATENT_SIZES_FILE)
"""Everything ``run_train_vae`` may write into a checkpoint folder."""


@dataclasses.dataclass(frozen=True)
class TrainRun:
    """What ``run_train_vae`` made, handed to its ``report`` once the checkpoint is written.

    Attributes:
      out_dir: the checkpoint folder.
      cfg, tcfg: model and hyper-parameters.
      params: the trained parameters.
      history: per-epoch history (NumPy), as ``TrainResult.history``.
      test_ds: the held-out poses.
      metrics: what ``metrics.json`` holds.
      latent_rows: the rows of ``latent_sizes.json`` (see ``latent_size_table``), or None.
    """

    out_dir: Path
    cfg: vae.VAEConfig
    tcfg: TrainConfig
    params: vae.Params
    history: dict[str, np.ndarray]
    test_ds: PoseDataset
    metrics: dict[str, Any]
    latent_rows: list[dict[str, Any]] | None


def run_train_vae(
    data: str | os.PathLike | PoseDataset,
    out_dir: str | os.PathLike,
    cfg: vae.VAEConfig | None = None,
    tcfg: TrainConfig = TrainConfig(),
    latent_sizes: Sequence[int] | None = None,
    onnx: bool = True,
    progress: bool = True,
    log: Callable[[str], None] = print,
    report: Callable[[TrainRun], None] | None = None,
) -> dict[str, Any]:
    """Train, evaluate and save a VAE checkpoint (``params.npz``, ``config.json``, ``metrics.json``,
    optionally ``decoder.onnx`` and a latent-size table ``latent_sizes.json``).

    The checkpoint folder is checked before any work. Files of an earlier run in ``out_dir`` that this
    run does not write again (``decoder.onnx`` without ``onnx``, ``latent_sizes.json`` without
    ``latent_sizes``) would no longer match the new parameters: they are removed, and said.

    Args:
      data: a dataset ``.npz`` path (see ``load_pose_dataset``) or a ``PoseDataset``.
      out_dir: the checkpoint folder.
      cfg: the model (default ``default_model_config()``).
      tcfg: the hyper-parameters.
      latent_sizes: latent sizes to tabulate (one extra training each), or None.
      report: called last with the ``TrainRun`` (``eval.figures_vae.train_vae_report`` writes the
        figures and logs the latent-size table), or None.

    Returns:
      The metrics written to ``metrics.json``.
    """
    from oneshot.io import check_output_dir, write_json

    check_output_dir(out_dir, "checkpoint folder", CHECKPOINT_FILES)
    ds = data if isinstance(data, PoseDataset) else load_pose_dataset(data)
    cfg = cfg or default_model_config()
    train_ds, test_ds = split_dataset(ds, tcfg.test_fraction, tcfg.seed)
    log(f"train-vae: {len(train_ds)} train / {len(test_ds)} test poses, latent {cfg.latent_dim}, "
        f"{tcfg.epochs} epochs, batch {tcfg.batch_size}")
    res = train_vae(train_ds, test_ds, cfg, tcfg, progress=progress)
    metrics = _run_metrics(res, len(train_ds), test_ds)
    data_info = {"n_samples": len(ds), "kind_names": list(ds.kind_names)}
    if not isinstance(data, PoseDataset):
        data_info["path"] = str(Path(data).resolve())
    out = vae.save_checkpoint(out_dir, cfg, res.params, {"train": tcfg.to_dict(), "data": data_info}, metrics)
    if onnx:
        vae.export_decoder_onnx(cfg, res.params, out / vae.ONNX_FILE)
    _remove_stale(out, onnx, bool(latent_sizes), log)
    _log_summary(res, metrics, log)
    log(f"train-vae: wrote {out}")
    rows = None
    if latent_sizes:
        rows = latent_size_table(train_ds, test_ds, latent_sizes, tcfg, widths=cfg.encoder_widths)
        write_json(out / LATENT_SIZES_FILE, {"rows": rows, "train": tcfg.to_dict(), "n_train": len(train_ds)})
    if report is not None:
        report(TrainRun(out, cfg, tcfg, res.params, res.history, test_ds, metrics, rows))
    return metrics


def _run_metrics(res: TrainResult, n_train: int, test_ds: PoseDataset) -> dict[str, Any]:
    """What ``metrics.json`` holds: timings, the test-set measures (``evaluate``), the history, the device."""
    return {
        "train_seconds": res.seconds,
        "compile_seconds": res.compile_seconds,
        "run_seconds": res.run_seconds,
        "n_train": n_train,
        **evaluate(res.cfg, res.tcfg, res.params, test_ds, seed=res.tcfg.seed),
        "history": {k: v.tolist() for k, v in res.history.items()},
        "device": jax.devices()[0].device_kind,
        "run": run_info(res.tcfg, res.cfg),
    }


def _remove_stale(out: Path, onnx: bool, latent_sizes: bool, log: Callable[[str], None]) -> None:
    """Remove the files of an earlier run in ``out`` that this run does not write again."""
    stale = [] if onnx else [vae.ONNX_FILE]
    stale += [] if latent_sizes else [LATENT_SIZES_FILE]
    for name in stale:
        if (out / name).is_file():
            (out / name).unlink()
            log(f"train-vae: removed {out / name} (from an earlier run; it does not match the new parameters)")


def _log_summary(res: TrainResult, metrics: dict[str, Any], log: Callable[[str], None]) -> None:
    log(
        f"train-vae: {res.seconds:.2f} s ({res.compile_seconds:.2f} s compiling); test RMSE "
        f"{metrics['test_rmse_deg']:.2f} deg (mean predictor {metrics['mean_predictor_rmse_deg']:.2f}); "
        f"KL {metrics['test_kl']:.2f}; prior latents within limits and coupled limits "
        f"{100 * metrics['prior_within_limits_and_coupled']:.2f}%"
    )
