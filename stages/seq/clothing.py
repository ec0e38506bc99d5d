"""A dressed ground-truth surface: garments offset from the body that do not follow it exactly.

A garment here keeps the body's topology (vertex i of the clothed surface sits over body
vertex i, which the drift error needs) and changes three things:

- shape, in the rest pose (model frame, metres, Y up, X to the subject's left, Z to the
  front): every covered vertex moves out along its normal by the garment's ease (looser
  on the shirt's lower half, tighter on trousers) plus a smooth seeded wrinkle field; a
  skirt replaces each horizontal slice of the thighs by an ellipse around both legs that
  widens towards the hem;
- skinning: garment weights are the body's weights diffused over the mesh (cloth bridges
  joints instead of bending sharply with them), and a skirt hangs mostly from the pelvis;
- dynamics: each frame lags behind the skinned garment by a fraction of the previous
  frame's offset (capped), and the wrinkles drift over time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from stages.body.names import JOINT_INDEX
from stages.incidence import face_cross
from stages.incidence import face_incidence as incidence

GARMENTS = ("none", "shirt_trousers", "dress")

_SHIRT = {"pelvis": 0.5, "spine1": 1.0, "spine2": 1.0, "spine3": 1.0, "neck": 0.3,
          "left_collar": 1.0, "right_collar": 1.0, "left_shoulder": 1.0, "right_shoulder": 1.0,
          "left_elbow": 0.6, "right_elbow": 0.6}
_TROUSERS = {"pelvis": 1.0, "left_hip": 1.0, "right_hip": 1.0, "left_knee": 1.0, "right_knee": 1.0,
             "left_ankle": 0.4, "right_ankle": 0.4, "spine1": 0.3}


@dataclass(frozen=True)
class ClothingParams:
    """How the garments sit (metres unless stated)."""

    garment: str = "shirt_trousers"
    shirt_ease_m: float = 0.018
    shirt_hem_ease_m: float = 0.03
    trousers_ease_m: float = 0.012
    skirt_flare: float = 0.06
    skirt_length: float = 0.6
    skirt_hang: float = 0.4
    wrinkle_m: float = 0.006
    wrinkle_wavelength_m: float = 0.15
    wrinkle_drift: float = 0.08
    smooth_iters: int = 12
    lag: float = 0.35
    max_lag_m: float = 0.03
    min_gap_m: float = 0.002
    max_offset_m: float = 0.08
    seed: int = 0

    def __post_init__(self) -> None:
        if self.garment not in GARMENTS:
            raise ValueError(f"garment must be one of {GARMENTS}, got {self.garment!r}")
        if not 0.0 <= self.lag < 1.0:
            raise ValueError(f"lag must be in [0, 1), got {self.lag}")
        if not 0.0 < self.skirt_length <= 1.0:
            raise ValueError(f"skirt_length (fraction of hip-to-knee) must be in (0, 1], got {self.skirt_length}")


@dataclass(frozen=True)
class Garment:
    """A body's garments in the rest pose.

    rest : (N, 3) float64, garment vertices at rest, model frame, metres
    weights : (N, 24) float64, garment skinning weights (rows sum to 1)
    normals : (N, 3) float64, unit rest normals of the body (wrinkle direction)
    covered : (N,) float64 in [0, 1], how much of each vertex is under cloth
    faces : (F, 3) int, the body's (and garment's) faces
    incidence : (N, F) sparse vertex-face incidence (vertex normals of the posed body)
    wrinkle0 : (N,) float64, the wrinkle field over ``rest`` at frame 0 (animation adds its drift)
    """

    rest: np.ndarray
    weights: np.ndarray
    normals: np.ndarray
    covered: np.ndarray
    faces: np.ndarray
    incidence: sp.csr_matrix
    wrinkle0: np.ndarray


def _coverage(weights: np.ndarray, table: dict) -> np.ndarray:
    c = np.zeros(weights.shape[1])
    for name, val in table.items():
        c[JOINT_INDEX[name]] = val
    return np.clip(weights @ c, 0.0, 1.0)


def _smoothing_operator(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Row-normalised (vertex + its 1-ring) averaging matrix, (N, N) sparse."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    i = np.concatenate([e[:, 0], e[:, 1], np.arange(n)])
    j = np.concatenate([e[:, 1], e[:, 0], np.arange(n)])
    a = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    a.data[:] = 1.0
    return sp.diags(1.0 / np.asarray(a.sum(1)).ravel()) @ a


def _wrinkle_waves(points: np.ndarray, params: ClothingParams) -> np.ndarray:
    """(N, 6) phases of the six seeded plane waves of the wrinkle field at ``points`` (N, 3), radians."""
    rng = np.random.default_rng(params.seed)
    k = rng.normal(size=(6, 3))
    k *= (2 * np.pi / params.wrinkle_wavelength_m) / np.linalg.norm(k, axis=1, keepdims=True)
    p0 = rng.uniform(0, 2 * np.pi, 6)
    return points @ k.T + p0


def _wrinkle_field(waves: np.ndarray, phase: float) -> np.ndarray:
    """(N,) wrinkle field in [-1, 1] from :func:`_wrinkle_waves`, drifted by ``phase``."""
    return np.sin(waves + phase * np.arange(1, 7)).mean(1) * np.sqrt(2.0)


def _wrinkles(points: np.ndarray, params: ClothingParams, phase: float) -> np.ndarray:
    """(N,) smooth seeded scalar field in [-1, 1] over rest positions, drifting with ``phase``."""
    return _wrinkle_field(_wrinkle_waves(points, params), phase)


def dress_rest(v_rest: np.ndarray, faces: np.ndarray, weights: np.ndarray, rest_joints: np.ndarray,
               params: ClothingParams) -> Garment:
    """Build the garments on a body in its rest pose.

    Parameters
    ----------
    v_rest : (N, 3) float, shaped rest-pose body vertices, model frame (Y up), metres
    faces : (F, 3) int
    weights : (N, 24) float, the body's skinning weights
    rest_joints : (24, 3) float, rest joints, model frame
    params : garment choice and fit

    Returns
    -------
    Garment (the body itself, with its own weights, for garment "none").
    """
    v = np.asarray(v_rest, np.float64)
    w = np.asarray(weights, np.float64)
    f = np.asarray(faces)
    inc = incidence(f, len(v))
    normals = vertex_normals(v[None], f, inc)[0]
    wr = _wrinkles(v, params, 0.0)
    if params.garment == "none":
        return Garment(v.copy(), w.copy(), normals, np.zeros(len(v)), f, inc, wr)
    J = np.asarray(rest_joints, np.float64)
    shirt = _coverage(w, _SHIRT)
    legs = _coverage(w, _TROUSERS)
    y = v[:, 1]
    waist_y = J[JOINT_INDEX["spine1"], 1]
    chest_y = J[JOINT_INDEX["spine3"], 1]
    hang = np.clip((chest_y - y) / max(chest_y - waist_y, 1e-6), 0.0, 1.5)  # 0 at chest, 1 at waist
    ease = shirt * (params.shirt_ease_m + params.shirt_hem_ease_m * hang * _coverage(w, {"spine1": 1, "pelvis": 1, "spine2": 1}))
    covered = np.maximum(shirt, legs)
    if params.garment == "shirt_trousers":
        ease = np.maximum(ease, legs * params.trousers_ease_m)
    rest = v + normals * ease[:, None]
    rest += normals * (params.wrinkle_m * covered * wr)[:, None]
    S = _smoothing_operator(np.asarray(faces), len(v))
    gw = w.copy()
    for _ in range(params.smooth_iters):
        gw = S @ gw
    gw = covered[:, None] * gw + (1 - covered[:, None]) * w
    if params.garment == "dress":
        rest, gw, covered = _skirt(rest, gw, covered, J, params)
    gw /= gw.sum(1, keepdims=True)
    return Garment(rest, gw, normals, covered, f, inc, _wrinkles(rest, params, 0.0))


def _skirt(rest: np.ndarray, gw: np.ndarray, covered: np.ndarray, J: np.ndarray, params: ClothingParams):
    """Wrap the thighs in an elliptic skirt hanging from the pelvis (rest pose, model frame)."""
    lh, rh = J[JOINT_INDEX["left_hip"]], J[JOINT_INDEX["right_hip"]]
    knee_y = 0.5 * (J[JOINT_INDEX["left_knee"], 1] + J[JOINT_INDEX["right_knee"], 1])
    top_y = J[JOINT_INDEX["pelvis"], 1]
    hem_y = top_y - params.skirt_length * (top_y - knee_y)
    centre = 0.5 * (lh + rh)
    y = rest[:, 1]
    rel = rest[:, [0, 2]] - centre[[0, 2]]
    band = (y <= top_y) & (y >= hem_y) & (np.abs(rel[:, 0]) < 1.5 * abs(lh[0] - rh[0]) + 0.12)
    at_top = band & (y > top_y - 0.04)
    half_w = np.percentile(np.abs(rel[at_top, 0]), 98) if at_top.any() else abs(lh[0] - rh[0])
    half_d = np.percentile(np.abs(rel[at_top, 1]), 98) if at_top.any() else 0.5 * half_w
    drop = np.clip(top_y - y, 0.0, None)
    a = half_w + params.skirt_flare * drop
    b = half_d + params.skirt_flare * drop
    r_ell = np.hypot(rel[:, 0] / a, rel[:, 1] / b)  # < 1 inside the ellipse
    scale = np.where(band & (r_ell < 1.0), 1.0 / np.maximum(r_ell, 1e-3), 1.0)
    out = rest.copy()
    out[:, [0, 2]] = centre[[0, 2]] + rel * scale[:, None]
    hang = np.clip(drop / max(top_y - hem_y, 1e-6), 0.0, 1.0) * band
    pelvis = np.zeros(gw.shape[1])
    pelvis[JOINT_INDEX["pelvis"]] = 1.0
    k = params.skirt_hang * hang[:, None]
    gw = gw * (1 - k) + k * pelvis
    return out, gw, np.maximum(covered, band.astype(float))


def _blend(garment: Garment, T_world_from_rest: np.ndarray) -> np.ndarray:
    """(B, N, 3, 4) per-vertex blended [R | t] of the garment's skinning."""
    T = np.asarray(T_world_from_rest, np.float64)
    B, n = T.shape[0], garment.rest.shape[0]
    Tj = T[:, :, :3, :].reshape(B, 24, 12).transpose(1, 0, 2).reshape(24, B * 12)
    return (garment.weights @ Tj).reshape(n, B, 3, 4).transpose(1, 0, 2, 3)  # one GEMM


