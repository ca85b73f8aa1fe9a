"""The pose dataset as training reads it: ``PoseDataset``, its ``.npz`` layout, a seeded split, and a
synthetic stand-in for tests and benchmarks (``train.dataset`` builds the real one by IK).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np

from oneshot.errors import InputError
from oneshot.io import read_npz, write_npz
from robots.icub import constants as C
from robots.icub.kinematics import pose_points
from train.dataset import KIND_NAMES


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
