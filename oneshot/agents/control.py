"""The control agent: the paper's two modes over the attention memory (§4.3).

ACQUIRE: the agent shows a latent v (writes ``act``); a SHORT whistle stores the pair (k = the
current ``features``, v) with the jitted ACQUIRE step and shows the next latent. USE: every new
``features`` q gives v = A(q, K, V) with the jitted USE step, written to ``act``. A LONG whistle
toggles the mode. Whistles arrive through ``events`` (every one, in order, none lost); features
through a trigger (the newest only). A pair that ACQUIRE refuses (a full memory, the novelty gate,
features with a NaN or an infinity, or a frame with nobody in view) is said in ``status``; after
non-finite features or an empty frame the same latent stays shown. In USE a frame with nobody in
view gets no answer: the robot holds its last pose, and ``status`` says so. An empty memory in USE keeps the robot at rest (``act`` with
no latent) and says so in ``status``; it never crashes.

Blocks written: ``act`` (``Act``), ``mode`` ("ACQUIRE" / "USE"), ``status`` (``Status``) and
``stored`` (``Stored``, one write per pair stored).
"""

from __future__ import annotations

import dataclasses
from typing import Iterator, Sequence

import jax.numpy as jnp
import numpy as np

from oneshot import memory as M
from oneshot.agents.base import Agent, Wake
from oneshot.agents.perception import Features
from oneshot.agents.whistle import Whistle
from oneshot.game import Steps

ACQUIRE, USE = "ACQUIRE", "USE"


@dataclasses.dataclass(frozen=True)
class Act:
    """What the robot should do.

    Attributes:
      latent: (m,) v for G, or None: go to the rest pose.
      mode: the mode that produced it.
      frame_index: the camera frame it answers (USE), or -1.
      frame_time: that frame's blackboard time [s] (latency reference), or None.
      time: the blackboard time it was written [s].
      index: 0, 1, ... counting every act written.
      pose: (p,) G(v) [deg] when the USE step computed it, else None.
    """

    latent: np.ndarray | None
    mode: str
    frame_index: int
    frame_time: float | None
    time: float
    index: int
    pose: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class Stored:
    """A pair stored by a short whistle: k (features of ``frame_index``), v; ``count`` pairs after it."""

    key: np.ndarray
    latent: np.ndarray
    frame_index: int
    count: int
    time: float


@dataclasses.dataclass(frozen=True)
class Status:
    """The control agent's state: mode, pairs stored, whether USE found the memory empty, a message."""

    mode: str
    pairs: int
    empty: bool
    message: str


