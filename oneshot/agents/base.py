"""The agent: one thread attached to a blackboard, woken by triggers on names, by a timer, or free-running.

An agent subclasses ``Agent`` and implements ``step(wake)``; the thread calls it

- once per wake when ``triggers`` or ``events`` are given: any number of accepted writes to its
  trigger names that arrive while it is busy give one wake (``Wake.names``, ``Wake.coalesced``), and
  the agent reads the latest values; writes to its ``events`` names are queued and handed over in
  order (``Wake.events``), none dropped;
- every ``period`` seconds when a period is given (missed ticks coalesce into one, never a burst);
- back to back when neither is given (an agent whose ``step`` blocks on its own source, e.g. a camera).

``step`` returns False, or raises ``StopAgent(reason)``, to end the agent cleanly; an exception raised
once a stop was requested (typically a blocked call that ``interrupt()`` ended) ends it as stopped;
any other exception is reported on the blackboard (``Blackboard.errors``, block ``system.errors``) and, with
``on_error="stop"`` (default), ends only this agent; with ``on_error="continue"`` it keeps running
until ``max_errors`` steps in a row have failed.
An agent made with ``stops_system=True`` asks the whole system to stop when it ends, giving its
reason (``Blackboard.stop_reasons``): a camera whose video has ended, a robot that went away.
An agent made with ``drain=True`` (a recorder, a logger: a consumer at the end of the pipeline) is
stopped last, after every other agent's thread has ended, and its queued events are handed to one
final step before it ends, so nothing written before the stop is lost from its record.

Stopping is bounded: ``Blackboard.stop()`` asks each agent to stop, calls its ``interrupt()`` (which a
subclass overrides to unblock its I/O: the action agent interrupts its robot, the camera agent its
source) and joins every thread within a timeout, naming the agents that did not end. The threads
are daemons, so an agent stuck in a call that nothing can interrupt never keeps the process alive
after that: a clean stop still runs every ``teardown`` of the agents that end within the timeout.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import threading
import time
from typing import TYPE_CHECKING, Any, Iterable

if TYPE_CHECKING:
    from oneshot.blackboard import Blackboard, Entry


class StopAgent(Exception):
    """Raised inside ``Agent.step`` to end the agent cleanly; the message says why."""


@dataclasses.dataclass(frozen=True)
class Wake:
    """Why an agent's step runs.

    Attributes:
      names: trigger names with an accepted write since the previous step.
      timer: True when the agent's period elapsed.
      events: every accepted write of the agent's event names since the previous step, in order.
      coalesced: how many notifications were merged into this wake beyond the first (0 = none).
    """

    names: frozenset[str] = frozenset()
    timer: bool = False
    events: tuple["Entry", ...] = ()
    coalesced: int = 0


class Agent:
    """A thread that reads and writes a blackboard.

    Args:
      name: unique on its blackboard; used as the writer of everything it writes.
      triggers: block names whose accepted writes wake it (coalescing).
      events: block names whose every accepted write is queued for it (``Wake.events``).
      period: seconds between timer wakes (None: no timer).
      stops_system: when it ends (source finished, error), ask the blackboard's driver to stop.
      on_error: ``"stop"`` ends this agent after an exception in ``step``; ``"continue"`` goes on.
      max_errors: with ``on_error="continue"``, end after this many failed steps in a row.
      drain: stop after every agent that does not drain, and step once more on the events still
        queued when the stop comes (module docstring).
    """

    def __init__(self, name: str, *, triggers: Iterable[str] = (), events: Iterable[str] = (),
                 period: float | None = None, stops_system: bool = False, on_error: str = "stop",
                 max_errors: int = 10, drain: bool = False):
        if on_error not in ("stop", "continue"):
            raise ValueError(f"agent {name}: on_error must be 'stop' or 'continue', got {on_error!r}")
        if period is not None and not (period > 0 and math.isfinite(period)):
            raise ValueError(f"agent {name}: period must be > 0 s, got {period}")
        self.name = name
        self.triggers = tuple(triggers)
        self.events = tuple(events)
        self.period = period
        self.stops_system = stops_system
        self.on_error = on_error
        self.max_errors = max_errors
        self.drain = drain
        self.board: Blackboard | None = None
        self.end_reason: str | None = None
        self._cv = threading.Condition(threading.Lock())
        self._pending: set[str] = set()
        self._queue: collections.deque = collections.deque()
        self._notifications = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._steps = 0
        self._wakes_coalesced = 0
        self._busy_s = 0.0
        self._first_step: float | None = None
        self._last_step: float | None = None
        self._errors = 0

    # -- what subclasses implement -----------------------------------------------------------------

    def setup(self) -> None:
        """Runs in the agent's thread before the first step (open devices here)."""

    def step(self, wake: Wake) -> bool | None:
        """One unit of work; return False (or raise ``StopAgent``) to end the agent."""
        raise NotImplementedError

    def teardown(self) -> None:
        """Runs in the agent's thread after the last step, whatever ended it (close devices here)."""

    def interrupt(self) -> None:
        """Called from the stopping thread after a stop request, to unblock a step waiting on I/O.

        It must return promptly (never wait on the agent's own thread); what it unblocks should
        raise or return in the agent's thread, which then ends as ``stopped``.
        """

    # -- helpers for steps -------------------------------------------------------------------------

    def read(self, name: str, default: Any = None) -> Any:
        return self.board.read(name, default)

    def write(self, name: str, value: Any, validity: float = 0.0, priority: float = 0.0) -> bool:
        return self.board.write(name, value, validity=validity, priority=priority, writer=self.name)

    @property
    def stopping(self) -> bool:
        """True once a stop has been requested."""
        return self._stop.is_set()

    def sleep(self, seconds: float) -> bool:
        """Sleep up to ``seconds``, returning early with True if a stop is requested meanwhile."""
        return self._stop.wait(max(0.0, seconds))

    def stats(self) -> dict:
        """Counters: steps run, wakes coalesced, busy seconds, steps a second, errors, end reason."""
        with self._cv:
            steps, coalesced, busy = self._steps, self._wakes_coalesced, self._busy_s
            first, last, errors = self._first_step, self._last_step, self._errors
        span = (last - first) if first is not None and last is not None else 0.0
        return {
            "steps": steps,
            "coalesced": coalesced,
            "busy_s": busy,
            "mean_step_s": busy / steps if steps else None,
            "steps_per_s": (steps - 1) / span if steps > 1 and span > 0 else None,
            "errors": errors,
            "alive": self.alive,
            "end_reason": self.end_reason,
        }

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- the machinery (called by the blackboard) --------------------------------------------------

    def _attach(self, board: "Blackboard") -> None:
        if self.board is not None:
            raise RuntimeError(f"agent {self.name} is already attached to a blackboard")
        self.board = board

    def _notify(self, entry: "Entry", event: bool) -> None:
        with self._cv:
            if event:
                self._queue.append(entry)
            else:
                self._pending.add(entry.name)
            self._notifications += 1
            self._cv.notify()

    def _start(self) -> None:
        if self._thread is not None:
            return
        # A daemon: stop() joins it within its timeout; one stuck past that must not keep the process alive.
        self._thread = threading.Thread(target=self._run, name=f"agent-{self.name}", daemon=True)
        self._thread.start()

    def _request_stop(self) -> None:
        with self._cv:
            self._stop.set()
            self._cv.notify_all()
        try:
            self.interrupt()
        except Exception as e:  # an interrupt that fails must not keep other agents from stopping
            self.board.report(self.name, "interrupt", e)

    def _join(self, timeout: float) -> bool:
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def _next_wake(self, next_due: float | None) -> tuple[Wake | None, float | None]:
        free_running = self.period is None and not self.triggers and not self.events
        with self._cv:
            while True:
                if self._stop.is_set():
                    if not (self.drain and self._queue):
                        return None, next_due
                    events = tuple(self._queue)  # the drain: one last step on what is queued
                    self._queue.clear()
                    self._pending, self._notifications = set(), 0
                    return Wake(events=events), next_due
                now = time.monotonic()
                timer = next_due is not None and now >= next_due
                if self._pending or self._queue or timer or free_running:
                    break
                self._cv.wait(None if next_due is None else next_due - now)
            names, self._pending = frozenset(self._pending), set()
            events = tuple(self._queue)
            self._queue.clear()
            n, self._notifications = self._notifications, 0
        if timer:
            next_due += self.period * (1 + math.floor((now - next_due) / self.period))
        return Wake(names, timer, events, max(0, n - 1)), next_due

    def _run(self) -> None:
        reason = "stopped"
        try:
            self.setup()
        except StopAgent as e:
            reason = str(e) or "ended in setup"
            self._finish(reason)
            return
        except Exception as e:
            if self._stop.is_set():  # ended by interrupt() during a stop: not a failure
                self._finish(f"stopped (setup ended with {type(e).__name__}: {e})")
                return
            self._count_error()
            self.board.report(self.name, "setup", e)
            self._finish(f"failed in setup: {type(e).__name__}: {e}")
            return
        next_due = time.monotonic() + self.period if self.period else None
        failed_in_a_row = 0
        try:
            while True:
                wake, next_due = self._next_wake(next_due)
                if wake is None:
                    break
                t0 = time.perf_counter()
                try:
                    result = self.step(wake)
                except StopAgent as e:
                    self._count_step(t0, wake)
                    reason = str(e) or "ended"
                    break
                except Exception as e:
                    self._count_step(t0, wake)
                    if self._stop.is_set():  # ended by interrupt() during a stop: not a failure
                        reason = f"stopped (the step in progress ended with {type(e).__name__}: {e})"
                        break
                    self._count_error()
                    self.board.report(self.name, "step", e)
                    failed_in_a_row += 1
                    if self.on_error == "stop" or failed_in_a_row >= self.max_errors:
                        reason = f"failed: {type(e).__name__}: {e}"
                        if self.on_error == "continue":
                            reason += f" ({failed_in_a_row} steps in a row)"
                        break
                    continue
                failed_in_a_row = 0
                self._count_step(t0, wake)
                if result is False:
                    reason = "finished"
                    break
        finally:
            try:
                self.teardown()
            except Exception as e:
                self._count_error()
                self.board.report(self.name, "teardown", e)
            self._finish(reason)

    def _finish(self, reason: str) -> None:
        self.end_reason = reason
        if self.stops_system and not self._stop.is_set():
            self.board.request_stop(f"{self.name}: {reason}")

    def _count_step(self, t0: float, wake: Wake) -> None:
        t1 = time.perf_counter()
        with self._cv:
            self._steps += 1
            self._wakes_coalesced += wake.coalesced
            self._busy_s += t1 - t0
            if self._first_step is None:
                self._first_step = t0
            self._last_step = t0

    def _count_error(self) -> None:
        with self._cv:
            self._errors += 1

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r})"


class FunctionAgent(Agent):
    """An agent whose step is a function ``fn(agent, wake)``; handy for small glue and tests.

    Args:
      name: the agent's name.
      fn: called as ``fn(agent, wake)``; its return value is the step's (False ends the agent).
      **kwargs: ``Agent``'s options (triggers, events, period, stops_system, on_error).
    """

    def __init__(self, name: str, fn, **kwargs):
        super().__init__(name, **kwargs)
        self._fn = fn

    def step(self, wake: Wake) -> bool | None:
        return self._fn(self, wake)
