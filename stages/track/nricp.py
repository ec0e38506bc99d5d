"""Optimal-step non-rigid ICP (Amberg, Romdhani and Vetter 2007; paper, section 3.3).

Every source vertex v_i has an affine transform X_i (4 x 3): v_i' = [v_i, 1] X_i. For a
stiffness alpha and a landmark weight beta, X minimises

    || W (D X - U) ||^2 + alpha^2 || (M kron G) X ||^2 + beta^2 || D_L X - U_L ||^2
    + damping || X - X_prev ||^2

with each landmark row weighted by N / L (L landmarks), so that at beta = 1 the
landmarks weigh as much as all N data rows together whatever their number (the data
term anchors the source tangentially at each iteration; a handful of landmarks with the
weight of one vertex each could not move it).

with D the (N, 4N) data matrix of the source, U the current closest target points, W
the correspondence weights (0 or 1), M the (E, N) node-arc incidence matrix of the
source's edges, G = diag(1, 1, 1, gamma) and (D_L, U_L) the landmarks. ``damping`` is
a tiny Tikhonov term that keeps X where nothing constrains it (a component without a
correspondence, or a target with no valid match at all) and the system positive
definite. The (4N, 4N) normal equations (three right-hand sides) keep one sparsity
pattern for the whole run: it and the stiffness part are assembled once, each solve
only refills the 4 x 4 diagonal blocks, and qdldl's LDL^T refactorises on the ordering
and symbolic factorisation of the first solve (cholespy, which cannot reuse them, took
5x longer per factorisation here). Closest points come from a k-d tree (pykdtree) over
the target vertices.

A correspondence (v_i', u_i) counts (w_i = 1) only when u_i is closer than
``max_distance_m``, the normals at v_i' (of the deformed source) and u_i are within
``max_normal_angle_deg`` (45 in the paper), and v_i' is visible to the camera at the
origin (paper): its normal faces the camera and no face of the deformed source lies in
front of it along the camera ray (``meshops.visible_vertex_mask``). u_i is the foot of
v_i' on the tangent plane at its nearest target vertex (``point_to_plane``), except on
the target's border (``target_border``): Amberg drops those matches ("drop"), but on a
depth frame the border is the silhouette, and a source vertex past it then stays where
the stiffness leaves it (on pdance's depth pair 105 of the 109 vertices ending > 1 cm
off); the border vertex's tangent plane runs on past the silhouette ("plane" pulls only
along its normal), so the default "point" pulls such a vertex onto the border vertex
itself (depth pair: mean residual 2.76 -> 1.40 mm, true-motion error 19.7 -> 17.7 mm).

The rules (normals, visibility, border) and so the weights W are evaluated at the first
solve of each stiffness step and held for its re-solves (``reweight="step"``; "iteration"
re-evaluates them at every solve): the step's matrix is then factorised once, and each
re-solve with new closest points costs only the triangular solves and a k-d tree query
(depth pair: 0.13 against 0.25 s CPU for 15 solves, same residual). With the matrix
fixed, the re-solves are a fixed-point iteration that slides the source tangentially
only slowly; ``relax`` = 2 doubles each re-solve's increment (over-relaxation), which
reached in 15 solves (true-motion error 14.1 mm) what 25 plain ones reach (14.4 mm).

Stiffness falls geometrically from ``alpha_start`` to ``alpha_end`` over ``n_steps`` (4 x 3 solves);
beta falls linearly from ``beta_start`` to ``beta_end`` (1 to 0, as in the paper). As in
trimesh's implementation, the problem is solved in coordinates centred on the source's
centroid and scaled by its bounding-box diagonal, with edges weighted by 1 / length, so
that the weights do not depend on the subject's size or the mesh resolution. The
paper's 10 -> 0.1 is a 100 : 1 range in its own (unstated) units; in these units the
same range is 1 -> 0.01, which ends at trimesh's final stiffness (0.01) and, measured on
pdance frames (bench/nricp.py), fits better than 10 -> 0.1 (1.4 against 6.1 mm mean
residual) and than 10 -> 0.01 (13.0 against 14.1 mm vertex error). Inputs are never
modified.

Coarse to fine (``coarse_vertices`` > 0, for large sources): the whole schedule runs on a
quadric decimation of the source, its displacement is interpolated onto every source
vertex (inverse-distance weights of the 4 nearest decimated vertices) as the initial
translation of each X_i, then ``fine_steps`` x ``fine_iters`` solves at the final
stiffness refine the full source. On pdance's 7061-vertex mesh pair (bench/nricp.py)
2000 + 2 full solves took 0.80 s CPU against trimesh's 15.6 s, at a lower residual (1.07
against 1.78 mm mean). The chain's sources (1500-2000 vertices) do not need it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import fast_simplification
import numpy as np
import qdldl
import scipy.sparse as sp
from pykdtree.kdtree import KDTree

from runner.types import Mesh, Output, StageDef
from stages.incidence import face_incidence
from stages.track.meshops import (
    boundary_vertex_mask,
    check_mesh_arrays,
    unique_edges,
    vertex_normals,
    visible_vertex_mask,
)


@dataclass(frozen=True)
class NricpParams:
    """Schedule and correspondence rules (distances in metres, angles in degrees)."""

    alpha_start: float = 1.0
    alpha_end: float = 0.01
    beta_start: float = 1.0
    beta_end: float = 0.0
    n_steps: int = 4
    iters_per_step: int = 3
    gamma: float = 1.0
    max_distance_m: float = 0.1
    max_normal_angle_deg: float = 45.0
    use_visibility: bool = True
    occlusion_tol_m: float = 0.01
    target_border: str = "point"  # matches on the target's border: "point", "plane" or "drop" (Amberg)
    damping: float = 1e-4
    point_to_plane: bool = True
    tol: float = 1e-4
    reweight: str = "step"  # correspondence weights once per stiffness step ("step") or per solve
    relax: float = 2.0  # over-relaxation of the re-solves within a step (reweight="step")
    coarse_vertices: int = 0  # > 0: run the schedule on a decimation of this size first
    fine_steps: int = 1  # coarse-to-fine: steps at alpha_end on the full source afterwards
    fine_iters: int = 2

    def __post_init__(self) -> None:
        if not (self.alpha_start > 0 and self.alpha_end > 0):
            raise ValueError(f"stiffness must be > 0, got {self.alpha_start} -> {self.alpha_end}")
        if self.beta_start < 0 or self.beta_end < 0:
            raise ValueError(f"landmark weights must be >= 0, got {self.beta_start} -> {self.beta_end}")
        if self.n_steps < 1 or self.iters_per_step < 1:
            raise ValueError(f"need n_steps, iters_per_step >= 1, got {self.n_steps}, {self.iters_per_step}")
        if not 0 < self.max_normal_angle_deg <= 180:
            raise ValueError(f"max_normal_angle_deg must be in (0, 180], got {self.max_normal_angle_deg}")
        if self.target_border not in ("point", "plane", "drop"):
            raise ValueError(f"target_border must be 'point', 'plane' or 'drop', got {self.target_border!r}")
        if self.reweight not in ("step", "iteration"):
            raise ValueError(f"reweight must be 'step' or 'iteration', got {self.reweight!r}")
        if not 0 < self.relax < 2.5:
            raise ValueError(f"relax must be in (0, 2.5), got {self.relax}")
        if not (self.max_distance_m > 0 and self.damping > 0 and self.gamma > 0):
            raise ValueError(
                f"max_distance_m, damping, gamma must be > 0, got {self.max_distance_m}, {self.damping}, {self.gamma}"
            )

    def schedule(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_steps,) stiffness alphas (geometric) and landmark betas (linear)."""
        alphas = np.geomspace(self.alpha_start, self.alpha_end, self.n_steps)
        betas = np.linspace(self.beta_start, self.beta_end, self.n_steps)
        return alphas, betas


