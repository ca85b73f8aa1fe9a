"""What a session of the live system perceives with and remembers in, written once: F (the model and
its feature head), the memory's options, and the record of F and G that a memory file keeps, so a
memory is resumed, merged and answered only with the F, the options and the G it was taught with.

``oneshot play``, ``oneshot teach`` and ``oneshot answer`` all take F and the memory options from
here, by the names of ``eval.defaults``: DINOv2 ViT-S/14 (``dinov2-s14``) with the feature head
``defaults.HEAD`` (:func:`extractor_config`) and the memory option set ``defaults.MEMORY``
(:func:`memory_config`), unless ``--head`` and ``--memory-config`` name others. ``pixels``
(``eval.play.pixel_features``, a downsampled grey image) stands in for F in smoke runs and tests; it
has no head. ``oneshot play`` also takes the heads on the examiner's crop (``eval.views.CROP_HEADS``):
their F needs the empty room's picture (``Perception.looking_at``; ``eval.look`` takes it), which
``teach`` and ``answer`` do not have, so they refuse those heads.

A memory file's ``meta`` (``oneshot.memory.save``) holds :func:`memory_meta`: ``features`` (which F
made the keys: its name, model, head and ``identity``, the hash of everything that fixes the
features), ``memory_options`` (the option set's name) and ``generator`` (which G the values are
latents of: the VAE's folder name, its latent size and the dataset settings it was trained on, from
which :func:`generator_settings` finds it again). :func:`recorded_setup` reads the head and the
option set back. Files saved before a record existed carry less: one without ``memory_options`` is
taken to hold the paper's options (all that sessions used then) only when its config is theirs, and
one without a head name has the head of its recorded pool grid, else the CLS token only with the
paper's options.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from eval import defaults
from eval.game import HEADS
from oneshot import memory as M
from oneshot.errors import InputError
from oneshot.extractor import ExtractorConfig

PERCEPTIONS = ("dino", "pixels")
"""The Fs a session can run: ``dino`` (DINOv2 through onnxruntime, with a head) and ``pixels``."""

PIXELS_IDENTITY = "pixels/16x12-grey-standardised"
"""The ``identity`` of the pixel stand-in for F (``eval.play.pixel_features``)."""

META_FORMAT = "oneshot.session/1"


def check_head(head: str, crop: bool = True) -> str:
    """``head`` when it names a head of F on the whole image (``eval.game.HEADS``) or, with ``crop``
    (the live system, which looks at the empty room first), on the examiner's crop
    (``eval.views.CROP_HEADS``); else InputError."""
    from eval.views import CROP_HEADS

    if head in HEADS or (crop and head in CROP_HEADS):
        return head
    if head in CROP_HEADS:
        raise InputError(f"--head {head}: a head on the examiner's crop needs the room's empty picture, which "
                         f"oneshot play takes (it looks at the room first) and this command does not; expected a head "
                         f"on the whole image: {', '.join(HEADS)}")
    names = ", ".join([*HEADS, *CROP_HEADS]) if crop else ", ".join(HEADS)
    where = "the heads on the whole image and on the examiner's crop" if crop else "the heads on the whole image"
    raise InputError(f"--head {head}: expected one of {names} ({where})")


def is_crop_head(head: str | None) -> bool:
    """Whether ``head`` names a head on the examiner's crop (it needs the empty room's picture)."""
    from eval.views import CROP_HEADS

    return head in CROP_HEADS


def extractor_config(head: str = defaults.HEAD) -> ExtractorConfig:
    """F of a session: the registry's default model with the head ``head`` (``eval.game.HEADS``:
    a pool grid, 0 for the CLS token, or a pair (grid, relative); a crop head of
    ``eval.views.CROP_HEADS`` takes the grid and ``relative`` of its ``CropHead``)."""
    from eval.views import CROP_HEADS

    check_head(head)
    if head in CROP_HEADS:
        return ExtractorConfig(pool=int(CROP_HEADS[head].pool), relative=bool(CROP_HEADS[head].relative))
    spec = HEADS[head]
    pool, relative = spec if isinstance(spec, tuple) else (spec, False)
    return ExtractorConfig(pool=int(pool), relative=bool(relative))


def head_of(pool: int, relative: bool) -> str | None:
    """The name in ``eval.game.HEADS`` of the head (pool grid, relative), or None."""
    for name, spec in HEADS.items():
        if (spec if isinstance(spec, tuple) else (spec, False)) == (int(pool), bool(relative)):
            return name
    return None


def _option_sets(key_dim: int, value_dim: int) -> dict[str, M.MemoryConfig]:
    from eval.trials import candidate_configs, paper_config

    return {defaults.PAPER: paper_config(key_dim, value_dim), **candidate_configs(key_dim, value_dim)}


def option_sets() -> tuple[str, ...]:
    """The names of the memory option sets a session can take: ``paper`` and the benchmark's candidates."""
    return tuple(_option_sets(1, 1))


