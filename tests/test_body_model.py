"""Body model on the toy SMPL-layout model: skinning, batching, exact Jacobians (issue 3)."""

import numpy as np
import pytest

from stages.body.model import BodyModel, heading_kind
from stages.body.names import JOINT_INDEX, SMPL_JOINTS, SMPL_PARENTS
from stages.body.smpl_io import save_smpl_npz
from stages.body.toy import TOY_JOINTS, make_toy_model
from stages.rotation import axis_angle_to_matrix


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture(scope="module", params=[False, True], ids=["no_posedirs", "posedirs"])
def toy(request):
    return BodyModel.from_arrays(make_toy_model(with_posedirs=request.param))


def _random_theta(rng, scale=0.5):
    return rng.normal(size=72) * scale, rng.normal(size=10), rng.normal(size=3)


def _central_differences(bm, pose, betas, trans, h=1e-6):
    theta = np.concatenate([pose, betas, trans])
    steps = np.eye(85) * h
    plus, minus = theta + steps, theta - steps
    o1 = bm.forward(plus[:, :72], plus[:, 72:82], plus[:, 82:])
    o0 = bm.forward(minus[:, :72], minus[:, 72:82], minus[:, 82:])
    fdv = np.moveaxis((o1.vertices - o0.vertices) / (2 * h), 0, -1)
    fdj = np.moveaxis((o1.joints - o0.joints) / (2 * h), 0, -1)
    return fdv, fdj


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_jacobian_matches_central_differences(toy, seed):
    rng = np.random.default_rng(seed)
    pose, betas, trans = _random_theta(rng)
    jac = toy.jacobian(pose, betas, trans)
    fdv, fdj = _central_differences(toy, pose, betas, trans)
    assert np.abs(jac.vertices - fdv).max() / np.abs(fdv).max() < 1e-5
    assert np.abs(jac.joints - fdj).max() / np.abs(fdj).max() < 1e-5
    out = toy.forward(pose, betas, trans)
    np.testing.assert_allclose(jac.vertex_positions, out.vertices[0], atol=1e-12)
    np.testing.assert_allclose(jac.joint_positions, out.joints[0], atol=1e-12)


def test_jacobian_subset_of_vertices(toy, rng):
    pose, betas, trans = _random_theta(rng)
    ids = rng.choice(toy.n_verts, 40, replace=False)
    full = toy.jacobian(pose, betas, trans)
    sub = toy.jacobian(pose, betas, trans, vertex_ids=ids)
    np.testing.assert_allclose(sub.vertices, full.vertices[ids], atol=1e-13)
    np.testing.assert_allclose(sub.joints, full.joints, atol=1e-13)


def test_zero_pose_and_shape_give_the_template(toy):
    out = toy.forward(np.zeros(72), np.zeros(10), np.zeros(3))
    np.testing.assert_allclose(out.vertices[0], toy.v_template, atol=1e-14)
    np.testing.assert_allclose(out.joints[0], TOY_JOINTS, atol=1e-14)
    np.testing.assert_allclose(out.T_world_from_rest[0], np.broadcast_to(np.eye(4), (24, 4, 4)), atol=1e-14)


def test_batch_equals_single_frames_and_inputs_untouched(toy, rng):
    pose = rng.normal(size=(4, 72)) * 0.5
    betas = rng.normal(size=(4, 10))
    trans = rng.normal(size=(4, 3))
    copies = [a.copy() for a in (pose, betas, trans)]
    out = toy.forward(pose, betas, trans)
    assert out.vertices.shape == (4, toy.n_verts, 3)
    assert out.joints.shape == (4, 24, 3) and out.T_world_from_rest.shape == (4, 24, 4, 4)
    for b in range(4):
        one = toy.forward(pose[b], betas[b], trans[b])
        np.testing.assert_allclose(one.vertices[0], out.vertices[b], atol=1e-13)
    for a, c in zip((pose, betas, trans), copies):
        assert np.array_equal(a, c)
    # shared betas broadcast against a batch of poses; (B, 24, 3) pose is accepted
    bc = toy.forward(pose.reshape(4, 24, 3), betas[0], trans[0])
    np.testing.assert_allclose(bc.vertices[1], toy.forward(pose[1], betas[0], trans[0]).vertices[0], atol=1e-13)