class _NormalEquations:
    """The (4N, 4N) normal matrix on a fixed sparsity pattern: stiffness plus 4 x 4 diagonal
    blocks, factorised by qdldl, whose ``update`` reuses the ordering and symbolic
    factorisation of the first call for every later matrix of the same pattern.

    Edges are weighted by 1 / length (normalised coordinates), as in trimesh's
    implementation, so that the stiffness term approximates the integral of |grad X|^2
    and the weights mean the same at any source resolution.
    """

    def __init__(self, vh: np.ndarray, edges: np.ndarray, gamma: float) -> None:
        n = len(vh)
        self.n = n
        length = np.linalg.norm(vh[edges[:, 0], :3] - vh[edges[:, 1], :3], axis=1)
        floor = np.median(length) * 1e-3 if len(length) else 1.0
        inv = 1.0 / np.maximum(length, floor)
        inc = sp.coo_matrix(
            ((np.array([[-1.0, 1.0]]) * inv[:, None]).ravel(), (np.repeat(np.arange(len(edges)), 2), edges.ravel())),
            shape=(len(edges), n),
        ).tocsr()
        stiff = sp.triu(sp.kron(inc.T @ inc, sp.diags([1.0, 1.0, 1.0, gamma**2])), format="coo")
        r = np.repeat(np.arange(n) * 4, 16) + np.tile(np.repeat(np.arange(4), 4), n)
        c = np.repeat(np.arange(n) * 4, 16) + np.tile(np.tile(np.arange(4), 4), n)
        upper = r <= c
        self.block_entry = np.flatnonzero(upper)  # which of the 16 N block entries are stored
        r, c = r[upper], c[upper]
        # the pattern: upper triangle, CSC; entries numbered 1..nnz so that none is pruned
        pattern = (abs(stiff) + sp.coo_matrix((np.ones(len(r)), (r, c)), shape=(4 * n, 4 * n))).tocsc()
        pattern.sort_indices()
        self.indptr, self.indices = pattern.indptr, pattern.indices
        self.shape = pattern.shape
        self.nnz = pattern.nnz
        lookup = sp.csc_matrix((np.arange(1.0, pattern.nnz + 1), pattern.indices, pattern.indptr), shape=pattern.shape)
        self.stiff_pos = np.asarray(lookup[stiff.row, stiff.col]).ravel().astype(np.int64) - 1
        self.stiff_val = stiff.data
        self.block_pos = np.asarray(lookup[r, c]).ravel().astype(np.int64) - 1
        self.outer = np.einsum("ni,nj->nij", vh, vh)  # (N, 4, 4)
        self._solver = None
        # the full symmetric matrix's pattern, CSR, made once as symmetric() used to make it
        # every time: each entry numbered by the upper-triangle entry it copies
        numbered = sp.csc_matrix((np.arange(1.0, self.nnz + 1), self.indices, self.indptr), shape=self.shape)
        full = (numbered + sp.triu(numbered, 1, format="csc").T).tocsr()
        self._full_indptr, self._full_indices = full.indptr, full.indices
        self._full_from = full.data.astype(np.int64) - 1

    def matrix(self, alpha: float, diag_w: np.ndarray, damping: float) -> sp.csc_matrix:
        """Upper triangle of alpha^2 S + blockdiag(diag_w_i vh_i vh_i^T + damping I), CSC."""
        data = np.zeros(self.nnz)
        data[self.stiff_pos] = alpha**2 * self.stiff_val
        blocks = diag_w[:, None, None] * self.outer + damping * np.eye(4)
        data[self.block_pos] += blocks.ravel()[self.block_entry]
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)

    def solve(self, A_upper: sp.csc_matrix, rhs: np.ndarray, refactor: bool = True) -> np.ndarray:
        """X (4N, 3) with A X = rhs, refactorising A on the kept symbolic factorisation."""
        if self._solver is None:
            self._solver = qdldl.Solver(A_upper, upper=True)
        elif refactor:
            self._solver.update(A_upper, upper=True)
        return np.stack([self._solver.solve(np.ascontiguousarray(rhs[:, k])) for k in range(rhs.shape[1])], axis=1)

    def symmetric(self, A_upper: sp.csc_matrix) -> sp.csr_matrix:
        """The full symmetric matrix whose upper triangle is given (for products A X), CSR
        on the pattern made once (an entry that is 0 stays stored: the same products)."""
        if A_upper.nnz != self.nnz:
            raise ValueError(f"A_upper has {A_upper.nnz} entries, the pattern {self.nnz}")
        return sp.csr_matrix((A_upper.data[self._full_from], self._full_indices, self._full_indptr), shape=self.shape)


