"""Carry arbitrary points from one body pose to another through the body model's skinning.

Each point follows its nearest body-model vertex: the vertex's linear-blend-skinning
transform of pose a is undone (inverse skinning to the rest pose) and the vertex's
transform of pose b is applied (forward skinning). Written per vertex i, with L_i the
(3, 3) blended linear part of the skinning transform and V_i the posed vertex::

    p_b = V_b[i] + L_b[i] @ inv(L_a[i]) @ (p_a - V_a[i])

which is exactly inverse-then-forward skinning of p through vertex i's transform, with the
vertex's own pose-dependent offsets (pose blend shapes) handled exactly: a body vertex
itself lands on its posed position in pose b. All geometry is in one frame (the camera
frame, metres, OpenCV axes) unless a caller says otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pykdtree.kdtree import KDTree


@dataclass(frozen=True)
class PosedBody:
    """A body-model pose, reduced to what point transfer needs.

    Parameters
    ----------
    vertices : (N, 3) float64, metres, camera frame: the posed body-model vertices
    linear : (N, 3, 3) float64: per-vertex blended linear part of the skinning transform
        (rest frame -> camera frame), sum_j w_ij R_j
    faces : (F, 3) int32: the body model's triangles
    """

    vertices: np.ndarray
    linear: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, np.float64)
        lin = np.asarray(self.linear, np.float64)
        f = np.asarray(self.faces, np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"PosedBody.vertices must be (N, 3), got {v.shape}")
        if lin.shape != (len(v), 3, 3):
            raise ValueError(f"PosedBody.linear must be {(len(v), 3, 3)}, got {lin.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"PosedBody.faces must be (F, 3), got {f.shape}")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "linear", lin)
        object.__setattr__(self, "faces", f)


def blend_linear(weights: np.ndarray, T_world_from_rest: np.ndarray) -> np.ndarray:
    """Per-vertex blended linear part of linear blend skinning.

    Parameters
    ----------
    weights : (N, J) float, skinning weights, rows summing to 1
    T_world_from_rest : (J, 4, 4) float, per-joint skinning transforms of one pose

    Returns
    -------
    (N, 3, 3) float64: sum_j weights[i, j] * T_world_from_rest[j, :3, :3]
    """
    w = np.asarray(weights, np.float64)
    T = np.asarray(T_world_from_rest, np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValueError(f"T_world_from_rest must be (J, 4, 4), got {T.shape}")
    if w.ndim != 2 or w.shape[1] != T.shape[0]:
        raise ValueError(f"weights must be (N, {T.shape[0]}), got {w.shape}")
    return np.einsum("nj,jab->nab", w, T[:, :3, :3])


def posed_bodies(model, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> list[PosedBody]:
    """Pose a body model for a batch of frames.

    Parameters
    ----------
    model : a ``stages.body.model.BodyModel`` (anything with ``forward``, ``weights``, ``faces``)
    pose : (B, 72) | (72,) float, axis-angle radians; betas : (B, 10) | (10,); trans : (B, 3) | (3,) metres

    Returns
    -------
    list of B PosedBody, camera frame
    """
    out = model.forward(pose, betas, trans)
    lin = np.einsum("nj,bjac->bnac", np.asarray(model.weights, np.float64), out.T_world_from_rest[:, :, :3, :3])
    return [PosedBody(v, m, model.faces) for v, m in zip(out.vertices, lin)]


def nearest_vertex(points: np.ndarray, body: PosedBody) -> tuple[np.ndarray, np.ndarray]:
    """Nearest body vertex of each point.

    Parameters
    ----------
    points : (P, 3) float, metres, the body's frame

    Returns
    -------
    index : (P,) int64, nearest vertex of ``body``
    distance : (P,) float64, metres
    """
    pts = _points(points)
    if len(pts) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    dist, idx = KDTree(body.vertices).query(pts, k=1)
    return idx.astype(np.int64), dist.astype(np.float64)


def transfer_points(
    points: np.ndarray,
    src: PosedBody,
    dst: PosedBody,
    normals: np.ndarray | None = None,
    index: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Un-pose points from ``src``'s pose and re-pose them to ``dst``'s (same body model).

    Parameters
    ----------
    points : (P, 3) float, metres, camera frame, near the body in pose ``src``
    src, dst : PosedBody of one body model (same vertex count) in two poses
    normals : (P, 3) float, optional unit normals of the points; carried by the inverse
        transpose of each point's linear map and renormalised
    index : (P,) int, optional: the body vertex each point follows (default: nearest in src)

    Returns
    -------
    points_dst : (P, 3) float64, metres, camera frame, in pose ``dst``
    normals_dst : (P, 3) float64 or None
    index : (P,) int64, the vertex each point followed
    """
    pts = _points(points)
    if len(src.vertices) != len(dst.vertices):
        raise ValueError(f"src and dst bodies differ in vertex count: {len(src.vertices)} vs {len(dst.vertices)}")
    if index is None:
        index, _ = nearest_vertex(pts, src)
    index = np.asarray(index, np.int64)
    if index.shape != (len(pts),):
        raise ValueError(f"index must be ({len(pts)},), got {index.shape}")
    M = relative_linear(src, dst, index)
    out = dst.vertices[index] + np.einsum("pab,pb->pa", M, pts - src.vertices[index])
    n_out = None
    if normals is not None:
        n = np.asarray(normals, np.float64)
        if n.shape != pts.shape:
            raise ValueError(f"normals must be {pts.shape}, got {n.shape}")
        n_out = np.einsum("pba,pb->pa", np.linalg.inv(M), n)
        n_out /= np.maximum(np.linalg.norm(n_out, axis=1, keepdims=True), 1e-12)
    return out, n_out, index


def relative_linear(src: PosedBody, dst: PosedBody, index: np.ndarray) -> np.ndarray:
    """(P, 3, 3) float64: L_dst[i] @ inv(L_src[i]) for each vertex i in ``index``."""
    idx = np.asarray(index, np.int64)
    return dst.linear[idx] @ np.linalg.inv(src.linear[idx])


def _points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {p.shape}")
    return p
