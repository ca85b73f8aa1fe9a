"""Figures of the VAE generator: the training curve (paper's Fig. 4), poses decoded over a latent grid
(Fig. 5) and the wrist position of each arm over the latent plane (Fig. 6); and the latent-size table.

Fig. 5 draws each pose with a ``PoseDrawer``, ``draw(ax, pose_deg)``: by default a front-view stick
figure from the DH kinematics; ``image_drawer(render)`` turns any renderer ``pose_deg -> image`` (the
MuJoCo scene, say) into a drawer, so the figure code stays the same.

``train_vae_report`` is what ``oneshot train-vae`` hands to ``train.vae.run_train_vae`` as its
``report``: it writes the figures (``write_figures``, Fig. 5 rendered by the MuJoCo iCub) and logs the
latent-size table (``format_table``).
"""

from __future__ import annotations

import functools
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from oneshot.io import save_figure

PoseDrawer = Callable[[object, np.ndarray], None]
"""``draw(ax, pose_deg)``: draw one (10,) pose in degrees into a matplotlib Axes."""

ARM_COLOURS = {"right": "tab:red", "left": "tab:blue"}
SIDES = ("right", "left")


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def front_view(points_m: np.ndarray) -> np.ndarray:
    """Project root-frame points onto the image plane of a viewer facing the robot.

    The robot looks along -x with z up, so a viewer in front sees the robot's right (+y) on the
    viewer's left: horizontal = -y, vertical = z.

    Args:
      points_m: (..., 3) metres in the iCub root frame.

    Returns:
      (..., 2) metres: (horizontal, vertical).
    """
    p = np.asarray(points_m)
    return np.stack([-p[..., 1], p[..., 2]], axis=-1)


@functools.cache
def _batched_pose_points():
    import jax

    from robots.icub.kinematics import pose_points

    return jax.jit(jax.vmap(pose_points))


def pose_points_np(pose_deg: np.ndarray) -> np.ndarray:
    """(..., 10) degrees -> (..., 2, 4, 3) metres: shoulder, elbow, wrist, hand of (right, left) arm."""
    q = np.asarray(pose_deg, np.float32)
    flat = q.reshape(-1, q.shape[-1])
    pts = np.asarray(_batched_pose_points()(flat))
    return pts.reshape(q.shape[:-1] + (2, 4, 3))


def draw_stick_figure(ax, pose_deg: np.ndarray) -> None:
    """Front-view stick figure of the iCub's arms (shoulder - elbow - wrist - hand) with a torso and
    head outline; right arm red, left arm blue."""
    pts = front_view(pose_points_np(pose_deg))  # (2, 4, 2)
    sh = pts[:, 0]
    ax.plot(sh[:, 0], sh[:, 1], color="0.3", lw=2)
    mid = sh.mean(axis=0)
    ax.plot([mid[0], mid[0]], [mid[1], -0.15], color="0.3", lw=2)
    ax.add_patch(_plt().Circle((mid[0], mid[1] + 0.14), 0.06, fill=False, color="0.3", lw=1.5))
    for i, side in enumerate(SIDES):
        ax.plot(pts[i, :, 0], pts[i, :, 1], "-o", color=ARM_COLOURS[side], lw=2, ms=3)
    ax.set_xlim(-0.5, 0.5)
    ax.set_ylim(-0.2, 0.55)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def image_drawer(render: Callable[[np.ndarray], np.ndarray]) -> PoseDrawer:
    """A ``PoseDrawer`` from a renderer ``render(pose_deg (10,)) -> (H, W, 3) RGB image``."""

    def draw(ax, pose_deg):
        ax.imshow(render(np.asarray(pose_deg)))
        ax.set_xticks([])
        ax.set_yticks([])

    return draw


