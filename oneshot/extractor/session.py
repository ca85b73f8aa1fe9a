"""The extractor F itself: one onnxruntime session per extractor, run in batches, with its heads and cache.

``load_extractor`` resolves the model (``oneshot.extractor.model``) and opens its session;
``Extractor`` preprocesses (``oneshot.extractor.preprocess``), runs the model and applies the heads
(``oneshot.extractor.heads``), through a ``FeatureCache`` when given. With ``quantize="int8"`` the
session runs the model's int8 twin (``oneshot.extractor.model.int8_model_path``), made once into the
model cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Iterable

import numpy as np

from oneshot.errors import InputError, first_line
from oneshot.extractor.heads import head
from oneshot.extractor.model import QUANTIZE, ModelSpec, int8_model_path, resolve_model, sha256_file
from oneshot.extractor.preprocess import PREPROCESSING, check_image, preprocess
from oneshot.features_cache import FeatureCache, image_key

BACKENDS = ("onnx", "jax")
DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class ExtractorConfig:
    """Static configuration of an extractor.

    Attributes:
      model: a registry name or a path to an ONNX file.
      pool: 0 for the CLS token (the paper); g >= 1 for the patch tokens mean-pooled onto a g x g
        grid, flattened (g*g*n features).
      input_size: side of the square input in pixels; None takes the registry's or the graph's.
      output_name: graph output to read; None takes the registry's or the graph's first output.
      batch_size: images per onnxruntime call.
      threads: onnxruntime intra-op threads; 0 uses every core this process may run on.
      relative: with pool g >= 2, every cell minus the image's mean patch token (see ``head``).
      rgb: images come in RGB order instead of OpenCV's BGR.
      backend: what runs the ViT: "onnx" (onnxruntime on the CPU, the design's F) or "jax" (the same
        network read from the ONNX file into JAX, ``oneshot.extractor.jax_vit``: on the GPU where
        JAX has one, else the CPU).
      dtype: the JAX backend's matrix products, "float32" or "bfloat16" (onnxruntime runs float32).
      quantize: "none" (the float32 graph) or "int8": onnxruntime runs the model's dynamically
        quantised twin (int8 weights, activations quantised at run time; ``model.INT8_RECIPE``),
        made once into the model cache. The backend onnx only. Each image runs alone (the range of
        an activation is measured over the whole tensor it quantises, so in a batch an image's
        features would depend on the other images in it): a call of several images runs ``threads``
        of them at a time, each on one thread; a call of one image runs it on ``threads`` threads.
    """

    model: str = "dinov2-s14"
    pool: int = 0
    input_size: int | None = None
    output_name: str | None = None
    batch_size: int = 16
    threads: int = 0
    relative: bool = False
    rgb: bool = False
    backend: str = "onnx"
    dtype: str = "float32"
    quantize: str = "none"

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise InputError(f"backend: expected one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.dtype not in DTYPES:
            raise InputError(f"dtype: expected one of {', '.join(DTYPES)}, got {self.dtype!r}")
        if self.quantize not in QUANTIZE:
            raise InputError(f"quantize: expected one of {', '.join(QUANTIZE)}, got {self.quantize!r}")
        if self.quantize != "none" and self.backend != "onnx":
            raise InputError(f"quantize {self.quantize}: runs under onnxruntime only; expected backend onnx, "
                             f"got {self.backend!r}")
        if self.backend == "onnx" and self.dtype != "float32":
            raise InputError(f"dtype {self.dtype}: onnxruntime runs float32; {self.dtype} needs backend jax")
        if self.pool < 0:
            raise InputError(f"pool: expected 0 (CLS token) or a grid side >= 1, got {self.pool}")
        if self.batch_size < 1:
            raise InputError(f"batch_size: expected >= 1, got {self.batch_size}")
        if self.threads < 0:
            raise InputError(f"threads: expected >= 0 (0 = all cores), got {self.threads}")
        if self.relative and self.pool < 2:
            raise InputError(f"relative: needs a pool grid of 2 or more, got pool {self.pool}")
        if self.input_size is not None and self.input_size < 1:
            raise InputError(f"input_size: expected a positive side in pixels, got {self.input_size}")



def _dims(shape) -> list:
    return [d if isinstance(d, int) else None for d in (shape or [])]


class Extractor:
    """F: images -> features q, over one onnxruntime session made once (with the backend "jax", the
    session checks the graph and the ViT read from it runs, ``oneshot.extractor.jax_vit``).

    Build it with ``load_extractor``. Static facts (input size, output, head, batch, threads) are
    attributes; ``identity`` names everything that determines the features, for caches.
    """

    def __init__(self, path: Path, config: ExtractorConfig, spec: ModelSpec | None = None, sha256: str | None = None):
        self.path = Path(path)
        self.config = config
        self.spec = spec
        self.threads = config.threads or len(os.sched_getaffinity(0))
        if config.quantize != "none" and not self.path.is_file():
            raise InputError(f"{self.path}: no such ONNX file")
        self.sha256 = sha256 or (sha256_file(self.path) if config.quantize != "none" else None)
        # the file the session runs: the model itself, or its int8 twin (self.path stays the model)
        self.session_path, self.quantized_sha256 = self.path, None
        if config.quantize == "int8":
            self.session_path, self.quantized_sha256 = int8_model_path(self.path, self.sha256)
        self._open_sessions()
        self.sha256 = self.sha256 or sha256_file(self.path)
        self.images_run = 0

        inputs = self.session.get_inputs()
        image_form = "one float32 image input of shape [batch, 3, H, W]"
        if len(inputs) != 1:
            listed = ", ".join(f"{i.name}{i.shape}" for i in inputs)
            raise InputError(f"{self.path}: has inputs {listed}; expected {image_form}")
        inp = inputs[0]
        dims = _dims(inp.shape)
        if inp.type != "tensor(float)" or len(dims) != 4 or dims[1] not in (3, None):
            raise InputError(f"{self.path}: input {inp.name!r} is {inp.type} {inp.shape}; expected {image_form}")
        if dims[2] is not None and dims[3] is not None and dims[2] != dims[3]:
            raise InputError(f"{self.path}: input {inp.name!r} is {inp.shape}; expected a square image input")
        self.input_name = inp.name
        fixed = dims[2] if dims[2] is not None else dims[3]
        wanted = config.input_size or (spec.input_size if spec else None)
        if fixed is not None and config.input_size is not None and config.input_size != fixed:
            raise InputError(f"input_size {config.input_size}: {self.path} takes {fixed}x{fixed} images")
        self.input_size = int(fixed or wanted or 224)
        self.fixed_batch = dims[0]
        if config.quantize != "none" and self.fixed_batch not in (None, 1):
            raise InputError(f"quantize {config.quantize}: {self.path} takes batches of exactly {self.fixed_batch}; "
                             "int8 runs each image alone (a batch shares its quantisation range), so it needs a "
                             "free or unit batch dimension")

        outputs = {o.name: o for o in self.session.get_outputs()}
        name = config.output_name or (spec.output_name if spec else None) or self.session.get_outputs()[0].name
        if name not in outputs:
            raise InputError(f"output_name {name!r}: {self.path} has outputs {', '.join(outputs)}")
        self.output_name = name
        out_dims = _dims(outputs[name].shape)
        if outputs[name].shape is not None and len(out_dims) not in (2, 3):
            raise InputError(
                f"{self.path}: output {name!r} has shape {outputs[name].shape}; expected (batch, n) or (batch, tokens, n)"
            )
        if config.pool and len(out_dims) == 2:
            raise InputError(f"pool {config.pool}: output {name!r} of {self.path} is one vector an image, not tokens")
        self._out_dims = out_dims
        self.jax = self._open_jax() if config.backend == "jax" else None

    def _open_sessions(self) -> None:
        """``session`` on ``threads`` intra-op threads; for int8 also ``session_one_thread``, on which
        several images run at once, one thread each (``_run_alone``)."""
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = self.threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.session_path), options, providers=["CPUExecutionProvider"])
            self.session_one_thread = self.session
            if self.config.quantize != "none" and self.threads > 1:
                options.intra_op_num_threads = 1
                self.session_one_thread = ort.InferenceSession(str(self.session_path), options,
                                                               providers=["CPUExecutionProvider"])
        except Exception as e:
            reason = first_line(e)
            raise InputError(f"{self.path}: not a valid ONNX model ({reason})") from None

    def _open_jax(self):
        """The JAX twin of the session (the backend "jax"): the same graph's ViT, checked to be one."""
        from oneshot.extractor.jax_vit import JaxViT

        vit = JaxViT(self.path, self.output_name, self.config.dtype, self.fixed_batch or self.config.batch_size)
        vit.check_size(self.input_size, self.path)
        vit.compile_ahead(self.input_size)
        return vit

    @property
    def identity(self) -> str:
        """A short hash of the model file, output, input size, head, colour order and preprocessing, of
        the backend and dtype where the backend is not onnxruntime, and of the quantisation (the int8
        file's SHA-256) where there is one."""
        facts = {
            "model_sha256": self.sha256,
            "output": self.output_name,
            "input_size": self.input_size,
            "pool": self.config.pool,
            "relative": self.config.relative,
            "colour": "rgb" if self.config.rgb else "bgr",
            "preprocessing": PREPROCESSING,
        }
        if self.config.backend != "onnx":  # only then: the features cached under onnxruntime keep their names
            facts.update(backend=self.config.backend, dtype=self.config.dtype)
        if self.config.quantize != "none":  # likewise: float32's identity is the one it always had
            facts.update(quantize=self.config.quantize, quantized_sha256=self.quantized_sha256)
        return hashlib.sha256(json.dumps(facts, sort_keys=True).encode()).hexdigest()[:32]

    @property
    def feature_size(self) -> int | None:
        """n, the length of q under this extractor's head (None where the graph leaves it symbolic)."""
        n = self._out_dims[-1] if self._out_dims else None
        if n is None:
            return None
        return n * self.config.pool**2 if self.config.pool else n

    def describe(self) -> dict:
        """The extractor's static facts, for JSON beside results."""
        return {
            "model": self.config.model,
            "path": str(self.path),
            "sha256": self.sha256,
            "input": self.input_name,
            "input_size": self.input_size,
            "output": self.output_name,
            "pool": self.config.pool,
            "relative": self.config.relative,
            "feature_size": self.feature_size,
            "batch_size": self.config.batch_size,
            "threads": self.threads,
            "rgb": self.config.rgb,
            "backend": self.config.backend,
            "dtype": self.config.dtype,
            "quantize": self.config.quantize,
            **({"quantized_path": str(self.session_path), "quantized_sha256": self.quantized_sha256}
               if self.quantized_sha256 else {}),
            **({"device": str(self.jax.device)} if self.jax is not None else {}),
            "identity": self.identity,
        }

    def run_blob(self, blob: np.ndarray) -> np.ndarray:
        """Run the model on preprocessed images in batches.

        Args:
          blob: (B, 3, S, S) float32, as ``preprocess`` makes.

        Returns:
          The model's output for each image: (B, T, n) tokens or (B, n).
        """
        if self.jax is not None:
            out = self.jax(blob)
            self.images_run += blob.shape[0]
            return out
        if self.config.quantize != "none":
            return self._run_alone(blob)
        step = self.fixed_batch or self.config.batch_size
        outs = []
        for start in range(0, blob.shape[0], step):
            chunk = blob[start : start + step]
            real = chunk.shape[0]
            if self.fixed_batch and real < step:
                pad = np.zeros((step - real,) + chunk.shape[1:], dtype=chunk.dtype)
                chunk = np.concatenate([chunk, pad])
            out = self.session.run([self.output_name], {self.input_name: chunk})[0]
            outs.append(np.asarray(out)[:real])
            self.images_run += real
        return np.concatenate(outs) if outs else np.zeros((0,), np.float32)

    def _run_alone(self, blob: np.ndarray) -> np.ndarray:
        """Each image on its own (int8): one image on ``threads`` threads; several, ``threads`` at a
        time, each on one thread (onnxruntime lets go of the GIL while it runs)."""
        one = lambda i: self.session.run([self.output_name], {self.input_name: blob[i : i + 1]})[0][0]  # noqa: E731
        single = lambda i: self.session_one_thread.run([self.output_name], {self.input_name: blob[i : i + 1]})[0][0]  # noqa: E731
        outs = []
        step = self.config.batch_size
        for start in range(0, blob.shape[0], step):
            idx = range(start, min(start + step, blob.shape[0]))
            if len(idx) == 1 or self.threads == 1:
                outs.extend(one(i) for i in idx)
            else:
                from concurrent.futures import ThreadPoolExecutor

                with ThreadPoolExecutor(min(self.threads, len(idx))) as pool:
                    outs.extend(pool.map(single, idx))
            self.images_run += len(idx)
        return np.stack(outs) if outs else np.zeros((0,), np.float32)

    def _batch(self, images) -> tuple[list[np.ndarray], bool]:
        if isinstance(images, np.ndarray) and images.ndim == 4:
            return [images[i] for i in range(images.shape[0])], False
        if isinstance(images, np.ndarray) and images.ndim == 3:
            return [images], True
        if isinstance(images, (list, tuple)):
            return list(images), False
        if isinstance(images, np.ndarray):
            check_image(images)
        raise InputError(f"images: got {type(images).__name__}; expected an (H, W, 3) uint8 image or a list of them")

    def _blob(self, images: list[np.ndarray]) -> np.ndarray:
        s = self.input_size
        blob = np.empty((len(images), 3, s, s), dtype=np.float32)
        for i, image in enumerate(images):
            check_image(image, f"image {i}")
            blob[i] = preprocess(image, s, self.config.rgb)
        return blob

    def tokens(self, images) -> np.ndarray:
        """The model's raw output for images (no head, no cache).

        Args:
          images: one (H, W, 3) uint8 image, a list of them (any sizes), or an (N, H, W, 3) array.

        Returns:
          (N, T, n) tokens or (N, n), float32 (the leading N is dropped for a single image).
        """
        batch, single = self._batch(images)
        out = self.run_blob(self._blob(batch))
        return out[0] if single else out

    def heads(self, images, specs: Iterable[int | tuple[int, bool]]) -> dict:
        """Several heads from one run of the model.

        Args:
          images: as in ``tokens``.
          specs: heads to compute, each a pool g (0 = CLS) or a pair (g, relative).

        Returns:
          {spec: (N, n_spec) float32} keyed by the specs as given ((n_spec,) for a single image).
        """
        batch, single = self._batch(images)
        out = self.run_blob(self._blob(batch))
        result = {}
        for spec in specs:
            pool, relative = spec if isinstance(spec, tuple) else (spec, False)
            f = head(out, int(pool), bool(relative))
            result[spec] = f[0] if single else f
        return result

    def __call__(self, images, cache: FeatureCache | None = None) -> np.ndarray:
        """q = F(image) for one image or a batch, through ``cache`` when given.

        Args:
          images: one (H, W, 3) uint8 image (BGR unless ``config.rgb``), a list of them (any
            sizes), or an (N, H, W, 3) array.
          cache: features already computed are taken from it (only sound entries: finite, of the
            model's length), new ones stored in it (only finite ones).

        Returns:
          (n,) for one image, else (N, n), float32.
        """
        batch, single = self._batch(images)
        for i, image in enumerate(batch):
            check_image(image, f"image {i}")
        if not batch:
            return np.zeros((0, self.feature_size or 0), np.float32)
        if cache is None:
            feats = head(self.run_blob(self._blob(batch)), self.config.pool, self.config.relative)
        else:
            identity = self.identity
            colour = "rgb" if self.config.rgb else "bgr"
            keys = [image_key(image, colour) for image in batch]
            size = self.feature_size  # None where the graph leaves it symbolic: checked below
            found = [cache.get(identity, k, size) for k in keys]
            if size is None and len({f.shape for f in found if f is not None}) > 1:
                found = [None] * len(batch)  # cached entries that disagree: recompute them all
            todo = [i for i, f in enumerate(found) if f is None]
            if todo:
                new = head(self.run_blob(self._blob([batch[i] for i in todo])), self.config.pool, self.config.relative)
                stale = [i for i, f in enumerate(found) if f is not None and f.shape != new.shape[1:]]
                if stale:  # hits of another length than the model gives now
                    redo = head(self.run_blob(self._blob([batch[i] for i in stale])), self.config.pool, self.config.relative)
                    todo, new = todo + stale, np.concatenate([new, redo])
                for i, f in zip(todo, new):
                    cache.put(identity, keys[i], f)  # a non-finite feature is returned, never cached
                    found[i] = f
            feats = np.stack(found)
        return feats[0] if single else feats


def load_extractor(config: ExtractorConfig | str | None = None, **overrides) -> Extractor:
    """Make an extractor (one onnxruntime session) from a config, a model name or a path.

    Args:
      config: an ``ExtractorConfig``, or a model name/path (then ``overrides`` fill the config).
      overrides: fields of ``ExtractorConfig`` to replace.

    Raises:
      InputError: unknown name, missing or corrupt file, or a model that does not take images.
    """
    if config is None or isinstance(config, str):
        config = ExtractorConfig(**({"model": config} if config else {}), **overrides)
    elif overrides:
        config = dataclasses.replace(config, **overrides)
    path, spec, sha = resolve_model(config.model)
    return Extractor(path, config, spec, sha)