class ControlAgent(Agent):
    """ACQUIRE / USE over an attention memory.

    Args:
      steps: the jitted steps (``oneshot.game.make_steps(G)``).
      memory: the memory to fill (donated to ACQUIRE: use ``agent.memory`` afterwards).
      latents: the latents to show in ACQUIRE, (N, m) or an iterator; when exhausted the agent
        draws standard normal latents from ``seed``.
      mode: the starting mode.
      name, whistle, features: the agent's name and the blocks it listens to.
      seed: for latents beyond ``latents``.
    """

    def __init__(self, steps: Steps, memory: M.Memory, latents: Sequence | Iterator | None = None, *,
                 mode: str = ACQUIRE, name: str = "control", whistle: str = "whistle",
                 features: str = "features", seed: int = 0):
        super().__init__(name, triggers=(features,), events=(whistle,))
        if mode not in (ACQUIRE, USE):
            raise ValueError(f"control: mode must be {ACQUIRE!r} or {USE!r}, got {mode!r}")
        self.steps = steps
        self.memory = memory
        self.mode = mode
        self.features_name = features
        self._latents = iter(np.asarray(latents, np.float32)) if latents is not None and not isinstance(latents, Iterator) else latents
        self._rng = np.random.default_rng(seed)
        self.shown: np.ndarray | None = None
        self.pairs = 0
        self.answers = 0
        self.short_whistles = 0
        self.long_whistles = 0
        self.refused = 0
        self.absent = 0
        self._acts = 0
        self._last_frame = -1

    def setup(self) -> None:
        cfg = self.memory.config
        self.steps.use(self.memory, jnp.zeros((cfg.key_dim,), jnp.dtype(cfg.dtype)))
        self.write("mode", self.mode)
        if self.mode == ACQUIRE:
            self._show_next()
        else:
            self._status("USE")

    def step(self, wake: Wake) -> None:
        for entry in wake.events:
            kind = getattr(entry.value, "kind", entry.value)
            if kind in (Whistle.SHORT, 1, "short"):
                self.short_whistles += 1
                if self.mode == ACQUIRE:
                    self._store()
            elif kind in (Whistle.LONG, 2, "long"):
                self.long_whistles += 1
                self._toggle()
        if self.mode == USE and (wake.names or wake.events):
            self._answer()

    # -- the two modes -----------------------------------------------------------------------------

    def _next_latent(self) -> np.ndarray:
        m = self.memory.config.value_dim
        if self._latents is not None:
            try:
                return np.asarray(next(self._latents), np.float32).reshape(m)
            except StopIteration:
                self._latents = None
        return self._rng.standard_normal(m).astype(np.float32)

    def _show_next(self, note: str = "") -> None:
        self.shown = self._next_latent()
        self._act(self.shown, -1, None)
        note = f"{note}; " if note else ""
        self._status(f"ACQUIRE: {note}showing latent {np.round(self.shown, 3).tolist()}, {self.pairs} pairs stored")

    def _store(self) -> None:
        feats: Features | None = self.read(self.features_name)
        if feats is None or self.shown is None:
            self.refused += 1
            self._status("ACQUIRE: whistle ignored, no features yet")
            return
        if feats.q is None:  # nobody in view: nothing is stored, the same latent stays shown
            self.refused += 1
            self._status(f"ACQUIRE: pair refused, nobody in view in frame {feats.frame_index} ({feats.absent}); "
                         f"still showing latent {np.round(self.shown, 3).tolist()}, whistle again "
                         f"({self.pairs} pairs stored)")
            return
        # ACQUIRE says whether it stored the pair by ``written`` growing (``count`` stays put when
        # a full ring memory overwrites its oldest pair).
        before = int(self.memory.written)
        self.memory = self.steps.acquire(self.memory, jnp.asarray(feats.q), jnp.asarray(self.shown))
        if int(self.memory.written) > before:
            self.pairs += 1
            self.write("stored", Stored(feats.q, self.shown, feats.frame_index, int(self.memory.count), self.board.clock()))
            self._show_next()
            return
        self.refused += 1
        with np.errstate(over="ignore", invalid="ignore"):  # finite in the memory's dtype, as ACQUIRE checks
            finite = np.all(np.isfinite(np.asarray(feats.q).astype(self.memory.keys.dtype)))
        if not finite:
            # ACQUIRE refuses a non-finite pair; the same latent stays shown so that a whistle on
            # the next good frame stores the pair the person is copying.
            self._status(f"ACQUIRE: pair refused, the features of frame {feats.frame_index} are not finite "
                         f"(NaN or inf); still showing latent {np.round(self.shown, 3).tolist()}, whistle again "
                         f"({self.pairs} pairs stored)")
            return
        cfg = self.memory.config
        why = "the memory is full" if int(self.memory.count) >= cfg.capacity else "not novel enough"
        self._show_next(f"pair refused ({why})")

    def _toggle(self) -> None:
        self.mode = USE if self.mode == ACQUIRE else ACQUIRE
        self.write("mode", self.mode)
        if self.mode == ACQUIRE:
            self._show_next()
        else:
            self._last_frame = -1
            self._status(f"USE with {self.pairs} pairs")

    def _answer(self) -> None:
        feats: Features | None = self.read(self.features_name)
        if feats is None or feats.frame_index <= self._last_frame:
            return
        self._last_frame = feats.frame_index
        if feats.q is None:  # nobody in view: no answer, the robot holds its last pose
            self.absent += 1
            self._status(f"USE: nobody in view in frame {feats.frame_index}, no answer; the robot holds its pose "
                         f"({feats.absent})")
            return
        out = self.steps.use(self.memory, jnp.asarray(feats.q))
        self.memory = out.memory
        self.answers += 1
        if bool(out.empty):
            self._act(None, feats.frame_index, feats.frame_time)
            self._status("USE: the memory is empty, the robot stays at rest (teach pairs in ACQUIRE first)", empty=True)
            return
        self._act(np.asarray(out.latent, np.float32), feats.frame_index, feats.frame_time, np.asarray(out.pose))

    def _act(self, latent, frame_index: int, frame_time, pose=None) -> None:
        self.write("act", Act(latent, self.mode, frame_index, frame_time, self.board.clock(), self._acts, pose))
        self._acts += 1

    def _status(self, message: str, empty: bool = False) -> None:
        self.write("status", Status(self.mode, self.pairs, empty, message))
