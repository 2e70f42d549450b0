"""The 22-joint SMPL/HumanML3D/InterHuman joint layout used everywhere downstream."""

from __future__ import annotations

import numpy as np

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist",
)
NUM_JOINTS = 22

# SMPL kinematic tree: parent of each joint (-1 for the root).
SMPL_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19], dtype=np.int32
)

# Left/right mirror: joint j of the mirrored body is joint MIRROR_PERMUTATION[j] of the original.
MIRROR_PERMUTATION = np.array(
    [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20], dtype=np.int32
)

PELVIS = 0
LEFT_HIP, RIGHT_HIP = 1, 2
LEFT_ANKLE, RIGHT_ANKLE = 7, 8
LEFT_FOOT, RIGHT_FOOT = 10, 11  # toes
LEFT_SHOULDER, RIGHT_SHOULDER = 16, 17
# Foot-contact joints in the order of feature slice 258:262: left ankle, left toe,
# right ankle, right toe.
FOOT_JOINTS = np.array([LEFT_ANKLE, LEFT_FOOT, RIGHT_ANKLE, RIGHT_FOOT], dtype=np.int32)
# Height thresholds (metres) for a contact at each of FOOT_JOINTS.
FOOT_HEIGHT_THRESHOLDS = np.array([0.12, 0.05, 0.12, 0.05], dtype=np.float32)
FOOT_VELOCITY_THRESHOLD = 0.001  # squared per-frame displacement, m^2

# Bones (child, parent) of the tree, for bone-length losses and stick figures.
BONES = tuple((j, int(SMPL_PARENTS[j])) for j in range(1, NUM_JOINTS))

FPS = 30  # every loader resamples to this rate


def children(joint: int) -> tuple[int, ...]:
    """Children of ``joint`` in the SMPL tree."""
    return tuple(int(j) for j in np.nonzero(SMPL_PARENTS == joint)[0])
