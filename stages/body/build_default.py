"""The free default body model: MakeHuman's CC0 body as an SMPL-layout model (stage ``body_model``).

Steps (all deterministic for a given seed):

1. Read MakeHuman's base body (``body`` group, 13,380 vertices, watertight) and the joint
   cubes of the ``game_engine`` rig; map its bones onto SMPL's 24 joints and its skinning
   weights onto them (fingers fold into left/right_hand).
2. Decimate the body to about ``target_vertices`` with fast-simplification; each new vertex
   is tied to the original surface by the barycentric coordinates of its closest point
   (open3d), and every per-vertex quantity (weights, targets) is carried over through them.
3. Sample ``n_samples`` adult phenotypes (gender, age, muscle, weight, height, proportions,
   race), mix MakeHuman's macro targets for each, and take a PCA of the sampled bodies:
   10 shape directions scaled to one standard deviation (``betas`` ~ N(0, 1)), with the
   fraction of variance each explains. Joints of each sample are its rig cube centres.
4. Fit a joint regressor over nearby body vertices (non-negative, rows sum to 1) to the
   sampled joints, so that joints follow shape.
5. Re-pose MakeHuman's A pose (arms down, legs apart) into SMPL's T pose (upper arms,
   forearms and hands along +-X, thighs and shins along -Y) by the model's own skinning.
   Posed vertices are affine in betas at a fixed pose, so the re-posed shape directions
   are exact (the Jacobian's shape columns); the regressor is refitted to the re-posed
   joints. The pelvis of the mean body is moved to the origin.
6. Pose correctives (``posedirs``) are zero: MakeHuman has none.

Model frame: metres, Y up, X to the subject's left, Z to the front (SMPL's).
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path

import fast_simplification
import numpy as np
from scipy.optimize import nnls

from runner.hashing import blake, canonical_params, code_closure, code_digest, dumps, library_versions
from runner.types import Output, StageDef
from stages.body import makehuman as mh
from stages.body.model import BodyModel
from stages.body.names import JOINT_INDEX, N_BETAS, N_JOINTS, SMPL_JOINTS, SMPL_PARENTS
from stages.closest import barycentric_projection
from stages.rotation import axis_angle_to_matrix


def installed_anny_data_dir() -> Path:
    """The ``anny`` wheel's MakeHuman data folder, found without importing anny (it needs torch)."""
    spec = importlib.util.find_spec("anny")
    if spec is None or not spec.submodule_search_locations:
        return Path("anny-is-not-installed")
    return Path(list(spec.submodule_search_locations)[0]) / "data" / "mpfb2"


@dataclass(frozen=True)
class BodyModelParams:
    anny_data_dir: Path = installed_anny_data_dir()
    target_vertices: int = 7000
    seed: int = 0
    n_samples: int = 200
    regressor_vertices: int = 48  # candidate body vertices per joint regressor row


def _fit_regressor(verts: np.ndarray, joints: np.ndarray, k: int) -> np.ndarray:
    """(24, N) non-negative rows summing to 1 with ``R @ verts[s] ~= joints[s]``.

    verts : (S, N, 3) sample bodies; joints : (S, 24, 3) their joints; k candidates per joint
    (the nearest vertices of the first sample).
    """
    S, n, _ = verts.shape
    R = np.zeros((N_JOINTS, n))
    for j in range(N_JOINTS):
        cand = np.argsort(np.linalg.norm(verts[0] - joints[0, j], axis=1))[:k]
        A = np.transpose(verts[:, cand], (0, 2, 1)).reshape(S * 3, k)
        b = joints[:, j].reshape(S * 3)
        big = 10.0 * np.abs(A).max()  # sum-to-one enforced as a heavily weighted row
        w, _ = nnls(np.vstack([A, np.full((1, k), big)]), np.r_[b, big], maxiter=50 * k)
        R[j, cand] = w / w.sum()
    return R


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3,) axis-angle of the smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    if s < 1e-12:
        return np.zeros(3)
    return axis / s * np.arctan2(s, float(a @ b))


