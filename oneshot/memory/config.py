"""The static configuration of an attention memory: :class:`MemoryConfig`, its validation, and the
choices its fields take (``SCALES``, ``SIMILARITIES``, ``FULL_POLICIES``, ``PRECISIONS``, ``DTYPES``).

The config is frozen and hashable: it is the pytree metadata of a memory and part of the jit cache
key, so changing it retraces while filling the memory never does. Every field is checked when the
config is made; a bad one raises a one-line :class:`InputError` naming the field and what it takes.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from jax import lax

from oneshot.errors import InputError

SCALES = ("cbrt", "sqrt")
SIMILARITIES = ("dot", "cosine")
FULL_POLICIES = ("reject", "ring", "redundant")
PRECISIONS = {"default": lax.Precision.DEFAULT, "high": lax.Precision.HIGH, "highest": lax.Precision.HIGHEST}
DTYPES = ("float32", "float64")
LOCAL_LINEAR_MAX_CAPACITY = 4096
"""The largest memory that takes ``local_linear``: its answer solves a capacity x capacity system per query."""


@dataclasses.dataclass(frozen=True)
class MemoryConfig:
    """Static configuration of an attention memory (hashable; part of the jit cache key).

    Attributes:
      capacity: C, the number of slots.
      key_dim: n, the feature size (384 for DINO ViT-S).
      value_dim: m, the latent size (2).
      scale: d for the dot product: "cbrt" (n^(1/3), the paper), "sqrt" (n^(1/2)) or a number > 0.
      similarity: "dot" (the paper) or "cosine".
      temperature: t > 0, the divisor of the cosine similarity.
      center_keys: subtract the mean of the stored keys before the similarity.
      center_queries: subtract the running mean of recent queries from the query (see :mod:`oneshot.memory`).
      query_momentum: momentum in [0, 1) of the running query mean, per observed query.
      top_k: attend only to the k best keys (None: all).
      full: "reject", "ring" or "redundant": what ACQUIRE does when the memory is full.
      novelty: epsilon of novelty-gated ACQUIRE, in value units (None: store every pair).
      prior: the answer of an empty memory, m numbers (None: zeros).
      chunk: keys per chunk of the online softmax (None: automatic from ``max_logits``).
      max_logits: the most query × key logits that USE materialises at once.
      precision: matrix-product precision, "default", "high" or "highest" (matters on GPUs, where
        "default" is TF32 and the paper's raw logits, around 200, would lose about 0.1).
      dtype: "float32" or "float64" (the latter needs ``jax.enable_x64``).
      local_linear: lambda > 0, the relative ridge of the local linear answer
        (:mod:`oneshot.memory.local`: the softmax's answer with its first-order bias removed by a
        weighted linear fit around the query); None: the softmax's answer. Cosine similarity only,
        no top-k, capacity at most ``LOCAL_LINEAR_MAX_CAPACITY``.
    """

    capacity: int
    key_dim: int
    value_dim: int
    scale: str | float = "cbrt"
    similarity: str = "dot"
    temperature: float = 0.1
    center_keys: bool = False
    center_queries: bool = False
    query_momentum: float = 0.99
    top_k: int | None = None
    full: str = "reject"
    novelty: float | None = None
    prior: tuple[float, ...] | None = None
    chunk: int | None = None
    max_logits: int = 1 << 26
    precision: str = "highest"
    dtype: str = "float32"
    local_linear: float | None = None

    def __post_init__(self) -> None:
        for name in ("capacity", "key_dim", "value_dim", "max_logits"):
            v = getattr(self, name)
            if not _is_int(v) or v < 1:
                raise _config_error(name, "a positive integer", v)
        if isinstance(self.scale, str):
            if self.scale not in SCALES:
                raise _config_error("scale", f"one of {SCALES} or a number > 0", self.scale)
        elif not (_is_real(self.scale) and float(self.scale) > 0):
            raise _config_error("scale", f"one of {SCALES} or a number > 0", self.scale)
        _check_choice("similarity", self.similarity, SIMILARITIES)
        if not (_is_real(self.temperature) and float(self.temperature) > 0):
            raise _config_error("temperature", "a number > 0", self.temperature)
        for name in ("center_keys", "center_queries"):
            v = getattr(self, name)
            if not isinstance(v, (bool, np.bool_)):
                raise _config_error(name, "true or false", v)
            object.__setattr__(self, name, bool(v))
        if not (_is_real(self.query_momentum) and 0.0 <= float(self.query_momentum) < 1.0):
            raise _config_error("query_momentum", "a number in [0, 1)", self.query_momentum)
        if self.top_k is not None and (not _is_int(self.top_k) or self.top_k < 1):
            raise _config_error("top_k", "None or a positive integer", self.top_k)
        _check_choice("full", self.full, FULL_POLICIES)
        if self.novelty is not None:
            infinite = isinstance(self.novelty, (float, np.floating)) and self.novelty == math.inf
            if not ((_is_real(self.novelty) or infinite) and float(self.novelty) >= 0):
                raise _config_error("novelty", "None or a number >= 0", self.novelty)
        if self.prior is not None:
            if not isinstance(self.prior, (list, tuple, np.ndarray)) or not all(_is_real(x) for x in self.prior):
                raise _config_error("prior", f"None or value_dim={self.value_dim} finite numbers", self.prior)
            prior = tuple(float(x) for x in self.prior)
            if len(prior) != self.value_dim:
                raise InputError(f"memory config: prior must have value_dim={self.value_dim} numbers, got {len(prior)}")
            object.__setattr__(self, "prior", prior)
        if self.chunk is not None and (not _is_int(self.chunk) or self.chunk < 1):
            raise _config_error("chunk", "None or a positive integer", self.chunk)
        _check_choice("precision", self.precision, tuple(PRECISIONS))
        _check_choice("dtype", self.dtype, DTYPES)
        if self.local_linear is not None:
            if not (_is_real(self.local_linear) and float(self.local_linear) > 0):
                raise _config_error("local_linear", "None or a number > 0", self.local_linear)
            object.__setattr__(self, "local_linear", float(self.local_linear))
            if self.similarity != "cosine" or self.top_k is not None:
                raise InputError("memory config: local_linear needs similarity 'cosine' and no top_k, got "
                                 f"similarity {self.similarity!r}, top_k {self.top_k!r}")
            if self.capacity > LOCAL_LINEAR_MAX_CAPACITY:
                raise _config_error("capacity", f"at most {LOCAL_LINEAR_MAX_CAPACITY} with local_linear "
                                    "(a capacity x capacity solve a query)", self.capacity)

    @property
    def initial_scale(self) -> float:
        """d for the dot product, t for cosine, as the config states it."""
        if self.similarity == "cosine":
            return float(self.temperature)
        if self.scale == "cbrt":
            return float(self.key_dim) ** (1.0 / 3.0)
        if self.scale == "sqrt":
            return float(self.key_dim) ** 0.5
        return float(self.scale)

    @property
    def tracks_key_sum(self) -> bool:
        """Whether ACQUIRE keeps the running key sum (only centring needs it)."""
        return self.center_keys or self.center_queries

    @property
    def prior_value(self) -> np.ndarray:
        """(m,) the answer of an empty memory."""
        if self.prior is None:
            return np.zeros(self.value_dim)
        return np.asarray(self.prior, dtype=float)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if d["prior"] is not None:
            d["prior"] = list(d["prior"])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MemoryConfig:
        if not isinstance(d, dict):
            raise InputError(f"memory config: expected a JSON object of config fields, got {type(d).__name__}")
        fields = dataclasses.fields(cls)
        unknown = sorted(set(d) - {f.name for f in fields})
        if unknown:
            raise InputError(f"memory config: unknown fields {unknown}")
        missing = [f.name for f in fields if f.default is dataclasses.MISSING and f.name not in d]
        if missing:
            raise InputError(f"memory config: missing fields {missing}")
        return cls(**d)


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_))


def _is_real(v: Any) -> bool:
    """A finite real number (not a bool, a string or a container)."""
    return (isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
            and math.isfinite(float(v)))


def _config_error(name: str, expected: str, got: Any) -> InputError:
    return InputError(f"memory config: {name} must be {expected}, got {got!r}")


def _check_choice(name: str, v: Any, choices: tuple[str, ...]) -> None:
    if not isinstance(v, str) or v not in choices:
        raise _config_error(name, f"one of {choices}", v)
