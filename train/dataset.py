"""The natural-pose dataset: IK over the paper's reachable grid, collision filters, four kinds of samples.

1. Targets on a grid (10 mm steps, x in [-300, 200], y in [-60, 400], z in [-110, 470] mm in the right
   arm's root frame: 141,423 targets; the left arm's grid is mirrored in y).
2. Each target is solved from the same rest-like seed by ``robots.icub.ik`` (FABRIK on the DH chain
   under joint and coupled limits) and kept when the wrist lands within 1 mm: the reachable set.
3. Poses whose arm touches the torso or head (MuJoCo collision geometry) are removed.
4. N samples (default the paper's 60,000), each of one kind with equal probability: left arm only,
   right arm only, both arms symmetric (equal angles = mirrored pose), both arms different. The idle
   arm of a one-arm sample is at ``constants.IDLE_DEG`` (iCub_SIM's home pose, roll raised to keep the
   coupled limits). Two-arm samples whose arms touch each other
   (and one-arm samples whose moving arm touches the resting one) are drawn again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import numpy as np

from oneshot import io
from oneshot.errors import InputError
from oneshot.paths import cache_dir
from oneshot.provenance import run_info
from robots.icub import constants as C
from robots.icub import ik
from robots.icub.kinematics import arm_points, pose_points

KIND_NAMES = ("left", "right", "symmetric", "different")
"""Sample kinds of the pose dataset: one arm moves (left / right), both mirrored, both independent."""
FIGURE_FILE = "fig2_reachable.png"
FORMAT_VERSION = 2


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Settings of the dataset; the file stores them and a rerun with equal settings reuses it.

    Attributes:
      step_mm: grid step of the wrist targets [mm].
      x_mm: MIN,MAX of the grid along x in the right arm's root frame [mm].
      y_mm: MIN,MAX of the grid along y [mm] (mirrored for the left arm).
      z_mm: MIN,MAX of the grid along z [mm].
      samples: poses drawn (the paper: 60,000).
      seed: seeds the sample kinds and the poses drawn.
      tol_mm: a target is reachable when IK puts the wrist within this distance of it [mm].
      collision_filter: remove poses whose arm touches the body, redraw arm-arm contacts.
      ik_iterations: FABRIK iterations per target.
      chunk: targets per IK call (one compilation for all chunks).
    """

    step_mm: float = 10.0
    x_mm: tuple[float, float] = dataclasses.field(default=(-300.0, 200.0), metadata={"metavar": ("MIN", "MAX")})
    y_mm: tuple[float, float] = dataclasses.field(default=(-60.0, 400.0), metadata={"metavar": ("MIN", "MAX")})
    z_mm: tuple[float, float] = dataclasses.field(default=(-110.0, 470.0), metadata={"metavar": ("MIN", "MAX")})
    samples: int = 60_000
    seed: int = 0
    tol_mm: float = 1.0
    collision_filter: bool = True
    ik_iterations: int = ik.IKConfig.iterations
    chunk: int = 32_768

    def __post_init__(self):
        # Settings are hashed into the cache name: 30 and 30.0 must name the same dataset.
        for name in ("step_mm", "tol_mm"):
            object.__setattr__(self, name, float(getattr(self, name)))
        for name in ("x_mm", "y_mm", "z_mm"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        for name in ("samples", "seed", "ik_iterations", "chunk"):
            object.__setattr__(self, name, int(getattr(self, name)))

    @classmethod
    def quick(cls) -> "DatasetConfig":
        """A coarse grid and a tenth of the samples: the dataset of quick runs and tests."""
        return cls(step_mm=30.0, samples=6000)

    def validate(self) -> "DatasetConfig":
        if not np.isfinite(self.step_mm) or self.step_mm <= 0:
            raise InputError(f"grid step must be > 0 mm, got {self.step_mm}")
        for name in ("x_mm", "y_mm", "z_mm"):
            lo, hi = getattr(self, name)
            if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
                raise InputError(f"{name[0]} range [{lo}, {hi}] mm is empty: need min <= max")
        if self.samples <= 0:
            raise InputError(f"sample count must be > 0, got {self.samples}")
        if self.tol_mm <= 0:
            raise InputError(f"IK tolerance must be > 0 mm, got {self.tol_mm}")
        if self.ik_iterations <= 0 or self.chunk <= 0:
            raise InputError("IK iterations and chunk size must be > 0")
        return self

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        text = json.dumps({"v": FORMAT_VERSION, **self.to_json()}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


def default_path(config: DatasetConfig) -> Path:
    return cache_dir("datasets") / f"poses-{config.digest()}.npz"


def grid_targets(config: DatasetConfig, side: str = "right") -> np.ndarray:
    """(N, 3) wrist targets [m] of the grid for one arm (the left arm's is mirrored in y)."""
    axes = []
    for lo, hi in (config.x_mm, config.y_mm, config.z_mm):
        n = int(np.floor((hi - lo) / config.step_mm + 1e-9)) + 1
        axes.append(lo + config.step_mm * np.arange(n))
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) / 1000.0
    if side == "left":
        g = g * np.array([1.0, -1.0, 1.0])
    return g


def reach_shell(side: str, config: ik.IKConfig = ik.IKConfig()) -> tuple[np.ndarray, float, float]:
    """Shoulder centre [m] and the min/max wrist distance from it over the elbow's range.

    All three shoulder joints turn about axes through the shoulder centre, so the wrist's distance
    from it depends on the elbow alone: targets outside this shell are unreachable for any angles.
    """
    elbow = np.linspace(*config.limits_deg()[3], 2001)
    q = np.zeros((len(elbow), 7))
    q[:, 3], q[:, 4] = elbow, config.prosup_deg
    pts = np.asarray(arm_points(q, side), np.float64)
    dist = np.linalg.norm(pts[:, 2] - pts[:, 0], axis=-1)
    return pts[0, 0], float(dist.min()), float(dist.max())


def solve_reachable(config: DatasetConfig, side: str, progress: bool = True) -> dict:
    """IK over one arm's grid: the reachable targets and their natural poses, with counts."""
    from tqdm import tqdm

    ik_config = ik.IKConfig(iterations=config.ik_iterations, tol_m=config.tol_mm / 1000.0)
    targets = grid_targets(config, side)
    shoulder, dmin, dmax = reach_shell(side, ik_config)
    dist = np.linalg.norm(targets - shoulder, axis=-1)
    slack = config.tol_mm / 1000.0
    candidates = np.flatnonzero((dist >= dmin - slack) & (dist <= dmax + slack))
    q = np.zeros((len(targets), ik.N_SOLVED), np.float32)
    err = np.full(len(targets), np.inf, np.float32)
    t0 = time.perf_counter()
    chunk = min(config.chunk, 1 << int(np.ceil(np.log2(max(len(candidates), 1)))))
    with tqdm(total=len(candidates), desc=f"IK {side} arm", unit="target", disable=not progress,
              leave=False) as bar:
        for start in range(0, len(candidates), chunk):
            idx = candidates[start:start + chunk]
            padded = np.concatenate([idx, np.repeat(idx[:1], chunk - len(idx))])  # one compilation
            qi, ei, _ = ik.solve(targets[padded], side, ik_config)
            q[idx], err[idx] = qi[: len(idx)], ei[: len(idx)]
            bar.update(len(idx))
    seconds = time.perf_counter() - t0
    kept = err < ik_config.tol_m
    q7 = ik.arm_q7(q[kept], ik_config)
    legal = C.within_limits(q7, tol=1e-3)
    return {
        "targets": targets,
        "kept": np.flatnonzero(kept)[legal],
        "q7": q7[legal],
        "err_m": err[kept][legal],
        "counts": {
            "grid": int(len(targets)),
            "in_reach_shell": int(len(candidates)),
            "ik_within_tol": int(kept.sum()),
            "ik_outside_limits": int((~legal).sum()),
        },
        "seconds": seconds,
    }


def build(config: DatasetConfig, progress: bool = True) -> dict:
    """Build the dataset in memory: the arrays of the .npz file (see ``save``).

    Stages: the reachable set of each arm (IK over the grid, poses touching the body removed); the
    samples of the four kinds drawn from those sets (arm-arm contacts drawn again); the arrays."""
    from robots.icub.collision import CollisionChecker

    config.validate()
    t0 = time.perf_counter()
    checker = CollisionChecker() if config.collision_filter else None
    reach, counts = _reachable_sets(config, checker, progress)
    kinds, right, left, redrawn = _draw_samples(config, reach, checker)
    joints = np.concatenate([right[:, :5], left[:, :5]], axis=1)
    points = np.asarray(pose_points(joints), np.float64)
    meta = {"config": config.to_json(), "counts": counts, "redrawn_arm_arm_collisions": redrawn,
            "format_version": FORMAT_VERSION, "build_seconds": time.perf_counter() - t0,
            "run": run_info(config)}
    return _sample_arrays(config, joints, kinds, points, meta) | _reach_arrays(reach)


def _reachable_sets(config: DatasetConfig, checker, progress: bool) -> tuple[dict, dict]:
    """Per arm: the IK solutions kept (``solve_reachable``) less those touching the torso or head,
    and the counts of each filter; InputError if an arm keeps none."""
    reach, counts = {}, {}
    for side in C.SIDES:
        r = solve_reachable(config, side, progress)
        c = dict(r["counts"])
        if checker is not None:
            hits = checker.arm_hits_body(r["q7"], side)
            c["collide_with_body"] = int(hits.sum())
            r = {**r, "kept": r["kept"][~hits], "q7": r["q7"][~hits], "err_m": r["err_m"][~hits]}
        c["reachable"] = int(len(r["kept"]))
        c["ik_seconds"] = r["seconds"]
        reach[side], counts[side] = r, c
    for side in C.SIDES:
        if counts[side]["reachable"] == 0:
            raise InputError(f"no reachable target for the {side} arm: the grid misses the arm's workspace")
    return reach, counts


def _draw_samples(config: DatasetConfig, reach: dict, checker) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(kinds (N,) int8, right (N, 7), left (N, 7) [deg], redraws per kind): a kind per sample, then
    its poses; samples whose arms touch are drawn again, up to 100 times (RuntimeError beyond)."""
    rng = np.random.default_rng(config.seed)
    kinds = rng.integers(0, len(KIND_NAMES), size=config.samples).astype(np.int8)
    right = np.broadcast_to(C.IDLE_DEG, (config.samples, 7)).copy()
    left = right.copy()
    redrawn = {k: 0 for k in KIND_NAMES}
    rows = np.arange(config.samples)
    _draw_poses(rng, reach, kinds, rows, right, left)
    for _ in range(100):
        if checker is None or not len(rows):
            break
        _, _, arms = checker.contacts(right[rows], left[rows])
        rows = rows[arms]
        for k in kinds[rows]:
            redrawn[KIND_NAMES[k]] += 1
        if len(rows):
            _draw_poses(rng, reach, kinds, rows, right, left)
    if checker is not None and len(rows):
        raise RuntimeError(f"{len(rows)} samples still collide after 100 redraws")
    return kinds, right, left, redrawn


def _draw_poses(rng: np.random.Generator, reach: dict, kinds: np.ndarray, rows: np.ndarray, right: np.ndarray,
                left: np.ndarray) -> None:
    """Fill ``right[rows]`` and ``left[rows]`` in place: a reachable pose for each moving arm of the
    rows' kinds (symmetric: the left arm takes the right arm's angles), the idle pose otherwise."""
    k = kinds[rows]
    ri = rng.integers(0, len(reach["right"]["q7"]), size=len(rows))
    li = rng.integers(0, len(reach["left"]["q7"]), size=len(rows))
    r_pose, l_pose = reach["right"]["q7"][ri], reach["left"]["q7"][li]
    right[rows] = np.where((k == 1)[:, None] | (k == 3)[:, None], r_pose, C.IDLE_DEG)
    right[rows] = np.where((k == 2)[:, None], r_pose, right[rows])
    left[rows] = np.where((k == 0)[:, None] | (k == 3)[:, None], l_pose, C.IDLE_DEG)
    left[rows] = np.where((k == 2)[:, None], r_pose, left[rows])  # symmetric: equal angles


def _sample_arrays(config: DatasetConfig, joints: np.ndarray, kinds: np.ndarray, points: np.ndarray,
                   meta: dict) -> dict:
    """The samples' arrays of the file, with the metadata as JSON."""
    return {
        "joints_deg": joints.astype(np.float32),
        "kind": kinds,
        "kind_names": np.array(KIND_NAMES),
        "joint_names": np.array(C.POSE_JOINTS),
        "points_m": points.astype(np.float32),
        "meta_json": np.array(json.dumps(meta)),
        "seed": np.array(config.seed),
    }


