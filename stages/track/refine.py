"""Pose and shape refinement by local energy minimisation (paper section 3.5).

E(Theta) = alpha * E1 + beta * E2 + gamma * E3 (+ shape_prior * |betas|^2), with

- E1 = mean_i d_i^T W_i d_i, d_i = V_f(i) - V_i: each target point V_i (the depth point
  cloud, metres) and its nearest neighbour V_f(i) among the *visible* body-model vertices
  (normal facing the camera at the origin of the frame). The mean (rather than the paper's
  sum) keeps alpha independent of the number of points. Pairs farther than ``max_pair_m``
  are dropped. W_i = n n^T + tangential_weight (I - n n^T), n the unit normal of V_f(i)
  when the pair was made: tangential_weight = 1 is the paper's |V_f - V_i|^2; below 1
  the error along the surface counts less. A vertex of the 7k-vertex body is about 15 mm
  from its neighbours, so a point's nearest vertex is up to about 8 mm away along the
  surface even when the body fits exactly: with the full point-to-point weight those
  tangential offsets snap the body by a few millimetres from frame to frame (measured
  over 15 fast frames of bench/track.py's `demo`: mean |drift| 4.3 mm at 1, 3.9 mm at 0.3,
  4.1 mm at 0.1). The normals are fixed with the pairs, so the gradient below is exact
  for the energy of fixed pairs.
- E2 = sum_j |theta_j - clamp(theta_j)|^2 over the 72 pose components (joint limits).
- E3 = sum_k g_k |theta_k - theta_k^prev|^2 over the 72 pose components (temporal
  smoothness), when the previous frame's pose is given; g_k = 1 (the paper) unless
  ``temporal_weights`` gives one weight per joint (24,), e.g. heavier for the hands and
  feet, which a depth camera at 2-3 m barely resolves.
- The shape prior (not in the paper) keeps betas near the population when the visible
  data say little about shape; set it to 0 to follow the paper exactly.
- E4, free space (not in the paper, ``free_space_weight``; :mod:`stages.track.freespace`):
  with the frame's segmented depth image, body vertices in front of the measured surface
  or outside the silhouette are paired with a target on the nearest allowed ray and count
  as ``free_space_weight`` data points each (alpha * w * sum_k |v_k - t_k|^2 / n_data, the
  same normalisation as E1). Targets are re-made with E1's pairs.
- The stature term (not in the paper, off by default): with the subject's height told
  (``stature_m``, metres, soles to crown in the rest pose, :meth:`BodyModel.stature_m`),
  ``stature_weight * (stature(betas) - stature_m)^2``. One view leaves the height open
  (a taller body crouching fits about as well as a shorter one standing straight);
  users often know it.
- The pose prior (not in the paper, off by default) sum_k p_k |theta_k|^2 keeps chosen
  joints, or chosen components of them, near their rest rotation (``pose_prior``, per
  joint (24,) or per pose component (72,)): for rotations a depth camera at 2-3 m barely
  resolves (the hands; the head's turn about its own vertical axis).

Theta = pose (72), betas (10), trans (3). E is a sum of squares, minimised (never with
finite differences) by one of:

- ``lbfgsb``: scipy's L-BFGS-B (the paper's quasi-Newton choice) with the exact gradient;
  correspondences and visibility are recomputed ``n_outer`` times, each time the optimiser
  runs ``max_iter`` iterations with them fixed.
- ``least_squares``: scipy's trust-region least squares with the exact residual Jacobian,
  same outer loop.
- ``gauss_newton``: Levenberg-Marquardt on the exact Gauss-Newton normal equations with the
  pairs recomputed at every accepted step (ICP style), ``max_iter`` accepted steps (fewer
  with ``rel_tol``: it stops after a step that gains under that fraction of the energy). No
  library optimiser can re-pair inside its loop, and re-pairing is what makes the data term
  converge in a few steps. The 85 x 85 system is formed without the Jacobian
  (:func:`normal_system`: E1's pairs grouped per model vertex, through
  ``BodyModel.normal_equations``).

All geometry in the camera frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pykdtree.kdtree import KDTree
from scipy.optimize import least_squares, minimize

from stages.body.limits import DEFAULT_LIMITS_CSV, JointLimits, load_joint_limits
from stages.body.model import BodyModel
from stages.body.names import N_BETAS, N_POSE
from stages.incidence import face_cross
from stages.track.freespace import DepthView, free_space_targets

N_THETA = N_POSE + N_BETAS + 3
# gauss_newton: a rejected step (energy not lowered) costs one model evaluation, an accepted
# one a re-pairing and a Jacobian; max_iter counts accepted steps, and this many rejections
# in all end the run (the damping grows 4x per rejection: 1e-3 -> 1e8 takes 19)
MAX_REJECTED = 24


@dataclass(frozen=True)
class RefineParams:
    alpha: float = 1e4  # per m^2 of mean squared distance: 1 cm RMS costs 1
    beta: float = 100.0  # per rad^2 outside the joint limits
    gamma: float = 1.0  # per rad^2 of change since the previous frame
    temporal_weights: tuple[float, ...] = ()  # (24,) per-joint factors on gamma; () = all 1
    shape_prior: float = 1e-2  # per unit beta^2
    pose_prior: tuple[float, ...] = ()  # (24,) per joint or (72,) per component, per rad^2 from rest; () = none
    n_outer: int = 3  # lbfgsb / least_squares: correspondence and visibility updates
    max_iter: int = 15  # gauss_newton: accepted steps; lbfgsb / least_squares: iterations per outer update
    max_pair_m: float = 0.1
    tangential_weight: float = 1.0  # W_i above: 1 = the paper's point-to-point E1, -> 0 point-to-plane
    n_points: int = 1500  # target points used (evenly subsampled); each pairs with one model vertex
    optimise_shape: bool = True
    method: Literal["lbfgsb", "least_squares", "gauss_newton"] = "gauss_newton"
    damping: float = 1e-3  # gauss_newton: initial Levenberg-Marquardt damping (relative to diag)
    rel_tol: float = 0.0  # gauss_newton: stop after an accepted step that lowers E by under this fraction (0: never)
    free_space_weight: float = 0.0  # E4 per violating vertex, relative to one E1 pair (0 = off)
    free_space_tol_m: float = 0.02  # E4: in front of the measured depth by more than this
    free_space_margin_px: float = 1.5  # E4: outside the silhouette by more than this
    free_space_max_m: float = float("inf")  # E4: ... and by no more than this
    stature_m: float = 0.0  # the subject's told height, metres (0: not told, no term)
    stature_weight: float = 1e4  # per m^2 off the told height: 1 cm costs 1 (as 1 cm RMS of E1)
    limits_csv: Path = DEFAULT_LIMITS_CSV


@dataclass(frozen=True)
class RefineResult:
    """pose (72,), betas (10,), trans (3,); energy before/after; rms_m of the final pairs;
    gauss_newton: accepted and rejected Levenberg-Marquardt steps (0 for the other methods)."""

    pose: np.ndarray
    betas: np.ndarray
    trans: np.ndarray
    energy_start: float
    energy_end: float
    rms_m: float
    n_pairs: int
    n_accepted: int = 0
    n_rejected: int = 0


@dataclass(frozen=True)
class Pairs:
    """Fixed correspondences: target point i pairs with model vertex vertex_ids[slot[i]].

    vertex_ids : (K,) int, unique model vertices used; slot : (P,) int into vertex_ids;
    points : (P, 3) float64 target points, metres; normals : (P, 3) float64, unit normal of
    each point's model vertex when the pair was made (camera frame), or None (then W = I);
    weights : (P,) float64 per-pair factor, or None (all 1); n_data : the E1 pairs, which
    come first and set the normalisation (None: all P)
    """

    vertex_ids: np.ndarray
    slot: np.ndarray
    points: np.ndarray
    normals: np.ndarray | None = None
    weights: np.ndarray | None = None
    n_data: int | None = None

    @property
    def norm(self) -> int:
        """The count E1 is a mean over (at least 1)."""
        return max(int(len(self.points) if self.n_data is None else self.n_data), 1)


def _weighted(diff: np.ndarray, normals: np.ndarray | None, w_t: float) -> np.ndarray:
    """(P, 3) W_i d_i with W_i = n n^T + w_t (I - n n^T) (diff itself when normals is None or w_t == 1)."""
    if normals is None or w_t == 1.0:
        return diff
    return w_t * diff + (1.0 - w_t) * normals * np.einsum("pc,pc->p", normals, diff)[:, None]


def _temporal_weights(params: RefineParams) -> np.ndarray:
    """(72,) gamma * g_k per pose component."""
    if not params.temporal_weights:
        return np.full(N_POSE, params.gamma)
    w = np.asarray(params.temporal_weights, np.float64)
    if w.shape != (N_POSE // 3,):
        raise ValueError(f"temporal_weights must hold 24 per-joint factors, got {w.shape}")
    return params.gamma * np.repeat(w, 3)


def _pose_prior_weights(params: RefineParams) -> np.ndarray | None:
    """(72,) weight per pose component of the pose prior, or None when there is none."""
    if not params.pose_prior:
        return None
    w = np.asarray(params.pose_prior, np.float64)
    if w.shape not in ((N_POSE // 3,), (N_POSE,)) or (w < 0).any():
        raise ValueError(f"pose_prior must hold 24 per-joint or 72 per-component weights >= 0, got {w.shape}")
    return np.repeat(w, 3) if w.shape == (N_POSE // 3,) else w


def _stature_term(model: BodyModel, betas: np.ndarray, params: RefineParams) -> tuple[float, np.ndarray] | None:
    """(r, dr/dbetas (10,)) of the stature term's residual ``sqrt(stature_weight) * (stature -
    stature_m)``, or None when no height is told."""
    if params.stature_m <= 0:
        return None
    h, g = model.stature_and_gradient(betas)
    s = np.sqrt(params.stature_weight)
    return s * (h - params.stature_m), s * g


def energy_and_gradient(theta: np.ndarray, model: BodyModel, pairs: Pairs, limits: JointLimits,
                        pose_prev: np.ndarray | None, params: RefineParams) -> tuple[float, np.ndarray]:
    """E(Theta) for fixed pairs, and its exact gradient.

    Parameters
    ----------
    theta : (85,) float, pose (72), betas (10), trans (3)

    Returns
    -------
    (float, (85,) float64)
    """
    theta = np.asarray(theta, dtype=np.float64)
    pose, betas, trans = theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS], theta[N_POSE + N_BETAS:]
    grad = np.zeros(N_THETA)
    e = 0.0
    n = len(pairs.points)
    if n:
        jac = model.jacobian(pose, betas, trans, vertex_ids=pairs.vertex_ids)
        diff = jac.vertex_positions[pairs.slot] - pairs.points  # (P, 3)
        wd = _weighted(diff, pairs.normals, params.tangential_weight)
        if pairs.weights is not None:
            wd = wd * pairs.weights[:, None]
        e += params.alpha * float(np.sum(diff * wd)) / pairs.norm
        # sum of weighted residuals per model vertex, then one contraction with its Jacobian
        r = np.zeros((len(pairs.vertex_ids), 3))
        np.add.at(r, pairs.slot, wd)
        grad += (2.0 * params.alpha / pairs.norm) * np.einsum("kc,kcp->p", r, jac.vertices)
    viol = limits.violation(pose)
    e += params.beta * float(viol @ viol)
    grad[:N_POSE] += 2.0 * params.beta * viol
    if pose_prev is not None:
        g = _temporal_weights(params)
        dp = pose - pose_prev
        e += float(dp @ (g * dp))
        grad[:N_POSE] += 2.0 * g * dp
    e += params.shape_prior * float(betas @ betas)
    grad[N_POSE:N_POSE + N_BETAS] += 2.0 * params.shape_prior * betas
    st = _stature_term(model, betas, params)
    if st is not None:
        e += st[0] ** 2
        grad[N_POSE:N_POSE + N_BETAS] += 2.0 * st[0] * st[1]
    wp = _pose_prior_weights(params)
    if wp is not None:
        e += float(pose @ (wp * pose))
        grad[:N_POSE] += 2.0 * wp * pose
    return e, grad


def residuals_and_jacobian(theta: np.ndarray, model: BodyModel, pairs: Pairs, limits: JointLimits,
                           pose_prev: np.ndarray | None, params: RefineParams) -> tuple[np.ndarray, np.ndarray]:
    """Residuals r (R,) with ``E = r @ r`` for fixed pairs, and their exact Jacobian (R, 85)."""
    theta = np.asarray(theta, dtype=np.float64)
    pose, betas, trans = theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS], theta[N_POSE + N_BETAS:]
    r, rows = [], []
    n = len(pairs.points)
    if n:
        jac = model.jacobian(pose, betas, trans, vertex_ids=pairs.vertex_ids)
        s = np.sqrt(params.alpha / pairs.norm)
        diff = jac.vertex_positions[pairs.slot] - pairs.points
        Jv = jac.vertices[pairs.slot]  # (P, 3, 85), a copy of the rows: scaled in place below
        if pairs.weights is not None:
            sw = np.sqrt(pairs.weights)
            diff *= sw[:, None]
            Jv *= sw[:, None, None]
        if pairs.normals is not None and params.tangential_weight != 1.0:
            # W^(1/2) = sqrt(w_t) I + (1 - sqrt(w_t)) n n^T
            st, nrm = np.sqrt(params.tangential_weight), pairs.normals
            diff = st * diff + (1.0 - st) * nrm * np.einsum("pc,pc->p", nrm, diff)[:, None]
            along = np.einsum("pc,pcq->pq", nrm, Jv)  # (P, 85), before Jv is scaled
            Jv *= st
            Jv += (1.0 - st) * nrm[:, :, None] * along[:, None, :]
        Jv *= s
        r.append(s * diff.ravel())
        rows.append(Jv.reshape(-1, N_THETA))
    eye = np.eye(N_THETA)
    viol = limits.violation(pose)
    r.append(np.sqrt(params.beta) * viol)
    rows.append(np.sqrt(params.beta) * eye[:N_POSE] * (viol != 0)[:, None])
    if pose_prev is not None:
        sg = np.sqrt(_temporal_weights(params))
        r.append(sg * (pose - pose_prev))
        rows.append(sg[:, None] * eye[:N_POSE])
    r.append(np.sqrt(params.shape_prior) * betas)
    rows.append(np.sqrt(params.shape_prior) * eye[N_POSE:N_POSE + N_BETAS])
    st = _stature_term(model, betas, params)
    if st is not None:
        row = np.zeros((1, N_THETA))
        row[0, N_POSE:N_POSE + N_BETAS] = st[1]
        r.append(np.array([st[0]]))
        rows.append(row)
    wp = _pose_prior_weights(params)
    if wp is not None:
        r.append(np.sqrt(wp) * pose)
        rows.append(np.sqrt(wp)[:, None] * eye[:N_POSE])
    return np.concatenate(r), np.concatenate(rows)


def _solve_least_squares(theta, free, model, pairs, lim, pose_prev, params):
    """Trust-region least squares over the free components; returns (theta, energy)."""
    last = {}  # this call's cache: residuals and Jacobian share one model evaluation

    def full(x):
        t = theta.copy()
        t[free] = x
        return t

    def both(x):
        if last.get("x") is None or not np.array_equal(last["x"], x):
            r, J = residuals_and_jacobian(full(x), model, pairs, lim, pose_prev, params)
            last.update(x=x.copy(), r=r, J=J[:, free])
        return last

    res = least_squares(lambda x: both(x)["r"], theta[free], jac=lambda x: both(x)["J"], method="trf",
                        max_nfev=params.max_iter, x_scale="jac", tr_solver="lsmr")
    return full(res.x), float(2.0 * res.cost)


def _energy(theta, model, pairs, lim, pose_prev, params, vertices: np.ndarray | None = None) -> float:
    """E(Theta) for fixed pairs from a forward pass only (no Jacobian); ``vertices``: the
    model's (V, 3) posed vertices at ``theta`` when the caller has them (not posed again)."""
    pose, betas = theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS]
    e = 0.0
    if len(pairs.points):
        if vertices is None:
            vertices = model.forward(pose, betas, theta[N_POSE + N_BETAS:]).vertices[0]
        v = vertices[pairs.vertex_ids[pairs.slot]]
        diff = v - pairs.points
        wd = _weighted(diff, pairs.normals, params.tangential_weight)
        if pairs.weights is not None:
            wd = wd * pairs.weights[:, None]
        e += params.alpha * float(np.sum(diff * wd)) / pairs.norm
    viol = lim.violation(pose)
    e += params.beta * float(viol @ viol) + params.shape_prior * float(betas @ betas)
    st = _stature_term(model, betas, params)
    if st is not None:
        e += st[0] ** 2
    if pose_prev is not None:
        dp = pose - pose_prev
        e += float(dp @ (_temporal_weights(params) * dp))
    wp = _pose_prior_weights(params)
    if wp is not None:
        e += float(pose @ (wp * pose))
    return e


