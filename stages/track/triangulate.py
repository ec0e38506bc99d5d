"""Depth frame -> point-cloud mesh in the camera frame (paper, section 4).

Each valid pixel (depth > 0) becomes a vertex at ((u - cx) z / fx, (v - cy) z / fy, z)
(metres, camera frame, OpenCV axes: x right, y down, z forward; u the column, v the row,
pixel centres at integer coordinates as in the intrinsics' usual convention). A pixel is
joined to its right and bottom neighbours: each 2x2 pixel quad gives the two triangles
of its (top-right, bottom-left) diagonal when all their corners are valid and all their
3D edges are shorter than ``max_edge_m``; a quad missing its top-right (bottom-left)
corner gives the one triangle of the other diagonal instead. Faces are wound so that
their normals face the camera, and vertex normals are oriented toward the camera.

A second, subsampled mesh of about ``sub_target_vertices`` vertices (quadric
decimation by fast-simplification, which keeps the full mesh's connectivity: it never
bridges a gap the full mesh does not) feeds the expensive steps (SIHKS, NRICP).
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np

from runner.types import Mesh, Output, StageDef
from stages.track.meshops import face_normals, vertex_normals


@dataclass(frozen=True)
class TriangulateParams:
    """max_edge_m: longest 3D edge kept (metres); sub_target_vertices: size of mesh_sub."""

    max_edge_m: float = 0.05
    sub_target_vertices: int = 2000

    def __post_init__(self) -> None:
        if not self.max_edge_m > 0:
            raise ValueError(f"max_edge_m must be > 0, got {self.max_edge_m}")
        if self.sub_target_vertices < 4:
            raise ValueError(f"sub_target_vertices must be >= 4, got {self.sub_target_vertices}")


def backproject(depth_mm: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Per-pixel 3D points.

    Parameters
    ----------
    depth_mm : (H, W) uint16 (or any numeric), millimetres, 0 = no measurement
    fx, fy, cx, cy : float, pixels

    Returns
    -------
    (H, W, 3) float32, metres, camera frame; (0, 0, 0) where depth is 0
    """
    d = np.asarray(depth_mm)
    if d.ndim != 2:
        raise ValueError(f"depth_mm must be (H, W), got {d.shape}")
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be > 0, got fx={fx}, fy={fy}")
    h, w = d.shape
    z = d.astype(np.float32) * np.float32(1e-3)
    x = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    y = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    pts = np.empty((h, w, 3), np.float32)
    pts[..., 0] = z * x[None, :]
    pts[..., 1] = z * y[:, None]
    pts[..., 2] = z
    return pts


def _short(p: np.ndarray, q: np.ndarray, max_sq: np.float32) -> np.ndarray:
    d = p - q
    return np.einsum("...k,...k->...", d, d) < max_sq


def grid_faces(points: np.ndarray, valid: np.ndarray, max_edge_m: float) -> np.ndarray:
    """Triangles of a pixel grid, in pixel indices (row-major, v * W + u).

    Parameters
    ----------
    points : (H, W, 3) float32, metres, camera frame
    valid : (H, W) bool
    max_edge_m : float, metres: every edge of a kept triangle is shorter

    Returns
    -------
    (F, 3) int64 pixel indices, wound so that face normals point toward the camera
    """
    h, w = valid.shape
    if h < 2 or w < 2:
        return np.zeros((0, 3), np.int64)
    m2 = np.float32(max_edge_m) ** 2
    a, b, c, d = points[:-1, :-1], points[:-1, 1:], points[1:, :-1], points[1:, 1:]
    va, vb, vc, vd = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    ab, ac, bd, cd = _short(a, b, m2), _short(a, c, m2), _short(b, d, m2), _short(c, d, m2)
    bc = _short(b, c, m2)
    ad = _short(a, d, m2)
    idx = np.arange(h * w, dtype=np.int64).reshape(h, w)
    ia, ib, ic, id_ = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    keep = [
        va & vb & vc & ab & ac & bc,  # (a, c, b)
        vb & vc & vd & bd & cd & bc,  # (b, c, d)
        ~vb & va & vc & vd & ac & cd & ad,  # (a, c, d)
        ~vc & va & vb & vd & ab & bd & ad,  # (a, d, b)
    ]
    corners = [(ia, ic, ib), (ib, ic, id_), (ia, ic, id_), (ia, id_, ib)]
    tris = [np.stack([x[k] for x in cs], axis=1) for k, cs in zip(keep, corners)]
    return np.concatenate(tris)


