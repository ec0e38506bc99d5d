"""Inverse kinematics on the body model by damped least squares (paper section 3.4).

``dtheta = J^T (J J^T + lambda^2 I)^-1 e`` with ``e`` the stacked marker errors, over pose
and translation (and optionally shape). It is evaluated in the equivalent form
``(J^T J + lambda^2 I)^-1 J^T e`` (the push-through identity), which solves an 85 x 85
system instead of a 3M x 3M one. Markers are a fixed choice of body-model vertices on
every bone (about 8 each, :func:`select_markers`) plus, optionally, the joints.

Joint limits: a step that would take any limited pose component outside its bounds is
rejected; the offending components are then locked for that iteration and the step is
recomputed without them, so that the solution never leaves the bounds (the initial pose
is clamped into them). A step that raises the error is rejected and the damping doubled.

All positions are in one frame (usually the camera frame), metres; pose is axis-angle
radians in SMPL order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.body.limits import DEFAULT_LIMITS_CSV, JointLimits, load_joint_limits
from stages.body.model import BodyModel
from stages.body.names import N_BETAS, N_JOINTS, N_POSE

_POSE = slice(0, N_POSE)
_BETAS = slice(N_POSE, N_POSE + N_BETAS)
_TRANS = slice(N_POSE + N_BETAS, N_POSE + N_BETAS + 3)


@dataclass(frozen=True)
class IKParams:
    n_iter: int = 50
    damping: float = 0.02  # lambda, metres (errors are metres, Jacobian columns metres/radian)
    solve_betas: bool = False
    # with solve_betas: a shape coefficient of 1 costs as much as one target coordinate this
    # far off (metres; the MAP weight of a unit-variance shape prior under target errors of
    # this size; 0: no prior, the damping alone holds betas)
    betas_prior_m: float = 0.0
    joint_weight: float = 1.0  # weight of joint targets relative to vertex markers
    tol_m: float = 1e-5  # stop early once the RMS marker error is below this (metres)
    limits_csv: Path = DEFAULT_LIMITS_CSV


@dataclass(frozen=True)
class IKResult:
    """pose (72,), betas (10,), trans (3,); rms_m: final RMS marker error (metres)."""

    pose: np.ndarray
    betas: np.ndarray
    trans: np.ndarray
    rms_m: float
    n_iter: int
    n_rejected: int


def select_markers(model: BodyModel, per_bone: int = 8) -> np.ndarray:
    """A fixed choice of marker vertices, ``per_bone`` on every joint's bone.

    For each of the 24 joints, the vertices it dominates (largest skinning weight, at
    least 0.6) are sampled by farthest-point sampling starting from the one closest to the
    group's centroid (deterministic).

    Returns
    -------
    (M,) int64 vertex ids, M <= 24 * per_bone, grouped by joint in SMPL order.
    """
    if per_bone < 1:
        raise ValueError(f"per_bone must be >= 1, got {per_bone}")
    w = model.weights
    owner = np.argmax(w, axis=1)
    strong = w[np.arange(len(w)), owner] >= 0.6
    out = []
    for j in range(N_JOINTS):
        ids = np.flatnonzero((owner == j) & strong)
        if ids.size == 0:
            ids = np.flatnonzero(owner == j)
        if ids.size == 0:
            continue
        pts = model.v_template[ids]
        chosen = [int(np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1)))]
        d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
        for _ in range(min(per_bone, ids.size) - 1):
            k = int(np.argmax(d))
            chosen.append(k)
            d = np.minimum(d, np.linalg.norm(pts - pts[k], axis=1))
        out.append(ids[chosen])
    return np.concatenate(out).astype(np.int64)


def _target_rms(e: np.ndarray, n_targets: int) -> float:
    """RMS distance (metres) of the targets' errors: the first ``n_targets`` entries of the
    stacked errors ``e`` (3 per target; the shape prior's rows after them left out)."""
    t = e[:n_targets]
    return float(np.sqrt(3.0 * float(t @ t) / max(n_targets, 1)))


def _residuals(jac, markers_target, joints_target, joint_mask, joint_weight):
    """Stacked errors e (K,) and Jacobian rows (K, 85) for the current state."""
    e = [(markers_target - jac.vertex_positions).ravel()]
    rows = [jac.vertices.reshape(-1, jac.vertices.shape[-1])]
    if joints_target is not None:
        sw = np.sqrt(joint_weight)
        e.append(sw * (joints_target[joint_mask] - jac.joint_positions[joint_mask]).ravel())
        rows.append(sw * jac.joints[joint_mask].reshape(-1, jac.joints.shape[-1]))
    return np.concatenate(e), np.concatenate(rows)


def solve_ik(model: BodyModel, markers_target: np.ndarray, marker_ids: np.ndarray,
             pose: np.ndarray, betas: np.ndarray, trans: np.ndarray, params: IKParams = IKParams(),
             joints_target: np.ndarray | None = None, limits: JointLimits | None = None) -> IKResult:
    """Fit pose and translation (optionally shape) so that the markers reach their targets.

    Parameters
    ----------
    model : BodyModel
    markers_target : (M, 3) float, metres, target positions of the marker vertices
    marker_ids : (M,) int, body-model vertex ids of the markers
    pose : (72,) initial pose (clamped into the limits); betas : (10,); trans : (3,), metres
    params : IKParams
    joints_target : (24, 3) float, optional joint targets (NaN rows are ignored)
    limits : JointLimits, optional (default: read from ``params.limits_csv``)

    Returns
    -------
    IKResult; its pose always lies within the limits. Inputs are not modified.
    """
    markers_target = np.asarray(markers_target, dtype=np.float64)
    marker_ids = np.asarray(marker_ids, dtype=np.int64)
    if markers_target.shape != (len(marker_ids), 3):
        raise ValueError(f"markers_target must be ({len(marker_ids)}, 3), got {markers_target.shape}")
    joint_mask = None
    if joints_target is not None:
        joints_target = np.asarray(joints_target, dtype=np.float64)
        if joints_target.shape != (N_JOINTS, 3):
            raise ValueError(f"joints_target must be (24, 3), got {joints_target.shape}")
        joint_mask = ~np.isnan(joints_target).any(axis=1)
    if params.n_iter < 0 or params.damping <= 0:
        raise ValueError(f"need n_iter >= 0 and damping > 0, got {params.n_iter}, {params.damping}")
    lim = limits if limits is not None else load_joint_limits(params.limits_csv)
    x = np.concatenate([lim.clamp(np.asarray(pose, float).reshape(N_POSE)),
                        np.asarray(betas, float).reshape(N_BETAS), np.asarray(trans, float).reshape(3)])
    free = np.ones(x.size, dtype=bool)
    free[_BETAS] = params.solve_betas
    lo = np.r_[lim.lower, np.full(N_BETAS + 3, -np.inf)]
    hi = np.r_[lim.upper, np.full(N_BETAS + 3, np.inf)]

    prior = params.betas_prior_m if params.solve_betas else 0.0
    prior_rows = prior * np.eye(x.size)[_BETAS]  # the shape prior's Jacobian rows (constant)
    n_targets = 3 * (len(marker_ids) + (0 if joint_mask is None else int(joint_mask.sum())))

    def evaluate(x):
        jac = model.jacobian(x[_POSE], x[_BETAS], x[_TRANS], vertex_ids=marker_ids)
        e, rows = _residuals(jac, markers_target, joints_target, joint_mask, params.joint_weight)
        if prior > 0:  # the shape prior's rows: prior * betas, towards the mean shape
            e = np.concatenate([e, -prior * x[_BETAS]])
            rows = np.concatenate([rows, prior_rows])
        return e, rows

    e, Jm = evaluate(x)
    err = float(e @ e)
    lam2 = params.damping ** 2
    n_rejected = 0
    it = 0
    for it in range(1, params.n_iter + 1):
        active = free.copy()
        JtJ, Jte = Jm.T @ Jm, Jm.T @ e
        d = np.zeros_like(x)  # components locked at a bound keep their step to it
        while True:  # a step that breaks a limit is rejected: lock those components at the bound, retry
            a = np.flatnonzero(active)
            rhs = Jte[a] - JtJ[np.ix_(a, ~active)] @ d[~active]
            d[a] = np.linalg.solve(JtJ[np.ix_(a, a)] + lam2 * np.eye(a.size), rhs)
            cand = x + d
            broken = active & ((cand < lo) | (cand > hi))
            if not broken.any():
                break
            n_rejected += 1
            d[broken] = np.clip(cand[broken], lo[broken], hi[broken]) - x[broken]
            active &= ~broken
        e_new, J_new = evaluate(cand)
        err_new = float(e_new @ e_new)
        if err_new >= err:  # rejected: more damping
            n_rejected += 1
            lam2 *= 4.0
            if lam2 > 1e6:
                break
            continue
        rms_old, rms_new = _target_rms(e, n_targets), _target_rms(e_new, n_targets)
        # done when the markers are reached, or when an undamped step gains under 1 % of tol_m
        converged = rms_new < params.tol_m or (lam2 <= params.damping ** 2 and rms_old - rms_new < 0.01 * params.tol_m)
        x, e, Jm, err = cand, e_new, J_new, err_new
        lam2 = max(lam2 / 2.0, params.damping ** 2)
        if converged:
            break
    rms = _target_rms(e, n_targets)
    return IKResult(pose=x[_POSE].copy(), betas=x[_BETAS].copy(), trans=x[_TRANS].copy(),
                    rms_m=rms, n_iter=it, n_rejected=n_rejected)