def normal_system(theta: np.ndarray, model: BodyModel, pairs: Pairs, limits: JointLimits,
                  pose_prev: np.ndarray | None, params: RefineParams) -> tuple[np.ndarray, np.ndarray, float]:
    """The Gauss-Newton system of E for fixed pairs, without forming the Jacobian.

    Returns (J^T J (85, 85), J^T r (85,), E) for the r and J of
    :func:`residuals_and_jacobian` (E = r @ r; the same values up to rounding). E1's pairs
    of one model vertex share its normal, so their terms sum to the term of their weighted
    mean target times their total weight (plus a constant, the spread of the targets, which
    changes neither the gradient nor the Hessian): one row per vertex instead of one per
    point. E4's pairs enter as they are. The rows go through
    :meth:`BodyModel.normal_equations`; the priors' terms are diagonal and added directly.
    E itself is summed over the pairs, as :func:`_energy` sums it.
    """
    theta = np.asarray(theta, dtype=np.float64)
    pose, betas, trans = theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS], theta[N_POSE + N_BETAS:]
    A = np.zeros((N_THETA, N_THETA))
    g = np.zeros(N_THETA)
    e = 0.0
    n = len(pairs.points)
    if n:
        c = params.alpha / pairs.norm
        wt = params.tangential_weight
        planar = pairs.normals is not None and wt != 1.0
        n_data = n if pairs.n_data is None else pairs.n_data
        w = np.ones(n) if pairs.weights is None else np.asarray(pairs.weights, np.float64)
        # E1's groups: the pairs of one model vertex, which share its normal ...
        group, group_vertex = pairs.slot[:n_data], pairs.vertex_ids
        per_vertex = None
        if planar:
            per_vertex = np.zeros((len(group_vertex), 3))
            per_vertex[group] = pairs.normals[:n_data]
            if not np.array_equal(per_vertex[group], pairs.normals[:n_data]):
                # ... unless the caller made the pairs otherwise: then each pair is its own group
                group, group_vertex = np.arange(n_data), pairs.vertex_ids[pairs.slot[:n_data]]
                per_vertex = pairs.normals[:n_data]
        k = len(group_vertex)
        total = np.bincount(group, w[:n_data], minlength=k)
        grouped = np.flatnonzero(total > 0)
        pts = pairs.points[:n_data]
        mean = np.stack([np.bincount(group, w[:n_data] * pts[:, i], minlength=k)[grouped] for i in range(3)],
                        axis=1) / total[grouped, None]
        rows = [group_vertex[grouped], pairs.vertex_ids[pairs.slot[n_data:]]]
        targets = [mean, pairs.points[n_data:]]
        h = np.concatenate([c * total[grouped], c * w[n_data:]])
        normals = normal_weights = None
        if planar:
            normals = np.concatenate([per_vertex[grouped], pairs.normals[n_data:]])
            normal_weights = (1.0 - wt) * h
            h = wt * h
        ne = model.normal_equations(pose, betas, trans, np.concatenate(rows), np.concatenate(targets), h,
                                    normals=normals, normal_weights=normal_weights)
        A += ne.JtHJ
        g += ne.JtHr
        posed = np.zeros((k, 3))
        posed[grouped] = ne.vertex_positions[:len(grouped)]
        diff = np.concatenate([posed[group], ne.vertex_positions[len(grouped):]]) - pairs.points
        wd = _weighted(diff, pairs.normals, wt)
        if pairs.weights is not None:
            wd = wd * pairs.weights[:, None]
        e += c * float(np.sum(diff * wd))
    d = np.zeros(N_THETA)  # the priors' Hessian diagonal
    viol = limits.violation(pose)
    d[:N_POSE] += params.beta * (viol != 0)
    g[:N_POSE] += params.beta * viol
    e += params.beta * float(viol @ viol)
    if pose_prev is not None:
        tw = _temporal_weights(params)
        dp = pose - pose_prev
        d[:N_POSE] += tw
        g[:N_POSE] += tw * dp
        e += float(dp @ (tw * dp))
    d[N_POSE:N_POSE + N_BETAS] += params.shape_prior
    g[N_POSE:N_POSE + N_BETAS] += params.shape_prior * betas
    e += params.shape_prior * float(betas @ betas)
    st = _stature_term(model, betas, params)
    if st is not None:
        bb = slice(N_POSE, N_POSE + N_BETAS)
        A[bb, bb] += np.outer(st[1], st[1])
        g[bb] += st[0] * st[1]
        e += st[0] ** 2
    wp = _pose_prior_weights(params)
    if wp is not None:
        d[:N_POSE] += wp
        g[:N_POSE] += wp * pose
        e += float(pose @ (wp * pose))
    A[np.diag_indices(N_THETA)] += d
    return A, g, e


