"""What produced a result: the run's settings, package versions, the git commit and the device.

``run_info(*settings)`` is the block every driver writes into its metrics JSON under ``"run"``;
``stamp(path, *settings)`` adds settings sections to the block of a JSON file already written (a
command whose settings are not the driver's: ``oneshot trials`` runs the demo's driver).
Settings are recorded by their class name, ``{"DemoSpec": {...}}``, so that ``--config FILE``
finds the section of the dataclass it fills (``scripts.settings.load_settings``).

Nothing here fails a run: a missing package is ``None``, code outside a git checkout (or no ``git``
program) gives ``git_commit: None``, an unreadable device is said as ``{"error": ...}``.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = {
    "jax": ("jax",),
    "jaxlib": ("jaxlib",),
    "flax": ("flax",),
    "optax": ("optax",),
    "numpy": ("numpy",),
    "mujoco": ("mujoco",),
    "onnxruntime": ("onnxruntime", "onnxruntime-gpu"),
    "opencv": ("opencv-python-headless", "opencv-python", "opencv-contrib-python",
               "opencv-contrib-python-headless"),
}
"""Reported name -> the distributions that provide it (the first installed one is reported)."""

SOURCE_ROOT = Path(__file__).resolve().parents[1]
"""The folder holding the ``oneshot`` package: a git checkout's root when the code runs from one."""


def package_versions() -> dict[str, str | None]:
    """{name: installed version or None} for ``PACKAGES``."""
    out = {}
    for name, dists in PACKAGES.items():
        out[name] = None
        for dist in dists:
            try:
                out[name] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    return out


def _git(root: Path, *args: str) -> str | None:
    try:
        proc = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return proc.stdout.strip() if proc.returncode == 0 else None


def git_state(root: Path | None = None) -> dict[str, Any]:
    """{"git_commit": HEAD's hash or None, "git_dirty": tracked files changed since it, or None}.

    Only a checkout whose root is the code's own folder counts: a package installed into a
    virtual environment that happens to live inside some other repository reports None, not that
    repository's commit."""
    root = SOURCE_ROOT if root is None else Path(root)
    if not (root / ".git").exists():  # a folder in a normal checkout, a file in a git worktree
        return {"git_commit": None, "git_dirty": None}
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no") if commit else None
    return {"git_commit": commit or None, "git_dirty": None if status is None else bool(status)}


def cpu_model(cpuinfo: str | Path = "/proc/cpuinfo") -> str | None:
    """The CPU's model name from ``/proc/cpuinfo`` (Linux), else what ``platform`` says, else None."""
    try:
        for line in Path(cpuinfo).read_text(errors="replace").splitlines():
            key, _, value = line.partition(":")
            if key.strip() in ("model name", "Model", "cpu model") and value.strip():
                return value.strip()
    except OSError:
        pass
    return platform.processor() or None


def device_info() -> dict[str, Any]:
    """JAX's default backend, its devices' kind and count, and the CPU model."""
    info: dict[str, Any] = {"cpu_model": cpu_model()}
    try:
        import jax

        devices = jax.devices()
        info.update(platform=devices[0].platform, kind=devices[0].device_kind, count=len(devices),
                    process_count=jax.process_count())
    except Exception as e:  # no usable backend: said, the run's results still written
        info["error"] = f"{type(e).__name__}: {e}"
    return info


def settings_sections(*settings) -> dict[str, dict]:
    """{class name: its fields as JSON values} of each settings dataclass."""
    out = {}
    for s in settings:
        if not (dataclasses.is_dataclass(s) and not isinstance(s, type)):
            raise TypeError(f"run settings must be dataclass instances, got {type(s).__name__}")
        out[type(s).__name__] = json.loads(json.dumps(dataclasses.asdict(s)))
    return out


def run_info(*settings) -> dict[str, Any]:
    """The provenance block of a run's metrics JSON: settings, versions, git state, device, time."""
    from oneshot import __version__

    return {
        "settings": settings_sections(*settings),
        "oneshot": __version__,
        **git_state(),
        "versions": package_versions(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "device": device_info(),
        "argv": list(sys.argv),
        "time_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def stamp(path: str | Path, *settings) -> Path:
    """Add the sections of ``settings`` to the ``"run"`` block of the JSON file at ``path`` (the
    whole block made here when the file has none), rewritten atomically."""
    from oneshot import io

    path = Path(path)
    data = json.loads(path.read_text())
    block = data.get("run") if isinstance(data.get("run"), dict) else run_info()
    block["settings"] = {**block.get("settings", {}), **settings_sections(*settings)}
    data["run"] = block
    return io.write_json(path, data)