def _closest_on_tangent_plane(p: np.ndarray, q: np.ndarray, nq: np.ndarray) -> np.ndarray:
    """(N, 3) foot of p on the plane through its closest target vertex q with normal nq:
    a first-order closest point on the target surface (Amberg's closest points), free of
    the bias of snapping to the target's vertices."""
    return p - np.einsum("ij,ij->i", p - q, nq)[:, None] * nq


def _normalise(src_v: np.ndarray) -> tuple[np.ndarray, float]:
    centroid = src_v.mean(axis=0)
    extent = src_v.max(axis=0) - src_v.min(axis=0)
    scale = float(np.linalg.norm(extent))
    if not scale > 0:
        raise ValueError(f"source mesh has zero extent: bounding box {extent}")
    return centroid, scale


def nricp(
    src: Mesh,
    dst: Mesh,
    landmarks: tuple[np.ndarray, np.ndarray] | None = None,
    params: NricpParams = NricpParams(),
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Deform ``src`` onto ``dst`` (both in the camera frame, metres).

    Parameters
    ----------
    src : Mesh, source (N vertices, F faces; faces give edges, normals and visibility)
    dst : Mesh, target; its vertex_normals are used when present, else computed from its
        faces (a target without faces needs vertex_normals)
    landmarks : optional ((L,) int source vertex indices, (L, 3) float target positions, metres)
    params : NricpParams

    Returns
    -------
    vertices : (N, 3) float64, deformed source, metres, camera frame
    diagnostics : dict of (I,) arrays over the I iterations run: ``residual_m`` (mean
        distance of the valid correspondences before each solve), ``n_valid``, ``alpha``,
        ``beta``; and ``final_residual_m`` (0-d, after the last solve, same rules)
    """
    sv, sf = check_mesh_arrays(src.vertices, src.faces)
    dv, df = check_mesh_arrays(dst.vertices, dst.faces)
    if len(sf) == 0:
        raise ValueError(f"source mesh needs faces for its edges, got {sf.shape}")
    if len(dv) == 0:
        raise ValueError(f"target mesh is empty: {dv.shape}")
    if dst.vertex_normals is not None:
        dn = np.asarray(dst.vertex_normals, dtype=np.float64)
    elif len(df):
        dn = vertex_normals(dv, df)
    else:
        raise ValueError("target without faces needs vertex_normals")
    lm_idx, lm_pos = _check_landmarks(landmarks, len(sv))

    n = len(sv)
    centroid, scale = _normalise(sv)
    vh = np.concatenate([(sv - centroid) / scale, np.ones((n, 1))], axis=1)  # (N, 4)
    X = np.tile(np.vstack([np.eye(3), np.zeros((1, 3))]), (n, 1))  # (4N, 3)
    alphas, betas = params.schedule()
    steps = [(a, b, params.iters_per_step) for a, b in zip(alphas, betas)]
    record = {"residual_m": [], "n_valid": [], "alpha": [], "beta": []}
    if params.coarse_vertices and n > 1.5 * params.coarse_vertices:
        # coarse to fine: the whole schedule on a decimated source, its displacement
        # interpolated onto every source vertex, then a few solves at the final stiffness
        cv, cf = _decimate(sv, sf, params.coarse_vertices)
        c_lm = None
        if len(lm_idx):
            _, near = KDTree(cv).query(sv[lm_idx], k=1)
            c_lm = (near.astype(np.int64), lm_pos)
        moved, diag = nricp(Mesh(cv, cf), Mesh(dv, df, dn), c_lm, replace(params, coarse_vertices=0))
        for k in record:
            record[k].extend(np.asarray(diag[k]).tolist())
        d, idx = KDTree(cv).query(sv, k=4)
        w = 1.0 / np.maximum(d, 1e-9)
        w /= w.sum(axis=1, keepdims=True)
        disp = np.einsum("nk,nkc->nc", w, (moved - cv)[idx.astype(np.int64)])
        X.reshape(n, 4, 3)[:, 3, :] = disp / scale
        steps = [(params.alpha_end, params.beta_end, params.fine_iters)] * params.fine_steps
    system = _NormalEquations(vh, unique_edges(sf), params.gamma)
    incidence = face_incidence(sf, n)  # the source's normals at every iteration, by one sparse product
    tree = KDTree(dv)
    border = boundary_vertex_mask(df, len(dv)) if len(df) else np.zeros(len(dv), bool)
    cos_max = np.cos(np.deg2rad(params.max_normal_angle_deg))
    lm_target = (lm_pos - centroid) / scale

    def correspondences(X, w=None):
        """(ok (N,) bool, w (N,) float, j (N,) target vertex, dist (N,) metres, cur (N, 3)):
        the rules are evaluated unless the weights ``w`` are given (then only j, dist)."""
        cur = np.einsum("ni,nij->nj", vh, X.reshape(n, 4, 3)) * scale + centroid
        dist, j = tree.query(cur, k=1)
        j = j.astype(np.int64)
        if w is None:
            nrm = vertex_normals(cur, sf, incidence=incidence)
            ok = dist < params.max_distance_m
            ok &= np.einsum("ij,ij->i", nrm, dn[j]) >= cos_max
            if params.use_visibility:
                ok &= visible_vertex_mask(cur, sf, nrm, occlusion_tol_m=params.occlusion_tol_m)
            if params.target_border == "drop":
                ok &= ~border[j]
            w = ok.astype(np.float64)
        return w > 0, w, j, dist, cur

    for alpha, beta, iters in steps:
        for it in range(iters):
            reweigh = it == 0 or params.reweight == "iteration"
            ok, w, j, dist, cur = correspondences(X, None if reweigh else w)
            record["residual_m"].append(float(dist[ok].mean()) if ok.any() else np.nan)
            record["n_valid"].append(int(ok.sum()))
            record["alpha"].append(alpha)
            record["beta"].append(beta)
            foot = _closest_on_tangent_plane(cur, dv[j], dn[j]) if params.point_to_plane else dv[j]
            if params.target_border == "point":
                # a border vertex's tangent plane runs on past the border: pull to the vertex
                foot = np.where(border[j, None], dv[j], foot)
            target = (foot - centroid) / scale
            rhs = (w[:, None, None] * vh[:, :, None] * target[:, None, :]).copy()  # (N, 4, 3)
            diag_w = w.copy()
            if len(lm_idx) and beta > 0:
                w_lm = beta**2 * n / len(lm_idx)  # at beta = 1 landmarks weigh as much as all data rows
                np.add.at(diag_w, lm_idx, w_lm)
                np.add.at(rhs, lm_idx, w_lm * vh[lm_idx, :, None] * lm_target[:, None, :])
            if not diag_w.any():
                break  # nothing pulls: X stays (the damping term alone would keep it)
            rhs += params.damping * X.reshape(n, 4, 3)
            if reweigh:  # same weights, same matrix: the factorisation is reused
                A = system.matrix(alpha, diag_w, params.damping)
                A_full = system.symmetric(A)
            # solve for the increment, A dX = B - A X: better conditioned than A X = B
            dX = system.solve(A, rhs.reshape(4 * n, 3) - A_full @ X, refactor=reweigh)
            X_new = X + (1.0 if reweigh else params.relax) * dX
            change = np.linalg.norm(X_new - X) / np.sqrt(n)
            X = X_new
            if change < params.tol:
                break
    ok, _, _, dist, _ = correspondences(X)
    vertices = np.einsum("ni,nij->nj", vh, X.reshape(n, 4, 3)) * scale + centroid
    diagnostics = {k: np.asarray(v) for k, v in record.items()}
    diagnostics["final_residual_m"] = np.asarray(float(dist[ok].mean()) if ok.any() else np.nan)
    return vertices, diagnostics


def _decimate(v: np.ndarray, f: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """About ``n_vertices`` vertices by quadric decimation (vertices in no face dropped)."""
    dv, df = fast_simplification.simplify(np.asarray(v, np.float32), np.asarray(f, np.int32),
                                          target_reduction=1.0 - n_vertices / len(v))
    used, inverse = np.unique(np.asarray(df, np.int64), return_inverse=True)
    return np.asarray(dv, np.float64)[used], inverse.reshape(-1, 3)


def _check_landmarks(landmarks, n: int) -> tuple[np.ndarray, np.ndarray]:
    if landmarks is None:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    idx, pos = landmarks
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    pos = np.asarray(pos, dtype=np.float64)
    if pos.shape != (len(idx), 3):
        raise ValueError(f"landmark positions must be ({len(idx)}, 3), got {pos.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= n):
        raise ValueError(f"landmark indices must be in [0, {n}), got min {idx.min()}, max {idx.max()}")
    return idx, pos


def sihks_landmarks(
    src_pts: np.ndarray,
    src_desc: np.ndarray,
    dst_pts: np.ndarray,
    dst_desc: np.ndarray,
    radius: float,
    *,
    dst_valid: np.ndarray | None = None,
    k: int = 32,
) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks from SIHKS matches searched only within a small spatial neighbourhood.

    SIHKS cannot tell symmetric body parts apart (paper, section 4), so each source point
    is matched to the target point of most similar descriptor (Euclidean) among the ``k``
    target points nearest to its own position and closer than ``radius``.

    Parameters
    ----------
    src_pts : (L, 3) float, metres, camera frame: the landmark candidates (e.g. M_t's
        vertices near the joints)
    src_desc : (L, D) float, their SIHKS
    dst_pts : (P, 3) float, metres, camera frame (e.g. M_t+1's vertices)
    dst_desc : (P, D) float
    radius : float, metres
    dst_valid : optional (P,) bool, target points allowed (e.g. sihks' ``valid``)
    k : int, candidates examined per source point

    Returns
    -------
    src_index : (L',) int64, rows of src_pts that found a match
    dst_index : (L',) int64, the matched rows of dst_pts
    """
    sp_ = np.asarray(src_pts, dtype=np.float64).reshape(-1, 3)
    dp = np.asarray(dst_pts, dtype=np.float64).reshape(-1, 3)
    sd, dd = np.asarray(src_desc, dtype=np.float64), np.asarray(dst_desc, dtype=np.float64)
    if sd.shape[0] != len(sp_) or dd.shape[0] != len(dp) or sd.shape[1:] != dd.shape[1:]:
        raise ValueError(f"descriptors {sd.shape}, {dd.shape} do not fit points {sp_.shape}, {dp.shape}")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    allowed = np.flatnonzero(np.ones(len(dp), bool) if dst_valid is None else np.asarray(dst_valid, bool))
    empty = np.zeros(0, np.int64)
    if len(sp_) == 0 or len(allowed) == 0:
        return empty, empty
    k = min(k, len(allowed))
    dist, nn = KDTree(dp[allowed]).query(sp_, k=k, distance_upper_bound=radius)
    dist, nn = dist.reshape(len(sp_), k), nn.reshape(len(sp_), k).astype(np.int64)
    found = np.isfinite(dist)
    cand = allowed[np.where(found, nn, 0)]
    cost = np.where(found, np.linalg.norm(dd[cand] - sd[:, None, :], axis=2), np.inf)
    best = np.argmin(cost, axis=1)
    ok = np.isfinite(cost[np.arange(len(sp_)), best])
    return np.flatnonzero(ok).astype(np.int64), cand[np.arange(len(sp_)), best][ok]



@dataclass(frozen=True)
class AlignParams:
    """Frame-to-frame alignment M_t-1 -> M'_t-1 (paper, section 4): NRICP of the previous
    subsampled cloud onto the current full cloud, with SIHKS landmarks from
    ``n_landmarks`` evenly spaced source vertices matched within ``landmark_radius_m``.

    ``landmark_weight`` is beta at the first step (falling linearly to 0): 1 gives the
    landmarks the weight of all data rows together. Measured on synthetic clothed depth
    sequences with known motion (docs/tracking.md), SIHKS matches of noisy depth clouds
    are too often wrong for that: the flow was 11.7 mm off at beta 1, 6.6 mm at 0.1 and
    without landmarks (true motion 7.8 mm per frame)."""

    n_landmarks: int = 64
    landmark_radius_m: float = 0.08
    n_steps: int = 4
    iters_per_step: int = 2
    max_distance_m: float = 0.1
    alpha_start: float = 1.0
    alpha_end: float = 0.01
    point_to_plane: bool = True
    landmark_weight: float = 0.1


def run_align(params: AlignParams, *, mesh: Mesh, mesh_sub: Mesh, sihks: dict,
              mesh_sub_prev: Mesh | None, sihks_prev: dict | None) -> dict:
    """Runner entry point (chain scope): ``mesh_sub_prev``/``sihks_prev`` wired ``@prev``.

    Output ``aligned`` (None at the first frame): arrays ``vertices`` (N, 3) float32, the
    previous subsampled cloud moved onto the current frame (metres, camera frame),
    ``landmark_src`` / ``landmark_dst`` (L,) int64 (rows of mesh_sub_prev / mesh_sub),
    ``residual_m`` and ``n_valid`` per NRICP iteration.
    """
    if mesh_sub_prev is None or sihks_prev is None or len(mesh_sub_prev.faces) == 0 or len(mesh.vertices) == 0:
        return {"aligned": None}
    src_valid = np.flatnonzero(np.asarray(sihks_prev["valid"], bool))
    cand = src_valid[np.linspace(0, len(src_valid) - 1, min(params.n_landmarks, len(src_valid))).astype(np.int64)]
    si, di = sihks_landmarks(mesh_sub_prev.vertices[cand], sihks_prev["sihks"][cand], mesh_sub.vertices,
                             sihks["sihks"], params.landmark_radius_m, dst_valid=sihks["valid"])
    src_idx, dst_idx = cand[si], di
    nparams = NricpParams(n_steps=params.n_steps, iters_per_step=params.iters_per_step,
                          max_distance_m=params.max_distance_m, alpha_start=params.alpha_start,
                          alpha_end=params.alpha_end, point_to_plane=params.point_to_plane,
                          beta_start=params.landmark_weight)
    landmarks = (src_idx, np.asarray(mesh_sub.vertices, np.float64)[dst_idx]) if len(src_idx) else None
    moved, diag = nricp(mesh_sub_prev, mesh, landmarks, nparams)
    return {"aligned": {
        "vertices": moved.astype(np.float32), "landmark_src": src_idx, "landmark_dst": dst_idx,
        "residual_m": diag["residual_m"], "n_valid": diag["n_valid"],
    }}


STAGE = StageDef(
    name="align", fn=run_align, scope="frame",
    inputs=("mesh", "mesh_sub", "sihks", "mesh_sub_prev", "sihks_prev"),
    outputs={"aligned": Output("arrays", optional=True)},
    params=AlignParams, libraries=("numpy", "scipy", "qdldl", "pykdtree", "open3d"),
    doc="previous frame's subsampled cloud non-rigidly aligned onto the current cloud (SIHKS landmarks)",
)
