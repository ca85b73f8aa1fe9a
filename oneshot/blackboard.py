"""The Agent-Space blackboard of the live system (paper §4.3): named blocks, validity, priority, wakes.

A blackboard holds named blocks, each the latest accepted value with its validity and priority.
``write(name, value, validity=0, priority=0)`` succeeds only when the block is empty, its value has
expired (``validity`` seconds after it was written; 0 = never) or its priority is <= the new one.
Both are checked to be finite real numbers (validity >= 0): a NaN priority, which compares as
neither lower nor higher than anything, or a string, is a ValueError, never a silent override.
Every accepted write wakes the agents attached to that name (``oneshot.agents.Agent``): an agent
triggered on a name runs once for any number of writes that came while it was busy and reads the
latest value (wakes coalesce), while an agent that lists a name in ``events`` is handed every
accepted write of it, in order, so that events such as whistles are never lost.

Unlike the authors' version, every operation holds one lock, so readers see whole blocks and
writers never overwrite each other's checks. The clock is injectable (``clock=``) so that expiry can
be tested without sleeping; timers and join timeouts use real time.

An agent's exception is logged (logger ``oneshot.blackboard``), appended to ``errors`` and written
to the block ``system.errors`` (a tuple of ``AgentError``) without stopping the other agents.
``stop()`` (or leaving a ``with`` block) stops every agent and joins every thread.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import numbers
import threading
import time
import traceback
from typing import Any, Callable

import numpy as np

log = logging.getLogger("oneshot.blackboard")

ERRORS = "system.errors"
"""Block holding the tuple of ``AgentError`` reported so far."""


@dataclasses.dataclass(frozen=True)
class Entry:
    """One accepted write of a block.

    Attributes:
      name: the block's name.
      value: what was written (shared between threads: treat as read-only).
      version: how many writes of this name had been accepted, this one included (1, 2, ...).
      time: the blackboard clock when it was written [s].
      validity: how long the value holds [s]; 0 = forever.
      priority: the writer's priority; a later write needs at least this much until expiry.
      writer: the agent (or other caller) that wrote it, if given.
    """

    name: str
    value: Any
    version: int
    time: float
    validity: float
    priority: float
    writer: str | None = None

    def expired(self, now: float) -> bool:
        """Whether the value has expired at clock time ``now`` [s]."""
        return self.validity > 0 and now - self.time >= self.validity


@dataclasses.dataclass(frozen=True)
class AgentError:
    """An exception raised inside an agent, as reported on the blackboard.

    Attributes:
      agent: the agent's name.
      where: ``setup``, ``step``, ``teardown`` or ``interrupt``.
      error: ``"TypeName: message"``.
      traceback: the formatted traceback.
      time: the blackboard clock when it was reported [s].
    """

    agent: str
    where: str
    error: str
    traceback: str
    time: float


def _number(name: str, field: str, x: Any) -> float:
    """``x`` as a float if it is a finite real number (int, float, NumPy scalar; not bool), else a
    ValueError naming the block and the field."""
    t = type(x)
    if t is not float and t is not int and (isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real)):
        raise ValueError(f"blackboard write {name!r}: {field} must be a finite real number, "
                         f"got {t.__name__} {x!r}")
    try:
        x = float(x)
    except OverflowError:
        x = math.inf
    if not math.isfinite(x):
        raise ValueError(f"blackboard write {name!r}: {field} must be a finite real number, got {x!r}")
    return x


class Blackboard:
    """A thread-safe blackboard and the set of agents attached to it.

    Args:
      clock: a function returning the time in seconds, used for validity and entry times
        (default ``time.monotonic``; tests inject a fake one).
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self._lock = threading.Lock()
        self._written = threading.Condition(self._lock)
        self._blocks: dict[str, Entry] = {}
        self._versions: dict[str, int] = {}
        self._triggers: dict[str, list] = {}
        self._events: dict[str, list] = {}
        self._agents: list = []
        self._errors: list[AgentError] = []
        self._stop_requested = threading.Event()
        self._reasons: list[str] = []
        self._started = False
        self._stopped = False

    # -- blocks ------------------------------------------------------------------------------------

    def write(self, name: str, value: Any, validity: float = 0.0, priority: float = 0.0,
              writer: str | None = None) -> bool:
        """Write ``value`` to block ``name`` if the acceptance rule allows it.

        Args:
          name: the block.
          value: anything; readers share the object, so do not mutate it afterwards.
          validity: seconds the value holds against lower priorities; 0 = forever. A finite real
            number >= 0.
          priority: accepted when the current value is absent, expired, or has priority <= this.
            A finite real number (a NaN would compare as neither lower nor higher than anything).
          writer: who writes (for logs and ``Entry.writer``).

        Returns:
          True when accepted (the block changed and its agents were woken), False when refused.

        Raises:
          ValueError: ``validity`` or ``priority`` is not a finite real number (a string, a bool,
            NaN, an infinity), or ``validity`` is negative.
        """
        tv, tp = type(validity), type(priority)
        if (tv is float or tv is int) and (tp is float or tp is int) and 0 <= validity < math.inf \
                and -math.inf < priority < math.inf:  # the common case, checked fast (NaN fails it)
            return self._write(name, value, float(validity), float(priority), writer)
        validity = _number(name, "validity", validity)
        if validity < 0:
            raise ValueError(f"blackboard write {name!r}: validity must be a finite number of seconds >= 0 "
                             f"(0 = forever), got {validity!r}")
        return self._write(name, value, validity, _number(name, "priority", priority), writer)

    def _write(self, name: str, value: Any, validity: float, priority: float, writer: str | None) -> bool:
        with self._lock:
            now = self.clock()
            current = self._blocks.get(name)
            if current is not None and not current.expired(now) and current.priority > priority:
                return False
            version = self._versions.get(name, 0) + 1
            self._versions[name] = version
            entry = Entry(name, value, version, now, validity, priority, writer)
            self._blocks[name] = entry
            for agent in self._triggers.get(name, ()):
                agent._notify(entry, event=False)
            for agent in self._events.get(name, ()):
                agent._notify(entry, event=True)
            self._written.notify_all()
        return True

    def entry(self, name: str) -> Entry | None:
        """The block's current entry, or None when it is empty or its value has expired."""
        with self._lock:
            current = self._blocks.get(name)
            if current is None or current.expired(self.clock()):
                return None
            return current

    def read(self, name: str, default: Any = None) -> Any:
        """The block's current value, or ``default`` when it is empty or its value has expired."""
        current = self.entry(name)
        return default if current is None else current.value

    def version(self, name: str) -> int:
        """How many writes of ``name`` have been accepted (0 if none), expired ones included."""
        with self._lock:
            return self._versions.get(name, 0)

    def wait_for(self, name: str, after: int = 0, timeout: float | None = None) -> Entry | None:
        """Block until ``name`` has a write with version > ``after``; return the latest entry.

        Args:
          name: the block.
          after: the version already seen.
          timeout: at most this many seconds (None = no limit).

        Returns:
          The latest entry (possibly expired), or None on timeout.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._lock:
            while self._versions.get(name, 0) <= after:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._written.wait(remaining)
            return self._blocks[name]

    def names(self) -> list[str]:
        """Names of the blocks that hold a live (unexpired) value."""
        with self._lock:
            now = self.clock()
            return [n for n, e in self._blocks.items() if not e.expired(now)]

    # -- agents ------------------------------------------------------------------------------------

    def add(self, agent):
        """Attach an agent (``oneshot.agents.Agent``); it starts now if the blackboard runs.

        Returns:
          The agent, for chaining.
        """
        with self._lock:
            if self._stopped:
                raise RuntimeError("blackboard: cannot add an agent after stop()")
            if any(a.name == agent.name for a in self._agents):
                raise ValueError(f"blackboard: an agent named {agent.name!r} is already attached")
            agent._attach(self)
            self._agents.append(agent)
            for name in agent.triggers:
                self._triggers.setdefault(name, []).append(agent)
                current = self._blocks.get(name)
                if current is not None and not current.expired(self.clock()):
                    agent._notify(current, event=False)
            for name in agent.events:
                self._events.setdefault(name, []).append(agent)
            started = self._started
        if started:
            agent._start()
        return agent

    @property
    def agents(self) -> list:
        with self._lock:
            return list(self._agents)

    def start(self) -> "Blackboard":
        """Start every attached agent's thread (once)."""
        with self._lock:
            if self._started:
                return self
            if self._stopped:
                raise RuntimeError("blackboard: cannot start after stop()")
            self._started = True
            agents = list(self._agents)
        for agent in agents:
            agent._start()
        return self

    def request_stop(self, reason: str) -> None:
        """Ask the driver to stop: ``wait`` returns; safe to call from an agent's thread."""
        with self._lock:
            self._reasons.append(reason)
        log.info("stop requested: %s", reason)
        self._stop_requested.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until some agent or caller requests a stop; True if one did within ``timeout`` s."""
        return self._stop_requested.wait(timeout)

    @property
    def stop_reasons(self) -> list[str]:
        """Why a stop was requested (e.g. ``"camera: video.mp4 ended after 120 frames"``), in order."""
        with self._lock:
            return list(self._reasons)

    def stop(self, timeout: float = 5.0) -> list[str]:
        """Stop every agent and join its thread: first the agents that do not drain, then those that do.

        Args:
          timeout: seconds to wait for all threads together.

        Returns:
          Names of agents whose thread did not end within ``timeout`` (empty when all did); each is
          also logged as an error.
        """
        with self._lock:
            self._stopped = True
            agents = list(self._agents)
        self._stop_requested.set()
        deadline = time.monotonic() + timeout
        current = threading.current_thread()
        stuck = []
        # Producers first, then the draining consumers, which then see every event written before.
        for phase in ([a for a in agents if not a.drain], [a for a in agents if a.drain]):
            for agent in phase:
                agent._request_stop()
            for agent in phase:
                if agent._thread is current:
                    continue
                if not agent._join(max(0.0, deadline - time.monotonic())):
                    stuck.append(agent.name)
        for name in stuck:
            log.error("agent %s did not stop within %.1f s", name, timeout)
        return stuck

    def __enter__(self) -> "Blackboard":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- errors ------------------------------------------------------------------------------------

    def report(self, agent: str, where: str, exc: BaseException) -> AgentError:
        """Record an agent's exception: log it, append it to ``errors`` and to ``system.errors``."""
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        err = AgentError(agent, where, f"{type(exc).__name__}: {exc}", tb, self.clock())
        log.error("agent %s failed in %s: %s\n%s", agent, where, err.error, tb)
        with self._lock:
            self._errors.append(err)
            errors = tuple(self._errors)
        # Priority +inf, which ``write`` refuses to anyone else: nobody overwrites the error record.
        self._write(ERRORS, errors, 0.0, math.inf, "blackboard")
        return err

    @property
    def errors(self) -> list[AgentError]:
        """Every agent exception reported so far, in order."""
        with self._lock:
            return list(self._errors)

    def stats(self) -> dict[str, dict]:
        """Each agent's counters (``Agent.stats``), by name."""
        return {a.name: a.stats() for a in self.agents}