def memory_config(capacity: int, key_dim: int, value_dim: int, options: str = defaults.MEMORY) -> M.MemoryConfig:
    """The memory of a session at this size: the option set named ``options`` (``paper``, the
    paper's rule, or one of ``eval.trials.candidate_configs``), with ``capacity`` slots."""
    sets = _option_sets(int(key_dim), int(value_dim))
    if options not in sets:
        raise InputError(f"--memory-config {options}: expected one of {', '.join(sets)}")
    return dataclasses.replace(sets[options], capacity=int(capacity))


def check_setup(head: str, options: str, crop: bool = True) -> None:
    """InputError (one line) unless ``head`` and ``options`` name a head (on the whole image, or with
    ``crop`` on the examiner's crop) and an option set."""
    check_head(head, crop)
    memory_config(1, 1, 1, options)


@dataclasses.dataclass(frozen=True, eq=False)
class Perception:
    """F as a session runs it: ``batch`` maps a list of (H, W, 3) uint8 BGR images to (N, size)
    features; calling it maps one image to (size,). ``record`` is what a memory file keeps of it.

    A head on the examiner's crop looks at the room first: ``looks_at`` makes ``batch`` from the
    empty room's picture, and :meth:`looking_at` gives the F of a session that has one (``empty``).
    Until then ``batch`` refuses; an image with nobody in view raises ``NobodyInView``."""

    name: str
    size: int
    record: dict
    batch: Callable[[list], np.ndarray]
    looks_at: Callable[[np.ndarray], Callable[[list], np.ndarray]] | None = None
    empty: np.ndarray | None = None

    def __call__(self, image: np.ndarray) -> np.ndarray:
        return np.asarray(self.batch([image]))[0]

    @property
    def needs_empty(self) -> bool:
        """Whether this F needs the empty room's picture (a head on the examiner's crop)."""
        return self.looks_at is not None

    def looking_at(self, empty: np.ndarray) -> "Perception":
        """This F in a room whose empty picture is ``empty`` ((H, W, 3) uint8 BGR); itself when it
        needs none."""
        if self.looks_at is None:
            return self
        return dataclasses.replace(self, batch=self.looks_at(empty), empty=empty)


def load_perception(name: str = "dino", head: str | None = None, backend: str = "onnx",
                    quantize: str = "none", nuisance: str | None = "auto") -> Perception:
    """F (:func:`_raw_perception`) with the nuisance directions of ``eval.nuisance.resolve(head, nuisance)``
    removed from every feature (``eval.nuisance.applied``; its record and identity name them)."""
    from eval import nuisance as N

    perception = _raw_perception(name, head, backend, quantize)
    chosen = None if name == "pixels" else N.resolve(head, nuisance)
    if chosen is None:
        return perception
    return N.applied(perception, N.load(chosen, perception.size, perception.record.get("head")))


