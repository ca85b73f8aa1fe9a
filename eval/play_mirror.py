"""``oneshot play --sim --mirror``: ACQUIRE at the mirror in the live system, then a person.

The scene's camera shows what the robot's eye sees in a plane mirror (``robots.mirror``) at the
joint angles its simulated encoders read, while ACQUIRE lasts; the teacher agent stores a pair as
soon as the robot has settled on the pose it shows and a frame taken after that has been through F,
by telling the control agent as a short whistle would (nobody whistles: the signal comes from the
robot's own encoders). Once the pairs are stored it switches the mode, the examiner steps in front
of the robot, and USE answers the person's new poses with what the robot taught itself.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from eval.play import ExaminerAgent, SimScene
from oneshot.agents.whistle import Whistle
from robots import mirror as R
from robots.icub import constants as C


@dataclasses.dataclass(frozen=True)
class SelfSignal:
    """The mirror teacher's signal to the control agent, in place of a whistle."""

    kind: Whistle
    source: str = "encoders"


class MirrorScene(SimScene):
    """The robot's eye at the mirror while ``at_mirror``; the examiner's world afterwards.

    Args:
      world, condition, rest_pose: as ``SimScene`` (the examiner's, for USE).
      robot: the ``robots.icub.sim.SimICub`` being driven (its joint angles are drawn).
      seed: picks the mirror's room (``robots.mirror.sample_conditions``, test split).
    """

    def __init__(self, world, condition, rest_pose: np.ndarray, robot, seed: int = 0):
        super().__init__(world, condition, rest_pose)
        self.robot = robot
        self.mirror_condition = R.sample_conditions("test", 1, seed)[0]
        self._mirror = None  # made in the camera's thread (its GL context lives there)
        self.at_mirror = True

    def __call__(self) -> np.ndarray | None:
        if not self.at_mirror:
            return super().__call__()
        with self._lock:
            if not self.alive:
                return None
            q = self.robot.data.qpos.copy()  # one reading: the frame's pose and its picture agree
            arms = np.rad2deg(np.stack([q[self.robot.index.qpos[s]] for s in C.SIDES]))
            self._frames.append((arms[:, : C.N_POSE_PER_ARM].reshape(-1), self._version))
        if self._mirror is None:
            self._mirror = R.MirrorWorld()
        return self._mirror.render(arms, self.mirror_condition)

    def close(self) -> None:
        """Release the mirror's renderer (the camera agent calls this in its own thread)."""
        if self._mirror is not None:
            self._mirror.close()
            self._mirror = None


class MirrorTeacher(ExaminerAgent):
    """The examiner's script with the robot as its own teacher in ACQUIRE: when the robot has
    settled it "shows" its own pose (the frames from then on are of it), and the pair is stored by
    a ``SelfSignal`` on the blackboard instead of a whistle; the long signal that ends ACQUIRE also
    brings the examiner in (``MirrorScene.at_mirror`` off)."""

    def signal(self, kind: Whistle) -> None:
        if kind == Whistle.LONG:
            self.scene.at_mirror = False
        self.write("whistle", SelfSignal(kind))
