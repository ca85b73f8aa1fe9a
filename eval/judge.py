"""The judge of an imitation with no ground truth: BlazePose (``oneshot.pose``) finds the person's
arms in the frame, and the robot's answered pose is scored by the mean angle between the person's
upper-arm and forearm directions and those the answer asks of them (``robots.examiner.retarget.
judge_score_deg``, through the project's kinematics, in the mirror mode the game is played in).

Measured against the exact truth in simulation by ``oneshot pose-eval`` (README): the detector's 3-D
directions are 14-21 deg off at 320 x 240, so the judge is biased by about that much for a perfect
answer, yet ranks answers as the truth does (the copied pose before a 10-deg noisy copy before
another pose). Use it to compare answers of one session, not as an absolute error.
"""

from __future__ import annotations

import numpy as np

NOBODY = float("nan")
"""The judge's score of a frame where nobody was found: no made-up pose, no score."""


class Judge:
    """Scores robot answers against the person in each frame.

    Args:
      empty: the empty room's picture (BGR), for the person's square from the background difference;
        None: BlazePose's own detector finds the person (a bystander may be picked in a crowd).
      mode: "mirror" (the game's) or "anatomical".
    """

    def __init__(self, empty: np.ndarray | None = None, mode: str = "mirror"):
        from oneshot.pose.blazepose import PoseDetector, check_image

        self.empty = None if empty is None else check_image(empty, "empty room")
        self.mode = mode
        self._detector = PoseDetector()

    def skeleton(self, frame: np.ndarray):
        """What BlazePose sees of the person in the frame (``oneshot.pose.blazepose.Skeleton``)."""
        return self._detector(frame, self.empty)

    def directions(self, frame: np.ndarray) -> np.ndarray | None:
        """The person's (2, 2, 3) arm directions in the frame (``oneshot.pose.blazepose.
        arm_directions``), or None where nobody was found."""
        return self._directions(self.skeleton(frame))

    def score(self, frame: np.ndarray, robot_pose_deg: np.ndarray) -> float:
        """The mean angle [deg] between the person's arms in ``frame`` and those ``robot_pose_deg``
        (10,) asks of them; :data:`NOBODY` (NaN) where nobody was found."""
        return self.score_skeleton(self.skeleton(frame), robot_pose_deg)

    def score_skeleton(self, skeleton, robot_pose_deg: np.ndarray) -> float:
        """:meth:`score` of a skeleton already found."""
        from robots.examiner.retarget import judge_score_deg

        d = self._directions(skeleton)
        if d is None:
            return NOBODY
        return float(judge_score_deg(d[None], np.asarray(robot_pose_deg, np.float64)[None], self.mode)[0])

    @staticmethod
    def _directions(skeleton) -> np.ndarray | None:
        from oneshot.pose.blazepose import arm_directions

        return arm_directions(skeleton) if skeleton.found else None


ARM_COLOURS = ((40, 40, 230), (230, 90, 30))
"""BGR of the person's right arm (red) and left arm (blue) in every drawing of a skeleton."""


def draw_skeleton_arms(image: np.ndarray, skeleton, scale: float = 1.0, width: int = 2,
                       joints: bool = False) -> None:
    """Draw the detected arms onto ``image`` (BGR, in place) of an image ``scale`` times smaller:
    each arm's shoulder -> elbow -> wrist line in :data:`ARM_COLOURS`, and rings at the joints
    where ``joints``; nothing where nobody was found."""
    import cv2

    from oneshot.pose.blazepose import ARM

    if not skeleton.found:
        return
    for arm, colour in zip(ARM, ARM_COLOURS):
        pts = np.round(scale * skeleton.xy[arm]).astype(np.int32)
        cv2.polylines(image, [pts.reshape(-1, 1, 2)], False, colour, width)
        for q in pts if joints else ():
            cv2.circle(image, (int(q[0]), int(q[1])), 5, colour, 2)


def draw_arms(image: np.ndarray, skeleton, score: float) -> np.ndarray:
    """A copy of the BGR image with the person's detected arms drawn (:func:`draw_skeleton_arms`)
    and the judge's score written at the bottom ("nobody found" where none)."""
    import cv2

    out = image.copy()
    draw_skeleton_arms(out, skeleton)
    text = f"judge {score:.0f} deg" if np.isfinite(score) else "judge: nobody found"
    cv2.putText(out, text, (6, out.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 255), 1, cv2.LINE_AA)
    return out


def judge_answers(images, poses: np.ndarray, empty: np.ndarray | None = None) -> np.ndarray:
    """(N,) the judge's score [deg] of each answered pose (N, 10) against its frame of ``images``
    (``eval.offline.Images``); NaN where nobody was found."""
    judge = Judge(empty)
    return np.array([judge.score(frame, poses[i]) for i, (_, frame) in enumerate(images.frames(len(poses)))])


def summary_line(scores: np.ndarray) -> str:
    """One line: the median and quartiles of the judged frames and how many had nobody."""
    ok = np.isfinite(scores)
    if not ok.any():
        return f"judge: nobody found in any of the {len(scores)} frames; no score"
    q1, med, q3 = np.percentile(scores[ok], [25, 50, 75])
    return (f"judge: median {med:.1f} deg (quartiles {q1:.1f}-{q3:.1f}) over {int(ok.sum())} frames with a person; "
            f"nobody found in {int((~ok).sum())} (the detector's own direction error, 14-21 deg, is included)")


def caption(score: float) -> str:
    """The judge's part of a frame's caption (``answer --render``)."""
    return f"; judge {score:.0f} deg" if np.isfinite(score) else "; judge: nobody found"