def test_vertex_subset_poses_the_same_vertices(toy, rng):
    """``vertex_ids`` poses only those vertices, with the full forward's values and joints,
    for per-frame and for shared shapes (with and without pose blend shapes)."""
    pose = rng.normal(size=(3, 72)) * 0.5
    betas = rng.normal(size=(3, 10))
    trans = rng.normal(size=(3, 3))
    ids = rng.choice(toy.n_verts, size=toy.n_verts // 3, replace=False)
    for b in (betas, betas[0]):
        full = toy.forward(pose, b, trans)
        sub = toy.forward(pose, b, trans, vertex_ids=ids)
        assert sub.vertices.shape == (3, len(ids), 3)
        np.testing.assert_allclose(sub.vertices, full.vertices[:, ids], atol=1e-13)
        np.testing.assert_array_equal(sub.joints, full.joints)


def test_root_rotation_and_trans_move_the_body_rigidly(toy, rng):
    pose = np.zeros(72)
    pose[:3] = rng.normal(size=3)
    t = rng.normal(size=3)
    out = toy.forward(pose, None, t)
    R = axis_angle_to_matrix(pose[:3])
    root = TOY_JOINTS[0]
    np.testing.assert_allclose(out.vertices[0], (toy.v_template - root) @ R.T + root + t, atol=1e-13)


def test_skinning_transforms_reproduce_vertices(rng):
    toy = BodyModel.from_arrays(make_toy_model())  # without pose correctives: v_posed = v_shaped
    pose, betas, trans = _random_theta(rng)
    out = toy.forward(pose, betas, trans)
    v_shaped = toy.v_template + toy.shapedirs @ betas
    T = np.einsum("nj,jab->nab", toy.weights, out.T_world_from_rest[0])
    v = np.einsum("nab,nb->na", T[:, :3, :3], v_shaped) + T[:, :3, 3]
    np.testing.assert_allclose(v, out.vertices[0], atol=1e-13)


def test_names_and_parents():
    bm = BodyModel.from_arrays(make_toy_model())
    assert bm.joint_names == SMPL_JOINTS and tuple(bm.parents) == SMPL_PARENTS
    assert bm.faces.dtype == np.int32 and JOINT_INDEX["left_elbow"] == 18


def test_npz_round_trip_reproduces_forward_exactly(tmp_path, rng):
    arrays = make_toy_model(with_posedirs=True)
    arrays["kintree_table"] = arrays["kintree_table"].astype(np.uint32)
    arrays["kintree_table"][0, 0] = 2**32 - 1  # as the official files store the root
    save_smpl_npz(tmp_path / "m.npz", arrays)
    a = BodyModel.from_arrays(make_toy_model(with_posedirs=True))
    b = BodyModel.load(tmp_path / "m.npz")
    pose, betas, trans = _random_theta(rng)
    assert np.array_equal(a.forward(pose, betas, trans).vertices, b.forward(pose, betas, trans).vertices)
    c = BodyModel.from_arrays(b.to_arrays())
    assert np.array_equal(c.forward(pose, betas, trans).vertices, b.forward(pose, betas, trans).vertices)


def test_more_or_fewer_shape_directions(rng):
    arrays = make_toy_model()
    sd = arrays["shapedirs"]
    more = dict(arrays, shapedirs=np.concatenate([sd, rng.normal(size=sd.shape)], axis=2))
    fewer = dict(arrays, shapedirs=sd[:, :, :4])
    betas = np.r_[rng.normal(size=4), np.zeros(6)]
    ref = BodyModel.from_arrays(arrays).forward(np.zeros(72), betas).vertices
    np.testing.assert_allclose(BodyModel.from_arrays(fewer).forward(np.zeros(72), betas).vertices, ref)
    assert BodyModel.from_arrays(more).shapedirs.shape[2] == 10


def test_bad_inputs_raise():
    arrays = make_toy_model()
    bm = BodyModel.from_arrays(arrays)
    with pytest.raises(ValueError, match="got shape"):
        bm.forward(np.zeros(71))
    with pytest.raises(ValueError, match="one frame"):
        bm.jacobian(np.zeros((2, 72)))
    with pytest.raises(ValueError, match="lack"):
        BodyModel.from_arrays({k: v for k, v in arrays.items() if k != "weights"})
    bad = dict(arrays, kintree_table=np.stack([np.r_[-1, np.arange(23) + 1], np.arange(24)]))
    with pytest.raises(ValueError, match="parent before"):
        BodyModel.from_arrays(bad)


def _dense_normal_equations(bm, pose, betas, trans, ids, targets, h, nu, g, jt, ju):
    """Reference: form the Jacobian and multiply out sum J^T H J, sum J^T H r, E."""
    jac = bm.jacobian(pose, betas, trans, vertex_ids=ids)
    r = jac.vertex_positions - targets
    H = h[:, None, None] * np.eye(3) + g[:, None, None] * nu[:, :, None] * nu[:, None, :]
    A = np.einsum("nap,nab,nbq->pq", jac.vertices, H, jac.vertices)
    b = np.einsum("nap,nab,nb->p", jac.vertices, H, r)
    e = np.einsum("na,nab,nb->", r, H, r)
    used = ju > 0
    rj = jac.joint_positions[used] - jt[used]
    Jj = jac.joints[used]
    A += np.einsum("jap,j,jaq->pq", Jj, ju[used], Jj)
    b += np.einsum("jap,j,ja->p", Jj, ju[used], rj)
    e += np.sum(ju[used] * np.sum(rj * rj, axis=1))
    return A, b, e


def test_normal_equations_equal_the_multiplied_out_jacobian(toy, rng):
    """Issue 3: J^T H J and J^T H r without forming J, against forming it (with posedirs too)."""
    pose, betas, trans = _random_theta(rng)
    ids = rng.integers(0, toy.n_verts, 300)  # repeats allowed
    targets = toy.forward(pose, betas, trans).vertices[0][ids] + rng.normal(scale=0.05, size=(300, 3))
    h, g = rng.uniform(0.1, 2.0, 300), rng.uniform(0.0, 3.0, 300)
    nu = rng.normal(size=(300, 3))
    nu /= np.linalg.norm(nu, axis=1, keepdims=True)
    jt = rng.normal(size=(24, 3))
    ju = rng.uniform(0.5, 1.5, 24)
    ju[[3, 7]] = 0.0
    jt[3] = np.nan  # ignored: zero weight
    copies = [a.copy() for a in (pose, ids, targets, h, nu)]
    ne = toy.normal_equations(pose, betas, trans, ids, targets, h, normals=nu, normal_weights=g,
                              joint_targets=jt, joint_weights=ju)
    A, b, e = _dense_normal_equations(toy, pose, betas, trans, ids, targets, h, nu, g, jt, ju)
    assert ne.JtHJ.shape == (85, 85) and ne.JtHr.shape == (85,)
    np.testing.assert_allclose(ne.JtHJ, A, rtol=0, atol=1e-10 * np.abs(A).max())
    np.testing.assert_allclose(ne.JtHr, b, rtol=0, atol=1e-10 * np.abs(b).max())
    assert abs(ne.energy - e) < 1e-10 * e
    assert np.array_equal(ne.JtHJ, ne.JtHJ.T)
    np.testing.assert_allclose(ne.vertex_positions, toy.forward(pose, betas, trans).vertices[0][ids], atol=1e-12)
    for a, c in zip((pose, ids, targets, h, nu), copies):
        assert np.array_equal(a, c, equal_nan=True)
    # isotropic weights only, default weights of one, no joints
    ne1 = toy.normal_equations(pose, betas, trans, ids, targets)
    A1, b1, _ = _dense_normal_equations(toy, pose, betas, trans, ids, targets, np.ones(300), nu, np.zeros(300),
                                        jt, np.zeros(24))
    np.testing.assert_allclose(ne1.JtHJ, A1, rtol=0, atol=1e-10 * np.abs(A1).max())
    np.testing.assert_allclose(ne1.JtHr, b1, rtol=0, atol=1e-10 * np.abs(b1).max())


def test_gauss_newton_steps_recover_known_parameters(rng):
    """Targets made by the model itself at Theta*: a few Gauss-Newton steps from nearby return to Theta*."""
    bm = BodyModel.from_arrays(make_toy_model())
    pose_true, betas_true, trans_true = _random_theta(rng, scale=0.3)
    targets = bm.forward(pose_true, betas_true, trans_true).vertices[0]
    theta = np.concatenate([pose_true, betas_true, trans_true]) + rng.normal(scale=0.02, size=85)
    for _ in range(4):
        ne = bm.normal_equations(theta[:72], theta[72:82], theta[82:], None, targets)
        theta = theta - np.linalg.solve(ne.JtHJ + 1e-12 * np.eye(85), ne.JtHr)
    final = bm.normal_equations(theta[:72], theta[72:82], theta[82:], None, targets)
    assert final.energy < 1e-20
    np.testing.assert_allclose(theta, np.concatenate([pose_true, betas_true, trans_true]), atol=1e-8)


def test_normal_equations_bad_inputs_raise(toy):
    with pytest.raises(ValueError, match="targets must have shape"):
        toy.normal_equations(np.zeros(72), None, None, [0, 1], np.zeros((3, 3)))
    with pytest.raises(ValueError, match=">= 0"):
        toy.normal_equations(np.zeros(72), None, None, [0, 1], np.zeros((2, 3)), [1.0, -1.0])
    with pytest.raises(ValueError, match="go together"):
        toy.normal_equations(np.zeros(72), None, None, [0, 1], np.zeros((2, 3)), normals=np.ones((2, 3)))
    jt = np.zeros((24, 3))
    jt[5] = np.nan
    with pytest.raises(ValueError, match="finite"):
        toy.normal_equations(np.zeros(72), None, None, [0], np.zeros((1, 3)), joint_targets=jt,
                             joint_weights=np.ones(24))


def test_read_only_arrays_are_shared_and_writable_ones_copied(rng):
    """A cached artifact's arrays (read-only) are taken without a copy; a caller's writable
    arrays are copied, so changing them afterwards cannot change the model."""
    arrays = make_toy_model(with_posedirs=True)
    frozen = {}
    for k, a in arrays.items():
        a = np.array(a)
        a.setflags(write=False)
        frozen[k] = a
    shared = BodyModel.from_arrays(frozen)
    assert np.shares_memory(shared.posedirs, frozen["posedirs"])
    assert np.shares_memory(shared.v_template, frozen["v_template"])
    writable = {k: np.array(a) for k, a in arrays.items()}
    own = BodyModel.from_arrays(writable)
    assert not np.shares_memory(own.posedirs, writable["posedirs"])
    pose, betas, trans = _random_theta(rng)
    before = own.forward(pose, betas, trans).vertices
    writable["posedirs"] += 1.0
    writable["v_template"] += 1.0
    np.testing.assert_array_equal(own.forward(pose, betas, trans).vertices, before)
    np.testing.assert_array_equal(shared.forward(pose, betas, trans).vertices, before)


def test_heading_kind_splits_the_turn_about_the_vertical_at_45_degrees():
    from scipy.spatial.transform import Rotation

    facing_camera = np.diag([1.0, -1.0, -1.0])  # model front -> camera -z
    for deg, kind in ((0, "facing"), (40, "facing"), (50, "side-on"), (90, "side-on"), (130, "side-on"),
                      (140, "away"), (180, "away"), (-60, "side-on"), (-30, "facing")):
        pose = np.zeros(72)
        pose[:3] = Rotation.from_matrix(facing_camera @ Rotation.from_euler("y", deg, degrees=True).as_matrix()).as_rotvec()
        assert heading_kind(pose) == kind, deg


def test_stature_is_the_rest_pose_height_and_grows_with_the_first_shape_coefficient(default_model_arrays):
    bm = BodyModel.from_arrays(default_model_arrays)
    tall = np.zeros(10)
    tall[0] = 2.0
    mean = bm.stature_m(np.zeros(10))
    assert mean == pytest.approx(np.ptp(bm.v_template[:, 1]))
    assert 1.5 < mean < 1.9 and bm.stature_m(tall) > mean + 0.15  # the default model: 1.69 m and 1.90 m
    # the rest pose posed through the model (skinning at rest) gives the same height, and the
    # gradient is the height's derivative (central differences; it is piecewise linear)
    rng = np.random.default_rng(0)
    for b in rng.standard_normal((3, 10)):
        v = bm.forward(np.zeros(72), b).vertices[0]
        h, g = bm.stature_and_gradient(b)
        assert h == pytest.approx(np.ptp(v[:, 1]), abs=1e-12) and h == bm.stature_m(b)
        d = rng.standard_normal(10)
        fd = (bm.stature_m(b + 1e-7 * d) - bm.stature_m(b - 1e-7 * d)) / 2e-7
        assert g @ d == pytest.approx(fd, rel=1e-6, abs=1e-9)
