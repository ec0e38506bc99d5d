"""Segmentation leftovers: what a subject's depth frame holds that is not the subject.

A sensor's body segmentation (the Kinect SDK's body index, or a ``mask/`` made by other
tools) leaves two kinds of foreign pixels in a "segmented" frame:

- **pieces apart from the subject in the image**: specks of background, another object,
  a patch of wall. A piece is kept only when it lies within ``2 * gap_px`` pixels (in
  the image) of the frame's largest piece, directly or through other kept pieces, or
  within ``link_m`` of them in 3D. The first test is in the image, because the subject's
  own depth mesh falls apart into many pieces at its occlusion edges, and a piece of an
  arm seen beside the torso can lie 0.4 m behind it in 3D (pdance), yet always next to
  it in the image. The second keeps a subject that the sensor itself cut in two (a
  black sleeve or belt that returns no light leaves a gap wider than 8 px).
- **a surface behind the subject, joined to it in the image**: another person or a wall
  that a segmentation by depth alone kept (a background cut at a fixed distance), seen
  around the subject's edges. The frame falls apart into surfaces at depth steps of over
  ``behind_jump_m`` between neighbouring pixels. The large ones have at least a fifth of
  the largest's pixels, and the nearest of them is the subject's. A large surface behind it
  is kept only when a fifth of it lies within ``behind_m`` in 3D of it or of a surface in
  front of it (a raised hand alone can come that near a person behind); small pieces go
  with what they lie nearest. A subject's own parts behind the torso are small (a far arm,
  or an arm reaching away from the camera, which can lie half a metre behind the torso
  and still beside it in the image) or near (a leg seen past the other); surfaces in front
  of the subject's (a hand reaching to the camera) are always kept.
  The piece test's "largest piece" is likewise the nearest of the large pieces when the
  points are given: a person behind, apart from the subject in the image, can show more
  pixels than the subject.
- **the floor around the feet** (the body index bleeds onto it where the feet touch it):
  a plane under the subject, seen from above, joined to the feet in the image and in 3D.
  It is found by RANSAC over the camera-facing points whose normals point up, with the
  camera assumed roughly level (its image rows within ``floor_max_tilt_deg`` of
  horizontal, as on a tripod). A candidate plane counts as floor only when enough points
  lie on it facing up and hardly any of the subject lies below it; a horizontal slice
  through the legs, or a squatting subject's thighs, has the shins and feet below it.
  Every point within ``floor_tol_m`` of the floor, or below it, is dropped: the soles'
  last 2 cm go with it. Hardly any of the subject may lie below a floor
  (``floor_max_below``, 5 % of the points on it): a plane through the tops of a tall
  subject's shoes, seen from above, has the rest of the shoes below it (14-19 %).

The tests run on pixels, all of them (a pixel in no triangle of the depth mesh is a
leftover or not as any other); the floor is found from the depth mesh's vertices, whose
normals it needs.

open3d's ``segment_plane`` is RANSAC too, but it takes no orientation or normal test and
draws from a process-wide seed; this one is a few vectorised lines with its own seeded
generator, so a frame always gives the same result (the stage's cache relies on it).

Points are in the camera frame (metres, OpenCV axes: x right, y down, z forward), so
"up" is -y.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

UP = np.array([0.0, -1.0, 0.0])  # camera frame, a level camera


@dataclass(frozen=True)
class LeftoverParams:
    """gap_px: image distance (pixels) up to which pieces join (2 * gap_px; 0 = keep all);
    link_m: 3D distance (metres) up to which pieces apart in the image join too (0 = none);
    floor_tol_m: distance to the floor plane dropped (metres; 0 = no floor removal);
    floor_max_tilt_deg: largest angle between the floor's normal and the camera's -y axis;
    floor_normal_deg: a floor point's own normal lies within this of the plane's;
    floor_min_points: fewest points on a floor plane; floor_max_below: most points below
    the floor, as a fraction of those on it; floor_hypotheses: RANSAC draws, each scored
    on at most floor_score_points of the candidates; behind_m: a large surface behind
    the subject farther than this from it in 3D (metres) is dropped, with the small pieces
    nearest to it (:func:`drop_behind`; 0 = keep all);
    behind_jump_m: a depth step between neighbouring pixels over this (metres) parts two
    surfaces; large_share: a piece or surface with at least this share of the largest's
    pixels is large: the subject's is the nearest large one, and a large surface behind it
    stays when this share of it lies within behind_m."""

    gap_px: int = 4
    link_m: float = 0.3
    floor_tol_m: float = 0.02
    floor_max_tilt_deg: float = 20.0
    floor_normal_deg: float = 35.0
    floor_min_points: int = 150
    # a subject stands on its floor: below a true one lie 0-1 % as many points as on it (the
    # synthetic bleeds, 2.4-3.2 m); a plane through a tall subject's shoe tops, tilted 16-20
    # degrees, has 14-19 % (25 Dec, thirty-eighth: 0.2 took it for floor and cut the feet off)
    floor_max_below: float = 0.05
    floor_hypotheses: int = 512
    floor_score_points: int = 2000
    behind_m: float = 0.45
    behind_jump_m: float = 0.1
    large_share: float = 0.2

    def __post_init__(self) -> None:
        if self.gap_px < 0:
            raise ValueError(f"gap_px must be >= 0, got {self.gap_px}")
        if self.link_m < 0:
            raise ValueError(f"link_m must be >= 0, got {self.link_m}")
        if self.floor_tol_m < 0:
            raise ValueError(f"floor_tol_m must be >= 0, got {self.floor_tol_m}")
        for name in ("floor_max_tilt_deg", "floor_normal_deg"):
            if not 0.0 < getattr(self, name) < 90.0:
                raise ValueError(f"{name} must be in (0, 90), got {getattr(self, name)}")
        if self.floor_min_points < 3:
            raise ValueError(f"floor_min_points must be >= 3, got {self.floor_min_points}")
        if not self.floor_max_below >= 0:
            raise ValueError(f"floor_max_below must be >= 0, got {self.floor_max_below}")
        if not 0.0 < self.large_share <= 1.0:
            raise ValueError(f"large_share must be in (0, 1], got {self.large_share}")
        if not self.behind_m >= 0 or not self.behind_jump_m > 0:
            raise ValueError(f"behind_m must be >= 0 and behind_jump_m > 0, got {self.behind_m} and "
                             f"{self.behind_jump_m}")
        if self.floor_hypotheses < 1 or self.floor_score_points < 3:
            raise ValueError(f"floor_hypotheses must be >= 1 and floor_score_points >= 3, got "
                             f"{self.floor_hypotheses} and {self.floor_score_points}")


def main_piece(mask: np.ndarray, gap_px: int, points: np.ndarray | None = None, link_m: float = 0.0,
               share: float = 0.2) -> np.ndarray:
    """The subject's piece of a pixel mask, pieces within ``2 * gap_px`` pixels joined, and
    the pieces within ``link_m`` of it in 3D (directly or through other joined pieces).

    The subject's piece is the largest; with ``points``, the nearest (lowest median depth)
    of the pieces with at least ``share`` of the largest's pixels. The subject stands in
    front of what a segmentation by depth keeps behind it, and a person behind, apart from
    it in the image, can show more pixels (a synthetic bystander 0.8 m behind pdance_front:
    6296 against the dancer's 6237 at frame 48).

    Parameters
    ----------
    mask : (H, W) bool
    gap_px : int >= 0; 0 keeps the whole mask
    points : (H, W, 3) float, metres, camera frame: each pixel's point (needed when link_m > 0)
    link_m : metres; 0 joins by the image alone
    share : with ``points``, the least size of a piece that may be the subject's, as a
        fraction of the largest's pixels

    Returns
    -------
    (H, W) bool, a subset of ``mask``
    """
    m = np.asarray(mask, bool)
    if gap_px == 0 or not m.any():
        return m.copy()
    grown = cv2.dilate(m.astype(np.uint8), np.ones((2 * gap_px + 1, 2 * gap_px + 1), np.uint8))
    n, labels = cv2.connectedComponents(grown, connectivity=8)
    counts = np.bincount(labels[m], minlength=n)
    kept = np.zeros(n, bool)
    seed = int(np.argmax(counts))
    if points is not None:  # of the large pieces, the nearest: a person behind may show more pixels
        large = np.flatnonzero(counts >= share * counts[seed])
        if len(large) > 1:
            z = np.asarray(points)[..., 2]
            seed = int(large[np.argmin([np.median(z[m & (labels == k)]) for k in large])])
    kept[seed] = True
    if link_m > 0 and points is not None and n > 2:
        flat = np.asarray(points, np.float64).reshape(-1, 3)
        lab = labels.reshape(-1)
        px = np.flatnonzero(m.reshape(-1))
        new = kept.copy()
        while new.any():  # join what lies within link_m of the pieces joined last
            tree = cKDTree(flat[px[new[lab[px]]]])
            rest = px[~kept[lab[px]]]
            if len(rest) == 0:
                break
            near = tree.query(flat[rest], distance_upper_bound=link_m)[0] <= link_m
            new = np.zeros(n, bool)
            new[np.unique(lab[rest[near]])] = True
            kept |= new
    return m & kept[labels]


def depth_surfaces(mask: np.ndarray, depth_m: np.ndarray, jump_m: float) -> tuple[int, np.ndarray]:
    """The mask's pixels grouped into surfaces: 8-neighbours join when their depths differ
    by at most ``jump_m``.

    Parameters
    ----------
    mask : (H, W) bool
    depth_m : (H, W) float, metres (read where ``mask``)
    jump_m : metres

    Returns
    -------
    n : the number of surfaces
    labels : (H, W) int64, each mask pixel's surface in 0 .. n-1, -1 outside the mask
    """
    full = np.asarray(mask, bool)
    labels = np.full(full.shape, -1, np.int64)
    rows, cols = np.flatnonzero(full.any(axis=1)), np.flatnonzero(full.any(axis=0))
    if not len(rows):
        return 0, labels
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))  # the mask's bounding box
    m = full[box]
    z = np.asarray(depth_m)[box].astype(np.float64)
    H, W = m.shape
    px = np.flatnonzero(m.reshape(-1))
    pos = np.full(H * W, -1, np.int64)
    pos[px] = np.arange(len(px))
    pos = pos.reshape(H, W)
    a, b = [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each neighbour pair once
        src = (slice(0, H - dy), slice(max(0, -dx), W - max(0, dx)))
        dst = (slice(dy, H), slice(max(0, dx), W + min(0, dx)))
        ok = m[src] & m[dst] & (np.abs(z[src] - z[dst]) <= jump_m)
        a.append(pos[src][ok])
        b.append(pos[dst][ok])
    a, b = np.concatenate(a), np.concatenate(b)
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(len(px), len(px)))
    n, lab = connected_components(graph, directed=False)
    inner = np.full(H * W, -1, np.int64)
    inner[px] = lab
    labels[box] = inner.reshape(H, W)
    return int(n), labels


def drop_behind(mask: np.ndarray, points: np.ndarray, behind_m: float, jump_m: float,
                share: float = 0.2) -> np.ndarray:
    """``mask`` less the surfaces behind the subject that lie apart from it in 3D (module
    docstring). Of :func:`depth_surfaces`, the large ones have at least ``share`` of the
    largest's pixels; the nearest large one (the lowest mean depth) and every surface in
    front of it are the core. A large surface behind the core goes unless ``share`` of its
    pixels lie within ``behind_m`` of the core's (a few within reach say nothing: a raised
    hand comes that near a person behind); a small one goes with a gone surface when most
    of its pixels lie nearer to that than to the kept ones. A limb is small: an arm
    reaching away from the camera lies more than ``behind_m`` behind the torso, seen beside
    it (pdance), and stays.

    Parameters
    ----------
    mask : (H, W) bool
    points : (H, W, 3) float, metres, camera frame: each pixel's point (a pixel whose point
        is not finite is dropped)
    behind_m : metres; 0 keeps the whole mask
    jump_m : metres, the depth step that parts two surfaces
    share : the least size of a large surface, as a fraction of the largest's pixels

    Returns
    -------
    (H, W) bool, a subset of ``mask``
    """
    m = np.array(mask, bool)  # a copy: the result
    if behind_m <= 0 or not m.any():
        return m
    px = np.flatnonzero(m.reshape(-1))  # the work is on the mask's pixels, not the image's
    p = np.asarray(points).reshape(-1, 3)[px].astype(np.float64)
    finite = np.isfinite(p).all(axis=1)
    if not finite.all():  # a pixel with no point is no surface
        m.reshape(-1)[px[~finite]] = False
        px, p = px[finite], p[finite]
        if not len(px):
            return m
    if float(np.linalg.norm(np.ptp(p, axis=0))) <= behind_m:  # nothing can lie farther than that apart
        return m
    n, labels = depth_surfaces(m, np.asarray(points)[..., 2], jump_m)
    if n < 2:
        return m
    lab = labels.reshape(-1)[px]
    count = np.bincount(lab, minlength=n)
    mean_z = np.bincount(lab, weights=p[:, 2], minlength=n) / count
    large = count >= share * count.max()
    front = int(np.flatnonzero(large)[np.argmin(mean_z[large])])  # the nearest large surface: the subject's
    core = mean_z <= mean_z[front]
    large &= ~core
    if not large.any():
        return m
    # a large surface behind: a fifth of it (``share``) within reach of the core, or gone
    cand = large[lab]
    reach = cKDTree(p[core[lab]]).query(p[cand], distance_upper_bound=behind_m)[0] <= behind_m
    gone = large & (np.bincount(lab[cand][reach], minlength=n) < share * count)
    if not gone.any():
        return m
    # a small one behind (a piece of the same surface, cut off by noise) goes with the
    # nearer of a gone surface and the kept ones
    small = ~core & ~large
    if small.any():
        pick = small[lab]
        to_kept = cKDTree(p[~gone[lab] & ~pick]).query(p[pick])[0]
        to_gone = cKDTree(p[gone[lab]]).query(p[pick])[0]
        near_gone = np.bincount(lab[pick], weights=(to_gone < to_kept).astype(np.float64), minlength=n)
        gone |= small & (near_gone > 0.5 * np.bincount(lab[pick], minlength=n))
    m.reshape(-1)[px[gone[lab]]] = False
    return m


def floor_plane(vertices: np.ndarray, normals: np.ndarray, params: LeftoverParams = LeftoverParams(),
                seed: int = 0) -> tuple[np.ndarray, float] | None:
    """The floor the subject stands on, when the frame shows some.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    normals : (N, 3) float, unit, toward the camera
    params : the floor_* thresholds
    seed : the RANSAC draws' generator seed

    Returns
    -------
    (n, d) with n (3,) the unit normal pointing down (into the floor, n_y > 0) and d the
    offset: a point x lies n . x - d metres below the floor. None when no plane passes.
    """
    v = np.asarray(vertices, np.float64)
    nv = np.asarray(normals, np.float64)
    cos_tilt = np.cos(np.deg2rad(params.floor_max_tilt_deg))
    cos_normal = np.cos(np.deg2rad(params.floor_normal_deg))
    # candidates: points whose normal could be a floor's (within tilt + normal angle of up)
    up = nv @ UP > np.cos(np.deg2rad(min(params.floor_max_tilt_deg + params.floor_normal_deg, 89.0)))
    cand, cand_n = v[up], nv[up]
    if len(cand) < params.floor_min_points:
        return None
    rng = np.random.default_rng(seed)
    tri = cand[rng.integers(0, len(cand), size=(params.floor_hypotheses, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        n = n / length[:, None]
    n = n * np.where(n[:, 1:2] < 0, -1.0, 1.0)  # point down
    ok = (length > 1e-12) & (n[:, 1] >= cos_tilt)
    if not ok.any():
        return None
    n, d = n[ok], np.einsum("hk,hk->h", n[ok], tri[ok, 0])

    def on_plane(normal: np.ndarray, offset: np.ndarray, pts: np.ndarray, pts_n: np.ndarray) -> np.ndarray:
        # (K, M): point m within tol of plane k and facing up like it
        near = np.abs(pts @ normal.T - offset).T < params.floor_tol_m
        return near & ((-pts_n @ normal.T).T > cos_normal)

    score = rng.permutation(len(cand))[: params.floor_score_points]
    best = int(np.argmax(on_plane(n, d, cand[score], cand_n[score]).sum(axis=1)))
    inl = cand[on_plane(n[best : best + 1], d[best : best + 1], cand, cand_n)[0]]
    if len(inl) < 3:
        return None
    centre = inl.mean(axis=0)
    normal = np.linalg.svd(inl - centre, full_matrices=False)[2][2]
    normal = normal if normal[1] > 0 else -normal
    offset = float(normal @ centre)
    if normal[1] < cos_tilt:
        return None
    n_on = int(on_plane(normal[None], np.array([offset]), cand, cand_n)[0].sum())
    below = int((v @ normal - offset > params.floor_tol_m).sum())
    if n_on < params.floor_min_points or below > params.floor_max_below * n_on:
        return None
    return normal, offset


def subject_mask(points: np.ndarray, valid: np.ndarray, pixel: np.ndarray, normals: np.ndarray,
                 params: LeftoverParams = LeftoverParams()) -> np.ndarray:
    """Which pixels of a segmented frame are the subject (module docstring): the main
    piece, less the surfaces behind it and apart from it, less the floor and what lies
    below it, less what that leaves apart.

    Parameters
    ----------
    points : (H, W, 3) float, metres, camera frame: every pixel's back-projected point
    valid : (H, W) bool, the pixels with a measurement
    pixel : (N,) int, row-major pixel index of each vertex of the frame's depth mesh
        (``triangulate_depth``), which the floor is found from
    normals : (N, 3) float, unit, toward the camera: those vertices' normals

    Returns
    -------
    (H, W) bool, a subset of ``valid``
    """
    keep = main_piece(valid, params.gap_px, points, params.link_m, params.large_share)
    keep = drop_behind(keep, points, params.behind_m, params.behind_jump_m, params.large_share)
    px = np.asarray(pixel, np.int64)
    if params.floor_tol_m > 0 and keep.any():
        pts = np.asarray(points, np.float64)
        on = keep.reshape(-1)[px]
        plane = floor_plane(pts.reshape(-1, 3)[px[on]], np.asarray(normals)[on], params)
        if plane is not None:
            normal, offset = plane
            keep = keep & (pts @ normal - offset <= -params.floor_tol_m)
            keep = main_piece(keep, params.gap_px, pts, params.link_m, params.large_share)
    return keep
