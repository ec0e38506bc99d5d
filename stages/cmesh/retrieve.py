"""Retrieve the frames a consensus mesh is fused from (paper section 5, "Retrieving candidate frames").

The front canonical parameters are the first frame's; the back canonical parameters are
the same with the root turned 180 degrees about the body's vertical axis. The frames
whose 3D joint positions are nearest to each canonical pose's are retrieved (5 each in
the paper). Beyond the paper, two side canonical poses (the root turned by +-90 degrees)
get their nearest frames too: seen from the side, a subject shows how far its back lies
behind its front, which the fusion stage uses to place the back surface
(:func:`stages.cmesh.fusion.back_shift`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from runner.types import Output, StageDef
from stages.body.model import facing
from stages.body.names import JOINT_INDEX


def up_axis(joints: np.ndarray, pelvis: int, neck: int) -> np.ndarray:
    """(3,) float64 unit vector from the pelvis joint to the neck joint, camera frame.

    This is the body's vertical axis for a standing subject; using it rather than the
    camera's y axis keeps "turned about the vertical" right under a tilted camera.
    """
    J = _joints(joints)
    d = J[neck] - J[pelvis]
    n = float(np.linalg.norm(d))
    if n < 1e-6:
        raise ValueError(f"pelvis and neck joints coincide (distance {n:.3g} m); no vertical axis")
    return d / n


def turn_root(pose: np.ndarray, joints: np.ndarray, axis: np.ndarray, angle_rad: float,
              pivot: int) -> tuple[np.ndarray, np.ndarray]:
    """Turn the body about ``axis`` through joint ``pivot`` by rotating its root.

    Parameters
    ----------
    pose : (72,) float, axis-angle per joint, root first (the root rotation is in the
        camera frame, about the root joint)
    joints : (24, 3) float, metres, camera frame, the posed joints of ``pose``
    axis : (3,) float, unit rotation axis, camera frame
    angle_rad : rotation angle, radians
    pivot : index of the root joint (the joint the root rotation turns about)

    Returns
    -------
    pose_turned : (72,) float64, root rotation R_axis @ R_root, other joints unchanged
    joints_turned : (24, 3) float64, the joints of ``pose_turned`` (same translation)
    """
    p = np.asarray(pose, np.float64)
    if p.ndim != 1 or p.size % 3 or p.size < 3:
        raise ValueError(f"pose must be (3K,) axis-angle, got {p.shape}")
    J = _joints(joints)
    a = np.asarray(axis, np.float64)
    R = Rotation.from_rotvec(a / np.linalg.norm(a) * angle_rad)
    out = p.copy()
    out[:3] = (R * Rotation.from_rotvec(p[:3])).as_rotvec()
    J_turned = R.apply(J - J[pivot]) + J[pivot]
    return out, J_turned


def joint_distance(candidates: np.ndarray, target: np.ndarray, pivot: int) -> np.ndarray:
    """Mean per-joint distance between root-aligned joint sets.

    Parameters
    ----------
    candidates : (T, J, 3) float, metres, camera frame
    target : (J, 3) float, metres, camera frame
    pivot : root joint index; both sets are translated to put it at the origin, so a
        subject walking about the room is matched by posture, not by place

    Returns
    -------
    (T,) float64, metres
    """
    C = np.asarray(candidates, np.float64)
    t = _joints(target)
    if C.ndim != 3 or C.shape[1:] != t.shape:
        raise ValueError(f"candidates must be (T, {t.shape[0]}, 3), got {C.shape}")
    d = (C - C[:, pivot:pivot + 1]) - (t - t[pivot])
    return np.linalg.norm(d, axis=2).mean(axis=1)


def nearest_frames(candidates: np.ndarray, target: np.ndarray, k: int, pivot: int,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """Indices of the ``k`` candidate frames nearest to ``target`` by joint positions.

    Parameters
    ----------
    candidates : (T, J, 3) float, metres, camera frame
    target : (J, 3) float, metres
    k : how many (fewer when fewer valid frames exist; at least one must exist)
    valid : (T,) bool, optional: frames allowed (e.g. not flagged by tracking)

    Returns
    -------
    (min(k, n_valid),) int64, nearest first, ties broken by frame order
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    d = joint_distance(candidates, target, pivot)
    ok = np.ones(len(d), bool) if valid is None else np.asarray(valid, bool)
    if ok.shape != d.shape:
        raise ValueError(f"valid must be ({len(d)},), got {ok.shape}")
    if not ok.any():
        raise ValueError(f"no valid candidate frame among {len(d)}")
    order = np.lexsort((np.arange(len(d)), np.where(ok, d, np.inf)))
    return order[: min(k, int(ok.sum()))].astype(np.int64)


