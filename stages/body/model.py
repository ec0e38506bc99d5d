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
from functools import cached_property
from pathlib import Path
from typing import Mapping

import numpy as np
import scipy.sparse

from stages.body.names import N_BETAS, N_JOINTS, N_POSE, SMPL_JOINTS
from stages.incidence import closed_outward, face_incidence
from stages.body.derivatives import NormalEquations, jacobian_from_terms, normal_equations_from_terms, skinning_terms
from stages.rotation import axis_angle_to_matrix

# The subject's front in the model's frame (SMPL: Z to the front).
MODEL_FORWARD = np.array([0.0, 0.0, 1.0])


def facing(pose: np.ndarray, forward: np.ndarray = MODEL_FORWARD) -> np.ndarray:
    """(3,) float64 unit direction the subject faces in the world (camera) frame.

    pose : (72,) float, axis-angle, root first (the root rotation is world from model);
    forward : (3,) float, the subject's front in the model's frame
    """
    d = axis_angle_to_matrix(np.asarray(pose, np.float64)[:3]) @ np.asarray(forward, np.float64)
    return d / np.linalg.norm(d)


def heading_kind(pose: np.ndarray, forward: np.ndarray = MODEL_FORWARD) -> str:
    """Which way the subject posed ``pose`` (72,) faces the camera (camera frame, OpenCV axes,
    the camera looking along +z): "side-on" when its front (:func:`facing`) is more than 45
    degrees off both the camera's axis and its reverse, about the vertical; else "facing"
    (its front towards the camera, -z) or "away"."""
    front = facing(pose, forward)
    if abs(front[2]) < np.cos(np.deg2rad(45.0)) * np.hypot(front[0], front[2]):
        return "side-on"
    return "facing" if front[2] < 0 else "away"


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


