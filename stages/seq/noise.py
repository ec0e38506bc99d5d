"""Kinect v2 depth noise: axial, lateral, flying pixels, grazing-angle dropout; and the
body segmentation's bleed onto the floor (``floor_bleed``).

The axial model is Fankhauser et al. 2015 (DESIGN.md, "Other facts measured here"):
sigma_z [mm] = 1.5 - 0.5 z + 0.3 z^2 + 0.1 z^1.5 theta^2 / (pi/2 - theta)^2, with z in
metres and theta the angle between the ray and the surface normal. The angle term
diverges at 90 degrees, so theta is capped at ``theta_cap_deg``. Lateral noise (about
1.6 px) shifts where each pixel's ray crosses the image, which roughens silhouettes and
leaves smooth interiors alone, as on the sensor. Flying pixels mix foreground and
background depth at silhouettes; grazing surfaces lose their data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from stages.seq.camera import Camera
from stages.seq.render import Render, coverage, render_depth


@dataclass(frozen=True)
class KinectNoise:
    """Kinect v2 noise parameters (metres, degrees, pixels, probabilities)."""

    lateral_px: float = 1.6
    theta_cap_deg: float = 80.0
    dropout_start_deg: float = 72.0
    dropout_full_deg: float = 86.0
    flying_prob: float = 0.35
    flying_jump_m: float = 0.05
    flying_tail_m: float = 0.4
    min_range_m: float = 0.5
    max_range_m: float = 4.5

    def __post_init__(self) -> None:
        if self.lateral_px < 0:
            raise ValueError(f"lateral_px must be >= 0, got {self.lateral_px}")
        if not 0.0 < self.theta_cap_deg < 90.0:
            raise ValueError(f"theta_cap_deg must be in (0, 90), got {self.theta_cap_deg}")
        if not self.dropout_start_deg < self.dropout_full_deg:
            raise ValueError(
                f"dropout_start_deg ({self.dropout_start_deg}) must be below dropout_full_deg ({self.dropout_full_deg})"
            )
        if not 0.0 <= self.flying_prob <= 1.0:
            raise ValueError(f"flying_prob must be in [0, 1], got {self.flying_prob}")


def axial_sigma_m(depth_m: np.ndarray, theta_rad: np.ndarray, theta_cap_deg: float = 80.0) -> np.ndarray:
    """Axial standard deviation of Kinect v2 depth, metres, same shape as ``depth_m``.

    Parameters
    ----------
    depth_m : (...) float, metres
    theta_rad : (...) float, angle between ray and surface normal, radians
    theta_cap_deg : the angle term is evaluated at min(theta, cap)
    """
    z = np.asarray(depth_m)
    th = np.minimum(np.asarray(theta_rad), np.float32(np.deg2rad(theta_cap_deg)))
    mm = 1.5 - 0.5 * z + 0.3 * z**2 + 0.1 * z**1.5 * th**2 / (np.pi / 2 - th) ** 2
    return mm * 1e-3


def _neighbour_far_depth(depth: np.ndarray, tail_m: float) -> np.ndarray:
    """(H, W): the largest depth among the 4-neighbours; empty neighbours count as depth + tail."""
    pad = np.pad(depth, 1, mode="constant")
    h, w = depth.shape
    nb = [pad[dy : dy + h, dx : dx + w] for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2))]
    far = np.maximum(np.maximum(nb[0], nb[1]), np.maximum(nb[2], nb[3]))
    empty = (nb[0] == 0) | (nb[1] == 0) | (nb[2] == 0) | (nb[3] == 0)
    far = np.where(empty, np.maximum(far, depth + np.float32(tail_m)), far)
    return np.where(depth > 0, far, 0.0).astype(depth.dtype)


def _valid_window(depth: np.ndarray) -> tuple[int, int, int, int]:
    """(v0, v1, u0, u1) bounding the non-zero pixels, grown by one pixel (flying pixels)."""
    rows, cols = np.flatnonzero(depth.any(1)), np.flatnonzero(depth.any(0))
    if rows.size == 0:
        return (0, 0, 0, 0)
    h, w = depth.shape
    return (max(rows[0] - 1, 0), min(rows[-1] + 2, h), max(cols[0] - 1, 0), min(cols[-1] + 2, w))


def add_kinect_noise(render: Render, rng: np.random.Generator, params: KinectNoise = KinectNoise()) -> np.ndarray:
    """Axial noise, flying pixels, grazing-angle dropout and range limits on a render.

    Parameters
    ----------
    render : a clean render (see ``render.render_depth``)
    rng : seeded generator; all randomness comes from it
    params : noise parameters

    Returns
    -------
    (H, W) float32 noisy depth in metres, 0 = no measurement.
    """
    out = np.zeros(render.depth_m.shape, np.float32)
    v0, v1, u0, u1 = _valid_window(render.depth_m)
    if v1 <= v0:
        return out
    z = render.depth_m[v0:v1, u0:u1].astype(np.float32)
    valid = z > 0
    theta = np.arccos(np.clip(render.cos_incidence[v0:v1, u0:u1], 0.0, 1.0))
    sigma = axial_sigma_m(z, theta, params.theta_cap_deg).astype(np.float32)
    noisy = z + rng.standard_normal(z.shape, dtype=np.float32) * sigma

    far = _neighbour_far_depth(z, params.flying_tail_m)
    edge = valid & (far - z > params.flying_jump_m)
    u = rng.random(z.shape, dtype=np.float32)
    fly = edge & (u < params.flying_prob)
    noisy = np.where(fly, z + (u / max(params.flying_prob, 1e-9)) * (far - z), noisy)

    t0, t1 = np.deg2rad(params.dropout_start_deg), np.deg2rad(params.dropout_full_deg)
    p_drop = np.clip((theta - t0) / (t1 - t0), 0.0, 1.0)
    drop = rng.random(z.shape, dtype=np.float32) < p_drop
    keep = valid & ~drop & (noisy >= params.min_range_m) & (noisy <= params.max_range_m)
    out[v0:v1, u0:u1] = np.where(keep, noisy, 0.0)
    return out


def kinect_depth(
    vertices: np.ndarray,
    faces: np.ndarray,
    camera: Camera,
    rng: np.random.Generator,
    params: KinectNoise = KinectNoise(),
) -> np.ndarray:
    """Render a mesh as a Kinect v2 would see it.

    Lateral noise: each pixel's ray crosses the image at a shift drawn from
    N(0, lateral_px) in u and v, independently per pixel (rays are cast from the mesh's
    coverage grown by 2 lateral sigmas).

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    faces : (F, 3) int
    camera, rng, params : intrinsics, seeded generator, noise parameters

    Returns
    -------
    (H, W) float32 noisy depth in metres, 0 = no measurement.
    """
    rows, cols = np.nonzero(coverage(vertices, faces, camera, margin_px=2.0 * params.lateral_px))
    shift = rng.standard_normal((2, len(rows)), dtype=np.float32) * np.float32(params.lateral_px)
    return add_kinect_noise(render_depth(vertices, faces, camera, (rows, cols), shift[0], shift[1]), rng, params)


def floor_bleed(depth_m: np.ndarray, camera: Camera, floor_y_m: float, width_px: int, rng: np.random.Generator,
                reach_m: float = 0.3, feet_band_m: float = 0.15, contact_m: float = 0.05,
                theta_cap_deg: float = 80.0) -> np.ndarray:
    """A body segmentation's bleed onto the floor around the feet (the Kinect SDK's body
    index does this where the feet touch the floor): the floor's pixels within
    ``width_px`` of the subject's silhouette whose floor point lies within ``reach_m`` of
    the subject's feet (its points within ``feet_band_m`` of the floor) get the floor's
    depth, with the axial noise of a surface seen at that angle. A frame with no point
    within ``contact_m`` of the floor (the subject in the air) gets none.

    Parameters
    ----------
    depth_m : (H, W) float, metres, 0 = none: the subject's segmented depth
    camera : the intrinsics; the camera is level (its y axis points down, at the floor)
    floor_y_m : the floor plane y = floor_y_m, camera frame (metres below the camera)
    width_px : the bleed's width in pixels (0 = none)
    rng : seeded generator

    Returns
    -------
    (H, W) float32 metres: ``depth_m`` with the bleed added (a new array)
    """
    d = np.asarray(depth_m, np.float32)
    out = d.copy()
    sil = d > 0
    if width_px <= 0 or not sil.any() or not floor_y_m > 0:
        return out
    h = d.shape[0]
    grown = cv2.dilate(sil.astype(np.uint8), np.ones((2 * width_px + 1, 2 * width_px + 1), np.uint8)) > 0
    rows, cols = np.nonzero(grown & ~sil & (np.arange(h)[:, None] > camera.cy + 0.5))
    if len(rows) == 0:
        return out
    rays = camera.rays_at(rows, cols).astype(np.float64)  # z = 1
    z = floor_y_m / rays[:, 1]  # where each ray meets the floor
    floor_pts = rays * z[:, None]
    pts = camera.unproject(d)[sil]
    if not (pts[:, 1] > floor_y_m - contact_m).any():
        return out
    feet = pts[pts[:, 1] > floor_y_m - feet_band_m]
    near = cKDTree(feet).query(floor_pts, distance_upper_bound=reach_m)[0] < reach_m
    near &= (z > 0.5) & (z < 4.5)
    rows, cols, z, p = rows[near], cols[near], z[near], floor_pts[near]
    cos_inc = floor_y_m / np.linalg.norm(p, axis=1)  # the ray against the floor's normal (0, -1, 0)
    sigma = axial_sigma_m(z, np.arccos(np.clip(cos_inc, 0.0, 1.0)), theta_cap_deg)
    out[rows, cols] = (z + rng.standard_normal(len(z)) * sigma).astype(np.float32)
    return out
