"""Pinhole depth rendering of a triangle mesh with open3d's ``RaycastingScene``.

One ray per pixel, through (u - cx) / fx, (v - cy) / fy (the unprojection the sequence
format defines, so that unprojecting a rendered depth lands on the surface). Measured
here: about 8 ms for a 512x424 frame of a 7k-13k-vertex body (DESIGN.md).
"""

from __future__ import annotations

from dataclasses import dataclass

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


def render_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    du: np.ndarray | None = None,
    dv: np.ndarray | None = None,
    window: tuple[int, int, int, int] | None = None,
) -> Render:
    """Render the depth of a mesh seen by a pinhole camera at the origin.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame (OpenCV axes: x right, y down, z forward)
    faces : (F, 3) int, 0-based
    camera : intrinsics of the image to render
    du, dv : (h, w) float, optional per-pixel shifts (pixels) of where each ray crosses
        the image, over ``window``; lateral noise uses them
    window : (v0, v1, u0, u1) pixels to cast rays through (default: where the mesh
        projects, ``camera.window``); pixels outside it are empty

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
    v0, v1, u0, u1 = win = window if window is not None else camera.window(v)
    if len(f) == 0 or v1 <= v0 or u1 <= u0:
        return Render(depth, cos, tri)
    if du is not None and du.shape != (v1 - v0, u1 - u0):
        raise ValueError(f"du/dv must match the window {(v1 - v0, u1 - u0)}, got {du.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
    rays = np.zeros((v1 - v0, u1 - u0, 6), np.float32)
    rays[..., 3:] = camera.rays(du, dv, win)
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))
    shape = rays.shape[:2]
    t = hit["t_hit"].numpy().reshape(shape)
    ok = np.isfinite(t)
    d = rays[ok][:, 3:]  # rays that hit, (K, 3)
    n = hit["primitive_normals"].numpy().reshape(-1, 3)[ok.ravel()]
    depth[v0:v1, u0:u1][ok] = t[ok]  # ray direction has z = 1: t is depth
    cos[v0:v1, u0:u1][ok] = np.abs((n * d).sum(1)) / np.sqrt((d * d).sum(1))
    tri[v0:v1, u0:u1][ok] = hit["primitive_ids"].numpy().reshape(shape)[ok]
    return Render(depth_m=depth, cos_incidence=cos, triangle=tri)


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres (0 = none) -> (H, W) uint16 millimetres, rounded, 0 = none.

    Depths beyond 65.535 m or non-finite become 0 (no measurement).
    """
    d = np.asarray(depth_m)
    mm = np.rint(d * np.asarray(1000.0, d.dtype))
    ok = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(ok, mm, 0).astype(np.uint16)
