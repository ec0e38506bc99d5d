"""Free space seen by the depth camera: where the body may not be (beyond the paper).

A segmented depth frame says more than its point cloud: along every pixel's ray the space
in front of the measured depth is empty, and the rays of background pixels (depth 0, the
mask applied) meet no part of the subject. A body vertex that lies in front of the measured
surface at its pixel, or projects outside the subject's silhouette, is therefore misplaced,
whether or not the camera would see it; the cloud's nearest-point pairs (the refinement's
E1) never pull such a vertex, because no point chose it (a limb fitted where the subject
has none: raised where the arm hangs, in front of the body where it reaches back).

:func:`free_space_targets` gives each such vertex a target: the nearest silhouette pixel's
ray at the vertex's depth (outside the silhouette), or the point of its own ray at the
measured depth less a tolerance (in front of the surface). Vertices behind the surface are
hidden, and say nothing. The test is one-sided, so a body that fits inside its clothes is
never pushed; the tolerance covers the sensor's noise and the clothes' own thickness is on
the safe side of it. Same idea as the silhouette and depth terms of depth-camera pose
trackers (e.g. Wei, Zhang and Chai 2012; Ganapathi et al. 2012's free-space constraint).

All geometry in the camera frame, metres, OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from stages.seq.camera import Camera


@dataclass(frozen=True)
class DepthView:
    """One segmented depth frame, prepared for free-space tests.

    camera : Camera, the frame's intrinsics (pixels)
    inside : (H, W) bool, the subject's silhouette (depth > 0), small holes closed
    nearest : (2, H, W) int32, row and column of the nearest silhouette pixel of every pixel
    outside_px : (H, W) float32, distance (pixels) to that pixel (0 inside)
    near_m : (H, W) float32, the nearest measured depth within a small window (metres; +inf
        where the window has none): a vertex is in free space only when it lies in front of
        every surface around its pixel, so that a depth edge (an arm over the torso) does not
        count as free space for a vertex beside it
    """

    camera: Camera
    inside: np.ndarray
    nearest: np.ndarray
    outside_px: np.ndarray
    near_m: np.ndarray


def depth_view(depth_mm: np.ndarray, camera: Camera | dict, close_px: int = 2, window_px: int = 5) -> DepthView:
    """A :class:`DepthView` of a segmented depth frame.

    Parameters
    ----------
    depth_mm : (H, W) uint16 (or float) millimetres, 0 = no subject / no depth
    camera : Camera or its ``meta["camera"]`` dict
    close_px : morphological closing of the silhouette (pixels): holes of the sensor
        (hair, dark cloth, grazing angles) inside the subject are not free space
    window_px : side of the window of ``near_m``
    """
    cam = camera if isinstance(camera, Camera) else Camera.from_meta(camera)
    d = np.asarray(depth_mm)
    if d.shape != (cam.height, cam.width):
        raise ValueError(f"depth must be ({cam.height}, {cam.width}), got {d.shape}")
    z = d.astype(np.float32) / 1000.0
    valid = z > 0
    inside = valid
    if close_px > 0 and valid.any():
        st = np.ones((2 * close_px + 1, 2 * close_px + 1), np.uint8)
        inside = cv2.morphologyEx(valid.astype(np.uint8), cv2.MORPH_CLOSE, st).astype(bool) | valid
    if inside.any():
        dist, nearest = ndimage.distance_transform_edt(~inside, return_distances=True, return_indices=True)
    else:
        dist, nearest = np.full(d.shape, np.inf), np.zeros((2,) + d.shape, np.int64)
    near = cv2.erode(np.where(valid, z, np.inf).astype(np.float32), np.ones((window_px, window_px), np.uint8),
                     borderType=cv2.BORDER_REPLICATE)  # the window's minimum
    return DepthView(camera=cam, inside=inside, nearest=nearest.astype(np.int32),
                     outside_px=dist.astype(np.float32), near_m=near)


def pixels_of(camera: Camera, vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixels the vertices project to, for those finite, in front of the camera and
    inside the image: each the pixel whose centre is nearest its projection, pixel (r, c)
    centred on (u, v) = (c, r) as ``Camera.rays`` and the depth frames have it.

    Parameters
    ----------
    camera : Camera
    vertices : (K, 3) float, camera frame, metres

    Returns
    -------
    ids : (M,) int64 indices into ``vertices`` of those vertices
    rows, cols : (M,) int64 their pixel
    z : (M,) float64 their depth, metres
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    z = v[:, 2]
    ok = np.isfinite(v).all(axis=1) & (z > 1e-3)
    uv = np.full((len(v), 2), -1.0)
    uv[ok] = camera.project(v[ok]) + 0.5  # floor(u + 0.5): the nearest whole coordinate
    c = np.floor(uv[:, 0]).astype(np.int64)
    r = np.floor(uv[:, 1]).astype(np.int64)
    ok &= (c >= 0) & (c < camera.width) & (r >= 0) & (r < camera.height)
    ids = np.flatnonzero(ok)
    return ids, r[ids], c[ids], z[ids]


def free_space_targets(view: DepthView, vertices: np.ndarray, tol_m: float = 0.02,
                       margin_px: float = 1.5, max_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """The vertices that lie in seen free space, and where each should be.

    Parameters
    ----------
    view : DepthView
    vertices : (K, 3) float, camera frame, metres
    tol_m : a vertex counts as in front of the surface when it is nearer than the measured
        depth (``near_m``) less this
    margin_px : a vertex counts as outside the silhouette when its pixel lies farther than
        this from it (a vertex on the body's outline projects to either side of it)
    max_m : farther out than this (metres, sideways at the vertex's depth) a vertex says
        nothing: its nearest silhouette pixel is then a poor guess of where it belongs (a
        limb that moved far since the last frame)

    Returns
    -------
    idx : (M,) int64 indices into ``vertices``; vertices behind the camera or projecting
        outside the image say nothing
    targets : (M, 3) float64: outside the silhouette, the nearest silhouette pixel's ray at
        the vertex's depth; in front of the surface, the vertex's own ray at depth
        ``near_m - tol_m``
    """
    v = np.asarray(vertices, np.float64)
    cam = view.camera
    ids, r, c, zz = pixels_of(cam, v)
    off = view.outside_px[r, c]
    out = (off > margin_px) & np.isfinite(off)  # (inf: no silhouette at all)
    k = np.flatnonzero(out)
    nr, nc = view.nearest[0, r[k], c[k]], view.nearest[1, r[k], c[k]]  # each one's nearest silhouette pixel
    if np.isfinite(max_m) and len(k):  # metres sideways at the vertex's depth, each axis by its own focal length
        near_enough = np.hypot((c[k] - nc) / cam.fx, (r[k] - nr) / cam.fy) * zz[k] <= max_m
        out[k[~near_enough]] = False
        k, nr, nc = k[near_enough], nr[near_enough], nc[near_enough]
    near = view.near_m[r, c]
    front = view.inside[r, c] & (zz < near - tol_m)
    tgt = np.empty((len(ids), 3))
    if len(k):
        ray = cam.rays_at(nr, nc)  # through the silhouette pixel's centre
        tgt[k] = ray.astype(np.float64) * zz[k, None]
    if front.any():
        tgt[front] = v[ids[front]] * ((near[front] - tol_m) / zz[front])[:, None]
    sel = out | front
    return ids[sel], tgt[sel]
