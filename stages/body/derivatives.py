"""Exact first derivatives of an SMPL-layout body for one frame (internal to ``stages.body``).

``BodyModel.jacobian`` and ``BodyModel.normal_equations`` validate their arguments and call
:func:`skinning_terms`, then :func:`jacobian_from_terms` or :func:`normal_equations_from_terms`.

Frames and units: the model's (metres, see ``model.py``); pose columns are axis-angle
radians, 24 joints x (x, y, z), then 10 betas, then 3 translation (``Theta`` (85,)).

The maths
---------
A change of joint k's rotation component c rotates the subtree of k about the posed joint
``Gt_k`` with world angular velocity ``omega[k, c] = GR[parent k] vee(dR[k, c] R[k]^T)``.
For a skinned point ``v = sum_j w_j (GR_j v_rest + At_j)`` only the part carried by the
subtree moves: ``dv / dtheta_kc = omega[k, c] x rel_k`` with
``rel_k = s_k - W_k Gt_k``, ``s_k = sum_{j in subtree k} w_j (GR_j v_rest + At_j)`` and
``W_k = sum_{j in subtree k} w_j``. The subtree sums ``s, W`` of every row (vertex or joint)
come from one product and a pass up the tree; the pose columns are then block products
(:func:`pose_block_matrices`), and the Gauss-Newton terms need only the Gram matrix of
``rel`` (``(a x b) . (c x d) = (a . c)(b . d) - (a . d)(b . c)``), never the Jacobian itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from stages.body.names import N_BETAS, N_JOINTS, N_PARAMS, N_POSE
from stages.rotation import axis_angle_to_matrix_with_jacobian, skew

if TYPE_CHECKING:
    from stages.body.model import BodyModel

BLOCK = 6  # consecutive joints per block of pose columns (24 joints = 4 blocks)
_POSE_BLOCK_SHAPE = (N_JOINTS // BLOCK, 3, 4 * BLOCK, 3 * BLOCK)


def _pose_block_index() -> np.ndarray:
    """(24 * 3 * 4 * 3,) int: flat position in ``_POSE_BLOCK_SHAPE`` of entry (k, a, q, c)."""
    k, a, q, c = np.meshgrid(np.arange(N_JOINTS), np.arange(3), np.arange(4), np.arange(3), indexing="ij")
    i, kk = np.divmod(k, BLOCK)
    return np.ravel_multi_index((i, a, kk * 4 + q, kk * 3 + c), _POSE_BLOCK_SHAPE).ravel()


_POSE_BLOCK_INDEX = _pose_block_index()
_POSE_BLOCK_INDEX.setflags(write=False)


def pose_block_matrices(omega: np.ndarray, Gt: np.ndarray) -> np.ndarray:
    """(4, 3, 24, 18) matrices that turn subtree sums into the pose columns of a Jacobian.

    Parameters
    ----------
    omega : (24, 3, 3) float64, world angular velocity per unit of pose component (k, c, xyz)
    Gt : (24, 3) float64, posed joints, metres (before trans)

    Returns
    -------
    M : (4, 3, 24, 18) float64. Block i covers joints k = 6 i .. 6 i + 5: a row vector with
    entries (kk, q) = (s_k, W_k) (q < 3: coordinate q of s_k, q = 3: W_k) times ``M[i, a]``
    gives, at column (kk, c), ``(omega[k, c] x (s_k - W_k Gt_k))_a``. Zero off the diagonal
    blocks kk = kk'; blocks of 6 trade multiplications by zero against the count of products.
    """
    S = skew(omega)  # (k, c, a, b): S[k, c] @ x = omega[k, c] x x
    cg = omega @ skew(Gt)  # (k, c, a): omega[k, c] x Gt[k]
    Sq = np.concatenate([S.transpose(0, 2, 3, 1), -cg.transpose(0, 2, 1)[:, :, None, :]], axis=2)  # (k, a, q, c)
    M = np.zeros(_POSE_BLOCK_SHAPE)
    M.reshape(-1)[_POSE_BLOCK_INDEX] = Sq.reshape(-1)
    return M


def pose_columns(sums: np.ndarray, blocks: np.ndarray, out: np.ndarray) -> None:
    """Write the 72 pose columns of rows of subtree sums into ``out[:, :, :72]``.

    sums : (24, 4, R) float64, joint-major subtree sums (s_k, W_k) of R rows
    blocks : (4, 3, 24, 18) from :func:`pose_block_matrices`
    out : (R, 3, >= 72) float64, written in place (a buffer this module allocated)
    """
    n_rows = sums.shape[2]
    for i in range(N_JOINTS // BLOCK):
        src = sums[BLOCK * i : BLOCK * (i + 1)].reshape(4 * BLOCK, n_rows).T  # (rows, (kk, q))
        for a in range(3):
            np.matmul(src, blocks[i, a], out=out[:, a, 3 * BLOCK * i : 3 * BLOCK * (i + 1)])


@dataclass(frozen=True)
class SkinningTerms:
    """What every first derivative of one frame is built from (M chosen vertices).

    sums : (24, 4, M + 24) float64, joint-major subtree sums (s_k (3,) metres, W_k) per row;
        rows 0..M-1 the vertices, rows M.. the joints (a joint: a point at its posed
        position with weight 1 on itself)
    omega : (24, 3, 3) float64, rad per rad, (k, c, xyz)
    Gt : (24, 3) float64, posed joints before trans, metres
    trans : (3,) float64, metres
    shape_cols : (M, 3, 10) float64, d vertex / d betas, metres per unit
    dJp : (24, 3, 10) float64, d posed joint / d betas
    pose_extra : (M, 3, 69) float64 or None, the pose correctives' part of the pose columns
        of joints 1..23 (None when the model has no posedirs)
    """

    sums: np.ndarray
    omega: np.ndarray
    Gt: np.ndarray
    trans: np.ndarray
    shape_cols: np.ndarray
    dJp: np.ndarray
    pose_extra: np.ndarray | None

    @property
    def n_vertices(self) -> int:
        return self.sums.shape[2] - N_JOINTS

    @property
    def vertex_positions(self) -> np.ndarray:
        """(M, 3) posed vertices, world frame: the root's subtree sum is the whole skinned vertex."""
        return self.sums[0, :3, : self.n_vertices].T + self.trans

    @property
    def joint_positions(self) -> np.ndarray:
        """(24, 3) posed joints, world frame."""
        return self.Gt + self.trans