def latent_grid(n: int = 5, extent: float = 2.0, latent_dim: int = 2) -> np.ndarray:
    """(n * n, latent_dim) latents on a square grid over [-extent, extent]^2 in the first two
    dimensions (others 0); row-major, the second dimension decreasing down the rows."""
    axis = np.linspace(-extent, extent, n)
    v1, v0 = np.meshgrid(axis[::-1], axis, indexing="ij")
    z = np.zeros((n * n, latent_dim), np.float32)
    z[:, 0] = v0.ravel()
    if latent_dim > 1:
        z[:, 1] = v1.ravel()
    return z


def plot_training_curve(history: Mapping[str, np.ndarray], path: str | os.PathLike) -> Path:
    """Fig. 4: train and test loss per epoch, and the test KL and reconstruction terms."""
    plt = _plt()
    tr = np.asarray(history["train_loss"])
    epochs = np.arange(1, len(tr) + 1)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(9, 3.4))
    a0.plot(epochs, tr, "o-", label="train (epoch mean, with the constraint term)")
    a0.plot(epochs, np.asarray(history["test_loss"]), "s-", label="test (end of epoch)")
    a0.set_xlabel("epoch")
    a0.set_ylabel("loss (negative ELBO)")
    a0.legend()
    a0.grid(alpha=0.3)
    if "test_kl" in history:
        a1.plot(epochs, np.asarray(history["test_kl"]), "o-", label="test KL (nats)")
    if "test_mse" in history:
        a1.plot(epochs, np.asarray(history["test_mse"]), "s-", label="test MSE (unit space)")
    if "test_violation" in history:
        a1.plot(epochs, np.asarray(history["test_violation"]), "^-", label="prior violation (deg)")
    a1.set_xlabel("epoch")
    a1.set_yscale("symlog", linthresh=1e-3)
    a1.legend()
    a1.grid(alpha=0.3)
    fig.suptitle("VAE training")
    return save_figure(fig, path)


def plot_pose_grid(
    G: Callable[[np.ndarray], np.ndarray],
    path: str | os.PathLike,
    latent_dim: int = 2,
    n: int = 5,
    extent: float = 2.0,
    draw: PoseDrawer = draw_stick_figure,
) -> Path:
    """Fig. 5: the poses G decodes from an n x n grid of latents over [-extent, extent]^2.

    Args:
      G: latent (N, latent_dim) -> pose (N, 10) degrees.
      draw: how one pose is drawn (default a stick figure; see ``image_drawer``).
    """
    plt = _plt()
    z = latent_grid(n, extent, latent_dim)
    poses = np.asarray(G(z))
    fig, axes = plt.subplots(n, n, figsize=(1.9 * n, 1.6 * n))
    for k, ax in enumerate(np.asarray(axes).ravel()):
        draw(ax, poses[k])
        ax.set_title(f"({z[k, 0]:.1f}, {z[k, 1] if latent_dim > 1 else 0:.1f})", fontsize=7)
    fig.suptitle("poses decoded over the latent grid (front view: the robot's right arm on the viewer's left)")
    return save_figure(fig, path)


def plot_wrist_over_latent(latents: np.ndarray, points_m: np.ndarray, path: str | os.PathLike) -> Path:
    """Fig. 6: for each arm, the wrist's x, y, z (mm) over the latent plane of the test set.

    Args:
      latents: (N, latent_dim) posterior means of the test poses (the first two dims are drawn).
      points_m: (N, 2, 4, 3) arm points of the same poses (right, left; wrist = index 2).
    """
    plt = _plt()
    lat = np.asarray(latents)
    wrist = np.asarray(points_m)[:, :, 2, :] * 1000.0
    fig, axes = plt.subplots(2, 3, figsize=(11, 6.4), sharex=True, sharey=True)
    v1 = lat[:, 1] if lat.shape[1] > 1 else np.zeros(len(lat))
    for i, side in enumerate(SIDES):
        for j, c in enumerate("xyz"):
            ax = axes[i, j]
            sc = ax.scatter(lat[:, 0], v1, c=wrist[:, i, j], s=2, cmap="viridis", rasterized=True)
            fig.colorbar(sc, ax=ax, label="mm")
            ax.set_title(f"{side} wrist {c}")
            if i == 1:
                ax.set_xlabel("latent 0")
            if j == 0:
                ax.set_ylabel("latent 1")
    fig.suptitle("wrist position over the latent plane (test set, posterior means)")
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------
# A training run's figures and table