def skin_garment(garment: Garment, T_world_from_rest: np.ndarray) -> np.ndarray:
    """Pose the garment with the body's per-joint transforms.

    Parameters
    ----------
    garment : from :func:`dress_rest`
    T_world_from_rest : (B, 24, 4, 4) float, the body's skinning transforms (BodyOutput)

    Returns
    -------
    (B, N, 3) float64 garment vertices, world (e.g. camera) frame.
    """
    M = _blend(garment, T_world_from_rest)
    return (M[..., :3] @ garment.rest[..., None])[..., 0] + M[..., 3]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, inc: sp.csr_matrix | None = None) -> np.ndarray:
    """(T, N, 3) unit area-weighted vertex normals of (T, N, 3) vertices on one face list."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces)
    inc = incidence(f, v.shape[1]) if inc is None else inc
    out = np.empty(v.shape)
    for t in range(len(v)):  # frame by frame: the temporaries stay in cache
        out[t] = _unit_vertex_normals(v[t], f, inc)
    return out


def _unit_vertex_normals(v: np.ndarray, f: np.ndarray, inc: sp.csr_matrix) -> np.ndarray:
    """(N, 3) unit area-weighted vertex normals of one frame's vertices (N, 3)."""
    fn = face_cross(v, f)  # (F, 3), twice the area times the normal
    vn = inc @ fn
    return vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), 1e-12)