def skinning_terms(model: "BodyModel", pose: np.ndarray, betas: np.ndarray, trans: np.ndarray,
                   ids: np.ndarray) -> SkinningTerms:
    """Shared terms of one frame's derivatives at vertices ``ids``.

    Parameters
    ----------
    model : BodyModel
    pose : (72,) float64 radians; betas : (10,) float64; trans : (3,) float64 metres
    ids : (M,) int64 vertex indices, checked by the caller
    """
    m = len(ids)
    p = model.parents
    r = pose.reshape(N_JOINTS, 3)
    R, dR = axis_angle_to_matrix_with_jacobian(r)  # (24,3,3), (24,3,3,3)
    J = model._J_template + model._J_shapedirs @ betas  # (24,3) rest joints
    sd = np.take(model.shapedirs, ids, axis=0)  # (M,3,10)
    v = np.take(model.v_template, ids, axis=0) + (sd.reshape(3 * m, N_BETAS) @ betas).reshape(m, 3)  # shaped rest
    pdir = None
    if model._has_posedirs:
        pdir = np.take(model.posedirs, ids, axis=0).reshape(m, 3, N_JOINTS - 1, 9)
        v = v + np.einsum("mcjk,jk->mc", pdir, (R[1:] - np.eye(3)).reshape(N_JOINTS - 1, 9))
    G = model._chain(R[None], J[None])[0]
    GR, Gt = G[:, :3, :3], G[:, :3, 3]
    At = Gt - np.einsum("jik,jk->ji", GR, J)  # (24,3) translations of the skinning transforms
    wT = np.take(model._weights_T, ids, axis=1)  # (24,M)

    GRp = np.concatenate([np.eye(3)[None], GR[p[1:]]])  # (24,3,3) parent rotations
    Wloc = dR @ np.swapaxes(R, -1, -2)[:, None]  # (24,3,3,3) skew matrices
    omega_local = np.stack([Wloc[..., 2, 1], Wloc[..., 0, 2], Wloc[..., 1, 0]], -1)  # (24,3c,3)
    omega = np.einsum("kab,kcb->kca", GRp, omega_local)

    n_rows = m + N_JOINTS
    sums = np.empty((N_JOINTS, 4, n_rows))
    Gh = np.zeros((N_JOINTS, 4, 4))  # (j, q, c of [v, 1]): Gh[j, :3] @ [v, 1] = GR_j v + At_j
    Gh[:, :3, :3] = GR
    Gh[:, :3, 3] = At
    vh = np.ones((4, m))
    vh[:3] = v.T
    np.matmul(Gh.reshape(4 * N_JOINTS, 4), vh, out=sums.reshape(4 * N_JOINTS, n_rows)[:, :m])
    sums[:, :3, :m] *= wT[:, None, :]
    sums[:, 3, :m] = np.take(model._W_closure_T, ids, axis=1)
    sums[:, :, m:] = 0.0
    k = np.arange(N_JOINTS)
    sums[k, :3, m + k] = Gt
    sums[:, 3, m:] = model._subtree.T
    for j in range(N_JOINTS - 1, 0, -1):  # children after parents: leaves first
        sums[p[j], :3] += sums[j, :3]

    Rb = (wT.T @ GR.reshape(N_JOINTS, 9)).reshape(m, 3, 3)  # blended rotations
    pose_extra = None
    if pdir is not None:
        dfeat = dR[1:].reshape(N_JOINTS - 1, 3, 9)  # d feature of joint k / d r_kc
        dvp = np.einsum("mcjk,jdk->mcjd", pdir, dfeat)  # (M,3,23,3)
        pose_extra = np.einsum("mab,mbjd->majd", Rb, dvp).reshape(m, 3, N_POSE - 3)

    # Shape: rest joints and vertices move; posed joint j follows the chain,
    # dJp_j = sum over i in {j and its ancestors} of GR[parent i] (JS_i - JS_parent(i)).
    JS = model._J_shapedirs  # (24,3,10)
    dJS = JS.copy()
    dJS[1:] -= JS[p[1:]]
    dJp = (model._subtree @ (GRp @ dJS).reshape(N_JOINTS, 3 * N_BETAS)).reshape(N_JOINTS, 3, N_BETAS)
    C = dJp - GR @ JS  # (24,3,10)
    shape_cols = (wT.T @ C.reshape(N_JOINTS, 3 * N_BETAS)).reshape(m, 3, N_BETAS)
    shape_cols += Rb @ sd
    return SkinningTerms(sums=sums, omega=omega, Gt=Gt, trans=np.array(trans, dtype=np.float64),
                         shape_cols=shape_cols, dJp=dJp, pose_extra=pose_extra)


