"""SMPL joint names, kinematic tree and left/right pairs (the language every output speaks).

Joint order is SMPL's: root (pelvis) first; every parent precedes its children.
"""

from __future__ import annotations

from types import MappingProxyType

import numpy as np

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

# Body parts for per-part figures (where a tracked body is off): each groups the joints
# whose vertices it holds, every joint in exactly one part, in a fixed order.
BODY_PARTS = MappingProxyType({
    "head": ("neck", "head"),
    "torso": ("pelvis", "spine1", "spine2", "spine3", "left_collar", "right_collar"),
    "left arm": ("left_shoulder", "left_elbow"), "right arm": ("right_shoulder", "right_elbow"),
    "left hand": ("left_wrist", "left_hand"), "right hand": ("right_wrist", "right_hand"),
    "left leg": ("left_hip", "left_knee"), "right leg": ("right_hip", "right_knee"),
    "left foot": ("left_ankle", "left_foot"), "right foot": ("right_ankle", "right_foot"),
})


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


def vertex_parts(weights) -> np.ndarray:
    """Index into ``BODY_PARTS`` of each vertex's part: the part of the joint that weighs
    it most (ties: the lower joint index).

    Parameters
    ----------
    weights : (N, 24) skinning weights, SMPL joint order

    Returns
    -------
    (N,) int64
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != N_JOINTS:
        raise ValueError(f"weights must be (N, {N_JOINTS}), got {w.shape}")
    part_of_joint = np.empty(N_JOINTS, np.int64)
    for k, joints in enumerate(BODY_PARTS.values()):
        part_of_joint[[JOINT_INDEX[j] for j in joints]] = k
    return part_of_joint[np.argmax(w, axis=1)]
