"""SMPL joint names, kinematic tree and left/right pairs (the language every output speaks).

Joint order is SMPL's: root (pelvis) first; every parent precedes its children.
"""

from __future__ import annotations

from types import MappingProxyType

SMPL_JOINTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)

# Parent of each joint (index into SMPL_JOINTS); -1 for the root.
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)

N_JOINTS = 24
N_POSE = 72
N_BETAS = 10
N_PARAMS = N_POSE + N_BETAS + 3  # columns of a Jacobian: 72 pose, 10 shape, 3 translation

# name -> index, read-only.
JOINT_INDEX = MappingProxyType({name: i for i, name in enumerate(SMPL_JOINTS)})


def mirror_joint_index() -> tuple[int, ...]:
    """Index of each joint's left/right counterpart (itself for the midline joints).

    Returns
    -------
    tuple of 24 int
    """
    out = []
    for name in SMPL_JOINTS:
        if name.startswith("left_"):
            out.append(JOINT_INDEX["right_" + name[5:]])
        elif name.startswith("right_"):
            out.append(JOINT_INDEX["left_" + name[6:]])
        else:
            out.append(JOINT_INDEX[name])
    return tuple(out)