def jacobian_from_terms(terms: SkinningTerms) -> tuple[np.ndarray, np.ndarray]:
    """d vertex / d Theta (M, 3, 85) and d joint / d Theta (24, 3, 85), float64.

    The two are views of one buffer (disjoint rows).
    """
    m = terms.n_vertices
    out = np.empty((m + N_JOINTS, 3, N_PARAMS))
    pose_columns(terms.sums, pose_block_matrices(terms.omega, terms.Gt), out)
    Jv, Jj = out[:m], out[m:]
    if terms.pose_extra is not None:
        Jv[:, :, 3:N_POSE] += terms.pose_extra
    Jv[:, :, N_POSE:N_POSE + N_BETAS] = terms.shape_cols
    Jj[:, :, N_POSE:N_POSE + N_BETAS] = terms.dJp
    out[:, :, N_POSE + N_BETAS:] = np.eye(3)
    return Jv, Jj


@dataclass(frozen=True)
class NormalEquations:
    """Gauss-Newton terms of one frame's weighted point-to-target energy, exact.

    E = sum_i r_i^T H_i r_i + sum_j u_j |q_j - p_j|^2 with r_i = v_i - t_i (chosen vertices,
    ``H_i = h_i I + g_i n_i n_i^T``) and q_j the posed joints (targets p_j, weights u_j).
    The Gauss-Newton step minimising E to first order in the parameters is
    ``-solve(JtHJ, JtHr)``; the gradient of E is ``2 JtHr``.

    JtHJ : (85, 85) float64, sum_i J_i^T H_i J_i + joint terms (symmetric, PSD)
    JtHr : (85,) float64, sum_i J_i^T H_i r_i + joint terms
    energy : float, E (metres^2 times the weights' units)
    vertex_positions : (M, 3) float64, the chosen posed vertices (world frame)
    joint_positions : (24, 3) float64, posed joints
    """

    JtHJ: np.ndarray
    JtHr: np.ndarray
    energy: float
    vertex_positions: np.ndarray
    joint_positions: np.ndarray