def _solve_gauss_newton(theta, free, model, points, candidates, lim, pose_prev, params, fs=None, pairs=None):
    """Levenberg-Marquardt with re-pairing after each accepted step; returns (theta, energy,
    pairs, (accepted, rejected) step counts, the starting energy). ``pairs``: those of
    ``theta``, when the caller has made them. A candidate step is posed once: its energy
    and, when it is accepted, its pairs come from the same vertices."""
    lam = params.damping
    if pairs is None:
        pairs = make_pairs(model, theta, points, candidates, params.max_pair_m, fs)
    A, g, e = normal_system(theta, model, pairs, lim, pose_prev, params)
    e_start = e
    sub = np.ix_(free, free)
    accepted = rejected = 0
    while accepted < params.max_iter and rejected < MAX_REJECTED:
        Af = A[sub]
        step = np.zeros_like(theta)
        step[free] = -np.linalg.solve(Af + lam * (np.diag(np.diag(Af)) + 1e-9 * np.eye(len(Af))), g[free])
        cand = theta + step
        v_cand = model.forward(cand[:N_POSE], cand[N_POSE:N_POSE + N_BETAS], cand[N_POSE + N_BETAS:]).vertices[0]
        e_new = _energy(cand, model, pairs, lim, pose_prev, params, vertices=v_cand)
        if e_new >= e:
            rejected += 1
            lam *= 4.0
            if lam > 1e8:
                break
            continue
        accepted += 1
        lam = max(lam / 3.0, 1e-9)
        # done: the last accepted step, or one that gained under rel_tol of the energy
        done = accepted >= params.max_iter or e - e_new < params.rel_tol * e
        theta = cand
        pairs = make_pairs(model, theta, points, candidates, params.max_pair_m, fs, vertices=v_cand)
        if done:  # no step follows: the energy on the new pairs, without the system
            e = _energy(theta, model, pairs, lim, pose_prev, params, vertices=v_cand)
            break
        A, g, e = normal_system(theta, model, pairs, lim, pose_prev, params)
    return theta, e, pairs, (accepted, rejected), e_start