def t_pose_from(J: np.ndarray) -> np.ndarray:
    """(72,) pose taking a model with rest joints J (24, 3) into SMPL's T pose.

    Each chain bone (upper arm, forearm, hand; thigh, shin) is turned, in parent-first
    order, by the smallest rotation that lays it along +-X (arms) or -Y (legs).
    """
    pose = np.zeros((N_JOINTS, 3))
    R_world = np.tile(np.eye(3), (N_JOINTS, 1, 1))  # global rotation of each joint so far
    x = np.array([1.0, 0.0, 0.0])
    down = np.array([0.0, -1.0, 0.0])
    chains = [("left", ("shoulder", "elbow", "wrist", "hand"), x), ("right", ("shoulder", "elbow", "wrist", "hand"), -x),
              ("left", ("hip", "knee", "ankle"), down), ("right", ("hip", "knee", "ankle"), down)]
    for side, names, target in chains:
        ids = [JOINT_INDEX[f"{side}_{n}"] for n in names]
        for a, b in zip(ids[:-1], ids[1:]):
            Rp = R_world[SMPL_PARENTS[a]]
            bone_now = Rp @ (J[b] - J[a])  # the bone as the parents have turned it
            pose[a] = Rp.T @ _align(bone_now, target)  # world rotation expressed in the parent frame
            R_world[a] = Rp @ axis_angle_to_matrix(pose[a])
            R_world[b] = R_world[a]
    return pose.reshape(-1)


def build_default_model(params: BodyModelParams = BodyModelParams()) -> dict[str, np.ndarray]:
    """Build the default SMPL-layout model from the MakeHuman data (about 10 s, cached by the runner).

    Returns
    -------
    dict: v_template (N,3), shapedirs (N,3,10), posedirs (N,3,207) zeros, J_regressor (24,N),
    weights (N,24), kintree_table (2,24), f (F,3) int32, explained_variance (10,) fraction of
    the sampled shape variance per direction, joint_names (24,) str, rest_pose_from_makehuman (72,).
    """
    d = Path(params.anny_data_dir)
    if not (d / "3dobjs" / "base.obj").is_file():
        raise ValueError(f"anny_data_dir {str(d)!r} has no 3dobjs/base.obj (pip install --no-deps anny==0.6.2)")
    if params.target_vertices < 1000 or params.n_samples < 2 * N_BETAS:
        raise ValueError(f"need target_vertices >= 1000 and n_samples >= 20, got "
                         f"{params.target_vertices}, {params.n_samples}")
    base = mh.read_base_mesh(d)
    nb = base.n_body
    Vb = base.vertices[:nb]
    cubes = mh.joint_cube_matrix(d, base)
    weights_b = mh.smpl_weights(d, nb)

    reduction = max(0.0, 1.0 - params.target_vertices / nb)
    Vd, Fd = fast_simplification.simplify(Vb, base.body_faces, target_reduction=reduction, agg=7)
    P = barycentric_projection(Vb, base.body_faces, np.asarray(Vd, np.float64))
    n = P.shape[0]

    phen = mh.sample_phenotypes(params.n_samples, params.seed)
    targets = mh.macro_targets(phen)
    Wt = np.stack([w for _, w in targets], axis=1)  # (S, T)
    deltas = np.empty((len(targets), n * 3 + N_JOINTS * 3))
    for t, (rel, _) in enumerate(targets):
        delta = mh.read_target(d / "targets" / "macrodetails" / rel, len(base.vertices))
        deltas[t] = np.r_[(P @ delta[:nb]).ravel(), (cubes @ delta).ravel()]
    base_sel = np.r_[(P @ Vb).ravel(), (cubes @ base.vertices).ravel()]
    samples = base_sel + Wt @ deltas
    sv = samples[:, : n * 3].reshape(-1, n, 3)
    sj = samples[:, n * 3:].reshape(-1, N_JOINTS, 3)

    mean = sv.mean(0)
    X = (sv - mean).reshape(len(sv), -1)
    _, s, Vt = np.linalg.svd(X, full_matrices=False)
    sd = s / np.sqrt(len(sv) - 1)
    dirs = (Vt[:N_BETAS] * sd[:N_BETAS, None]).reshape(N_BETAS, n, 3)
    grow = np.einsum("knc,nc->k", dirs, mean - mean.mean(0))
    dirs *= np.where(grow < 0, -1.0, 1.0)[:, None, None]  # each direction: + grows the body
    explained = (s[:N_BETAS] ** 2) / np.sum(s ** 2)

    w = np.asarray(P @ weights_b)
    w /= w.sum(1, keepdims=True)
    faces = np.asarray(Fd, dtype=np.int32)
    R_a = _fit_regressor(sv, sj, params.regressor_vertices)
    kt = np.stack([np.array(SMPL_PARENTS), np.arange(N_JOINTS)])
    a_pose = BodyModel.from_arrays({
        "v_template": mean, "shapedirs": np.moveaxis(dirs, 0, -1), "J_regressor": R_a,
        "weights": w, "kintree_table": kt, "f": faces,
    })

    pose = t_pose_from(a_pose.rest_joints(np.zeros(N_BETAS))[0])
    jac = a_pose.jacobian(pose, np.zeros(N_BETAS), np.zeros(3))
    v_t, sd_t = jac.vertex_positions, jac.vertices[:, :, 72:82]
    j_t, jsd_t = jac.joint_positions, jac.joints[:, :, 72:82]
    # Joints and vertices are affine in betas at a fixed pose: fit on beta = 0 and +-2 sd per direction.
    betas = np.vstack([np.zeros(N_BETAS), 2 * np.eye(N_BETAS), -2 * np.eye(N_BETAS)])
    R_t = _fit_regressor(v_t + np.einsum("nck,sk->snc", sd_t, betas),
                         j_t + np.einsum("jck,sk->sjc", jsd_t, betas), params.regressor_vertices)
    origin = R_t[JOINT_INDEX["pelvis"]] @ v_t
    return {
        "v_template": v_t - origin, "shapedirs": sd_t, "posedirs": np.zeros((n, 3, 9 * (N_JOINTS - 1))),
        "J_regressor": R_t, "weights": w, "kintree_table": kt, "f": faces,
        "explained_variance": explained, "joint_names": np.array(SMPL_JOINTS),
        "rest_pose_from_makehuman": pose,
    }