def _cross_moments(M: np.ndarray) -> np.ndarray:
    """(..., 3) vector of sum_n a_n x b_n from M (..., 3, 3) = sum_n a_n b_n^T (a index first)."""
    return np.stack([M[..., 1, 2] - M[..., 2, 1], M[..., 2, 0] - M[..., 0, 2], M[..., 0, 1] - M[..., 1, 0]], -1)


def _dense_terms(Jf: np.ndarray, r: np.ndarray, h: np.ndarray, nu: np.ndarray | None,
                 g: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, float]:
    """(85, 85), (85,), energy of rows Jf (K, 3, 85) with residuals r (K, 3), H = h I + g nu nu^T."""
    Jh = Jf * h[:, None, None]
    A = Jh.reshape(-1, N_PARAMS).T @ Jf.reshape(-1, N_PARAMS)
    b = Jh.reshape(-1, N_PARAMS).T @ r.ravel()
    e = float(np.sum(h * np.sum(r * r, axis=1)))
    if nu is not None:
        q = np.einsum("ka,kap->kp", nu, Jf)  # (K, 85) rows nu^T J
        d = np.sum(nu * r, axis=1)
        A += (q * g[:, None]).T @ q
        b += q.T @ (g * d)
        e += float(np.sum(g * d * d))
    return A, b, e