def _subsample(n: int, k: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(k, n)).astype(np.int64))


def vertex_normals(v: np.ndarray, faces: np.ndarray, incidence=None) -> np.ndarray:
    """(N, 3) area-weighted vertex normals (not normalised: only their direction is used).

    v : (N, 3) float vertices; faces : (F, 3) int, counter-clockwise seen from outside;
    incidence : optional (N, F) :func:`stages.incidence.face_incidence` of ``faces`` (the
    same sums, in the same order, by one sparse product).
    """
    v = np.asarray(v)
    fn = face_cross(v, faces)  # 2 * area * normal
    if incidence is not None:
        return incidence @ fn
    idx = faces.ravel()
    w = np.repeat(fn, 3, axis=0)
    return np.stack([np.bincount(idx, w[:, c], minlength=len(v)) for c in range(3)], axis=1)


@dataclass(frozen=True)
class FreeSpace:
    """E4's inputs: the frame's DepthView, the model vertices tested (ids (K,) int64), the
    weight per violating vertex, and :func:`stages.track.freespace.free_space_targets`'s
    ``tol_m`` (metres), ``margin_px`` (pixels) and ``max_m`` (metres)."""

    view: DepthView
    ids: np.ndarray
    weight: float
    tol_m: float = 0.02
    margin_px: float = 1.5
    max_m: float = float("inf")