def _reach_arrays(reach: dict) -> dict:
    """The reachable sets' arrays of the file: joints, targets, IK errors and arm points per arm."""
    out = {}
    for side in C.SIDES:
        r = reach[side]
        out[f"reach_{side}_joints_deg"] = r["q7"][:, :5].astype(np.float32)
        out[f"reach_{side}_targets_m"] = r["targets"][r["kept"]].astype(np.float32)
        out[f"reach_{side}_error_m"] = r["err_m"].astype(np.float32)
        out[f"reach_{side}_points_m"] = np.asarray(arm_points(r["q7"], side), np.float32)
    return out


def save(path: str | Path, arrays: dict) -> Path:
    return io.write_npz(path, **arrays)


def load(path: str | Path) -> dict:
    """Load a dataset file; InputError if it is missing, corrupt or lacks a field."""
    path = Path(path)
    data = io.read_npz(path, "dataset file", hint="(make one with `oneshot dataset`)")
    for key, shape in (("joints_deg", (None, 10)), ("kind", (None,)), ("points_m", (None, 2, 4, 3))):
        if key not in data:
            raise InputError(f"{path}: field {key!r} is missing")
        arr = data[key]
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            raise InputError(f"{path}: field {key!r} has shape {arr.shape}, expected {shape}")
    return data


