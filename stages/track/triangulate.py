"""Depth frame -> point-cloud mesh in the camera frame (paper, section 4).

Each valid pixel (depth > 0) becomes a vertex at ((u - cx) z / fx, (v - cy) z / fy, z)
(metres, camera frame, OpenCV axes: x right, y down, z forward; u the column, v the row,
pixel centres at integer coordinates as in the intrinsics' usual convention). A pixel is
joined to its right and bottom neighbours: each 2x2 pixel quad gives the two triangles
of its (top-right, bottom-left) diagonal when all their corners are valid and all their
3D edges are shorter than ``max_edge_m``; a quad missing its top-right (bottom-left)
corner gives the one triangle of the other diagonal instead. Faces are wound so that
their normals face the camera, and vertex normals are oriented toward the camera.

Then the frame's segmentation leftovers are dropped (``stages.track.leftovers``): pieces
apart from the subject in the image, a large surface behind it and apart from it in 3D
(another person), and the floor around the feet (found from the mesh's normals); the mesh
keeps the faces of the pixels left.

A second, subsampled mesh of about ``sub_target_vertices`` vertices (quadric
decimation by fast-simplification, which keeps the full mesh's connectivity: it never
bridges a gap the full mesh does not) feeds the expensive steps (SIHKS, NRICP).
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np

from runner.types import Mesh, Output, StageDef
from stages.track.leftovers import LeftoverParams, subject_mask
from stages.track.meshops import face_normals, vertex_normals


@dataclass(frozen=True)
class TriangulateParams:
    """max_edge_m: longest 3D edge kept (metres); sub_target_vertices: size of mesh_sub;
    leftover_gap_px, leftover_link_m, leftover_behind_m, floor_tol_m, floor_max_tilt_deg:
    the segmentation-leftover removal (``LeftoverParams``' gap_px, link_m, behind_m,
    floor_tol_m, floor_max_tilt_deg; leftover_gap_px 0, leftover_behind_m 0 and floor_tol_m
    0 turn it off)."""

    max_edge_m: float = 0.05
    sub_target_vertices: int = 2000
    leftover_gap_px: int = 4
    leftover_link_m: float = 0.3
    leftover_behind_m: float = 0.45
    floor_tol_m: float = 0.02
    floor_max_tilt_deg: float = 20.0

    def __post_init__(self) -> None:
        if not self.max_edge_m > 0:
            raise ValueError(f"max_edge_m must be > 0, got {self.max_edge_m}")
        if self.sub_target_vertices < 4:
            raise ValueError(f"sub_target_vertices must be >= 4, got {self.sub_target_vertices}")
        _ = self.leftovers  # LeftoverParams checks its own fields

    @property
    def leftovers(self) -> LeftoverParams:
        return LeftoverParams(gap_px=self.leftover_gap_px, link_m=self.leftover_link_m, behind_m=self.leftover_behind_m,
                              floor_tol_m=self.floor_tol_m, floor_max_tilt_deg=self.floor_max_tilt_deg)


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


def keep_vertices(
    vertices: np.ndarray, faces: np.ndarray, pixel: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The sub-mesh of the kept vertices: faces with a dropped corner go, and so do the
    vertices left in no face; normals are recomputed (toward the camera).

    Parameters
    ----------
    vertices : (N, 3) float32, metres, camera frame; faces : (F, 3) int; pixel : (N,) int64
    keep : (N,) bool

    Returns
    -------
    vertices (M, 3) float32, faces (G, 3) int32, normals (M, 3) float32, pixel (M,) int64
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    f = f[np.asarray(keep, bool)[f].all(axis=1)]
    used = np.zeros(len(vertices), bool)
    used[f.ravel()] = True
    remap = np.cumsum(used, dtype=np.int64) - 1
    v = np.asarray(vertices, np.float32)[used]
    faces_out = remap[f].astype(np.int32)
    normals = vertex_normals(v, faces_out, toward_camera=True).astype(np.float32)
    return v, faces_out, normals, np.asarray(pixel, np.int64)[used]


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
    """Runner entry point: ``depth`` {"depth_mm": (H, W) uint16}, ``meta`` {"camera": {...}}.

    Returns ``mesh`` and ``mesh_sub`` (the leftovers dropped), and ``depth``: the input
    frame with the leftovers' pixels set to 0 (the input itself when there were none),
    for the steps that read the image (the refinement's free-space term), and
    ``leftover_px`` (0-d int64), how many pixels were dropped.
    """
    if "depth_mm" not in depth:
        raise ValueError(f"depth must hold 'depth_mm', got keys {sorted(depth)}")
    if "camera" not in meta:
        raise ValueError(f"meta must hold 'camera', got keys {sorted(meta)}")
    depth_mm = np.asarray(depth["depth_mm"])
    cam = meta["camera"]
    v, f, n, px = triangulate_depth(depth_mm, cam, max_edge_m=params.max_edge_m)
    valid = depth_mm > 0
    points = backproject(depth_mm, float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))
    subject = subject_mask(points, valid, px, n, params.leftovers)
    if not np.array_equal(subject, valid):
        depth_mm = np.where(subject, depth_mm, 0).astype(depth_mm.dtype)
        keep = subject.reshape(-1)[px]
        if not keep.all():
            v, f, n, px = keep_vertices(v, f, px, keep)
    vs, fs, ns = subsample_mesh(v, f, params.sub_target_vertices)
    return {
        "mesh": Mesh(vertices=v, faces=f, vertex_normals=n),
        "mesh_sub": Mesh(vertices=vs, faces=fs, vertex_normals=ns),
        "depth": {"depth_mm": depth_mm, "leftover_px": np.asarray(int(valid.sum() - (depth_mm > 0).sum()), np.int64)},
    }


STAGE = StageDef(
    name="triangulate",
    fn=run,
    scope="frame",
    inputs=("depth", "meta"),
    outputs={"mesh": Output("mesh"), "mesh_sub": Output("mesh"), "depth": Output("arrays")},
    params=TriangulateParams,
    libraries=("numpy", "fast-simplification", "opencv-python-headless"),
    doc="depth frame -> point-cloud mesh (camera frame, metres), segmentation leftovers dropped, and a ~2k-vertex subsample",
)
