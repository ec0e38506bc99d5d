"""BVH motion capture: parsing, forward kinematics, and retargeting to SMPL's 24 joints.

No BVH library is among the project's dependencies, so the (small, text) format is read
here: HIERARCHY (ROOT/JOINT/End Site with OFFSET and CHANNELS) and MOTION (frame
count, frame time, one row of channel values per frame). Rotation channels are intrinsic
Euler angles in degrees in the order listed.

Retargeting copies each mapped bone's global rotation change from the BVH rest pose
(all channels zero) into the body model's frame, corrected by the rotation that takes
the model's rest bone direction onto the BVH's rest bone direction; SMPL local rotations
then follow from the tree. The root's initial heading is removed (the subject starts
facing the model's +Z) and its translation is scaled by the ratio of leg lengths.

Many exported clips (the CMU "daz" conversions among them) open with reference frames, a
T pose and a blend into the motion, that no person performs: a joint turns 90-110 degrees
in one frame. ``leading_reference_frames`` finds them by a joint speed no person reaches,
and ``load_bvh_motion`` skips them by default, so that frame 0 of a retargeted motion is
the motion's first frame (its heading and root origin are taken there).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from stages.body.names import JOINT_INDEX, N_JOINTS, SMPL_JOINTS, SMPL_PARENTS
from stages.seq.motion import Motion, _aim

# SMPL joint -> BVH joint names tried in order (lower case; CMU, DAZ/MakeHuman, Mixamo-like).
ALIASES: dict[str, tuple[str, ...]] = {
    "pelvis": ("hips", "hip", "pelvis", "root"),
    "spine1": ("lowerback", "abdomen", "abdomenlower", "spine"),
    "spine2": ("spine", "abdomenupper", "abdomen2", "chest"),
    "spine3": ("spine1", "chest2", "chest", "chestupper", "spine2"),
    "neck": ("neck", "lowerneck", "neck1", "necklower"),
    "head": ("head",),
}
for _side, _s in (("left", "l"), ("right", "r")):
    ALIASES |= {
        f"{_side}_hip": (f"{_side}upleg", f"{_s}thigh", f"{_side}thigh", f"{_side}upperleg", f"{_side}hip"),
        f"{_side}_knee": (f"{_side}leg", f"{_s}shin", f"{_side}shin", f"{_side}lowerleg", f"{_side}knee"),
        f"{_side}_ankle": (f"{_side}foot", f"{_s}foot", f"{_side}ankle"),
        f"{_side}_foot": (f"{_side}toebase", f"{_side}toe", f"{_s}toe"),
        f"{_side}_collar": (f"{_s}collar", f"{_side}collar", f"{_side}clavicle", f"{_side}shoulder"),
        f"{_side}_shoulder": (f"{_side}arm", f"{_s}shldr", f"{_side}upperarm", f"{_side}shoulder"),
        f"{_side}_elbow": (f"{_side}forearm", f"{_s}forearm", f"{_side}lowerarm", f"{_side}elbow"),
        f"{_side}_wrist": (f"{_side}wrist", f"{_side}hand", f"{_s}hand"),
        f"{_side}_hand": (f"{_side}fingerbase", f"{_s}hand", f"{_side}handindex1"),
    }


@dataclass(frozen=True)
class Bvh:
    """A parsed BVH file.

    names : J joint names; parents : (J,) int, -1 for the root
    offsets : (J, 3) float64, rest offsets from the parent, file units
    channels : J tuples of channel names (e.g. ("Xposition", ..., "Zrotation"))
    motion : (F, C) float64 channel values, file order
    frame_time : seconds per frame
    """

    names: tuple
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple
    motion: np.ndarray
    frame_time: float


def parse_bvh(text: str, source: str = "<bvh>") -> Bvh:
    """Parse BVH text (``source`` names it in error messages)."""
    tok = text.split()
    names, parents, offsets, channels, stack = [], [], [], [], []
    i, end_site = 0, False
    try:
        if tok[0] != "HIERARCHY":
            raise ValueError(f"{source}: does not start with HIERARCHY (got {tok[0]!r})")
        i = 1
        while tok[i] != "MOTION":
            t = tok[i]
            if t in ("ROOT", "JOINT"):
                names.append(tok[i + 1])
                parents.append(stack[-1] if stack else -1)
                i += 2
            elif t == "End":
                end_site = True
                i += 2
            elif t == "{":
                stack.append(-2 if end_site else len(names) - 1)
                i += 1
            elif t == "}":
                stack.pop()
                end_site = False
                i += 1
            elif t == "OFFSET":
                if stack[-1] != -2:
                    offsets.append([float(x) for x in tok[i + 1 : i + 4]])
                i += 4
            elif t == "CHANNELS":
                n = int(tok[i + 1])
                channels.append(tuple(tok[i + 2 : i + 2 + n]))
                i += 2 + n
            else:
                raise ValueError(f"{source}: unexpected token {t!r} in HIERARCHY")
        n_frames = int(tok[i + 2])
        frame_time = float(tok[i + 5])
        values = np.asarray(tok[i + 6 :], np.float64)
    except (IndexError, ValueError) as e:
        raise ValueError(f"{source}: not a readable BVH file ({e})") from None
    n_ch = sum(len(c) for c in channels)
    if len(channels) != len(names) or len(offsets) != len(names) or values.size != n_frames * n_ch:
        raise ValueError(f"{source}: {len(names)} joints, {len(channels)} channel lists, {values.size} values "
                         f"for {n_frames} frames of {n_ch} channels")
    return Bvh(tuple(names), np.asarray(parents), np.asarray(offsets, np.float64), tuple(channels),
               values.reshape(n_frames, n_ch), frame_time)


def forward_kinematics(bvh: Bvh, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations (F, J, 3, 3) and positions (F, J, 3) (file units) of the chosen frames."""
    m = bvh.motion[frames]
    F, J = len(m), len(bvh.names)
    R = np.empty((F, J, 3, 3))
    P = np.empty((F, J, 3))
    col = 0
    for j in range(J):
        ch = bvh.channels[j]
        vals = m[:, col : col + len(ch)]
        col += len(ch)
        rot = [(c[0].upper(), k) for k, c in enumerate(ch) if c.lower().endswith("rotation")]
        pos = {c[0].upper(): k for k, c in enumerate(ch) if c.lower().endswith("position")}
        local_r = (Rotation.from_euler("".join(a for a, _ in rot), vals[:, [k for _, k in rot]], degrees=True).as_matrix()
                   if rot else np.broadcast_to(np.eye(3), (F, 3, 3)))
        local_t = np.broadcast_to(bvh.offsets[j], (F, 3)).copy()
        for a, k in pos.items():
            local_t[:, "XYZ".index(a)] = vals[:, k]
        p = bvh.parents[j]
        if p < 0:
            R[:, j], P[:, j] = local_r, local_t
        else:
            R[:, j] = R[:, p] @ local_r
            P[:, j] = P[:, p] + np.einsum("fab,fb->fa", R[:, p], local_t)
    return R, P