def meta(data: dict) -> dict:
    return json.loads(str(data["meta_json"])) if "meta_json" in data else {}


def ensure(config: DatasetConfig, path: str | Path | None = None, progress: bool = True,
           force: bool = False) -> tuple[Path, dict, bool]:
    """The dataset for ``config`` at ``path`` (default: the cache), built only if missing or made
    with other settings. Returns (path, arrays, built)."""
    from oneshot.paths import build_lock

    config.validate()
    path = io.check_output_file(path, "dataset path") if path is not None else default_path(config)
    io._prepare_dir(path)
    with build_lock(path):  # the lock file lives in the cache folder, not beside ``path``
        if path.exists() and not force:
            try:
                data = load(path)
                if meta(data).get("config") == json.loads(json.dumps(config.to_json())):
                    return path, data, False
            except InputError:
                pass
        data = build(config, progress)
        save(path, data)
    return path, data, True


def figure_reachable(data: dict, path: str | Path) -> Path:
    """The paper's Figure 2: coordinates reachable by the elbow and by the wrist, both arms."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(13, 8), layout="constrained")  # no label over another
    views = (("x", "y", 0, 1), ("x", "z", 0, 2), ("y", "z", 1, 2))
    colors = {"right": "tab:red", "left": "tab:blue"}
    for row, (point, k) in enumerate((("elbow", 1), ("wrist", 2))):
        for col, (a, b, i, j) in enumerate(views):
            ax = axes[row, col]
            for side in C.SIDES:
                p = data[f"reach_{side}_points_m"][:, k] * 1000
                ax.scatter(p[:, i], p[:, j], s=0.3, alpha=0.25, color=colors[side],
                           label=f"{side} ({len(p)})", rasterized=True)
            ax.set_xlabel(f"{a} [mm]")
            ax.set_ylabel(f"{b} [mm]")
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title(f"{point}: {a}-{b}")
    # one legend below the panels, where it hides no point
    fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=2, markerscale=20)
    fig.suptitle("Coordinates reachable by the elbow and the wrist (iCub root frame; x backward)")
    return io.save_figure(fig, path)
