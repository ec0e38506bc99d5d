import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.cmesh.arap import ArapParams, deform_arap, repose, run, select_handles
from stages.rotation import rigid_fit
from stages.cmesh.poisson import vertex_normals
from stages.cmesh.skinning import PosedBody, posed_bodies
from stages.o3d import o3d

R_CAM_FROM_MODEL = Rotation.from_rotvec([np.pi, 0.0, 0.0])


@pytest.fixture(scope="module")
def model_arrays():
    return make_toy_model(n_around=10, n_rings=5)


def canonical_and_frame(model, rng):
    pose = np.zeros(72)
    pose[:3] = R_CAM_FROM_MODEL.as_rotvec()
    frame = pose.copy()
    frame[3:] = rng.normal(size=69) * 0.3
    frame[:3] = (Rotation.from_rotvec([0.0, 0.7, 0.0]) * R_CAM_FROM_MODEL).as_rotvec()
    trans = np.array([[0.0, 0.1, 2.5], [0.2, 0.1, 2.8]])
    return pose, frame, trans


def test_handles_land_on_their_targets():
    """Issue 6: handles of the ARAP step land on their targets."""
    s = o3d.geometry.TriangleMesh.create_sphere(0.3, 30)
    v, f = np.asarray(s.vertices), np.asarray(s.triangles)
    handles = np.flatnonzero(v[:, 1] > 0.2)
    fixed = np.flatnonzero(v[:, 1] < -0.2)
    h = np.concatenate([handles, fixed])
    targets = np.concatenate([v[handles] + [0.05, 0.1, 0.0], v[fixed]])
    copy = v.copy()
    out = deform_arap(v, f, h, targets, iterations=5)
    np.testing.assert_array_equal(v, copy)
    np.testing.assert_allclose(out[h], targets, atol=1e-6)
    free = np.setdiff1d(np.arange(len(v)), h)
    assert np.abs(out[free] - v[free]).max() > 0.01  # the rest followed
    with pytest.raises(ValueError, match="handles"):
        deform_arap(v, f, np.zeros(0, int), np.zeros((0, 3)), 5)


def test_rigid_fit_recovers_a_known_transform():
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    t = rng.normal(size=3)
    a = rng.normal(size=(40, 3))
    T = rigid_fit(a, a @ R.T + t)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-10)


def test_repose_of_a_clothed_body_follows_the_skinning(model_arrays):
    rng = np.random.default_rng(2)
    model = BodyModel.from_arrays(model_arrays)
    pose, frame, trans = canonical_and_frame(model, rng)
    canon, target = posed_bodies(model, np.stack([pose, frame]), np.zeros(10), trans)
    # a "consensus mesh": the body inflated by 1 cm (all vertices are handles)
    v = canon.vertices + 0.01 * vertex_normals(canon.vertices, canon.faces)
    keep = ArapParams(snap_m=0.0)
    v_posed, h = repose(v, canon.faces, canon, target, keep)
    assert len(h) == len(v)
    expected = target.vertices + 0.01 * vertex_normals(target.vertices, target.faces)
    assert np.median(np.linalg.norm(v_posed - expected, axis=1)) < 3e-3
    # the runner entry point gives the same
    from runner.types import Mesh
    out = run(keep, cmesh=Mesh(v, canon.faces),
              canon={"front_pose": pose, "betas": np.zeros(10), "trans": trans[0]},
              state={"pose": frame, "betas": np.zeros(10), "trans": trans[1]}, model=model_arrays)
    np.testing.assert_allclose(out["cmesh_posed"].vertices, v_posed, atol=1e-9)


def test_handles_nearer_the_body_than_snap_m_land_on_it(model_arrays):
    """Body topology: offsets under snap_m are the tracked body's; longer ones are kept."""
    rng = np.random.default_rng(3)
    model = BodyModel.from_arrays(model_arrays)
    pose, frame, trans = canonical_and_frame(model, rng)
    canon, target = posed_bodies(model, np.stack([pose, frame]), np.zeros(10), trans)
    n = vertex_normals(canon.vertices, canon.faces)
    loose = canon.vertices[:, 1] > np.median(canon.vertices[:, 1])     # the lower half (camera y down)
    off = np.where(loose, 0.015, 0.005)
    v = canon.vertices + off[:, None] * n
    v_posed, h = repose(v, canon.faces, canon, target, ArapParams(handle_dist_m=0.02, snap_m=0.01))
    assert len(h) == len(v)                                              # all within 2 cm: all handles
    np.testing.assert_allclose(v_posed[~loose], target.vertices[~loose], atol=1e-6)
    n_t = vertex_normals(target.vertices, target.faces)
    expected = target.vertices[loose] + 0.015 * n_t[loose]
    assert np.median(np.linalg.norm(v_posed[loose] - expected, axis=1)) < 3e-3
    with pytest.raises(ValueError, match="snap_m"):
        ArapParams(snap_m=-1.0)


def test_select_handles_by_distance_and_budget():
    s = o3d.geometry.TriangleMesh.create_sphere(0.3, 30)
    v, f = np.asarray(s.vertices), np.asarray(s.triangles)
    body = PosedBody(v, np.tile(np.eye(3), (len(v), 1, 1)), f)
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    pts = np.concatenate([v + 0.005 * n, v + 0.05 * n])
    idx = select_handles(pts, body, ArapParams(handle_dist_m=0.02))
    np.testing.assert_array_equal(idx, np.arange(len(v)))
    sub = select_handles(pts, body, ArapParams(handle_dist_m=0.02, max_handles=50))
    assert len(sub) == 50 and set(sub.tolist()) <= set(idx.tolist())
    with pytest.raises(ValueError, match="handle_dist_m"):
        ArapParams(handle_dist_m=0.0)