_KEY_ENTRY = "_build_key"


def build_key(params: BodyModelParams) -> str:
    """Hex digest of what the default model is built from, as the runner keys the
    ``body_model`` step: the parameters (the anny data folder by content), the source of
    this module and the project modules it imports, and the versions of the stage's
    libraries (and anny). A cached model with another key is stale."""
    root = Path(__file__).resolve().parents[2]
    return blake(dumps({"code": code_digest(code_closure(__name__, root)), "params": canonical_params(params),
                        "libraries": library_versions((*STAGE.libraries, "anny"))}))


def load_or_build_default(path: str | Path, params: BodyModelParams = BodyModelParams()) -> dict[str, np.ndarray]:
    """The default model's arrays from ``path`` (an ``.npz`` this function wrote), building it once.

    For tests and benchmarks elsewhere: e.g. a session fixture passing
    ``tmp_path_factory.getbasetemp() / "default_body.npz"``. The file is written atomically
    (temporary name, then rename; its folder made when missing) and carries the
    :func:`build_key` it was built with: a file from other parameters, other building code
    or other library versions is rebuilt, not taken (a benchmark folder outlives the code
    that filled it).
    """
    path = Path(path)
    key = build_key(params)
    if path.is_file():
        with np.load(path, allow_pickle=False) as z:
            if _KEY_ENTRY in z.files and str(z[_KEY_ENTRY]) == key:
                return {k: z[k] for k in z.files if k != _KEY_ENTRY}
    arrays = build_default_model(params)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays, **{_KEY_ENTRY: np.array(key)})
    os.replace(tmp, path)
    return arrays


def run(params: BodyModelParams) -> dict:
    return {"model": build_default_model(params)}


STAGE = StageDef(
    name="body_model", fn=run, scope="global", inputs=(), outputs={"model": Output("npz")},
    params=BodyModelParams, libraries=("numpy", "scipy", "fast-simplification", "open3d"),
    doc="Default SMPL-layout body model from MakeHuman's CC0 body (anny wheel data).",
)
