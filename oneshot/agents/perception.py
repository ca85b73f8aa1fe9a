"""The perception agent: ``camera`` -> q = F(image) -> ``features``, at the extractor's own pace.

It is triggered by writes to ``camera``; frames that arrive while F is busy coalesce, so each run takes
the newest frame and the ones in between are dropped (counted in ``Features.dropped``). A frame is
never processed twice. F is any callable mapping one (H, W, 3) uint8 BGR image to a vector
(``oneshot.extractor.Extractor`` is one; tests pass a fake).

An F that looks at the examiner alone (a crop found against the empty room, ``eval.session``)
raises ``NobodyInView`` for a frame with nobody in it; such a frame is written as ``Features`` with
no ``q`` and the reason in ``absent``, so that the control agent stores no pair for it and gives no
answer, rather than acting on an older frame's features.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import numpy as np

from oneshot.agents.base import Agent, Wake
from oneshot.errors import InputError, NobodyInView, first_line


@dataclasses.dataclass(frozen=True)
class Features:
    """q of one camera frame on the blackboard.

    Attributes:
      q: (n,) float32 feature vector F(image); None when nobody was in view (``absent`` says why).
      frame_index: the ``Frame.index`` it came from.
      frame_time: the blackboard clock when that frame was taken [s].
      time: the blackboard clock when q was ready [s].
      extract_s: seconds F took (wall clock).
      dropped: frames skipped since the previously processed one.
      absent: why F found nobody in the frame (one line), or None.
    """

    q: np.ndarray | None
    frame_index: int
    frame_time: float
    time: float
    extract_s: float
    dropped: int
    absent: str | None = None


class PerceptionAgent(Agent):
    """Maps the newest camera frame to features.

    Args:
      extractor: F, image (H, W, 3) uint8 -> (n,) (or (1, n)) features.
      name: the agent's name.
      input: the block holding ``Frame``s.
      output: the block to write ``Features`` to.
      on_error: as in ``Agent``; ``"continue"`` (default) skips a frame on which F fails.
    """

    def __init__(self, extractor: Callable[[np.ndarray], np.ndarray], *, name: str = "perception",
                 input: str = "camera", output: str = "features", on_error: str = "continue"):
        super().__init__(name, triggers=(input,), on_error=on_error)
        self.extractor = extractor
        self.input = input
        self.output = output
        self.last_index = -1
        self.processed = 0
        self.dropped = 0
        self.absent = 0

    def step(self, wake: Wake) -> None:
        frame = self.read(self.input)
        if frame is None or frame.index <= self.last_index:
            return
        dropped = frame.index - self.last_index - 1 if self.last_index >= 0 else frame.index
        self.last_index = frame.index
        t0 = time.perf_counter()
        try:
            q = np.asarray(self.extractor(frame.image), dtype=np.float32)
        except NobodyInView as e:
            self.absent += 1
            self.dropped += dropped
            self.write(self.output, Features(None, frame.index, frame.time, self.board.clock(),
                                             time.perf_counter() - t0, dropped, absent=first_line(e)))
            return
        extract_s = time.perf_counter() - t0
        if q.ndim == 2 and q.shape[0] == 1:
            q = q[0]
        if q.ndim != 1 or q.size == 0 or not np.all(np.isfinite(q)):
            raise InputError(f"perception: extractor gave shape {q.shape} (or non-finite values); expected a finite (n,) vector")
        self.processed += 1
        self.dropped += dropped
        self.write(self.output, Features(q, frame.index, frame.time, self.board.clock(), extract_s, dropped))
