import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.cmesh.poisson import vertex_normals
from stages.cmesh.skinning import PosedBody, blend_linear, posed_bodies, transfer_points

R_CAM_FROM_MODEL = Rotation.from_rotvec([np.pi, 0.0, 0.0])


@pytest.fixture(scope="module")
def model():
    return BodyModel.from_arrays(make_toy_model(n_around=8, n_rings=4, with_posedirs=True))


def random_pose(rng, scale=0.4):
    pose = np.zeros(72)
    pose[3:] = rng.normal(size=69) * scale
    pose[:3] = (Rotation.from_rotvec(rng.normal(size=3) * 0.3) * R_CAM_FROM_MODEL).as_rotvec()
    return pose


def test_unpose_then_repose_of_body_mesh_returns_it(model):
    """Issue 6: a body-model mesh carried pose a -> pose b lands on the body in pose b (< 1 mm)."""
    rng = np.random.default_rng(0)
    betas_a, betas_b = rng.normal(size=10) * 0.5, rng.normal(size=10) * 0.5
    a, b = posed_bodies(model, np.stack([random_pose(rng), random_pose(rng)]),
                        np.stack([betas_a, betas_b]), np.array([[0, 0, 2.5], [0.3, -0.1, 3.0]]))
    moved, _, idx = transfer_points(a.vertices, a, b)
    np.testing.assert_array_equal(idx, np.arange(model.n_verts))
    assert np.abs(moved - b.vertices).max() < 1e-3
    # and back again
    back, _, _ = transfer_points(moved, b, a, index=idx)
    assert np.abs(back - a.vertices).max() < 1e-9


def test_rigid_body_motion_moves_offset_points_rigidly(model):
    """A pose change that only turns and shifts the root carries clothes-like points rigidly."""
    rng = np.random.default_rng(1)
    pose = random_pose(rng)
    turn = Rotation.from_rotvec(rng.normal(size=3))
    pose_b = pose.copy()
    pose_b[:3] = (turn * Rotation.from_rotvec(pose[:3])).as_rotvec()
    a = posed_bodies(model, pose, np.zeros(10), np.array([0.0, 0.0, 2.5]))[0]
    b = posed_bodies(model, pose_b, np.zeros(10), np.array([0.1, 0.2, 2.0]))[0]
    n = vertex_normals(a.vertices, a.faces)
    pts = a.vertices + n * rng.uniform(0.0, 0.03, size=(len(n), 1))
    moved, n_moved, _ = transfer_points(pts, a, b, normals=n)
    # the rigid map taking body a to body b: about the pelvis
    T_b_from_a_rot = turn.as_matrix()
    t = b.vertices.mean(0) - a.vertices.mean(0) @ T_b_from_a_rot.T
    np.testing.assert_allclose(moved, pts @ T_b_from_a_rot.T + t, atol=1e-9)
    np.testing.assert_allclose(n_moved, n @ T_b_from_a_rot.T, atol=1e-9)


def test_inputs_are_not_mutated_and_shapes_checked(model):
    rng = np.random.default_rng(2)
    a, b = posed_bodies(model, np.stack([random_pose(rng), random_pose(rng)]), np.zeros(10), np.zeros(3))
    pts = rng.normal(size=(50, 3))
    copy = pts.copy()
    transfer_points(pts, a, b)
    np.testing.assert_array_equal(pts, copy)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        transfer_points(pts[:, :2], a, b)
    with pytest.raises(ValueError, match="vertex count"):
        transfer_points(pts, a, PosedBody(a.vertices[:5], a.linear[:5], a.faces[:0]))
    with pytest.raises(ValueError, match="weights"):
        blend_linear(np.ones((4, 3)), np.tile(np.eye(4), (24, 1, 1)))