def well_fitted(residuals: list, valid: np.ndarray, factor: float) -> np.ndarray:
    """(T,) bool: frames whose tracking residual is within ``factor`` times the 25th percentile
    of the valid frames' residuals (a tracker that lost the subject in the turn fits it
    several times worse; un-posing such a frame's cloud would fuse it in the wrong place).

    Parameters
    ----------
    residuals : T floats (metres) or None (unknown: the frame passes)
    valid : (T,) bool, the frames the percentile is taken over
    factor : 0 disables the gate
    """
    r = np.array([np.nan if x is None else float(np.asarray(x)) for x in residuals], np.float64)
    ok = np.ones(len(r), bool)
    known = np.isfinite(r) & np.asarray(valid, bool)
    if factor <= 0 or not known.any():
        return ok
    limit = factor * np.percentile(r[known], 25)
    return ~(np.isfinite(r) & (r > limit))


def _joints(joints: np.ndarray) -> np.ndarray:
    J = np.asarray(joints, np.float64)
    if J.ndim != 2 or J.shape[1] != 3:
        raise ValueError(f"joints must be (J, 3), got {J.shape}")
    return J


# ---------------------------------------------------------------------- runner entry point
@dataclass(frozen=True)
class RetrieveParams:
    n_frames: int = 5              # frames retrieved per canonical pose (paper: 5)
    back_angle_deg: float = 180.0  # the back canonical pose: root turned by this about the vertical
    side_angle_deg: float = 90.0   # the two side canonical poses: root turned by +- this (0: no side frames)
    max_facing_deg: float = 60.0   # a retrieved frame faces within this of its canonical pose
    max_residual_factor: float = 1.5  # a retrieved frame's tracking residual is at most this times the
                                      # 25th percentile of the source frames' (0: no such gate)

    def __post_init__(self) -> None:
        if self.n_frames < 1:
            raise ValueError(f"RetrieveParams.n_frames must be >= 1, got {self.n_frames}")
        if self.max_residual_factor < 0:
            raise ValueError(f"RetrieveParams.max_residual_factor must be >= 0, got {self.max_residual_factor}")
        if not 0 <= self.side_angle_deg < 180:
            raise ValueError(f"RetrieveParams.side_angle_deg must be in [0, 180), got {self.side_angle_deg}")
        if not 0 < self.max_facing_deg <= 180:
            raise ValueError(f"RetrieveParams.max_facing_deg must be in (0, 180], got {self.max_facing_deg}")


def source_sequences(meta: Mapping[str, dict]) -> tuple[str, list[str]]:
    """Which of a subject's sequences the consensus mesh is built from.

    Returns ("turntable", its turntable sequences) when it has any, else ("motion", all
    its sequences); names sorted, so the first one's first frame is the front canonical.
    """
    if not meta:
        raise ValueError("no sequence in the group")
    turntable = sorted(name for name, m in meta.items() if m.get("kind", "motion") == "turntable")
    if turntable:
        return "turntable", turntable
    return "motion", sorted(meta)