def make_pairs(model: BodyModel, theta: np.ndarray, points: np.ndarray, candidates: np.ndarray,
               max_pair_m: float, free_space: FreeSpace | None = None, vertices: np.ndarray | None = None) -> Pairs:
    """Nearest visible model vertex (among ``candidates``) for every target point, then
    (with ``free_space``) E4's pairs: the tested vertices in seen free space and their targets.

    Visible: the posed vertex normal faces the camera at the frame's origin
    (``dot(n, v) < 0``); self-occlusion is not modelled. ``vertices``: the model's (V, 3)
    posed vertices at ``theta`` when the caller has them (not posed again).
    """
    if vertices is None:
        vertices = model.forward(theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS], theta[N_POSE + N_BETAS:]).vertices[0]
    v = vertices
    normals = vertex_normals(v, model.faces, model.face_incidence)
    cand = candidates[np.einsum("nc,nc->n", normals[candidates], v[candidates]) < 0]
    if cand.size == 0 or len(points) == 0:
        pairs = Pairs(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    else:
        dist, idx = KDTree(v[cand]).query(points, k=1)
        keep = dist <= max_pair_m
        used, slot = np.unique(cand[idx[keep]], return_inverse=True)
        nrm = normals[used][slot]
        nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
        pairs = Pairs(used, slot.astype(np.int64), points[keep], nrm)
    if free_space is None:
        return pairs
    hit, targets = free_space_targets(free_space.view, v[free_space.ids], free_space.tol_m, free_space.margin_px,
                                      free_space.max_m)
    if len(hit) == 0:
        return pairs
    fs_ids = free_space.ids[hit]
    d = v[fs_ids] - targets
    n_fs = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-300)  # W d = d along d
    ids, inverse = np.unique(np.r_[pairs.vertex_ids, fs_ids], return_inverse=True)
    slot = np.r_[inverse[pairs.slot], inverse[len(pairs.vertex_ids):]].astype(np.int64)
    n_data = len(pairs.points)
    return Pairs(ids, slot, np.r_[pairs.points, targets], np.r_[pairs.normals, n_fs],
                 np.r_[np.ones(n_data), np.full(len(fs_ids), free_space.weight)], n_data)


