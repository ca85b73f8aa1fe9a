"""What a session of the live system perceives with and remembers in, written once: F (the model and
its feature head), the memory's options, and the record of F and G that a memory file keeps, so a
memory is resumed, merged and answered only with the F and the G it was taught with.

``oneshot play``, ``oneshot teach`` and ``oneshot answer`` all take F and the memory options from
here. They are what ``oneshot play`` has always used: DINOv2 ViT-S/14 (``dinov2-s14``) and its CLS
token (:data:`EXTRACTOR`), and the paper's memory, the dot product over d = n^(1/3) with no
centring (:func:`memory_config`). ``pixels`` (``eval.play.pixel_features``, a downsampled grey
image) stands in for F in smoke runs and tests.

A memory file's ``meta`` (``oneshot.memory.save``) holds :func:`memory_meta`: ``features`` (which F
made the keys: its name, model, head and ``identity``, the hash of everything that fixes the
features) and ``generator`` (which G the values are latents of: the VAE's folder name, its latent
size and the dataset settings it was trained on, from which :func:`generator_settings` finds it
again). Files saved before this record existed carry none; then only the config can be checked.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.extractor import ExtractorConfig

EXTRACTOR = ExtractorConfig()
"""F of a session: the registry's default model, its CLS token (``pool=0``)."""

PERCEPTIONS = ("dino", "pixels")
"""The Fs a session can run: ``dino`` (:data:`EXTRACTOR` through onnxruntime) and ``pixels``."""

PIXELS_IDENTITY = "pixels/16x12-grey-standardised"
"""The ``identity`` of the pixel stand-in for F (``eval.play.pixel_features``)."""

META_FORMAT = "oneshot.session/1"


def memory_config(capacity: int, key_dim: int, value_dim: int) -> M.MemoryConfig:
    """The memory options of a session: the paper's (``MemoryConfig``'s defaults) at this size."""
    return M.MemoryConfig(capacity=int(capacity), key_dim=int(key_dim), value_dim=int(value_dim))


@dataclasses.dataclass(frozen=True, eq=False)
class Perception:
    """F as a session runs it: ``batch`` maps a list of (H, W, 3) uint8 BGR images to (N, size)
    features; calling it maps one image to (size,). ``record`` is what a memory file keeps of it."""

    name: str
    size: int
    record: dict
    batch: Callable[[list], np.ndarray]

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return np.asarray(self.batch([image]))[0]


def load_perception(name: str = "dino", backend: str = "onnx") -> Perception:
    """The F named ``name`` (one of :data:`PERCEPTIONS`), loaded (the ONNX model opened), run by
    ``backend`` (onnx, or jax: the same ViT in JAX; its identity, and so the memory's record, names it)."""
    if name == "pixels":
        from eval.play import pixel_features

        size = int(pixel_features(np.zeros((12, 16, 3), np.uint8)).size)
        return Perception("pixels", size, {"name": "pixels", "identity": PIXELS_IDENTITY},
                          lambda images: np.stack([pixel_features(i) for i in images]))
    if name != "dino":
        raise InputError(f"extractor {name!r}: expected one of {', '.join(PERCEPTIONS)}")
    from oneshot.extractor import load_extractor

    ex = load_extractor(dataclasses.replace(EXTRACTOR, backend=backend))
    size = ex.feature_size or int(np.asarray(ex(np.zeros((224, 224, 3), np.uint8))).size)
    record = {"name": "dino", "model": ex.config.model, "pool": ex.config.pool, "relative": ex.config.relative,
              "identity": ex.identity}
    return Perception("dino", int(size), record, lambda images: np.asarray(ex(list(images)), np.float32))


def describe_features(record: dict | None) -> str:
    """F in words, from a ``features`` record ("dinov2-s14, CLS token")."""
    if not record:
        return "not recorded"
    if record.get("name") == "pixels":
        return "pixels (16x12 grey, standardised)"
    pool = record.get("pool", 0)
    head = "CLS token" if not pool else f"patch tokens pooled {pool}x{pool}{' relative' if record.get('relative') else ''}"
    return f"{record.get('model', record.get('name', '?'))}, {head}"


def generator_record(generator, dataset_step_mm: float, dataset_samples: int) -> dict:
    """What a memory file keeps of G: its folder name, latent size and the dataset it was trained on."""
    return {"folder": Path(generator.folder).name, "latent_dim": int(generator.latent_dim),
            "dataset_step_mm": float(dataset_step_mm), "dataset_samples": int(dataset_samples)}