def retrieve(states: Mapping[str, list[dict]], meta: Mapping[str, dict], params: RetrieveParams
             ) -> tuple[dict[str, np.ndarray], dict]:
    """Canonical parameters and the retrieved frames of one subject.

    Parameters
    ----------
    states : {sequence name: list of per-frame state arrays (pose (72,), betas (10,),
        trans (3,), joints (24, 3) metres camera frame, optional flagged ())}
    meta : {sequence name: sequence meta json (``kind``)}

    Returns
    -------
    canon : arrays dict: front_pose (72,), back_pose (72,), betas (10,), trans (3,) (the
        back pose shares the front's betas and trans), front_joints (24, 3), back_joints (24, 3);
        with ``side_angle_deg`` > 0 also side_poses (2, 72) and side_joints (2, 24, 3), the root
        turned by +side_angle_deg and -side_angle_deg
    selection : json dict: {"source": "turntable" | "motion", "sequences": [...],
        "front": [[sequence, frame], ...], "back": [[sequence, frame], ...], "sides": [[...],
        [...]] (the frames of each side pose; [] without side poses)}, nearest first.
        Only frames facing within ``max_facing_deg`` of a canonical pose, and tracked about as
        well as the sequence's better frames (``well_fitted``), are retrieved for it, so
        "back" is empty for a subject that never turned away from the camera (a front-facing
        cloud fused as a back would put a second, inside-out front in the mesh).
    """
    kind, names = source_sequences(meta)
    missing = [n for n in names if not states.get(n)]
    if missing:
        raise ValueError(f"sequences {missing} have no tracked state")
    refs = [(n, i) for n in names for i in range(len(states[n]))]
    frames = [states[n][i] for n, i in refs]
    joints = np.stack([np.asarray(s["joints"], np.float64) for s in frames])
    valid = np.array([not bool(np.asarray(s.get("flagged", False))) for s in frames])
    valid &= well_fitted([s.get("residual_m") for s in frames], valid, params.max_residual_factor)
    first = frames[0]
    pelvis, neck = JOINT_INDEX["pelvis"], JOINT_INDEX["neck"]
    front_pose = np.asarray(first["pose"], np.float64)
    front_joints = joints[0]
    axis = up_axis(front_joints, pelvis, neck)
    back_pose, back_joints = turn_root(front_pose, front_joints, axis, np.deg2rad(params.back_angle_deg), pelvis)
    sides = [turn_root(front_pose, front_joints, axis, np.deg2rad(sign * params.side_angle_deg), pelvis)
             for sign in ((1.0, -1.0) if params.side_angle_deg > 0 else ())]
    faces = np.stack([facing(s["pose"]) for s in frames])
    cos_max = np.cos(np.deg2rad(params.max_facing_deg))

    def nearest(pose: np.ndarray, target: np.ndarray) -> list:
        ok = valid & (faces @ facing(pose) >= cos_max)
        idx = nearest_frames(joints, target, params.n_frames, pelvis, ok) if ok.any() else []
        return [[refs[i][0], int(refs[i][1])] for i in idx]

    picks = {"front": nearest(front_pose, front_joints), "back": nearest(back_pose, back_joints),
             "sides": [nearest(pose, target) for pose, target in sides]}
    if not picks["front"]:
        raise ValueError(f"no unflagged frame of {names} faces like the first frame of {names[0]!r}")
    canon = {"front_pose": front_pose, "back_pose": back_pose,
             "betas": np.asarray(first["betas"], np.float64), "trans": np.asarray(first["trans"], np.float64),
             "front_joints": front_joints, "back_joints": back_joints}
    if sides:
        canon["side_poses"] = np.stack([pose for pose, _ in sides])
        canon["side_joints"] = np.stack([target for _, target in sides])
    return canon, {"source": kind, "sequences": names, **picks}


def run(params: RetrieveParams, *, state: Mapping[str, list[dict]], meta: Mapping[str, dict]) -> dict:
    canon, selection = retrieve(state, meta, params)
    return {"canon": canon, "selection": selection}


STAGE = StageDef(
    name="retrieve", fn=run, scope="group", inputs=("state", "meta"),
    outputs={"canon": Output("arrays"), "selection": Output("json")}, params=RetrieveParams,
    libraries=("numpy", "scipy"),
    doc="front/back (and side) canonical parameters and the frames nearest to each (paper section 5)")
