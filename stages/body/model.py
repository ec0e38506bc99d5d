"""SMPL-layout body model: shape blend, forward kinematics, linear blend skinning, exact Jacobians.

Frames and units
----------------
The model lives in its own canonical frame: metres, right-handed, Y up, X towards the
subject's left, Z towards the subject's front (SMPL's convention). Pose is axis-angle in
radians, 24 joints in SMPL order (root first), each rotation relative to its parent and
expressed in axes parallel to the canonical frame at rest (SMPL's convention). ``trans``
is added after skinning. The root rotation and ``trans`` together are
``T_world_from_model``: pipeline stages use them to place the body in the camera frame.

Parameters of one frame, ``Theta`` (85,): pose (72,), betas (10,), trans (3,); Jacobian
columns follow this order.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
import scipy.sparse

from stages.body.names import N_BETAS, N_JOINTS, N_PARAMS, N_POSE, SMPL_JOINTS
from stages.rotation import axis_angle_to_matrix, axis_angle_to_matrix_with_jacobian, skew


@dataclass(frozen=True)
class BodyOutput:
    """A batch of posed bodies.

    vertices : (B, N, 3) float64, metres, world frame (model frame moved by pose and trans)
    joints : (B, 24, 3) float64, posed joint positions, same frame
    T_world_from_rest : (B, 24, 4, 4) float64, per-joint skinning transforms taking a
        rest-pose point (after the shape and pose blend shapes) to the world frame
    """

    vertices: np.ndarray
    joints: np.ndarray
    T_world_from_rest: np.ndarray


@dataclass(frozen=True)
class BodyJacobian:
    """Exact derivatives of one posed body, columns 72 pose, 10 shape, 3 translation.

    vertices : (M, 3, 85) float64, d vertex / d Theta for the chosen vertices, metres per unit
    joints : (24, 3, 85) float64, d joint / d Theta
    vertex_positions : (M, 3) float64, the chosen posed vertices (world frame)
    joint_positions : (24, 3) float64, posed joints
    """

    vertices: np.ndarray
    joints: np.ndarray
    vertex_positions: np.ndarray
    joint_positions: np.ndarray


_BLOCK = 6  # consecutive joints per block of pose columns in the Jacobian (24 joints = 4 blocks)


def _pose_block_matrices(omega: np.ndarray, Gt: np.ndarray) -> np.ndarray:
    """(4, 3, 24, 18) matrices that turn subtree sums into the pose columns of a Jacobian.

    omega : (24, 3, 3) world angular velocity of joint k's subtree per unit of its pose
        component c (k, c, xyz), rad per rad; Gt : (24, 3) posed joints, metres (before trans).

    A row of the Jacobian's left factor holds, per joint k, ``(s_k, W_k)``: s_k (3,) the
    skinned point summed over the subtree of k with its skinning weights, W_k the summed
    weight. Block i covers joints k = 6 i .. 6 i + 5; ``[s | W]`` (row (kk, q), q < 3 the
    coordinate of s, q = 3 W) times ``M[i, a]`` (column (kk, c)) is
    ``(omega[k, c] x (s_k - W_k Gt_k))_a``, the derivative of coordinate a along pose
    component (k, c); the matrix is zero off its diagonal blocks kk = kk' (a joint's
    columns read only that joint's sums). Blocks of 6 trade wasted multiplications by
    zero against the count of matrix products.
    """
    S = skew(omega)  # (k, c, a, b): S[k, c] @ x = omega[k, c] x x
    cg = np.cross(omega, Gt[:, None, :])  # (k, c, a): omega[k, c] x Gt[k]
    Sq = np.concatenate([S.transpose(0, 2, 3, 1), -cg.transpose(0, 2, 1)[:, :, None, :]], axis=2)  # (k, a, q, c)
    M = np.zeros(_POSE_BLOCK_SHAPE)
    M.reshape(-1)[_POSE_BLOCK_INDEX] = Sq.reshape(-1)
    return M


def _pose_block_index() -> np.ndarray:
    """(24 * 3 * 4 * 3,) int: flat position in ``_POSE_BLOCK_SHAPE`` of entry (k, a, q, c)."""
    k, a, q, c = np.meshgrid(np.arange(N_JOINTS), np.arange(3), np.arange(4), np.arange(3), indexing="ij")
    i, kk = np.divmod(k, _BLOCK)
    return np.ravel_multi_index((i, a, kk * 4 + q, kk * 3 + c), _POSE_BLOCK_SHAPE).ravel()


_POSE_BLOCK_SHAPE = (N_JOINTS // _BLOCK, 3, 4 * _BLOCK, 3 * _BLOCK)
_POSE_BLOCK_INDEX = _pose_block_index()
_POSE_BLOCK_INDEX.setflags(write=False)


def _as_batch(a, width: int, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != width:
        raise ValueError(f"{name} must be ({width},) or (B, {width}), got shape {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class BodyModel:
    """SMPL-layout body model (arrays fixed at construction; every call depends only on its arguments).

    Attributes
    ----------
    v_template : (N, 3) float64, metres, model frame, rest pose
    shapedirs : (N, 3, 10) float64, metres per unit beta
    posedirs : (N, 3, 207) float64, metres per unit of (R_j - I) for joints 1..23
    J_regressor : (24, N) float64, rows sum to 1
    weights : (N, 24) float64, skinning weights, rows sum to 1
    parents : (24,) int64, -1 for the root
    faces : (F, 3) int32
    joint_names : tuple of 24 str
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray
    joint_names: tuple[str, ...] = SMPL_JOINTS
    # Derived at construction (read-only):
    _J_template: np.ndarray = field(init=False, repr=False)
    _J_shapedirs: np.ndarray = field(init=False, repr=False)
    _subtree: np.ndarray = field(init=False, repr=False)
    _weights_T: np.ndarray = field(init=False, repr=False)
    _W_closure_T: np.ndarray = field(init=False, repr=False)
    _weights_csr: object = field(init=False, repr=False)
    _levels: tuple = field(init=False, repr=False)
    _has_posedirs: bool = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = self.v_template.shape[0]
        checks = {
            "v_template": (self.v_template, (n, 3)),
            "shapedirs": (self.shapedirs, (n, 3, N_BETAS)),
            "posedirs": (self.posedirs, (n, 3, 9 * (N_JOINTS - 1))),
            "J_regressor": (self.J_regressor, (N_JOINTS, n)),
            "weights": (self.weights, (n, N_JOINTS)),
            "parents": (self.parents, (N_JOINTS,)),
        }
        for name, (a, shape) in checks.items():
            if a.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be (F, 3), got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ValueError(f"faces index out of range [0, {n}): {self.faces.min()}..{self.faces.max()}")
        p = self.parents
        if p[0] != -1 or np.any(p[1:] < 0) or np.any(p[1:] >= np.arange(1, N_JOINTS)):
            raise ValueError(f"parents must have the root first and each parent before its child, got {p.tolist()}")
        if len(self.joint_names) != N_JOINTS:
            raise ValueError(f"joint_names must name 24 joints, got {len(self.joint_names)}")
        subtree = np.eye(N_JOINTS, dtype=bool)  # subtree[j, k]: j is k or a descendant of k
        for j in range(1, N_JOINTS):
            subtree[j] |= subtree[p[j]]
        derived = {
            "_J_template": self.J_regressor @ self.v_template,
            "_J_shapedirs": np.einsum("jn,nck->jck", self.J_regressor, self.shapedirs),
            "_subtree": subtree,
            # (24, N) joint-major copies for the Jacobian: the weights, and W[k, n] = the weight
            # of vertex n summed over the subtree of joint k
            "_weights_T": np.ascontiguousarray(self.weights.T),
            "_W_closure_T": np.ascontiguousarray((self.weights @ subtree.astype(np.float64)).T),
        }
        for name, a in derived.items():
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "_has_posedirs", bool(np.any(self.posedirs)))
        object.__setattr__(self, "_weights_csr", scipy.sparse.csr_matrix(self.weights))
        depth = np.zeros(N_JOINTS, dtype=np.int64)
        for j in range(1, N_JOINTS):
            depth[j] = depth[p[j]] + 1
        # joints grouped by depth in the tree: the chain is one batched step per level
        object.__setattr__(self, "_levels", tuple(np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "BodyModel":
        """Build from SMPL-layout arrays (an ``.npz`` dict or an unpickled SMPL file).

        Parameters
        ----------
        arrays : mapping with v_template (N,3), shapedirs (N,3,B), posedirs (N,3,207),
            J_regressor (24,N) (dense or scipy sparse), weights (N,24), kintree_table (2,24)
            (or ``parents`` (24,)), f (F,3). ``shapedirs`` with B > 10 keeps the first 10
            directions; B < 10 is padded with zero directions. ``posedirs`` may be absent (zeros).
            Optional ``joint_names`` (24,) str.
        """
        missing = [k for k in ("v_template", "shapedirs", "J_regressor", "weights", "f") if k not in arrays]
        if "kintree_table" not in arrays and "parents" not in arrays:
            missing.append("kintree_table")
        if missing:
            raise ValueError(f"SMPL-layout arrays lack {missing}; got keys {sorted(arrays)}")
        v = np.array(arrays["v_template"], dtype=np.float64)
        n = v.shape[0]
        sd = np.asarray(arrays["shapedirs"], dtype=np.float64)
        if sd.ndim != 3 or sd.shape[:2] != (n, 3):
            raise ValueError(f"shapedirs must be ({n}, 3, B), got {sd.shape}")
        if sd.shape[2] >= N_BETAS:
            sd = sd[:, :, :N_BETAS].copy()
        else:
            sd = np.concatenate([sd, np.zeros((n, 3, N_BETAS - sd.shape[2]))], axis=2)
        pd = arrays.get("posedirs")
        pd = np.zeros((n, 3, 207)) if pd is None else np.array(pd, dtype=np.float64)
        jr = arrays["J_regressor"]
        jr = np.array(jr.toarray() if hasattr(jr, "toarray") else jr, dtype=np.float64)
        if "kintree_table" in arrays:
            kt = np.asarray(arrays["kintree_table"]).astype(np.int64)
            if kt.shape != (2, N_JOINTS):
                raise ValueError(f"kintree_table must be (2, 24), got {kt.shape}")
            parents = kt[0].copy()
            parents[0] = -1  # SMPL stores 2**32 - 1 for the root
        else:
            parents = np.asarray(arrays["parents"]).astype(np.int64)
        names = SMPL_JOINTS
        if "joint_names" in arrays:
            names = tuple(str(s) for s in np.asarray(arrays["joint_names"]).tolist())
        model = cls(
            v_template=v,
            shapedirs=sd,
            posedirs=pd,
            J_regressor=jr,
            weights=np.array(arrays["weights"], dtype=np.float64),
            parents=parents,
            faces=np.asarray(arrays["f"]).astype(np.int32),
            joint_names=names,
        )
        for a in (model.v_template, model.shapedirs, model.posedirs, model.J_regressor, model.weights,
                  model.parents, model.faces):
            a.setflags(write=False)
        return model

    @classmethod
    def load(cls, path: str | Path) -> "BodyModel":
        """Load an SMPL-layout ``.npz`` or an official chumpy ``.pkl`` (restricted unpickler)."""
        from stages.body.smpl_io import load_smpl_arrays

        return cls.from_arrays(load_smpl_arrays(path))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The SMPL-layout dict (``kintree_table`` row 0 root = -1), as ``from_arrays`` reads it."""
        kt = np.stack([self.parents, np.arange(N_JOINTS)]).astype(np.int64)
        return {
            "v_template": np.array(self.v_template), "shapedirs": np.array(self.shapedirs),
            "posedirs": np.array(self.posedirs), "J_regressor": np.array(self.J_regressor),
            "weights": np.array(self.weights), "kintree_table": kt, "f": np.array(self.faces),
            "joint_names": np.array(self.joint_names),
        }

    # ------------------------------------------------------------------ properties
    @property
    def n_verts(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def n_joints(self) -> int:
        return N_JOINTS

    def rest_joints(self, betas) -> np.ndarray:
        """(B, 24, 3) float64 rest-pose joints (model frame) for betas (10,) | (B, 10)."""
        b = _as_batch(betas, N_BETAS, "betas")
        return self._J_template + np.einsum("jck,bk->bjc", self._J_shapedirs, b)

    # ------------------------------------------------------------------ forward pass
    def _chain(self, R: np.ndarray, J: np.ndarray) -> np.ndarray:
        """(B, 24, 4, 4) global joint frames [GR | Gt] from local rotations R (B,24,3,3) and rest joints J (B,24,3).

        GR is each joint's world rotation, Gt its posed position (model frame, before trans);
        one batched 4x4 product per level of the tree.
        """
        p = self.parents
        G = np.zeros(R.shape[:2] + (4, 4))
        G[:, :, :3, :3] = R
        G[:, 0, :3, 3] = J[:, 0]
        G[:, 1:, :3, 3] = J[:, 1:] - J[:, p[1:]]
        G[:, :, 3, 3] = 1.0
        for js in self._levels:
            G[:, js] = G[:, p[js]] @ G[:, js]
        return G

    def _shaped(self, betas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """v_shaped (B,N,3) and rest joints (B,24,3) for betas (B,10)."""
        n = self.n_verts
        if not betas.any():  # the common case of a fixed mean shape: no blend needed
            return (np.broadcast_to(self.v_template, (len(betas), n, 3)),
                    np.broadcast_to(self._J_template, (len(betas), N_JOINTS, 3)).copy())
        v = self.v_template + (betas @ self.shapedirs.reshape(n * 3, N_BETAS).T).reshape(-1, n, 3)
        J = self._J_template + (betas @ self._J_shapedirs.reshape(N_JOINTS * 3, N_BETAS).T).reshape(-1, N_JOINTS, 3)
        return v, J

    def forward(self, pose, betas=None, trans=None) -> BodyOutput:
        """Posed vertices, joints and skinning transforms for a batch of frames.

        Parameters
        ----------
        pose : (72,) | (B, 72) | (B, 24, 3) float, axis-angle, radians, SMPL order
        betas : (10,) | (B, 10) float, shape coefficients (None: zeros)
        trans : (3,) | (B, 3) float, metres (None: zeros)

        Returns
        -------
        BodyOutput with vertices (B, N, 3), joints (B, 24, 3), T_world_from_rest (B, 24, 4, 4)
        """
        pose = np.asarray(pose, dtype=np.float64)
        if pose.ndim == 3:
            pose = pose.reshape(pose.shape[0], -1)
        pose = _as_batch(pose, N_POSE, "pose")
        betas = _as_batch(np.zeros(N_BETAS) if betas is None else betas, N_BETAS, "betas")
        trans = _as_batch(np.zeros(3) if trans is None else trans, 3, "trans")
        B = max(len(pose), len(betas), len(trans))
        for name, a in (("pose", pose), ("betas", betas), ("trans", trans)):
            if len(a) not in (1, B):
                raise ValueError(f"{name} batch {len(a)} does not match batch {B}")
        pose, betas, trans = (np.broadcast_to(a, (B, a.shape[1])) for a in (pose, betas, trans))
        n = self.n_verts
        v_shaped, J = self._shaped(betas)
        R = axis_angle_to_matrix(pose.reshape(B, N_JOINTS, 3))
        if self._has_posedirs:
            feat = (R[:, 1:] - np.eye(3)).reshape(B, 207)
            v_shaped = v_shaped + (self.posedirs.reshape(n * 3, 207) @ feat.T).T.reshape(B, n, 3)
        T = self._chain(R, J)
        GR, Gt = T[:, :, :3, :3], T[:, :, :3, 3].copy()
        T[:, :, :3, 3] -= np.einsum("bjik,bjk->bji", GR, J) - trans[:, None]
        # legend: b batch, n vertex, j joint; M = per-vertex blended [R | t] (3 x 4)
        A = np.ascontiguousarray(T[:, :, :3, :].reshape(B, N_JOINTS, 12).transpose(1, 0, 2)).reshape(N_JOINTS, B * 12)
        M = (self._weights_csr @ A).reshape(n, B, 3, 4).transpose(1, 0, 2, 3)  # sparse weights: ~2 per vertex
        verts = (M[..., 0] * v_shaped[..., 0:1] + M[..., 1] * v_shaped[..., 1:2]
                 + M[..., 2] * v_shaped[..., 2:3] + M[..., 3])
        return BodyOutput(vertices=verts, joints=Gt + trans[:, None], T_world_from_rest=T)

    # ------------------------------------------------------------------ derivatives
    def jacobian(self, pose, betas=None, trans=None, vertex_ids=None) -> BodyJacobian:
        """Exact Jacobian of posed vertices and joints for one frame.

        Parameters
        ----------
        pose : (72,) float, axis-angle radians; betas : (10,) float; trans : (3,) float, metres
        vertex_ids : (M,) int, optional; default all vertices

        Returns
        -------
        BodyJacobian: vertices (M, 3, 85), joints (24, 3, 85), plus the posed positions.
        Columns: 72 pose (joint-major, x y z), 10 betas, 3 trans.
        """
        pose = _as_batch(pose, N_POSE, "pose")
        betas = _as_batch(np.zeros(N_BETAS) if betas is None else betas, N_BETAS, "betas")
        trans = _as_batch(np.zeros(3) if trans is None else trans, 3, "trans")
        if len(pose) != 1 or len(betas) != 1 or len(trans) != 1:
            raise ValueError(f"jacobian takes one frame, got batches {len(pose)}, {len(betas)}, {len(trans)}")
        ids = np.arange(self.n_verts) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)
        if ids.ndim != 1 or (ids.size and (ids.min() < 0 or ids.max() >= self.n_verts)):
            raise ValueError(f"vertex_ids must be 1-D in [0, {self.n_verts}), got shape {ids.shape}")
        r = pose[0].reshape(N_JOINTS, 3)
        b, t = betas[0], trans[0]
        m = len(ids)
        p = self.parents
        R, dR = axis_angle_to_matrix_with_jacobian(r)  # (24,3,3), (24,3,3,3)
        J = self._J_template + self._J_shapedirs @ b  # (24,3)
        sd = np.take(self.shapedirs, ids, axis=0)  # (M,3,10)
        v = np.take(self.v_template, ids, axis=0) + (sd.reshape(3 * m, N_BETAS) @ b).reshape(m, 3)  # shaped rest
        if self._has_posedirs:
            pdir = np.take(self.posedirs, ids, axis=0).reshape(m, 3, N_JOINTS - 1, 9)
            v = v + np.einsum("mcjk,jk->mc", pdir, (R[1:] - np.eye(3)).reshape(N_JOINTS - 1, 9))
        G = self._chain(R[None], J[None])[0]
        GR, Gt = G[:, :3, :3], G[:, :3, 3]
        At = Gt - np.einsum("jik,jk->ji", GR, J)  # (24,3) translations of the skinning transforms
        wT = np.take(self._weights_T, ids, axis=1)  # (24,M)

        # Pose: a change of joint k's rotation rotates its subtree about the posed joint k with
        # world angular velocity omega[k, c] = GR[parent k] vee(dR[k, c] R[k]^T).
        GRp = np.concatenate([np.eye(3)[None], GR[p[1:]]])  # (24,3,3) parent rotations
        Wloc = dR @ np.swapaxes(R, -1, -2)[:, None]  # (24,3,3,3) skew matrices
        omega_local = np.stack([Wloc[..., 2, 1], Wloc[..., 0, 2], Wloc[..., 1, 0]], -1)  # (24,3c,3)
        omega = np.einsum("kab,kcb->kca", GRp, omega_local)
        # Subtree sums, joint-major: sums[k, :3, row] = the skinned point w_j (GR_j v + At_j)
        # summed over the joints j in the subtree of k, sums[k, 3, row] = the summed weight.
        # Rows 0..M-1 are the vertices, rows M.. the joints (a joint: a point at its posed
        # position with weight 1 on itself).
        n_rows = m + N_JOINTS
        sums = np.empty((N_JOINTS, 4, n_rows))
        Gh = np.zeros((N_JOINTS, 4, 4))  # (j, q, c of [v, 1]): Gh[j, :3] @ [v, 1] = GR_j v + At_j
        Gh[:, :3, :3] = GR
        Gh[:, :3, 3] = At
        vh = np.ones((4, m))
        vh[:3] = v.T
        np.matmul(Gh.reshape(4 * N_JOINTS, 4), vh, out=sums.reshape(4 * N_JOINTS, n_rows)[:, :m])
        sums[:, :3, :m] *= wT[:, None, :]
        sums[:, 3, :m] = np.take(self._W_closure_T, ids, axis=1)
        sums[:, :, m:] = 0.0
        k = np.arange(N_JOINTS)
        sums[k, :3, m + k] = Gt
        sums[:, 3, m:] = self._subtree.T
        for j in range(N_JOINTS - 1, 0, -1):  # children after parents: leaves first
            sums[p[j], :3] += sums[j, :3]
        out = np.empty((n_rows, 3, N_PARAMS))
        blocks = _pose_block_matrices(omega, Gt)  # (4, 3, 24, 18)
        for i in range(N_JOINTS // _BLOCK):
            src = sums[_BLOCK * i : _BLOCK * (i + 1)].reshape(4 * _BLOCK, n_rows).T  # (rows, (kk, q))
            for a in range(3):
                np.matmul(src, blocks[i, a], out=out[:, a, 3 * _BLOCK * i : 3 * _BLOCK * (i + 1)])
        Jv, Jj = out[:m], out[m:]
        Rb = (wT.T @ GR.reshape(N_JOINTS, 9)).reshape(m, 3, 3)  # blended rotations
        if self._has_posedirs:
            dfeat = dR[1:].reshape(N_JOINTS - 1, 3, 9)  # d feature of joint k / d r_kc
            dvp = np.einsum("mcjk,jdk->mcjd", pdir, dfeat)  # (M,3,23,3)
            Jv[:, :, 3:N_POSE] += np.einsum("mab,mbjd->majd", Rb, dvp).reshape(m, 3, N_POSE - 3)

        # Shape: rest joints and vertices move; posed joint j follows the chain,
        # dJp_j = sum over i in {j and its ancestors} of GR[parent i] (JS_i - JS_parent(i)).
        JS = self._J_shapedirs  # (24,3,10)
        dJS = JS.copy()
        dJS[1:] -= JS[p[1:]]
        dJp = (self._subtree @ (GRp @ dJS).reshape(N_JOINTS, 3 * N_BETAS)).reshape(N_JOINTS, 3, N_BETAS)
        C = dJp - GR @ JS  # (24,3,10)
        shape = (wT.T @ C.reshape(N_JOINTS, 3 * N_BETAS)).reshape(m, 3, N_BETAS)
        shape += Rb @ sd
        Jv[:, :, N_POSE:N_POSE + N_BETAS] = shape
        Jj[:, :, N_POSE:N_POSE + N_BETAS] = dJp
        out[:, :, N_POSE + N_BETAS:] = np.eye(3)
        vpos = sums[0, :3, :m].T + t  # the root's subtree sum is the whole skinned vertex
        return BodyJacobian(vertices=Jv, joints=Jj, vertex_positions=vpos, joint_positions=Gt + t)
