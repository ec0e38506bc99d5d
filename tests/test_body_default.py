"""The default model built from MakeHuman's CC0 body (issue 3). Built once per module (~10-15 s)."""

import numpy as np
import pytest
import trimesh

from stages.body.build_default import STAGE, BodyModelParams, installed_anny_data_dir, load_or_build_default
from stages.body.model import BodyModel
from stages.body.names import JOINT_INDEX, SMPL_JOINTS
from stages.body.smpl_io import save_smpl_npz
from stages.o3d import o3d

pytestmark = pytest.mark.skipif(not (installed_anny_data_dir() / "3dobjs" / "base.obj").is_file(),
                                reason="anny wheel data not installed")


@pytest.fixture(scope="module")
def arrays(tmp_path_factory):
    return load_or_build_default(tmp_path_factory.getbasetemp() / "default_body.npz", BodyModelParams())


@pytest.fixture(scope="module")
def bm(arrays):
    return BodyModel.from_arrays(arrays)


def _scene(v, f):
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(v.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(f.astype(np.int32))
    scene.add_triangles(mesh)
    return scene


def test_layout_and_metadata(arrays, bm):
    n = bm.n_verts
    assert 6000 <= n <= 8000
    assert arrays["shapedirs"].shape == (n, 3, 10) and arrays["posedirs"].shape == (n, 3, 207)
    assert not np.any(arrays["posedirs"])  # MakeHuman has no pose correctives
    assert arrays["J_regressor"].shape == (24, n) and arrays["weights"].shape == (n, 24)
    np.testing.assert_allclose(arrays["J_regressor"].sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(arrays["weights"].sum(1), 1.0, atol=1e-9)
    assert arrays["J_regressor"].min() >= 0 and arrays["weights"].min() >= 0
    ev = arrays["explained_variance"]
    assert ev.shape == (10,) and np.all(np.diff(ev) <= 0) and 0.9 < ev.sum() <= 1.0
    assert tuple(arrays["joint_names"]) == SMPL_JOINTS
    assert set(STAGE.outputs) == {"model"} and STAGE.scope == "global" and STAGE.name == "body_model"


def test_template_is_one_closed_manifold_of_human_height(bm):
    out = bm.forward(np.zeros(72), np.zeros(10), np.zeros(3))
    np.testing.assert_allclose(out.vertices[0], bm.v_template, atol=1e-12)
    m = trimesh.Trimesh(bm.v_template, bm.faces, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    assert len(m.split(only_watertight=False)) == 1
    height = np.ptp(bm.v_template[:, 1])
    assert 1.6 <= height <= 1.9, height
    # T pose: wrists level with the shoulders, left arm on +X
    J = out.joints[0]
    assert J[JOINT_INDEX["left_wrist"], 0] > 0.5 and abs(J[JOINT_INDEX["left_wrist"], 1] - J[JOINT_INDEX["left_shoulder"], 1]) < 0.01


def test_joints_inside_the_body(bm):
    J = bm.rest_joints(np.zeros(10))[0]
    sd = _scene(bm.v_template, bm.faces).compute_signed_distance(o3d.core.Tensor(J.astype(np.float32))).numpy()
    assert np.all(sd < 0), dict(zip(SMPL_JOINTS, sd.round(3)))


def test_left_right_mirror_maps_the_body_onto_itself(bm):
    mirrored = bm.v_template * np.array([-1.0, 1.0, 1.0])
    d = _scene(bm.v_template, bm.faces).compute_distance(o3d.core.Tensor(mirrored.astype(np.float32))).numpy()
    assert d.max() < 0.005, d.max()


def test_left_elbow_moves_only_the_left_forearm_and_hand(bm):
    pose = np.zeros(72)
    pose[3 * JOINT_INDEX["left_elbow"] + 1] = -np.pi / 2  # flex forward
    v = bm.forward(pose).vertices[0]
    moved = np.linalg.norm(v - bm.v_template, axis=1) > 1e-9
    assert moved.sum() > 100
    hip_y = bm.rest_joints(np.zeros(10))[0, JOINT_INDEX["left_hip"], 1]
    right_or_legs = (bm.v_template[:, 0] < 0) | (bm.v_template[:, 1] < hip_y)
    assert not np.any(moved & right_or_legs)
    wrist = bm.forward(pose).joints[0, JOINT_INDEX["left_wrist"]]
    assert wrist[2] > 0.2  # the forearm now points forward (+Z)


def test_first_shape_direction_changes_height_or_girth(bm):
    ext = []
    for b0 in (-2.0, 2.0):
        v = bm.forward(np.zeros(72), np.r_[b0, np.zeros(9)]).vertices[0]
        ext.append(np.ptp(v, axis=0))
    change = np.abs(ext[1] - ext[0])
    assert max(change[1], change[2]) > 0.05, change


def test_jacobian_matches_central_differences(bm):
    rng = np.random.default_rng(0)
    pose, betas, trans = rng.normal(size=72) * 0.3, rng.normal(size=10), rng.normal(size=3)
    ids = rng.choice(bm.n_verts, 300, replace=False)
    jac = bm.jacobian(pose, betas, trans, vertex_ids=ids)
    theta = np.concatenate([pose, betas, trans])
    h = 1e-6
    plus, minus = theta + np.eye(85) * h, theta - np.eye(85) * h
    o1 = bm.forward(plus[:, :72], plus[:, 72:82], plus[:, 82:])
    o0 = bm.forward(minus[:, :72], minus[:, 72:82], minus[:, 82:])
    fdv = np.moveaxis((o1.vertices[:, ids] - o0.vertices[:, ids]) / (2 * h), 0, -1)
    fdj = np.moveaxis((o1.joints - o0.joints) / (2 * h), 0, -1)
    assert np.abs(jac.vertices - fdv).max() / np.abs(fdv).max() < 1e-5
    assert np.abs(jac.joints - fdj).max() / np.abs(fdj).max() < 1e-5


def test_normal_equations_equal_the_multiplied_out_jacobian(bm):
    """Issue 3: the J^T H J path on the default model (refinement's sizes: 1000 vertices, point-to-plane)."""
    rng = np.random.default_rng(1)
    pose, betas, trans = rng.normal(size=72) * 0.3, rng.normal(size=10), rng.normal(size=3)
    ids = rng.choice(bm.n_verts, 1000, replace=False)
    jac = bm.jacobian(pose, betas, trans, vertex_ids=ids)
    targets = jac.vertex_positions + rng.normal(scale=0.01, size=(1000, 3))
    h, g = rng.uniform(0.5, 1.5, 1000), rng.uniform(0.0, 1.0, 1000)
    nu = rng.normal(size=(1000, 3))
    nu /= np.linalg.norm(nu, axis=1, keepdims=True)
    ne = bm.normal_equations(pose, betas, trans, ids, targets, h, normals=nu, normal_weights=g)
    H = h[:, None, None] * np.eye(3) + g[:, None, None] * nu[:, :, None] * nu[:, None, :]
    r = jac.vertex_positions - targets
    A = np.einsum("nap,nab,nbq->pq", jac.vertices, H, jac.vertices)
    b = np.einsum("nap,nab,nb->p", jac.vertices, H, r)
    np.testing.assert_allclose(ne.JtHJ, A, rtol=0, atol=1e-10 * np.abs(A).max())
    np.testing.assert_allclose(ne.JtHr, b, rtol=0, atol=1e-10 * np.abs(b).max())
    assert abs(ne.energy - np.einsum("na,nab,nb->", r, H, r)) < 1e-10 * ne.energy


def test_cached_copy_is_identical(arrays, tmp_path_factory):
    again = load_or_build_default(tmp_path_factory.getbasetemp() / "default_body.npz")
    assert sorted(again) == sorted(arrays) and all(np.array_equal(again[k], arrays[k]) for k in arrays)


def test_cache_folder_is_made_when_missing(arrays, tmp_path, monkeypatch):
    import stages.body.build_default as bd

    monkeypatch.setattr(bd, "build_default_model", lambda params: arrays)  # the build itself is tested above
    path = tmp_path / "not" / "yet" / "default_body.npz"
    built = load_or_build_default(path)
    assert path.is_file() and sorted(path.parent.iterdir()) == [path]  # no temporary left behind
    again = load_or_build_default(path)
    assert all(np.array_equal(again[k], built[k]) for k in arrays)


def test_a_cache_built_otherwise_is_rebuilt(arrays, tmp_path, monkeypatch):
    import stages.body.build_default as bd

    builds = []
    monkeypatch.setattr(bd, "build_default_model", lambda params: builds.append(1) or arrays)
    path = tmp_path / "default_body.npz"
    np.savez(path, **{k: (v * 0 if v.dtype.kind in "fiu" else v) for k, v in arrays.items()})  # no key: older code
    got = load_or_build_default(path)
    assert len(builds) == 1 and np.array_equal(got["v_template"], arrays["v_template"])
    load_or_build_default(path)
    assert len(builds) == 1  # its own key now: taken
    assert bd.build_key(BodyModelParams(n_samples=199)) != bd.build_key(BodyModelParams())
    monkeypatch.setattr(bd, "build_key", lambda params: "other code")
    load_or_build_default(path)
    assert len(builds) == 2


def test_npz_written_reproduces_forward_exactly(arrays, bm, tmp_path):
    save_smpl_npz(tmp_path / "default.npz", arrays)
    loaded = BodyModel.load(tmp_path / "default.npz")
    rng = np.random.default_rng(1)
    pose, betas = rng.normal(size=(3, 72)) * 0.4, rng.normal(size=10)
    assert np.array_equal(loaded.forward(pose, betas).vertices, bm.forward(pose, betas).vertices)