def smpl_mapping(names: tuple) -> dict[int, int]:
    """SMPL joint index -> BVH joint index for the joints found (each BVH joint used once)."""
    lower = {n.lower().replace("_", "").replace(":", ""): i for i, n in enumerate(names)}
    lower = {k.split("mixamorig")[-1]: v for k, v in lower.items()}
    out, used = {}, set()
    for s in SMPL_JOINTS:
        for alias in ALIASES.get(s, ()):
            b = lower.get(alias)
            if b is not None and b not in used:
                out[JOINT_INDEX[s]] = b
                used.add(b)
                break
    return out


def _rest_positions(bvh: Bvh) -> np.ndarray:
    P = np.zeros((len(bvh.names), 3))
    for j, p in enumerate(bvh.parents):
        P[j] = bvh.offsets[j] + (P[p] if p >= 0 else 0.0)
    return P


def retarget(bvh: Bvh, rest_joints: np.ndarray, frames: np.ndarray) -> Motion:
    """SMPL pose (model frame: Y up, X left, Z front) and root offset for the chosen BVH frames.

    Parameters
    ----------
    bvh : parsed file
    rest_joints : (24, 3) float, the body model's rest joints, model frame, metres
    frames : (T,) int, BVH frame indices
    """
    mp = smpl_mapping(bvh.names)
    need = ("pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "head")
    missing = [n for n in need if JOINT_INDEX[n] not in mp]
    if missing:
        raise ValueError(f"BVH skeleton lacks joints for {missing}; its joints: {list(bvh.names)}")
    Pr = _rest_positions(bvh)
    b = {n: Pr[mp[JOINT_INDEX[n]]] for n in need}
    up = b["head"] - b["pelvis"]
    up /= np.linalg.norm(up)
    left = b["left_hip"] - b["right_hip"]
    left -= up * (left @ up)
    left /= np.linalg.norm(left)
    A = np.stack([left, up, np.cross(left, up)])  # rows: BVH vector -> model axes
    G, P = forward_kinematics(bvh, frames)
    D = np.einsum("ab,fjbc,dc->fjad", A, G, A)  # global rotation change, model frame
    J = np.asarray(rest_joints, np.float64)
    children = {s: [c for c in range(N_JOINTS) if SMPL_PARENTS[c] == s and c in mp] for s in range(N_JOINTS)}
    T = len(frames)
    Q = np.broadcast_to(np.eye(3), (T, N_JOINTS, 3, 3)).copy()
    heading = D[0, mp[0]] @ [0.0, 0.0, 1.0]
    yaw0 = np.arctan2(heading[0], heading[2])
    H = Rotation.from_euler("y", -yaw0).as_matrix()
    for s in range(N_JOINTS):
        par = SMPL_PARENTS[s]
        if s not in mp:
            Q[:, s] = Q[:, par] if par >= 0 else H
            continue
        C = np.eye(3)
        if children[s] and s != 0:
            c = children[s][0]
            C = Rotation.from_rotvec(_aim(J[c] - J[s], A @ (Pr[mp[c]] - Pr[mp[s]]))[0]).as_matrix()
        Q[:, s] = H @ D[:, mp[s]] @ C
    local = np.empty_like(Q)
    local[:, 0] = Q[:, 0]
    par = np.asarray(SMPL_PARENTS[1:])
    local[:, 1:] = np.einsum("tjba,tjbc->tjac", Q[:, par], Q[:, 1:])
    pose = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(T, 72)
    leg_bvh = sum(np.linalg.norm(b[x] - b[y]) for x, y in (("left_hip", "left_knee"), ("left_knee", "left_ankle")))
    li = [JOINT_INDEX[n] for n in ("left_hip", "left_knee", "left_ankle")]
    leg_model = np.linalg.norm(J[li[1]] - J[li[0]]) + np.linalg.norm(J[li[2]] - J[li[1]])
    root = P[:, mp[0]] - P[:1, mp[0]]
    offset = (root @ A.T @ H.T) * (leg_model / leg_bvh)
    return Motion(pose=pose, root_offset=offset)


# A joint turning faster than this is not a person moving (fast kicks and throws peak near
# 1000-2000 deg/s at the knee or elbow); leading frames that do it are reference frames.
MAX_JOINT_SPEED_DEG_S = 2500.0
REFERENCE_SEARCH_S = 1.0  # reference frames are looked for in the file's first second only


def leading_reference_frames(bvh: Bvh) -> int:
    """Number of frames at the start of ``bvh`` that are reference frames, not motion.

    A frame is a reference frame when, within the file's first REFERENCE_SEARCH_S seconds,
    some later step from one frame to the next turns a joint (global rotation) faster
    than MAX_JOINT_SPEED_DEG_S: the motion starts after the last such step. 0 for a clip
    that is motion from its first frame.
    """
    n = bvh.motion.shape[0]
    dt = bvh.frame_time if bvh.frame_time > 0 else 1.0 / 30.0
    m = int(min(n, np.ceil(REFERENCE_SEARCH_S / dt) + 1))
    if m < 2:
        return 0
    R, _ = forward_kinematics(bvh, np.arange(m))
    rel = np.einsum("fjba,fjbc->fjac", R[:-1], R[1:])  # (m-1, J, 3, 3) change per step
    cos = np.clip((np.trace(rel, axis1=2, axis2=3) - 1.0) / 2.0, -1.0, 1.0)
    speed = np.degrees(np.arccos(cos)).max(axis=1) / dt  # (m-1,) deg/s, fastest joint
    jumps = np.flatnonzero(speed > MAX_JOINT_SPEED_DEG_S)
    return int(jumps[-1]) + 1 if len(jumps) else 0


def load_bvh_motion(path: Path, rest_joints: np.ndarray, n_frames: int, start: int = 0, step: int = 1,
                    skip_reference: bool = True) -> Motion:
    """Read a BVH file and retarget ``n_frames`` frames from ``start`` every ``step``.

    With ``skip_reference`` (default) ``start`` counts from the first frame after the
    file's leading reference frames (:func:`leading_reference_frames`); without, from the
    file's first frame.
    """
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot read BVH file ({e.strerror or e})") from None
    bvh = parse_bvh(text, str(path))
    first = start + (leading_reference_frames(bvh) if skip_reference else 0)
    frames = np.arange(first, bvh.motion.shape[0], max(step, 1))[:n_frames]
    if len(frames) == 0:
        raise ValueError(f"{path}: no frames from {first} (the file has {bvh.motion.shape[0]})")
    return retarget(bvh, rest_joints, frames)