def triangulate_depth(
    depth_mm: np.ndarray, camera: dict, *, max_edge_m: float = 0.05
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Depth frame to a point-cloud mesh.

    Parameters
    ----------
    depth_mm : (H, W) uint16, millimetres, 0 = none
    camera : dict with fx, fy, cx, cy (pixels); width and height, when present, must match
    max_edge_m : float, metres

    Returns
    -------
    vertices : (N, 3) float32, metres, camera frame; only pixels used by some face
    faces : (F, 3) int32
    normals : (N, 3) float32, unit, toward the camera
    pixel : (N,) int64, row-major pixel index v * W + u of each vertex
    """
    d = np.asarray(depth_mm)
    if d.ndim != 2:
        raise ValueError(f"depth_mm must be (H, W), got {d.shape}")
    for key, size in (("width", d.shape[1]), ("height", d.shape[0])):
        if key in camera and int(camera[key]) != size:
            raise ValueError(f"camera {key} is {camera[key]} but depth_mm is {d.shape} (H, W)")
    valid = d > 0
    rows, cols = np.flatnonzero(valid.any(axis=1)), np.flatnonzero(valid.any(axis=0))
    if len(rows) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros((0, 3), np.float32), np.zeros(0, np.int64)
    # work on the bounding box of the valid pixels (a segmented body is a small part of the frame)
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    crop = d[r0:r1, c0:c1]
    fx, fy = float(camera["fx"]), float(camera["fy"])
    pts = backproject(crop, fx, fy, float(camera["cx"]) - c0, float(camera["cy"]) - r0)
    faces_px = grid_faces(pts, crop > 0, max_edge_m)
    used = np.zeros(crop.size, bool)
    used[faces_px.ravel()] = True
    local = np.flatnonzero(used)
    remap = np.cumsum(used, dtype=np.int64) - 1
    faces = remap[faces_px].astype(np.int32)
    vertices = pts.reshape(-1, 3)[local]
    pixel = (local // crop.shape[1] + r0) * d.shape[1] + local % crop.shape[1] + c0
    normals = vertex_normals(vertices, faces, toward_camera=True).astype(np.float32)
    return vertices, faces, normals, pixel


def subsample_mesh(
    vertices: np.ndarray, faces: np.ndarray, target_vertices: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadric decimation to about ``target_vertices`` vertices (fast-simplification).

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    faces : (F, 3) int, wound toward the camera
    target_vertices : int

    Returns
    -------
    vertices : (M, 3) float32, M about min(N, target_vertices); vertices in no face dropped
    faces : (G, 3) int32
    normals : (M, 3) float32, unit, toward the camera
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
    if len(v) > target_vertices and len(f) > 0:
        # the decimator's reduction counts faces; on a grid-like mesh faces ~ 2 x vertices
        # before and after, so the same fraction applies to vertices
        reduction = 1.0 - target_vertices / len(v)
        v, f = fast_simplification.simplify(v, f, target_reduction=reduction)
        v = np.asarray(v, dtype=np.float32)
        f = np.asarray(f, dtype=np.int64).reshape(-1, 3)
    used, inverse = np.unique(f, return_inverse=True)
    v = v[used]
    f = inverse.reshape(-1, 3).astype(np.int32)
    # a depth mesh was seen from the camera: rewind the few faces decimation flipped
    fn, _ = face_normals(v, f)
    away = np.einsum("ij,ij->i", fn, v[f[:, 0]]) > 0
    f[away] = f[away][:, [0, 2, 1]]
    normals = vertex_normals(v, f, toward_camera=True).astype(np.float32)
    return v, f, normals


def run(params: TriangulateParams, *, depth: dict, meta: dict) -> dict:
    """Runner entry point: ``depth`` {"depth_mm": (H, W) uint16}, ``meta`` {"camera": {...}}."""
    if "depth_mm" not in depth:
        raise ValueError(f"depth must hold 'depth_mm', got keys {sorted(depth)}")
    if "camera" not in meta:
        raise ValueError(f"meta must hold 'camera', got keys {sorted(meta)}")
    v, f, n, _ = triangulate_depth(depth["depth_mm"], meta["camera"], max_edge_m=params.max_edge_m)
    vs, fs, ns = subsample_mesh(v, f, params.sub_target_vertices)
    return {
        "mesh": Mesh(vertices=v, faces=f, vertex_normals=n),
        "mesh_sub": Mesh(vertices=vs, faces=fs, vertex_normals=ns),
    }


STAGE = StageDef(
    name="triangulate",
    fn=run,
    scope="frame",
    inputs=("depth", "meta"),
    outputs={"mesh": Output("mesh"), "mesh_sub": Output("mesh")},
    params=TriangulateParams,
    libraries=("numpy", "fast-simplification"),
    doc="depth frame -> point-cloud mesh (camera frame, metres) and a ~2k-vertex subsample",
)