def animate(garment: Garment, T_world_from_rest: np.ndarray, params: ClothingParams,
            body_vertices: np.ndarray | None = None) -> np.ndarray:
    """Garment surfaces over a sequence: skinned, with lag behind motion and drifting wrinkles.

    Parameters
    ----------
    garment : from :func:`dress_rest`
    T_world_from_rest : (T, 24, 4, 4) float, per-frame skinning transforms, in frame order
    params : as used for :func:`dress_rest`
    body_vertices : optional (T, N, 3) posed body (same frame): then each garment
        vertex is kept at least ``min_gap_m`` outside its body vertex (along the body's
        normal) and at most ``max_offset_m`` from it

    Returns
    -------
    (T, N, 3) float64 clothed surface per frame, same frame as the transforms.
    Frames are computed one after the other (each needs the previous one's lag), so the
    per-frame temporaries stay small.
    """
    M = _blend(garment, T_world_from_rest)  # (T, N, 3, 4)
    rest = garment.rest[..., None]
    out = np.empty(M.shape[:3])
    if params.garment == "none":
        for t in range(len(M)):
            out[t] = (M[t, :, :, :3] @ rest)[..., 0] + M[t, :, :, 3]
        return out
    waves = _wrinkle_waves(garment.rest, params)
    normals0 = garment.normals[..., None]
    amplitude = params.wrinkle_m * garment.covered
    body = None if body_vertices is None else np.asarray(body_vertices, np.float64)
    f = np.asarray(garment.faces)
    cov = garment.covered[:, None]
    prev = None
    for t in range(len(M)):
        R, tr = M[t, :, :, :3], M[t, :, :, 3]
        skinned = (R @ rest)[..., 0] + tr
        normals = (R @ normals0)[..., 0]  # blended rotation: direction only
        dw = _wrinkle_field(waves, params.wrinkle_drift * t) - garment.wrinkle0
        cur = skinned + normals * (amplitude * dw)[..., None]
        if prev is not None and params.lag > 0:
            d = params.lag * (prev - cur) * cov
            norm = np.linalg.norm(d, axis=1, keepdims=True)
            cur = cur + d * np.minimum(1.0, params.max_lag_m / np.maximum(norm, 1e-12))
        if body is not None:
            b = body[t]
            n = _unit_vertex_normals(b, f, garment.incidence)
            along = ((cur - b) * n).sum(1, keepdims=True)
            cur = cur + n * np.maximum(params.min_gap_m - along, 0.0) * cov
            off = cur - b
            dist = np.linalg.norm(off, axis=1, keepdims=True)
            cur = np.where(dist > params.max_offset_m, b + off * (params.max_offset_m / np.maximum(dist, 1e-12)), cur)
        out[t] = cur
        prev = cur
    return out