def _raw_perception(name: str = "dino", head: str | None = None, backend: str = "onnx",
                    quantize: str = "none") -> Perception:
    """The F named ``name`` (one of :data:`PERCEPTIONS`), loaded (the ONNX model opened); ``dino``
    with the feature head ``head`` (none: ``defaults.HEAD``), which ``pixels`` has not, run by
    ``backend`` (onnx, or jax: the same ViT in JAX; its identity, and so the memory's record, names it)
    and, under onnx, ``quantize`` (none, or int8: the model's dynamically quantised twin).
    A head on the examiner's crop (``eval.views.CROP_HEADS``) gives an F that needs the empty room
    (:meth:`Perception.looking_at`); its record names the crop, and its identity includes it."""
    if name == "pixels":
        from eval.play import pixel_features

        size = int(pixel_features(np.zeros((12, 16, 3), np.uint8)).size)
        return Perception("pixels", size, {"name": "pixels", "identity": PIXELS_IDENTITY},
                          lambda images: np.stack([pixel_features(i) for i in images]))
    if name != "dino":
        raise InputError(f"extractor {name!r}: expected one of {', '.join(PERCEPTIONS)}")
    from oneshot.extractor import load_extractor

    head = head or defaults.HEAD
    ex = load_extractor(dataclasses.replace(extractor_config(head), backend=backend, quantize=quantize))
    record = {"name": "dino", "model": ex.config.model, "head": head, "pool": ex.config.pool,
              "relative": ex.config.relative, "identity": ex.identity}
    # a crop head pools the crop's tokens as the whole image's head of the same grid pools the image's
    size = int(ex.feature_size or np.asarray(ex(np.zeros((224, 224, 3), np.uint8))).size)
    if is_crop_head(head):
        return _crop_perception(ex, head, record, size)
    return Perception("dino", size, record, lambda images: np.asarray(ex(list(images)), np.float32))


def _crop_perception(ex, head: str, record: dict, size: int) -> Perception:
    """F on the examiner's crop (``eval.views.CROP``) of each image against the empty room, as the
    benchmark's pools compute it (``eval.views.crop_features``)."""
    from eval.views import CROP, CROP_HEADS, crop_features

    heads = {head: CROP_HEADS[head]}
    crop = CROP.describe()
    record = {**record, "crop": crop, "identity": f"{record['identity']}/{crop}"}

    def looks_at(empty: np.ndarray) -> Callable[[list], np.ndarray]:
        def batch(images: list) -> np.ndarray:
            return np.asarray(crop_features(ex, np.stack(images), empty, heads, CROP, "camera frame")[head], np.float32)
        return batch

    def unseen(images: list) -> np.ndarray:
        raise InputError(f"--head {head}: F on the examiner's crop needs the empty room's picture; expected a "
                         "session that looks at the room first (or --empty IMAGE)")

    return Perception("dino", size, record, unseen, looks_at)


def check_pixels_head(extractor: str, head_given: bool) -> None:
    """InputError when a head was asked for explicitly (``head_given``) of the pixel stand-in for F."""
    if extractor == "pixels" and head_given:
        raise InputError("--head: the pixel stand-in for F (--extractor pixels) has no feature head; expected no "
                         "--head with it (or --extractor dino)")


def setup_record(perception, options: str) -> dict:
    """What a session's log and summary say it ran with: F (``extractor``: its name, None for an F
    not made by :func:`load_perception`), its ``head`` (None for ``pixels``), ``memory_options`` and the
    ``nuisance`` directions removed (their name, or None)."""
    record = getattr(perception, "record", None) or {}
    return {"extractor": record.get("name"), "head": record.get("head"), "memory_options": options,
            "nuisance": (record.get("nuisance") or {}).get("name")}


def describe_features(record: dict | None) -> str:
    """F in words, from a ``features`` record ("dinov2-s14, CLS token"), and the nuisance directions
    removed from its features where there are any."""
    if not record:
        return "not recorded"
    removed = f", nuisance directions {record['nuisance'].get('name')} removed" \
        if isinstance(record.get("nuisance"), dict) else ""
    if record.get("name") == "pixels":
        return "pixels (16x12 grey, standardised)" + removed
    pool = record.get("pool", 0)
    head = "CLS token" if not pool else f"patch tokens pooled {pool}x{pool}{' relative' if record.get('relative') else ''}"
    named = f" (head {record['head']})" if record.get("head") else ""
    return f"{record.get('model', record.get('name', '?'))}, {head}{named}{removed}"


def generator_record(generator, dataset_step_mm: float, dataset_samples: int) -> dict:
    """What a memory file keeps of G: its folder name, latent size and the dataset it was trained on."""
    return {"folder": Path(generator.folder).name, "latent_dim": int(generator.latent_dim),
            "dataset_step_mm": float(dataset_step_mm), "dataset_samples": int(dataset_samples)}


