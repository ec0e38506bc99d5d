"""Two tracking passes over one recording, forward and backward in time, fused (beyond the paper).

The chain (:mod:`stages.track.chain`) fits frame t starting from frame t-1, so where one
view says little (a nearly round torso turning fast, an arm half hidden) each fit stays
near where the previous frame left it: on the real dance, the tracked torso's turn lags
the true turn by 6-8 degrees (docs/tracking.md). Run backward in time, from the last
frame's forward fit, the chain lags the other way. This module fuses the two passes frame
by frame: each joint's rotation is the normalised weighted mean of the two unit
quaternions (the pair's signs aligned first), the root translation the weighted mean. For
rotations that differ by a few degrees this is the rotation half way between them (at
``weight`` 0.5). A frame one pass flagged as lost takes the other pass's fit. The shape
and every other key come from the forward pass, so frame 0's initialisation record
stays with it.

The pipeline does not run a backward pass yet: the runner can wire a chain backward in
time (``@next``), and the nodes that would use it are not in pipeline.yaml.
``bench/track.py --backward`` measures it (docs/tracking.md, "Forward and backward").

All geometry in the camera frame, metres; pose as SMPL axis-angle (72,) per frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.body.names import N_JOINTS


def fuse_passes(forward: list[dict], backward: list[dict], model: BodyModel, weight: float = 0.5) -> list[dict]:
    """The two passes' states fused frame by frame.

    Parameters
    ----------
    forward, backward : T states each (``pose`` (72,), ``betas`` (10,), ``trans`` (3,),
        ``flagged`` ()), frame t of both the same frame in time (the backward pass already
        put back in time order)
    model : BodyModel, for the fused joints
    weight : the backward pass's weight in [0, 1] (0: the forward pass as it is)

    Returns
    -------
    T new states: the forward state's keys, with ``pose``, ``trans``, ``joints`` (24, 3) and
    ``flagged`` (lost in both passes) replaced; the inputs are not modified
    """
    if len(forward) != len(backward):
        raise ValueError(f"the passes differ in length: {len(forward)} forward, {len(backward)} backward frames")
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must be in [0, 1], got {weight}")
    if not forward:
        return []
    lost_f = np.array([bool(np.asarray(s["flagged"])) for s in forward])
    lost_b = np.array([bool(np.asarray(s["flagged"])) for s in backward])
    w = np.full(len(forward), float(weight))  # (T,) the backward pass's weight
    w[lost_f] = 1.0
    w[lost_b] = 0.0  # lost in both: the forward pass's, flagged
    t = len(forward)
    qf, qb = (Rotation.from_rotvec(np.stack([np.asarray(s["pose"], np.float64) for s in states]).reshape(-1, 3))
              .as_quat().reshape(t, N_JOINTS, 4) for states in (forward, backward))
    qb = np.where((np.einsum("tjc,tjc->tj", qf, qb) < 0)[..., None], -qb, qb)  # the same hemisphere
    q = (1.0 - w)[:, None, None] * qf + w[:, None, None] * qb
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    poses = Rotation.from_quat(q.reshape(-1, 4)).as_rotvec().reshape(t, 3 * N_JOINTS)
    trans = ((1.0 - w)[:, None] * np.stack([np.asarray(s["trans"], np.float64) for s in forward])
             + w[:, None] * np.stack([np.asarray(s["trans"], np.float64) for s in backward]))
    out = []
    for k, s in enumerate(forward):
        joints = model.forward(poses[k], s["betas"], trans[k]).joints[0]
        out.append({**s, "pose": poses[k], "trans": trans[k], "joints": np.asarray(joints, np.float64),
                    "flagged": np.asarray(bool(lost_f[k] and lost_b[k]))})
    return out
