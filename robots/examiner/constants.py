"""The simulated examiner's constants: body proportions, arm joints, their axes and human ranges.

Proportions are fractions of stature H after Drillis & Contini (1966), as tabulated in Winter,
"Biomechanics and Motor Control of Human Movement" (segment lengths and landmark heights); ranges of
motion are the AAOS (American Academy of Orthopaedic Surgeons) averages. The examiner's frame: origin on the floor between the
feet, x forward (the way the examiner faces), y to the examiner's LEFT, z up (right-handed).
"""

from __future__ import annotations

import numpy as np

SIDES = ("right", "left")
"""The examiner's arms, in the same order as the robot's pose (right first)."""

NOMINAL_STATURE_M = 1.75
"""The stature the committed ``examiner.xml`` is built for; other statures scale it at run time."""

# Landmark heights above the floor and segment lengths, fractions of H (Drillis & Contini).
HEAD_TOP = 1.0
EYE_HEIGHT = 0.936
CHIN_HEIGHT = 0.870
SHOULDER_HEIGHT = 0.818
CHEST_HEIGHT = 0.720
HIP_HEIGHT = 0.530
KNEE_HEIGHT = 0.285
ANKLE_HEIGHT = 0.039
UPPER_ARM = 0.186
FOREARM = 0.146
HAND = 0.108
SHOULDER_WIDTH = 0.259
CHEST_WIDTH = 0.174
HIP_WIDTH = 0.191
FOOT_LENGTH = 0.152
FOOT_WIDTH = 0.055

# Girths (radii as fractions of H) of an average build; ``build`` scales them.
UPPER_ARM_RADIUS = 0.026
FOREARM_RADIUS = 0.021
THIGH_RADIUS = 0.040
SHANK_RADIUS = 0.028
NECK_RADIUS = 0.030

ARM_JOINTS = ("flexion", "abduction", "rotation", "elbow", "pronation")
"""The 5 hinges of one examiner arm: shoulder flexion, abduction, rotation, elbow flexion, forearm
pronation. The shoulder's three hinges share the joint centre and act in this order (flexion about
the body's lateral axis first, then abduction, then rotation about the upper arm)."""

N_JOINTS = len(ARM_JOINTS)

RANGES_DEG = np.array(
    [
        [-60.0, 180.0],  # flexion 180, extension 60
        [-40.0, 180.0],  # abduction 180; adduction 40 (not among the AAOS averages: see README)
        [-90.0, 70.0],  # internal rotation 70, external 90 (axial rotation, see below)
        [0.0, 150.0],  # elbow flexion 150
        [-80.0, 80.0],  # pronation 80, supination 80
    ]
)
"""(5, 2) human ranges [deg] of the arm's anatomical coordinates, same for both arms (equal angles =
mirrored pose). Flexion, abduction, elbow and pronation are the hinge angles. Rotation is the
humerus' axial rotation measured as goniometry does, from the hanging arm: the twist left after the
shortest swing that takes the hanging upper arm to its direction (so 0 at 90 deg abduction has the
flexed forearm pointing forward). It differs from the rotation hinge's angle by a function of
flexion and abduction (Codman's paradox), which ``imitate.to_hinges`` accounts for."""

HINGE_RANGES_DEG = RANGES_DEG.copy()
HINGE_RANGES_DEG[2] = (-180.0, 180.0)
"""(5, 2) ranges written into the MJCF: the rotation hinge spans a full turn, since its human limit
applies to the axial rotation, not to the hinge angle."""

AXES = {
    "left": np.array(
        [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    ),
}
"""side -> (5, 3) joint axes in the examiner's frame at the zero pose (arms hanging, palms facing the
thighs). Positive angles: flexion raises the arm forward, abduction raises it sideways, rotation
turns it inward, the elbow flexes the forearm forward, pronation turns the palm backward."""

MIRROR_Y = np.diag([1.0, -1.0, 1.0])
"""Reflection through the examiner's sagittal plane (left <-> right)."""

AXES["right"] = -(AXES["left"] @ MIRROR_Y)
"""A mirror image of a rotation about axis a is a rotation by the same angle about -M a."""

PALM_AXIS = np.array([0.0, 1.0, 0.0])
"""The hand's thin axis (the palm normal, as a line) in the hand body's frame."""