def refine(model: BodyModel, points: np.ndarray, pose: np.ndarray, betas: np.ndarray, trans: np.ndarray,
           params: RefineParams = RefineParams(), pose_prev: np.ndarray | None = None,
           limits: JointLimits | None = None, view: DepthView | None = None,
           free_space_ids: np.ndarray | None = None) -> RefineResult:
    """Refine pose, shape and translation against a target point cloud.

    Parameters
    ----------
    model : BodyModel
    points : (P, 3) float, target points (the frame's point cloud), camera frame, metres
    pose : (72,), betas : (10,), trans : (3,): the starting estimate (e.g. from IK)
    params : RefineParams
    pose_prev : (72,) previous frame's pose for E3, or None
    limits : JointLimits (default: read from ``params.limits_csv``)
    view : the frame's DepthView for E4 (used when ``params.free_space_weight`` > 0)
    free_space_ids : (K,) int model vertices E4 tests (default: all)

    Returns
    -------
    RefineResult (inputs are not modified)
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (P, 3), got {points.shape}")
    if pose_prev is not None:
        pose_prev = np.asarray(pose_prev, dtype=np.float64).reshape(N_POSE)
    if params.method not in ("lbfgsb", "least_squares", "gauss_newton"):
        raise ValueError(f"method must be 'lbfgsb', 'least_squares' or 'gauss_newton', got {params.method!r}")
    lim = limits if limits is not None else load_joint_limits(params.limits_csv)
    theta = np.concatenate([np.asarray(pose, float).reshape(N_POSE), np.asarray(betas, float).reshape(N_BETAS),
                            np.asarray(trans, float).reshape(3)])
    candidates = np.arange(model.n_verts)
    points = points[_subsample(len(points), params.n_points)] if len(points) else points
    bounds = [(None, None)] * N_THETA
    free = np.ones(N_THETA, dtype=bool)
    if not params.optimise_shape:
        bounds[N_POSE:N_POSE + N_BETAS] = [(b, b) for b in theta[N_POSE:N_POSE + N_BETAS]]
        free[N_POSE:N_POSE + N_BETAS] = False
    fs = None
    if view is not None and params.free_space_weight > 0:
        ids = np.arange(model.n_verts) if free_space_ids is None else np.asarray(free_space_ids, np.int64)
        fs = FreeSpace(view, ids, params.free_space_weight, params.free_space_tol_m, params.free_space_margin_px,
                       params.free_space_max_m)
    pairs = make_pairs(model, theta, points, candidates, params.max_pair_m, fs)
    steps = (0, 0)
    if params.method == "gauss_newton":
        theta, e_end, pairs, steps, e_start = _solve_gauss_newton(theta, free, model, points, candidates, lim,
                                                                  pose_prev, params, fs, pairs)
    else:
        e_start, _ = energy_and_gradient(theta, model, pairs, lim, pose_prev, params)
        e_end = e_start
    for outer in range(params.n_outer if params.method != "gauss_newton" else 0):
        if outer:
            pairs = make_pairs(model, theta, points, candidates, params.max_pair_m, fs)
        if params.method == "least_squares":
            theta, e_end = _solve_least_squares(theta, free, model, pairs, lim, pose_prev, params)
        else:
            res = minimize(energy_and_gradient, theta, args=(model, pairs, lim, pose_prev, params), jac=True,
                           method="L-BFGS-B", bounds=bounds, options={"maxiter": params.max_iter})
            theta, e_end = res.x, float(res.fun)
    n_data = len(pairs.points) if pairs.n_data is None else pairs.n_data  # E1's pairs (E4's follow)
    diff = model.forward(theta[:N_POSE], theta[N_POSE:N_POSE + N_BETAS], theta[N_POSE + N_BETAS:]).vertices[0][
        pairs.vertex_ids[pairs.slot[:n_data]]] - pairs.points[:n_data]
    rms = float(np.sqrt(np.mean(np.sum(diff ** 2, axis=1)))) if len(diff) else float("nan")
    return RefineResult(pose=theta[:N_POSE].copy(), betas=theta[N_POSE:N_POSE + N_BETAS].copy(),
                        trans=theta[N_POSE + N_BETAS:].copy(), energy_start=e_start, energy_end=e_end,
                        rms_m=rms, n_pairs=n_data, n_accepted=steps[0], n_rejected=steps[1])
