"""What a perfectly tracked articulated body would score: the figures' floor on a sequence.

The tracked mesh of frame 0 is carried through the frames by the ground truth's *own*
motion, part by part: each body part (a set of vertices, e.g. those whose largest skinning
weight is one joint's) moves with the rigid transform that best maps the ground-truth
vertices paired with it at frame 0 (nearest neighbours, as the drift pairs) onto the same
ground-truth vertices at frame t (Kabsch, least squares), and a vertex blends its parts'
transforms by its skinning weights (linear blend skinning). No tracker can follow the
ground truth's motion better than its own part motion does, so the drift of this sequence
says how much of a tracker's drift comes from the ground truth moving non-rigidly
(clothes and skin sliding), and the rest from the tracker; its Hausdorff figures are
frame 0's fit carried forward.

All arrays share one frame (the camera frame, metres).
"""

from __future__ import annotations

import numpy as np

from stages.evaluate.metrics import nearest_index
from stages.rotation import rigid_fit


def part_transforms(ref0: np.ndarray, ref_t: np.ndarray, labels: np.ndarray,
                    n_parts: int) -> tuple[np.ndarray, np.ndarray]:
    """Per part, the rigid transform x -> R x + t that best maps ref0's points onto ref_t's
    (:func:`stages.rotation.rigid_fit`: Kabsch, no reflection; a part of 1-2 points only
    translates, a part with none keeps the identity).

    Parameters
    ----------
    ref0, ref_t : (N, 3) float, metres, the same points at two frames
    labels : (N,) int in [0, n_parts), each point's part

    Returns
    -------
    R : (n_parts, 3, 3) rotations (det +1); t : (n_parts, 3) metres
    """
    x = np.asarray(ref0, np.float64)
    y = np.asarray(ref_t, np.float64)
    lab = np.asarray(labels, np.int64)
    T = np.tile(np.eye(4), (n_parts, 1, 1))
    for j in np.unique(lab):
        T[j] = rigid_fit(x[lab == j], y[lab == j])
    return T[:, :3, :3], T[:, :3, 3]


def carried_by_reference(verts0: np.ndarray, weights: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Frame 0's tracked vertices moved through every frame by the reference's part motion.

    Parameters
    ----------
    verts0 : (N, 3) float, metres: the tracked mesh at frame 0
    weights : (N, J) float, rows summing to 1: skinning weights; a vertex's part is its
        largest weight's joint
    reference : (T, M, 3) float, metres: the ground truth (fixed topology)

    Returns
    -------
    (T, N, 3) float64, metres; frame 0 is ``verts0``
    """
    v0 = np.asarray(verts0, np.float64)
    w = np.asarray(weights, np.float64)
    ref = np.asarray(reference, np.float64)
    if v0.ndim != 2 or v0.shape[1] != 3 or w.shape[0] != len(v0) or ref.ndim != 3 or ref.shape[2] != 3:
        raise ValueError(f"need verts0 (N, 3), weights (N, J), reference (T, M, 3); got {v0.shape}, {w.shape}, "
                         f"{ref.shape}")
    corr = nearest_index(v0, ref[0])
    labels = w.argmax(1)
    out = np.empty((len(ref), len(v0), 3))
    for k in range(len(ref)):
        R, t = part_transforms(ref[0][corr], ref[k][corr], labels, w.shape[1])
        A = np.einsum("nj,jab->nab", w, R)
        out[k] = np.einsum("nab,nb->na", A, v0) + w @ t
    return out
