"""The iCub in MuJoCo as a robot backend of the live system: position actuators, speed-limited moves.

``SimICub`` takes the paper's 10-number pose [deg] like ``robots.icub.yarp.ICubSim`` does
(``send_pose``, ``read_pose``, ``close``) and adds ``advance(dt)``, which steps the physics. A
command does not jump the actuators' set points to the target: the set point of each joint moves
toward it at most ``max_speed_deg_s`` (default 60 deg/s, about what iCub's position controller
uses for reference speeds), and the gravity-compensated position actuators (kp 200) follow it.
``advance`` is called with the wall time elapsed to run in real time, or with any dt to run as fast
as asked; the simulated time is ``time_s``.

Like the YARP client, it only ever heads for legal poses: a commanded pose is projected onto the
nearest one within iCub_SIM's joint ranges and iKin's coupled shoulder limits
(``robots.icub.pose.project_to_limits``), and the arms rest at ``constants.IDLE_DEG`` (iCub_SIM's
home with the shoulder roll at 26.5 deg: the home itself breaks the torso-clearance limit).
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from oneshot.errors import InputError
from robots.icub import constants as C
from robots.icub.model import ArmIndex, arms_to_qpos, load_model
from robots.icub.pose import project_to_limits

DEFAULT_SPEED_DEG_S = 60.0
SETTLED_DEG = 1.0
"""A pose counts as reached when every pose joint is within this of the target [deg]."""


def rest_pose() -> np.ndarray:
    """(10,) the rest pose of both arms [deg]: ``constants.IDLE_DEG``, the legal pose nearest iCub_SIM's home."""
    return np.concatenate([C.IDLE_DEG[: C.N_POSE_PER_ARM]] * 2)


class SimICub:
    """Both arms of the MuJoCo iCub, commanded with 10-number poses.

    Args:
      max_speed_deg_s: the fastest a joint's set point moves [deg/s].
      max_substep_s: ``advance`` splits longer intervals into physics steps of the model's timestep
        and runs at most this much simulated time per call (a stalled caller does not make the
        robot jump) [s].

    Attributes:
      time_s: simulated time [s].
      target: (10,) the pose last commanded, made legal (see ``send_pose``) [deg].
    """

    description = "MuJoCo iCub"

    def __init__(self, max_speed_deg_s: float = DEFAULT_SPEED_DEG_S, max_substep_s: float = 0.25):
        if not (max_speed_deg_s > 0 and np.isfinite(max_speed_deg_s)):
            raise InputError(f"SimICub max_speed_deg_s: expected a finite number > 0, got {max_speed_deg_s}")
        self.model = copy.copy(load_model(scene=True))
        self.data = mujoco.MjData(self.model)
        self.index = ArmIndex.of(self.model)
        self.max_speed = float(max_speed_deg_s)
        self.max_substep_s = max_substep_s
        self.time_s = 0.0
        rest = np.tile(C.IDLE_DEG, (2, 1))
        self.data.qpos[:] = arms_to_qpos(self.model, rest[0], rest[1])
        self._setpoint = rest.copy()  # (2, 7) [deg], right then left
        self._goal = rest.copy()
        self._apply_setpoint()
        mujoco.mj_forward(self.model, self.data)
        self.target = rest_pose()

    def send_pose(self, pose_deg) -> np.ndarray:
        """Command a pose; wrists keep their rest angles.

        Args:
          pose_deg: (10,) right arm joints 0-4 then left arm joints 0-4 [deg]; each arm's five are
            projected onto the nearest legal pose (iCub_SIM's ranges, iKin's coupled shoulder limits).

        Returns:
          (10,) the pose actually commanded [deg] (``constants.within_limits`` holds for each arm).
        """
        pose = np.asarray(pose_deg, np.float64).reshape(-1)
        if pose.shape != (10,) or not np.all(np.isfinite(pose)):
            raise InputError(f"SimICub pose: expected 10 finite numbers [deg], got {pose.tolist()}")
        n = C.N_POSE_PER_ARM
        pose = np.concatenate([project_to_limits(pose[:n]), project_to_limits(pose[n:])])
        self._goal[0, :n], self._goal[1, :n] = pose[:n], pose[n:]
        self.target = pose
        return pose

    def read_pose(self) -> np.ndarray:
        """(10,) the measured pose: right arm joints 0-4 then left arm joints 0-4 [deg]."""
        n = C.N_POSE_PER_ARM
        return np.rad2deg(np.concatenate([self.data.qpos[self.index.qpos[s][:n]] for s in C.SIDES]))

    def settled(self, tol_deg: float = SETTLED_DEG) -> bool:
        """Whether the measured pose is within ``tol_deg`` of the target on every joint."""
        return bool(np.max(np.abs(self.read_pose() - self.target)) <= tol_deg)

    def advance(self, dt: float) -> None:
        """Run ``dt`` seconds of simulated time (at most ``max_substep_s``)."""
        h = self.model.opt.timestep
        steps = int(round(min(max(dt, 0.0), self.max_substep_s) / h))
        for _ in range(steps):
            delta = np.clip(self._goal - self._setpoint, -self.max_speed * h, self.max_speed * h)
            self._setpoint += delta
            self._apply_setpoint()
            mujoco.mj_step(self.model, self.data)
        self.time_s += steps * h

    def _apply_setpoint(self) -> None:
        for s, side in enumerate(C.SIDES):
            self.data.ctrl[self.index.ctrl[side]] = np.deg2rad(self._setpoint[s])

    def close(self) -> None:
        pass