def memory_meta(perception: Perception, generator, dataset_step_mm: float, dataset_samples: int,
                options: str = defaults.MEMORY, **more) -> dict:
    """The ``meta`` a session saves with its memory (module docstring): F, the memory option set
    ``options``, G, plus ``more`` fields."""
    return {"format": META_FORMAT, "features": dict(perception.record), "memory_options": options,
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


def recorded_setup(path, memory: M.Memory, meta: dict | None, head: str | None = None,
                   options: str | None = None) -> tuple[str | None, str]:
    """(head, option set) a saved memory was taught with, from its record: the head (None for the
    pixel stand-in for F) and the option set's name, whose config the memory's must be (all but the
    capacity). ``head`` and ``options`` are what the command was asked for explicitly (None:
    nothing): one that contradicts the record is refused; for a file without a record they name
    what it holds (module docstring: else the paper's options and the CLS token, if its config is theirs).

    Raises:
      InputError: one line naming the file, the field and the expected value.
    """
    meta = meta or {}
    recorded = meta.get("memory_options")
    if recorded is not None and recorded not in option_sets():
        raise InputError(f"{path}: field 'meta.memory_options' is {recorded!r}; expected one of {', '.join(option_sets())}")
    if recorded is not None and options is not None and options != recorded:
        raise InputError(f"--memory-config {options}: {path} was taught with the option set {recorded!r} (field "
                         "'meta.memory_options'); expected that or no option")
    chosen = recorded or options or defaults.PAPER
    cfg = memory.config
    for name, got, want in M.differences(cfg, memory_config(cfg.capacity, cfg.key_dim, cfg.value_dim, chosen))[:1]:
        why = (f"the option set {chosen!r} of field 'meta.memory_options'" if recorded else
               f"the option set {chosen!r} asked for" if options else
               "the paper's options, as a file that records none (field 'meta.memory_options') is taken to hold; "
               "give --memory-config NAME of its options")
        raise InputError(f"{path}: memory config field {name!r} is {got!r}; expected {want!r} ({why})")
    return _recorded_head(path, meta.get("features") or {}, head, chosen), chosen


def _recorded_head(path, features: dict, head: str | None, options: str) -> str | None:
    """The head of :func:`recorded_setup` from a ``features`` record (see there)."""
    if features.get("name") == "pixels":
        check_pixels_head("pixels", head is not None)
        return None
    named = features.get("head")
    if named is None and "pool" in features:  # recorded before heads were named: its pool grid
        named = head_of(features["pool"], features.get("relative", False))
        if named is None:
            raise InputError(f"{path}: fields 'meta.features.pool', 'meta.features.relative' are {features['pool']!r}, "
                             f"{features.get('relative')!r}; expected a head of {', '.join(HEADS)}")
    if named is not None:
        if named not in HEADS and not is_crop_head(named):
            from eval.views import CROP_HEADS

            raise InputError(f"{path}: field 'meta.features.head' is {named!r}; expected one of "
                             f"{', '.join([*HEADS, *CROP_HEADS])}")
        if head is not None and head != named:
            raise InputError(f"--head {head}: {path} was taught with the head {named!r} (field 'meta.features.head'); "
                             "expected that or no option")
        return named
    if head is not None:
        return check_head(head)
    if options == defaults.PAPER:  # the paper's options and no head recorded: the setup of every session then
        return defaults.PAPER_HEAD
    raise InputError(f"{path}: records no feature head (field 'meta.features.head'); expected a file that does, or "
                     "--head NAME of its keys")


def check_features(path, memory: M.Memory, meta: dict | None, perception: Perception) -> None:
    """InputError (one line: the file, the field, the expected value) unless the memory's keys are
    features of ``perception``: its size, and the identity of the F recorded (the model and head)."""
    if memory.config.key_dim != perception.size:
        raise InputError(f"{path}: memory config field 'key_dim' is {memory.config.key_dim}; expected {perception.size} "
                         f"(the size of this session's features: {describe_features(perception.record)})")
    rec = (meta or {}).get("features")
    if isinstance(rec, dict) and rec.get("identity") != perception.record["identity"]:
        raise InputError(f"{path}: field 'meta.features' records keys of {describe_features(rec)} (identity "
                         f"{rec.get('identity')}); expected {describe_features(perception.record)} (identity "
                         f"{perception.record['identity']})")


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
