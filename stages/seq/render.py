"""Pinhole depth rendering of a triangle mesh with open3d's ``RaycastingScene``.

One ray per pixel, through (u - cx) / fx, (v - cy) / fy (the unprojection the sequence
format defines, so that unprojecting a rendered depth lands on the surface). Measured
here: about 8 ms for a 512x424 frame of a 7k-13k-vertex body (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.o3d import o3d
from stages.seq.camera import Camera


@dataclass(frozen=True)
class Render:
    """What a depth render returns.

    Attributes
    ----------
    depth_m : (H, W) float32, metres along the optical axis (z), 0 where no surface
    cos_incidence : (H, W) float32, |cos| of the angle between the ray and the surface
        normal, 0 where no surface
    triangle : (H, W) int64, index of the triangle hit, -1 where no surface
    """

    depth_m: np.ndarray
    cos_incidence: np.ndarray
    triangle: np.ndarray


def _surface_samples(uv: np.ndarray, faces: np.ndarray, spacing_px: float, max_grid: int = 16):
    """Points on the projected triangles, no point of a triangle farther than ``spacing_px``
    from one of them: the vertices, plus a barycentric grid on each triangle whose longest
    projected edge exceeds the spacing. Triangles needing a grid finer than ``max_grid``
    are returned apart, as (K, 3, 2) corners, for their bounding boxes to be marked whole.

    Returns
    -------
    (M, 2) float sample points, (K, 3, 2) float corners of the large triangles
    """
    tri = uv[faces]  # (F, 3, 2)
    d = tri - tri[:, [1, 2, 0]]  # edges
    sq = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]  # (F, 3) squared edge lengths
    longest = np.sqrt(np.maximum(np.maximum(sq[:, 0], sq[:, 1]), sq[:, 2]))
    k = np.ceil(longest / spacing_px).astype(np.int64)
    out = [uv]
    gridded = np.flatnonzero((k > 1) & (k <= max_grid))
    gridded = gridded[np.argsort(k[gridded], kind="stable")]  # grouped by grid size
    sizes, starts = np.unique(k[gridded], return_index=True)
    for n, lo, hi in zip(sizes, starts, np.r_[starts[1:], len(gridded)]):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        b = np.stack([i[keep], j[keep], n - i[keep] - j[keep]], 1) / n  # (S, 3) barycentric
        out.append((b @ tri[gridded[lo:hi]]).reshape(-1, 2))  # (Fn, S, 2)
    return np.concatenate(out), tri[k > max_grid]


def coverage(vertices: np.ndarray, faces: np.ndarray, camera: Camera, margin_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: pixels a mesh can cover (a conservative mask, so that rays go only there).

    Points on the projected triangles (vertices, plus a grid on long triangles) no more
    than 3 px from any point of the mesh's image are marked and dilated by 3 px plus
    ``margin_px``; clipping a point to the image brings it no farther from a pixel inside.
    Triangles over 48 px across mark their whole bounding box.
    The whole image when a vertex is at or behind z = 0.01 m.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    faces : (F, 3) int
    camera : intrinsics
    margin_px : extra dilation, pixels (lateral noise shifts rays by a few pixels)
    """
    h, w = camera.height, camera.width
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    if len(f) == 0:
        return np.zeros((h, w), bool)
    if v[:, 2].min() <= 0.01:
        return np.ones((h, w), bool)
    pts, large = _surface_samples(camera.project(v), f, 3.0)
    px = np.rint(pts).astype(np.int64)
    m = np.zeros((h, w), np.uint8)
    m[np.clip(px[:, 1], 0, h - 1), np.clip(px[:, 0], 0, w - 1)] = 1
    lo = np.clip(np.floor(large.min(1)).astype(np.int64), 0, [w - 1, h - 1])
    hi = np.clip(np.ceil(large.max(1)).astype(np.int64), 0, [w - 1, h - 1])
    for (u0, v0), (u1, v1) in zip(lo, hi):  # few: triangles over 48 px across
        m[v0 : v1 + 1, u0 : u1 + 1] = 1
    r = int(np.ceil(3.0 + 0.5 + margin_px))  # + rounding to the pixel grid
    return cv2.dilate(m, np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    pixels: tuple[np.ndarray, np.ndarray] | None = None,
    du: np.ndarray | None = None,
    dv: np.ndarray | None = None,
) -> Render:
    """Render the depth of a mesh seen by a pinhole camera at the origin.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame (OpenCV axes: x right, y down, z forward)
    faces : (F, 3) int, 0-based
    camera : intrinsics of the image to render
    pixels : (rows, cols), each (K,) int: the pixels to cast rays through (default: the
        mesh's :func:`coverage`); the others stay empty
    du, dv : (K,) float, optional shifts (pixels) of where each of those rays crosses the
        image; lateral noise uses them

    Returns
    -------
    Render (full image size) with depth z (not ray length), incidence and hit triangle.
    """
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    h, w = camera.height, camera.width
    depth, cos = np.zeros((h, w), np.float32), np.zeros((h, w), np.float32)
    tri = np.full((h, w), -1, np.int64)
    rows, cols = pixels if pixels is not None else np.nonzero(coverage(v, f, camera))
    if len(f) == 0 or len(rows) == 0:
        return Render(depth, cos, tri)
    for name, d in (("du", du), ("dv", dv)):
        if d is not None and np.shape(d) != np.shape(rows):
            raise ValueError(f"{name} must have one shift per pixel, {np.shape(rows)}, got {np.shape(d)}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    rays = np.zeros((len(rows), 6), np.float32)
    rays[:, 3:] = camera.rays_at(rows, cols, du, dv)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    r_ok, c_ok = rows[ok], cols[ok]
    d = rays[ok, 3:].T  # (3, K') directions
    n = hit["primitive_normals"].numpy()[ok].T
    depth[r_ok, c_ok] = t[ok]  # ray direction has z = 1: t is depth
    cos[r_ok, c_ok] = np.abs(n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    tri[r_ok, c_ok] = hit["primitive_ids"].numpy()[ok]
    return Render(depth_m=depth, cos_incidence=cos, triangle=tri)


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres (0 = none) -> (H, W) uint16 millimetres, rounded, 0 = none.

    Depths beyond 65.535 m or non-finite become 0 (no measurement).
    """
    d = np.asarray(depth_m)
    mm = np.rint(d * np.asarray(1000.0, d.dtype))
    ok = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(ok, mm, 0).astype(np.uint16)