def normal_equations_from_terms(terms: SkinningTerms, targets: np.ndarray, weights: np.ndarray,
                                normals: np.ndarray | None = None, normal_weights: np.ndarray | None = None,
                                joint_targets: np.ndarray | None = None,
                                joint_weights: np.ndarray | None = None) -> NormalEquations:
    """Normal equations without forming the (M, 3, 85) Jacobian (arguments checked by the caller).

    Parameters
    ----------
    terms : from :func:`skinning_terms`
    targets : (M, 3) float64, metres, world frame; weights : (M,) float64 >= 0 (h_i)
    normals : (M, 3) float64 unit vectors or None; normal_weights : (M,) float64 >= 0 (g_i) or None
    joint_targets : (24, 3) float64 or None; joint_weights : (24,) float64 >= 0 (u_j), zero rows
        (their targets may be NaN) are ignored

    Notes
    -----
    Vertex rows: with rel_nk = s_k - W_k Gt_k (3,) of vertex n, the pose columns are
    omega_kc x rel_nk, so sum_n h_n over pose x pose products is
    ``omega_kc^T (tr(G_kk') I - G_kk'^T) omega_k'e`` with the Gram blocks
    ``G_kk' = sum_n h_n rel_nk rel_nk'^T``; pose x shape, pose x trans and the right-hand
    side are moments ``sum_n h_n rel_nk x (.)``. Cost O(M 72^2 / 2) against
    O(M 3 85^2 / 2) for forming J^T J. The normal term g n n^T adds one row per vertex.
    With pose correctives (posedirs) the Jacobian is formed and multiplied out instead.
    """
    m = terms.n_vertices
    v = terms.vertex_positions
    r = v - targets
    h = weights
    use_normals = normals is not None and normal_weights is not None and np.any(normal_weights)
    nu = normals if use_normals else None
    g = normal_weights if use_normals else None
    if terms.pose_extra is not None:
        Jv, _ = jacobian_from_terms(terms)
        A, b, e = _dense_terms(Jv, r, h, nu, g)
    else:
        omega, S, Gt = terms.omega, terms.shape_cols, terms.Gt
        rel = terms.sums[:, :3, :m] - terms.sums[:, 3:4, :m] * Gt[:, :, None]  # (24, 3, M) = s - W Gt
        relF = rel.reshape(N_POSE, m)
        hrel = relF * h
        S30 = S.reshape(m, 3 * N_BETAS)
        rho = r * h[:, None]
        G = (hrel @ relF.T).reshape(N_JOINTS, 3, N_JOINTS, 3)  # (k, b, k', b'): sum h rel_kb rel_k'b'
        tr = G[:, 0, :, 0] + G[:, 1, :, 1] + G[:, 2, :, 2]
        Q = np.kron(tr, np.eye(3)) - G.transpose(0, 3, 2, 1).reshape(N_POSE, N_POSE)
        Om = np.zeros((N_JOINTS, 3, N_JOINTS, 3))  # block diagonal, Om[(k, c), (k, b)] = omega[k, c, b]
        k = np.arange(N_JOINTS)
        Om[k, :, k, :] = omega
        Om = Om.reshape(N_POSE, N_POSE)
        X = _cross_moments((hrel @ S30).reshape(N_JOINTS, 3, 3, N_BETAS).transpose(0, 3, 1, 2))  # (k, l, 3)
        Y = _cross_moments((relF @ rho).reshape(N_JOINTS, 3, 3))  # (k, 3): sum h rel_k x r
        Rs = hrel.sum(axis=1).reshape(N_JOINTS, 3)  # (k, 3): sum h rel_k
        A = np.empty((N_PARAMS, N_PARAMS))
        P, Sh, T = slice(0, N_POSE), slice(N_POSE, N_POSE + N_BETAS), slice(N_POSE + N_BETAS, N_PARAMS)
        A[P, P] = Om @ Q @ Om.T
        A[P, Sh] = np.einsum("kca,kla->kcl", omega, X).reshape(N_POSE, N_BETAS)
        A[P, T] = (omega @ skew(Rs)).reshape(N_POSE, 3)  # omega_kc x Rs_k
        A[Sh, Sh] = np.einsum("alam->lm", ((S30 * h[:, None]).T @ S30).reshape(3, N_BETAS, 3, N_BETAS))
        A[Sh, T] = (h @ S30).reshape(3, N_BETAS).T
        A[T, T] = np.sum(h) * np.eye(3)
        A[Sh, P] = A[P, Sh].T
        A[T, P] = A[P, T].T
        A[T, Sh] = A[Sh, T].T
        b = np.concatenate([np.einsum("kca,ka->kc", omega, Y).ravel(),
                            rho.reshape(-1) @ S.reshape(3 * m, N_BETAS), rho.sum(0)])
        e = float(np.sum(rho * r))
        if nu is not None:
            # rows q_n = nu_n^T J_n, joint-major: pose part nu_n . (omega_kc x rel_nk)
            Sk = skew(omega).reshape(N_JOINTS, 9, 3)  # (k, (c, a), b)
            Prot = np.matmul(Sk, rel).reshape(N_JOINTS, 3, 3, m)  # (k, c, a, M): (omega_kc x rel_k)_a
            nT = nu.T
            qT = np.empty((N_PARAMS, m))
            qp = qT[:N_POSE].reshape(N_JOINTS, 3, m)
            np.multiply(Prot[:, :, 0], nT[0], out=qp)
            qp += Prot[:, :, 1] * nT[1]
            qp += Prot[:, :, 2] * nT[2]
            qT[N_POSE:N_POSE + N_BETAS] = np.einsum("na,nal->ln", nu, S)
            qT[N_POSE + N_BETAS:] = nT
            d = np.sum(nu * r, axis=1)
            A += (qT * g) @ qT.T
            b += qT @ (g * d)
            e += float(np.sum(g * d * d))
    if joint_targets is not None and joint_weights is not None and np.any(joint_weights):
        out = np.empty((N_JOINTS, 3, N_PARAMS))
        pose_columns(terms.sums[:, :, m:], pose_block_matrices(terms.omega, terms.Gt), out)
        out[:, :, N_POSE:N_POSE + N_BETAS] = terms.dJp
        out[:, :, N_POSE + N_BETAS:] = np.eye(3)
        used = joint_weights > 0
        rj = terms.joint_positions[used] - joint_targets[used]
        Aj, bj, ej = _dense_terms(out[used], rj, joint_weights[used], None, None)
        A, b, e = A + Aj, b + bj, e + ej
    return NormalEquations(JtHJ=0.5 * (A + A.T), JtHr=b, energy=e, vertex_positions=v,
                           joint_positions=terms.joint_positions)