FIGURE_FILES = ("vae_training_curve.png", "vae_pose_grid.png", "vae_wrist_over_latent.png")
"""The PNG figures ``write_figures`` writes."""

LATENT_TABLE_COLUMNS = ("latent_dim", "test_rmse_deg", "prior_within_limits_and_coupled", "train_seconds")
"""The columns of the latent-size table ``train_vae_report`` logs."""


def write_figures(figures_dir: str | os.PathLike, cfg, params, history: Mapping[str, np.ndarray], test_ds,
                  pose_drawer: PoseDrawer | None = None) -> list[Path]:
    """Write the training curve (Fig. 4), the decoded pose grid (Fig. 5) and the wrist over the latent
    plane (Fig. 6) as PNG files; returns their paths.

    Args:
      cfg, params: the model (``oneshot.vae.VAEConfig``) and its trained parameters.
      history: the per-epoch history of the training (``train.vae.TrainResult.history``).
      test_ds: the held-out poses (``train.poses.PoseDataset``), encoded for Fig. 6.
      pose_drawer: how Fig. 5 draws a pose, ``draw(ax, pose_deg)`` (default: a stick figure from the
        kinematics; ``image_drawer(render)`` adapts a robot renderer).
    """
    import jax
    import jax.numpy as jnp

    from oneshot import vae
    from train.vae_metrics import reconstruct

    d = Path(figures_dir)
    G = jax.jit(vae.make_generator(cfg, params))
    mu, _ = jax.jit(lambda p, x: reconstruct(cfg, p, x))(params, jnp.asarray(test_ds.joints_deg))
    pts = test_ds.points_m if test_ds.points_m is not None else pose_points_np(test_ds.joints_deg)
    curve, grid, wrist = FIGURE_FILES
    return [
        plot_training_curve(history, d / curve),
        plot_pose_grid(lambda z: np.asarray(G(z)), d / grid, cfg.latent_dim, draw=pose_drawer or draw_stick_figure),
        plot_wrist_over_latent(np.asarray(mu), pts, d / wrist),
    ]


def format_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A plain-text table of dict rows (floats with 4 significant digits)."""

    def fmt(v):
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    cells = [[fmt(r[c]) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(columns, widths))]
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)


def train_vae_report(figures_dir: str | os.PathLike | None = None, log: Callable[[str], None] = print) -> Callable:
    """The ``report`` of ``train.vae.run_train_vae`` behind ``oneshot train-vae``.

    The figures folder is checked here, before any training. The report writes the figures into
    ``figures_dir`` (when given), Fig. 5 rendered by the MuJoCo iCub from the front, and logs the
    latent-size table when the run made one.

    Returns:
      ``report(run: train.vae.TrainRun) -> None``.
    """
    from oneshot.io import check_output_dir

    if figures_dir is not None:
        check_output_dir(figures_dir, "figures folder", FIGURE_FILES)

    def report(run) -> None:
        if figures_dir is not None:
            from robots.icub.model import PoseRenderer

            robot = PoseRenderer(camera="front", width=200, height=200)
            try:
                drawer = image_drawer(lambda pose: robot(pose, bgr=False))
                paths = write_figures(figures_dir, run.cfg, run.params, run.history, run.test_ds, pose_drawer=drawer)
            finally:
                robot.close()
            for p in paths:
                log(f"train-vae: wrote {p}")
        if run.latent_rows:
            log(format_table(run.latent_rows, LATENT_TABLE_COLUMNS))

    return report