def _frozen(a) -> np.ndarray:
    """``a`` as a read-only float64 array: itself when it already is one (no copy), else a copy."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and not a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64)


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
    _shapedirs_rows: np.ndarray = field(init=False, repr=False)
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
            # (10, N*3) contiguous: the shape blend reads it row by row (twice as fast as the transpose)
            "_shapedirs_rows": np.ascontiguousarray(self.shapedirs.reshape(n * 3, N_BETAS).T),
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
            Read-only float64 arrays (as the runner hands a cached artifact over) are taken
            as they are, not copied: they cannot change through this model, and the 35 MB
            of ``posedirs`` cost a copy per step otherwise. Writable ones are copied.
        """
        missing = [k for k in ("v_template", "shapedirs", "J_regressor", "weights", "f") if k not in arrays]
        if "kintree_table" not in arrays and "parents" not in arrays:
            missing.append("kintree_table")
        if missing:
            raise ValueError(f"SMPL-layout arrays lack {missing}; got keys {sorted(arrays)}")
        v = _frozen(arrays["v_template"])
        n = v.shape[0]
        sd = np.asarray(arrays["shapedirs"], dtype=np.float64)
        if sd.ndim != 3 or sd.shape[:2] != (n, 3):
            raise ValueError(f"shapedirs must be ({n}, 3, B), got {sd.shape}")
        if sd.shape[2] >= N_BETAS:
            sd = sd[:, :, :N_BETAS].copy()
        else:
            sd = np.concatenate([sd, np.zeros((n, 3, N_BETAS - sd.shape[2]))], axis=2)
        pd = arrays.get("posedirs")
        pd = np.zeros((n, 3, 207)) if pd is None else _frozen(pd)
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
            weights=_frozen(arrays["weights"]),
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

    @cached_property
    def face_incidence(self) -> scipy.sparse.csr_matrix:
        """(N, F) vertex-face incidence of ``faces`` (:func:`stages.incidence.face_incidence`):
        made on first use, for the vertex normals of every posed body."""
        return face_incidence(self.faces, self.n_verts)

    @cached_property
    def closed_surface(self) -> bool:
        """Whether ``faces`` close the rest-pose surface, turned outward
        (:func:`stages.incidence.closed_outward`; SMPL's and the default body's do): then a
        posed body's visibility casts its camera-facing faces only
        (:func:`stages.track.meshops.visible_vertex_masks`, ``closed``). Made on first use."""
        return closed_outward(self.v_template, self.faces)

    def stature_m(self, betas) -> float:
        """Metres from the soles to the crown of the body with ``betas`` (10,) in the rest pose
        (the vertical extent of its vertices along model Y, pose blend shapes at rest)."""
        return self.stature_and_gradient(betas)[0]

    def stature_and_gradient(self, betas) -> tuple[float, np.ndarray]:
        """:meth:`stature_m` and its gradient (10,), metres per unit beta. The rest pose's
        vertices are affine in betas, so the stature is the crown vertex's height less the
        sole vertex's, and linear in betas while those two vertices stay the highest and the
        lowest."""
        b = np.asarray(betas, np.float64).reshape(N_BETAS)
        y = self.v_template[:, 1] + self.shapedirs[:, 1, :] @ b
        crown, sole = int(np.argmax(y)), int(np.argmin(y))
        return float(y[crown] - y[sole]), self.shapedirs[crown, 1, :] - self.shapedirs[sole, 1, :]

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
        v = self.v_template + (betas @ self._shapedirs_rows).reshape(-1, n, 3)
        J = self._J_template + (betas @ self._J_shapedirs.reshape(N_JOINTS * 3, N_BETAS).T).reshape(-1, N_JOINTS, 3)
        return v, J

    def forward(self, pose, betas=None, trans=None, vertex_ids=None) -> BodyOutput:
        """Posed vertices, joints and skinning transforms for a batch of frames.

        Parameters
        ----------
        pose : (72,) | (B, 72) | (B, 24, 3) float, axis-angle, radians, SMPL order
        betas : (10,) | (B, 10) float, shape coefficients (None: zeros)
        trans : (3,) | (B, 3) float, metres (None: zeros)
        vertex_ids : (K,) int, optional: pose only these vertices (a sub-body scored for
            many poses), the same values as the full forward's rows ``vertex_ids``

        Returns
        -------
        BodyOutput with vertices (B, N, 3) (or (B, K, 3)), joints (B, 24, 3),
        T_world_from_rest (B, 24, 4, 4)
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
        # one shape for the whole batch (many poses of one subject): blended once
        v_shaped, J = self._shaped(betas)
        weights, posedirs = self._weights_csr, self.posedirs
        if vertex_ids is not None:
            ids = np.asarray(vertex_ids, np.int64)
            v_shaped, weights = v_shaped[:, ids], weights[ids]
            if self._has_posedirs:  # (the default model has none: no 35 MB gather of zeros)
                posedirs = posedirs[ids]
        n = v_shaped.shape[1]
        v_shaped, J = np.broadcast_to(v_shaped, (B, n, 3)), np.broadcast_to(J, (B, N_JOINTS, 3))
        pose, betas, trans = (np.broadcast_to(a, (B, a.shape[1])) for a in (pose, betas, trans))
        R = axis_angle_to_matrix(pose.reshape(B, N_JOINTS, 3))
        if self._has_posedirs:
            feat = (R[:, 1:] - np.eye(3)).reshape(B, 207)
            v_shaped = v_shaped + (posedirs.reshape(n * 3, 207) @ feat.T).T.reshape(B, n, 3)
        T = self._chain(R, J)
        GR, Gt = T[:, :, :3, :3], T[:, :, :3, 3].copy()
        T[:, :, :3, 3] -= np.einsum("bjik,bjk->bji", GR, J) - trans[:, None]
        # legend: b batch, n vertex, j joint; M = per-vertex blended [R | t] (3 x 4)
        A = np.ascontiguousarray(T[:, :, :3, :].reshape(B, N_JOINTS, 12).transpose(1, 0, 2)).reshape(N_JOINTS, B * 12)
        M = (weights @ A).reshape(n, B, 3, 4).transpose(1, 0, 2, 3)  # sparse weights: ~2 per vertex
        verts = (M[..., 0] * v_shaped[..., 0:1] + M[..., 1] * v_shaped[..., 1:2]
                 + M[..., 2] * v_shaped[..., 2:3] + M[..., 3])
        return BodyOutput(vertices=verts, joints=Gt + trans[:, None], T_world_from_rest=T)

    # ------------------------------------------------------------------ derivatives
    def _one_frame(self, pose, betas, trans, vertex_ids, what: str):
        """Checked (72,), (10,), (3,) float64 parameters and (M,) int64 vertex ids of one frame."""
        pose = _as_batch(pose, N_POSE, "pose")
        betas = _as_batch(np.zeros(N_BETAS) if betas is None else betas, N_BETAS, "betas")
        trans = _as_batch(np.zeros(3) if trans is None else trans, 3, "trans")
        if len(pose) != 1 or len(betas) != 1 or len(trans) != 1:
            raise ValueError(f"{what} takes one frame, got batches {len(pose)}, {len(betas)}, {len(trans)}")
        ids = np.arange(self.n_verts) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64)
        if ids.ndim != 1 or (ids.size and (ids.min() < 0 or ids.max() >= self.n_verts)):
            raise ValueError(f"vertex_ids must be 1-D in [0, {self.n_verts}), got shape {ids.shape}")
        return pose[0], betas[0], trans[0], ids

    def jacobian(self, pose, betas=None, trans=None, vertex_ids=None) -> BodyJacobian:
        """Exact Jacobian of posed vertices and joints for one frame.

        Parameters
        ----------
        pose : (72,) float, axis-angle radians; betas : (10,) float; trans : (3,) float, metres
        vertex_ids : (M,) int, optional; default all vertices

        Returns
        -------
        BodyJacobian: vertices (M, 3, 85), joints (24, 3, 85), plus the posed positions.
        Columns: 72 pose (joint-major, x y z), 10 betas, 3 trans. ``vertices`` and ``joints``
        are views of one buffer (disjoint rows). How it is computed: ``stages/body/derivatives.py``.
        """
        pose, betas, trans, ids = self._one_frame(pose, betas, trans, vertex_ids, "jacobian")
        terms = skinning_terms(self, pose, betas, trans, ids)
        Jv, Jj = jacobian_from_terms(terms)
        return BodyJacobian(vertices=Jv, joints=Jj, vertex_positions=terms.vertex_positions,
                            joint_positions=terms.joint_positions)

    def normal_equations(self, pose, betas, trans, vertex_ids, targets, weights=None, *, normals=None,
                         normal_weights=None, joint_targets=None, joint_weights=None) -> NormalEquations:
        """Exact Gauss-Newton terms of a weighted point-to-target energy, without forming the Jacobian.

        E = sum_i (v_i - t_i)^T (h_i I + g_i n_i n_i^T) (v_i - t_i) + sum_j u_j |q_j - p_j|^2
        over the chosen vertices v_i (rows of ``vertex_ids``; repeats allowed) and the posed
        joints q_j. Returns ``NormalEquations`` with ``JtHJ`` (85, 85) = sum J^T H J,
        ``JtHr`` (85,) = sum J^T H r (half the gradient of E), ``energy``, and the positions:
        the Gauss-Newton step is ``-solve(JtHJ + damping, JtHr)``. Equal to forming
        ``jacobian(...)`` and multiplying out, several times cheaper for many vertices.

        Parameters
        ----------
        pose : (72,) float radians; betas : (10,) float | None; trans : (3,) float metres | None
        vertex_ids : (M,) int | None (all vertices)
        targets : (M, 3) float, metres, world frame (t_i)
        weights : (M,) float >= 0 (h_i), default ones
        normals : (M, 3) float unit vectors (n_i), with normal_weights (M,) float >= 0 (g_i):
            point-to-plane terms (e.g. h_i = w_t, g_i = 1 - w_t blends point-to-point and
            point-to-plane)
        joint_targets : (24, 3) float metres (p_j), with joint_weights (24,) float >= 0 (u_j);
            rows of weight 0 are ignored (their targets may be NaN)
        """
        pose, betas, trans, ids = self._one_frame(pose, betas, trans, vertex_ids, "normal_equations")
        m = len(ids)

        def checked(a, shape, name, nonneg=False):
            a = np.asarray(a, dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
            if nonneg and not np.all(a >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got min {np.min(a) if a.size else 0}")
            return a

        targets = checked(targets, (m, 3), "targets")
        weights = np.ones(m) if weights is None else checked(weights, (m,), "weights", True)
        if (normals is None) != (normal_weights is None):
            raise ValueError("normals and normal_weights go together, got only one of them")
        if normals is not None:
            normals = checked(normals, (m, 3), "normals")
            normal_weights = checked(normal_weights, (m,), "normal_weights", True)
        if (joint_targets is None) != (joint_weights is None):
            raise ValueError("joint_targets and joint_weights go together, got only one of them")
        if joint_targets is not None:
            joint_weights = checked(joint_weights, (N_JOINTS,), "joint_weights", True)
            joint_targets = checked(joint_targets, (N_JOINTS, 3), "joint_targets")
            bad = (joint_weights > 0) & ~np.all(np.isfinite(joint_targets), axis=1)
            if bad.any():
                raise ValueError(f"joint_targets of weighted joints must be finite, got NaN/inf at joints "
                                 f"{np.flatnonzero(bad).tolist()}")
        terms = skinning_terms(self, pose, betas, trans, ids)
        return normal_equations_from_terms(terms, targets, weights, normals, normal_weights,
                                           joint_targets, joint_weights)