def memory_meta(perception: Perception, generator, dataset_step_mm: float, dataset_samples: int,
                **more) -> dict:
    """The ``meta`` a session saves with its memory (module docstring), plus ``more`` fields."""
    return {"format": META_FORMAT, "features": dict(perception.record),
            "generator": generator_record(generator, dataset_step_mm, dataset_samples), **more}


def generator_settings(path, meta: dict | None, step_mm: float, samples: int,
                       given: set[str] = frozenset()) -> tuple[float, int]:
    """The dataset settings (step [mm], samples) of the G a memory file's values are latents of:
    the recorded ones, else ``step_mm`` and ``samples`` (the command's). An option the user gave
    (``given``: ``dataset_step_mm``, ``dataset_samples``) that contradicts the record is refused."""
    rec = (meta or {}).get("generator")
    if not isinstance(rec, dict) or "dataset_step_mm" not in rec or "dataset_samples" not in rec:
        return step_mm, samples
    recorded = {"dataset_step_mm": float(rec["dataset_step_mm"]), "dataset_samples": int(rec["dataset_samples"])}
    for name, value in (("dataset_step_mm", step_mm), ("dataset_samples", samples)):
        if name in given and value != recorded[name]:
            raise InputError(f"--{name.replace('_', '-')} {value:g}: {path} was taught with the G of "
                             f"{name} = {recorded[name]:g} (field 'meta.generator.{name}'); expected that value "
                             "or no option")
    return recorded["dataset_step_mm"], recorded["dataset_samples"]


@dataclasses.dataclass(frozen=True, eq=False)
class SavedMemory:
    """A saved memory opened (``open``: loaded, every invariant checked, one memory, not a batch):
    the file, the memory, its ``meta`` (or None). A session continues it with ``start``."""

    path: Path
    memory: M.Memory
    meta: dict | None

    @classmethod
    def open(cls, path) -> "SavedMemory":
        path = Path(path)
        memory = M.load(path)
        if np.ndim(memory.count) != 0:
            raise InputError(f"{path}: holds a batch of {np.shape(memory.count)} memories; expected one memory")
        return cls(path, memory, M.read_meta(path))

    def start(self, capacity: int, room: int) -> M.Memory:
        """The session's memory: these pairs, in a memory of at least ``capacity`` slots with room
        for ``room`` more (its own capacity when that is enough)."""
        need = max(int(capacity), int(self.memory.count) + int(room), self.memory.config.capacity)
        return M.resize(self.memory, need)

    def record(self, memory: M.Memory) -> dict:
        """What the session's log says of the resumption."""
        return {"from": str(self.path), "pairs": int(self.memory.count),
                "capacity": int(memory.config.capacity), "capacity_in_file": int(self.memory.config.capacity)}


def check_features(path, memory: M.Memory, meta: dict | None, perception: Perception, options: bool = True) -> None:
    """InputError (one line: the file, the field, the expected value) unless the memory's keys are
    features of ``perception`` and, with ``options``, its config is a session's (but the capacity)."""
    want = memory_config(memory.config.capacity, perception.size, memory.config.value_dim)
    if memory.config.key_dim != want.key_dim:
        raise InputError(f"{path}: memory config field 'key_dim' is {memory.config.key_dim}; expected {want.key_dim} "
                         f"(the size of this session's features: {describe_features(perception.record)})")
    rec = (meta or {}).get("features")
    if isinstance(rec, dict) and rec.get("identity") != perception.record["identity"]:
        raise InputError(f"{path}: field 'meta.features' records keys of {describe_features(rec)} (identity "
                         f"{rec.get('identity')}); expected {describe_features(perception.record)} (identity "
                         f"{perception.record['identity']})")
    if options:
        for name, got, expected in M.differences(memory.config, want):
            raise InputError(f"{path}: memory config field {name!r} is {got!r}; expected {expected!r} (the "
                             "session's memory options, eval.session.memory_config)")


def check_generator(path, memory: M.Memory, meta: dict | None, generator) -> None:
    """InputError unless the memory's values are latents of ``generator`` (size, and the recorded G)."""
    if memory.config.value_dim != generator.latent_dim:
        raise InputError(f"{path}: memory config field 'value_dim' is {memory.config.value_dim}; expected "
                         f"{generator.latent_dim} (the latent size of G, {Path(generator.folder).name})")
    rec = (meta or {}).get("generator")
    name = Path(generator.folder).name
    if isinstance(rec, dict) and rec.get("folder") != name:
        raise InputError(f"{path}: field 'meta.generator.folder' is {rec.get('folder')!r}; expected {name!r} "
                         "(the G of these dataset settings; the memory's latents mean other poses under another G)")
