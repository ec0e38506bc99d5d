"""Where a fitted surface contradicts its depth frame: a check of the fit without ground truth.

A segmented depth frame says where the subject is *not*: along every pixel's ray the space
in front of the measured depth is empty, and the rays of background pixels meet no part of
the subject (``stages.track.freespace``). A fitted surface that passes through that space is
wrong there, whatever the point-to-surface residuals say: a leg drawn up into the picture to
explain a forearm's points, an arm held out where the subject's hangs, a lost hand left
beside the body. The input points themselves can all lie close to such a fit, so the
residuals read as clean; this figure does not.

:func:`free_space_share` is the share of the surface's area inside the image (hidden parts
included: a vertex in seen free space is misplaced whether or not the camera would see it)
that lies in seen free space by more than a tolerance: nearer the camera than the measured
depth around its pixel less ``tol_m``, or outside the silhouette by more than ``tol_m``
sideways at its own depth. The test is one-sided, so a body inside its clothes (a skirt, a
loose shirt) is never counted; the tolerance covers the sensor's noise and a surface's
outline projecting to either side of the silhouette's edge.

All geometry in the camera frame, metres, OpenCV axes (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from stages.track.freespace import DepthView, pixels_of
from stages.track.meshops import vertex_areas

FREE_SPACE_TOL_M = 0.03  # deeper into seen free space than this counts (sensor noise, outlines)


def free_space_mask(view: DepthView, vertices: np.ndarray,
                    tol_m: float = FREE_SPACE_TOL_M) -> tuple[np.ndarray, np.ndarray]:
    """Which vertices the depth frame contradicts.

    Parameters
    ----------
    view : DepthView of the frame (``stages.track.freespace.depth_view``)
    vertices : (N, 3) float, camera frame, metres
    tol_m : metres: a vertex counts when it lies nearer than ``view.near_m`` less this at
        its pixel (inside the silhouette), or when its pixel lies farther than this from the
        silhouette, measured sideways at the vertex's depth

    Returns
    -------
    in_image : (N,) bool, the vertex is finite, in front of the camera and projects into
        the image (onto the pixel whose centre is nearest, ``pixels_of``)
    conflict : (N,) bool, a subset of ``in_image``: the vertex lies in seen free space
    (a frame without any subject: every vertex in the image)
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    cam = view.camera
    ids, r, c, zz = pixels_of(cam, v)
    if view.inside.any():
        # sideways at the vertex's depth, to the nearest silhouette pixel (rows by fy, columns by fx)
        nr, nc = view.nearest[0, r, c], view.nearest[1, r, c]
        outside = np.hypot((c - nc) / cam.fx, (r - nr) / cam.fy) * zz > tol_m
    else:
        outside = np.ones(len(ids), bool)
    front = view.inside[r, c] & (zz < view.near_m[r, c] - tol_m)
    in_image, conflict = np.zeros(len(v), bool), np.zeros(len(v), bool)
    in_image[ids] = True
    conflict[ids[outside | front]] = True
    return in_image, conflict


def free_space_share(view: DepthView, vertices: np.ndarray, faces: np.ndarray,
                     tol_m: float = FREE_SPACE_TOL_M) -> float:
    """Share (0-1) of the surface's in-image area that lies in seen free space
    (:func:`free_space_mask`), each vertex weighted by its area (:func:`vertex_areas`: the
    body model's head and hands hold most of its vertices, not of its surface); NaN when no
    part of the surface projects into the image, or when the frame holds no subject at all
    (an empty frame, which the tracker flags as lost, says where nothing is, not where the
    subject is).

    Parameters
    ----------
    view : DepthView of the frame
    vertices : (N, 3) float, camera frame, metres
    faces : (F, 3) int, the surface's triangles
    tol_m : see :func:`free_space_mask`
    """
    if not view.inside.any():  # no subject in the frame (a lost frame): nothing to compare with
        return float("nan")
    area = vertex_areas(vertices, faces)
    in_image, conflict = free_space_mask(view, vertices, tol_m)
    seen = float(area[in_image].sum())
    return float(area[conflict].sum()) / seen if seen > 0 else float("nan")
