"""Procedural motions for the body model: arm raises, squat, kick, bending, turning, turntable.

Poses are SMPL axis-angle (T, 72) in the body model's frame (metres, Y up, X to the
subject's left, Z to the front; each joint's rotation relative to its parent in axes
parallel to that frame). Limbs are aimed from the model's own rest joints, so a motion
means the same on any SMPL-layout model whatever its rest pose (T or A). ``root_offset``
(T, 3) moves the pelvis (metres, model frame), e.g. down in a squat to keep the feet on
the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from stages.body.names import JOINT_INDEX, N_JOINTS

PROCEDURAL = ("still", "arm_raise", "squat", "kick", "bend", "turn", "turntable", "demo")


@dataclass(frozen=True)
class Motion:
    """pose : (T, 72) float64 axis-angle, radians; root_offset : (T, 3) float64 metres, model frame."""

    pose: np.ndarray
    root_offset: np.ndarray


def _ease(t: np.ndarray) -> np.ndarray:
    """Smooth 0 -> 1 -> 0 bump over t in [0, 1] (raised cosine)."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * np.clip(t, 0.0, 1.0))


def _aim(rest_dir: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(T, 3) axis-angle of the shortest rotation taking unit rest_dir (3,) to each target (T, 3)."""
    a = rest_dir / np.linalg.norm(rest_dir)
    b = np.atleast_2d(np.asarray(target, np.float64))
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    b = b / np.where(nb > 0, nb, 1.0)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    ang = np.arctan2(s, b @ a)
    safe = (s > 1e-9) & (nb[:, 0] > 0)
    return np.where(safe[:, None], axis / np.where(safe, s, 1.0)[:, None] * ang[:, None], 0.0)


def _rx(angle: np.ndarray) -> np.ndarray:
    return np.stack([angle, np.zeros_like(angle), np.zeros_like(angle)], -1)


def _ry(angle: np.ndarray) -> np.ndarray:
    return np.stack([np.zeros_like(angle), angle, np.zeros_like(angle)], -1)


class _Poser:
    """Fills per-joint rotations for T frames, aiming limbs from the rest joints."""

    def __init__(self, rest_joints: np.ndarray, n: int) -> None:
        self.J = np.asarray(rest_joints, np.float64)
        self.pose = np.zeros((n, N_JOINTS, 3))
        self.n = n

    def bone(self, a: str, b: str) -> np.ndarray:
        return self.J[JOINT_INDEX[b]] - self.J[JOINT_INDEX[a]]

    def arms(self, abduct_deg: np.ndarray) -> None:
        """Aim both arms, straight, in the frontal plane: 0 hanging down, 90 horizontal, 180 up."""
        ab = np.deg2rad(np.broadcast_to(abduct_deg, (self.n,)))
        for side, sx in (("left", 1.0), ("right", -1.0)):
            d = np.stack([sx * np.sin(ab), -np.cos(ab), np.zeros_like(ab)], -1)
            upper = self.bone(f"{side}_shoulder", f"{side}_elbow")
            self.pose[:, JOINT_INDEX[f"{side}_shoulder"]] = _aim(upper, d)
            self.pose[:, JOINT_INDEX[f"{side}_elbow"]] = _aim(
                self.bone(f"{side}_elbow", f"{side}_wrist"), np.broadcast_to(upper, (self.n, 3)))

    def legs_straight(self) -> None:
        """Aim both thighs and shins straight down (feet under the hips)."""
        for side in ("left", "right"):
            down = np.broadcast_to([0.0, -1.0, 0.0], (self.n, 3))
            self.pose[:, JOINT_INDEX[f"{side}_hip"]] = _aim(self.bone(f"{side}_hip", f"{side}_knee"), down)
            self.pose[:, JOINT_INDEX[f"{side}_knee"]] = _aim(self.bone(f"{side}_knee", f"{side}_ankle"), self.bone(f"{side}_hip", f"{side}_knee"))

    def add(self, joint: str, rotvec: np.ndarray) -> None:
        """Compose a rotation (T, 3) after the joint's current local rotation (in the parent's axes)."""
        j = JOINT_INDEX[joint]
        r = Rotation.from_rotvec(rotvec) * Rotation.from_rotvec(self.pose[:, j])
        self.pose[:, j] = r.as_rotvec()

    def result(self) -> np.ndarray:
        return self.pose.reshape(self.n, 72)


def _floor_drop(poser: _Poser, thigh_deg: np.ndarray, knee_deg: np.ndarray) -> np.ndarray:
    """How far the pelvis sinks for a symmetric crouch (hip flex, knee flex), metres."""
    th = np.linalg.norm(poser.bone("left_hip", "left_knee"))
    sh = np.linalg.norm(poser.bone("left_knee", "left_ankle"))
    a, k = np.deg2rad(thigh_deg), np.deg2rad(knee_deg)
    return th * (1 - np.cos(a)) + sh * (1 - np.cos(k - a))


def procedural(name: str, n_frames: int, rest_joints: np.ndarray) -> Motion:
    """A named procedural motion of ``n_frames`` frames for a body with these rest joints.

    Parameters
    ----------
    name : one of PROCEDURAL
    n_frames : number of frames (>= 1)
    rest_joints : (24, 3) float, rest-pose joints, model frame (Y up), metres

    Returns
    -------
    Motion, starting in an A pose (arms 45 degrees down, legs straight, facing +Z).
    """
    if name not in PROCEDURAL:
        raise ValueError(f"unknown procedural motion {name!r}; expected one of {PROCEDURAL}")
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    n = n_frames
    t = np.arange(n) / max(n - 1, 1)  # 0 .. 1
    p = _Poser(rest_joints, n)
    p.legs_straight()
    drop = np.zeros(n)
    abduct = np.full(n, 45.0)
    if name == "arm_raise":
        abduct = 45.0 + 115.0 * _ease(t)
    elif name == "demo":  # arms up and down over the whole sequence, a right kick in its middle half
        abduct = 45.0 + 105.0 * _ease(t)
    p.arms(abduct)
    if name == "squat":
        a = 55.0 * _ease(t)
        for side in ("left", "right"):
            p.add(f"{side}_hip", _rx(-np.deg2rad(a)))
            p.add(f"{side}_knee", _rx(np.deg2rad(2 * a)))
            p.add(f"{side}_ankle", _rx(-np.deg2rad(a)))
        p.add("spine1", _rx(np.deg2rad(0.4 * a)))
        drop = _floor_drop(p, a, 2 * a)
    elif name in ("kick", "demo"):
        u = np.clip((t - 0.25) / 0.5, 0, 1) if name == "demo" else t
        lift = (70.0 if name == "kick" else 40.0) * _ease(u)
        p.add("right_hip", _rx(-np.deg2rad(lift)))
        # bent on the way up: fast for the kick, over the whole lift in the (smooth) demo
        knee = 40.0 * _ease(np.clip(2 * u, 0, 1)) if name == "kick" else 30.0 * _ease(u)
        p.add("right_knee", _rx(np.deg2rad(knee)))
        p.add("spine1", _rx(-np.deg2rad(0.15 * lift)))
    elif name == "bend":
        b = 65.0 * _ease(t)
        for j in ("spine1", "spine2", "spine3"):
            p.add(j, _rx(np.deg2rad(b / 3)))
        for side in ("left", "right"):
            p.add(f"{side}_hip", _rx(-np.deg2rad(0.25 * b)))
    elif name == "turn":
        p.add("pelvis", _ry(np.deg2rad(180.0 * np.clip(t, 0, 1))))
    elif name == "turntable":
        p.add("pelvis", _ry(2 * np.pi * np.arange(n) / n))
    offset = np.zeros((n, 3))
    offset[:, 1] = -np.asarray(drop, np.float64)
    return Motion(pose=p.result(), root_offset=offset)
