"""The iCub body: constants, DH kinematics in JAX, the MJCF model on MuJoCo and MJX."""

from robots.icub import constants
from robots.icub.kinematics import arm_frames, arm_points, mirror_pose, point_jacobian, pose_points, pose_to_arm

__all__ = ["constants", "arm_frames", "arm_points", "mirror_pose", "point_jacobian", "pose_points", "pose_to_arm"]
