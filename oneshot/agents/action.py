"""The action agent: ``act`` (a latent v) -> G(v) -> joint angles [deg] -> a robot backend.

A backend is any object with ``send_pose(pose_deg (10,)) -> (10,)`` (returning the target it heads
for) and ``read_pose() -> (10,)`` in degrees, optionally ``advance(dt)``, called on every tick (a
simulation steps its physics; the YARP client sends its next speed-limited step toward the target),
and optionally ``interrupt()``, called when the system stops, to end a call blocked on the robot:
the MuJoCo iCub (``robots.icub.sim.SimICub``) or iCubSim / a real iCub over YARP
(``robots.icub.yarp.ICubSim``). This module does not import either: the caller builds the backend.

The agent wakes on every ``act`` (coalescing: the newest act wins) and every ``period`` seconds, when
it steps a simulated backend (by the wall time elapsed, times ``speedup``) and writes ``robot``
(``RobotState``). An act without a latent sends the rest pose, which the caller passes (the robot's
own fact: ``robots.icub.sim.rest_pose()`` for the iCub). Each command's latency from the camera frame
it answers to the joint command is kept in ``latencies``.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from oneshot.agents.base import Agent, Wake
from oneshot.errors import InputError


@dataclasses.dataclass(frozen=True)
class RobotState:
    """What the robot does, as the action agent last saw it.

    Attributes:
      pose: (10,) measured pose [deg].
      target: (10,) the pose last commanded [deg].
      act_index: ``Act.index`` of the act being carried out (-1 before any).
      settled: every joint within ``settle_deg`` of the target.
      time: blackboard time [s].
    """

    pose: np.ndarray
    target: np.ndarray
    act_index: int
    settled: bool
    time: float


class ActionAgent(Agent):
    """Drives a robot backend from ``act``.

    Args:
      generator: G, latent (m,) -> pose (10,) [deg] (JAX; jitted here).
      robot: the backend (see the module docstring).
      rest_pose: the pose [deg] sent for an act without a latent, and the target before any act
        (for the iCub ``robots.icub.sim.rest_pose()``, a pose within its limits).
      period: seconds between backend ticks (simulation steps, ``robot`` updates).
      speedup: simulated seconds per wall second for a backend with ``advance``.
      settle_deg: tolerance of ``RobotState.settled`` [deg].
      name, input, output: the agent's name and blocks.
      stops_system: ask the system to stop when the robot fails (e.g. the YARP server went away).
    """

    def __init__(self, generator: Callable, robot, *, rest_pose: np.ndarray, period: float = 0.02,
                 speedup: float = 1.0, settle_deg: float = 1.0, name: str = "action", input: str = "act",
                 output: str = "robot", stops_system: bool = True):
        rest = np.asarray(rest_pose, np.float64)
        if rest.ndim != 1 or rest.size == 0:
            raise InputError(f"rest_pose: expected a 1-d pose in degrees, got shape {rest.shape}")
        if not np.all(np.isfinite(rest)):
            raise InputError(f"rest_pose: expected finite degrees, got {rest.tolist()}")
        super().__init__(name, triggers=(input,), period=period, stops_system=stops_system)
        self.g = jax.jit(generator)
        self.robot = robot
        self.speedup = speedup
        self.settle_deg = settle_deg
        self.input, self.output = input, output
        self.rest_pose = rest
        self.target = self.rest_pose.copy()
        self.act_index = -1
        self.commands = 0
        self.latencies: list[float] = []
        self._last_tick: float | None = None
        self._latent_dim: int | None = None

    def setup(self) -> None:
        self._tick()

    def interrupt(self) -> None:
        """Unblock a call waiting on the robot (e.g. a YARP reply) so that the agent stops promptly."""
        interrupt = getattr(self.robot, "interrupt", None)
        if interrupt is not None:
            interrupt()

    def step(self, wake: Wake) -> None:
        act = self.read(self.input)
        if act is not None and act.index != self.act_index:
            self._command(act)
        self._tick()

    def _command(self, act) -> None:
        if act.latent is None:
            pose = self.rest_pose
        elif act.pose is not None:
            pose = np.asarray(act.pose, np.float64)
        else:
            pose = np.asarray(self.g(jnp.asarray(act.latent)), np.float64)
        self.target = np.asarray(self.robot.send_pose(pose), np.float64)
        self.act_index = act.index
        self.commands += 1
        if act.frame_time is not None:
            self.latencies.append(self.board.clock() - act.frame_time)

    def _tick(self) -> None:
        now = time.monotonic()
        advance = getattr(self.robot, "advance", None)
        if advance is not None and self._last_tick is not None:
            advance((now - self._last_tick) * self.speedup)
        self._last_tick = now
        pose = np.asarray(self.robot.read_pose(), np.float64)
        settled = bool(np.max(np.abs(pose - self.target)) <= self.settle_deg)
        self.write(self.output, RobotState(pose, self.target.copy(), self.act_index, settled, self.board.clock()))
