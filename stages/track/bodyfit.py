"""Shared pieces of the per-frame body fit: the posed body as a mesh, its visible part, the
sub-body used by non-rigid ICP, and the fit residual.

Everything is in the camera frame, metres, OpenCV axes (x right, y down, z forward);
the camera centre is the origin. Pose is SMPL axis-angle (72,), betas (10,), trans (3,).
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np
from pykdtree.kdtree import KDTree

from runner.types import Mesh
from stages.body.model import BodyModel
from stages.track.meshops import vertex_normals, visible_vertex_mask

IN_VIEW_MARGIN_PX = 2.0  # in_view: a body vertex this near the image border is taken as cut off

FIT_CAP_M = 0.5  # fit_residual's cap on one point's distance, metres: a point far off counts this much


@dataclass(frozen=True)
class SubBody:
    """A coarse mesh over a subset of the body model's vertices.

    ids : (K,) int64, body-model vertex ids; the sub-body's vertex k is body vertex ids[k]
    faces : (G, 3) int32, faces over 0..K-1 (a decimation of the body's connectivity)
    """

    ids: np.ndarray
    faces: np.ndarray


def make_sub_body(model: BodyModel, n_vertices: int) -> SubBody:
    """Decimate the template to about ``n_vertices`` and snap each kept vertex to a body vertex.

    The decimated connectivity is kept; its vertices are replaced by the nearest template
    vertices, so that a deformation of the sub-body gives targets for true body vertices.
    """
    v = np.array(model.v_template, np.float64)  # a writable copy: the decimator needs one
    f = np.array(model.faces, np.int32)
    if n_vertices < len(v):
        dv, df = fast_simplification.simplify(v, f, target_reduction=1.0 - n_vertices / len(v))
    else:
        dv, df = v, f
    _, nearest = KDTree(v).query(np.asarray(dv, np.float64), k=1)
    nearest = nearest.astype(np.int64)
    ids, inverse = np.unique(nearest, return_inverse=True)
    faces = inverse[np.asarray(df, np.int64)].reshape(-1, 3)
    good = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    return SubBody(ids=ids, faces=faces[good].astype(np.int32))


def posed_mesh(model: BodyModel, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray) -> tuple[Mesh, np.ndarray]:
    """The posed body as a mesh with camera-facing-agnostic outward normals, and its joints.

    Returns
    -------
    mesh : Mesh, (N, 3) float64 vertices, camera frame, outward vertex normals
    joints : (24, 3) float64
    """
    out = model.forward(pose, betas, trans)
    v = out.vertices[0]
    normals = vertex_normals(v, model.faces, incidence=model.face_incidence)
    return Mesh(v, model.faces, vertex_normals=normals.astype(np.float32)), out.joints[0]


def visible_ids(mesh: Mesh, occlusion_tol_m: float = 0.01, closed: bool = False) -> np.ndarray:
    """(V,) int64 ids of the mesh's vertices that the camera at the origin sees. ``closed``:
    the mesh is a closed surface turned outward (a posed body whose model's
    ``closed_surface`` holds), so only its camera-facing faces are cast
    (:func:`stages.track.meshops.visible_vertex_masks`)."""
    return np.flatnonzero(visible_vertex_mask(mesh.vertices, mesh.faces, mesh.vertex_normals,
                                              occlusion_tol_m=occlusion_tol_m, closed=closed))


def in_view(camera, points: np.ndarray, margin_px: float = IN_VIEW_MARGIN_PX) -> np.ndarray:
    """(N,) bool: the camera-frame points (N, 3) (metres) in front of the camera whose pixel
    lies at least ``margin_px`` inside the image border. A body part outside the image
    (a subject standing close, the feet or the head cut off) was not seen, whether or
    not it is there: it says nothing about the fit. ``camera``: a
    :class:`stages.seq.camera.Camera`."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    ok = p[:, 2] > 1e-3
    uv = np.full((len(p), 2), -np.inf)
    uv[ok] = camera.project(p[ok])
    return (ok & (uv[:, 0] >= margin_px) & (uv[:, 0] <= camera.width - 1 - margin_px)
            & (uv[:, 1] >= margin_px) & (uv[:, 1] <= camera.height - 1 - margin_px))


def fit_residual(cloud_points: np.ndarray, body_points: np.ndarray, max_m: float = FIT_CAP_M) -> float:
    """Mean distance (metres) from each cloud point to its nearest body point, capped at ``max_m``.

    cloud_points : (P, 3) float, body_points : (V, 3) float (the visible body vertices)
    """
    if len(cloud_points) == 0 or len(body_points) == 0:
        return float("inf")
    d, _ = KDTree(np.asarray(body_points, np.float64)).query(np.asarray(cloud_points, np.float64), k=1)
    return float(np.mean(np.minimum(d, max_m)))


def nearest_within(src: np.ndarray, dst: np.ndarray, max_m: float) -> tuple[np.ndarray, np.ndarray]:
    """For each src point its nearest dst point index, and whether it lies within ``max_m``.

    src : (A, 3), dst : (B, 3) float, metres. Returns idx (A,) int64, ok (A,) bool.
    """
    if len(dst) == 0:
        return np.zeros(len(src), np.int64), np.zeros(len(src), bool)
    d, idx = KDTree(np.asarray(dst, np.float64)).query(np.asarray(src, np.float64), k=1)
    return idx.astype(np.int64), d <= max_m
