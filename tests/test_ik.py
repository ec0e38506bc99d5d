"""Damped-least-squares IK on the toy model: known poses recovered, limits never left (issue 5)."""

import numpy as np
import pytest

from stages.body.limits import load_joint_limits
from stages.body.model import BodyModel
from stages.body.names import N_JOINTS
from stages.body.toy import make_toy_model
from stages.track.ik import IKParams, select_markers, solve_ik


@pytest.fixture(scope="module")
def toy():
    return BodyModel.from_arrays(make_toy_model())


@pytest.fixture(scope="module")
def limits():
    return load_joint_limits()


def _true_pose(rng, limits, scale=0.3):
    pose = limits.clamp(rng.normal(size=72) * scale)
    pose[:3] = rng.normal(size=3) * 0.5
    return pose


def test_markers_cover_every_bone(toy):
    ids = select_markers(toy, per_bone=8)
    owner = np.argmax(toy.weights[ids], axis=1)
    counts = np.bincount(owner, minlength=N_JOINTS)
    assert np.all(counts >= 4) and len(np.unique(ids)) == len(ids)
    assert np.array_equal(ids, select_markers(toy, per_bone=8))  # a fixed choice


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_known_pose_from_its_markers(toy, limits, seed):
    rng = np.random.default_rng(seed)
    true = _true_pose(rng, limits)
    trans = np.array([0.1, -0.2, 2.5])
    ids = select_markers(toy)
    target = toy.forward(true, None, trans).vertices[0, ids]
    init_trans = trans + rng.normal(size=3) * 0.05
    res = solve_ik(toy, target, ids, np.zeros(72), np.zeros(10), init_trans, limits=limits)
    assert res.rms_m < 1e-4
    v_fit = toy.forward(res.pose, None, res.trans).vertices[0]
    v_true = toy.forward(true, None, trans).vertices[0]
    assert np.abs(v_fit - v_true).max() < 1e-3
    np.testing.assert_allclose(res.trans, trans, atol=1e-3)


def test_never_returns_a_pose_outside_the_limits(toy, limits):
    rng = np.random.default_rng(5)
    ids = select_markers(toy)
    for _ in range(2):
        wild = rng.normal(size=72) * 1.5  # far outside many limits: the markers ask for it
        target = toy.forward(wild, None, None).vertices[0, ids]
        init = rng.normal(size=72) * 2.0  # outside too: clamped on entry
        res = solve_ik(toy, target, ids, init, np.zeros(10), np.zeros(3), IKParams(n_iter=15), limits=limits)
        assert limits.contains(res.pose)
        assert res.n_rejected > 0


def test_shape_and_joint_targets(toy, limits):
    rng = np.random.default_rng(3)
    true = _true_pose(rng, limits, 0.2)
    betas = rng.normal(size=10) * 0.8
    ids = select_markers(toy)
    out = toy.forward(true, betas, None)
    joints = out.joints[0].copy()
    joints[5] = np.nan  # ignored
    res = solve_ik(toy, out.vertices[0, ids], ids, np.zeros(72), np.zeros(10), np.zeros(3),
                   IKParams(solve_betas=True, n_iter=25), joints_target=joints, limits=limits)
    v_fit = toy.forward(res.pose, res.betas, res.trans).vertices[0]
    assert np.abs(v_fit - out.vertices[0]).max() < 2e-3
    fixed = solve_ik(toy, out.vertices[0, ids], ids, np.zeros(72), np.zeros(10), np.zeros(3), limits=limits)
    assert np.array_equal(fixed.betas, np.zeros(10))  # shape untouched unless asked


def test_inputs_untouched_and_bad_shapes(toy, limits):
    ids = select_markers(toy)
    pose = np.full(72, 0.05)
    target = toy.forward(pose).vertices[0, ids]
    copies = pose.copy(), target.copy()
    solve_ik(toy, target, ids, pose, np.zeros(10), np.zeros(3), IKParams(n_iter=3), limits=limits)
    assert np.array_equal(pose, copies[0]) and np.array_equal(target, copies[1])
    with pytest.raises(ValueError, match="markers_target"):
        solve_ik(toy, target[:-1], ids, pose, np.zeros(10), np.zeros(3), limits=limits)
    with pytest.raises(ValueError, match="joints_target"):
        solve_ik(toy, target, ids, pose, np.zeros(10), np.zeros(3), joints_target=np.zeros((23, 3)), limits=limits)


def test_a_looser_tolerance_stops_sooner_at_nearly_the_same_fit(toy, limits):
    """``tol_m``: the solve stops once an undamped step gains under 1 % of it. Against targets
    with 1 cm of noise (no pose reaches them), 1 mm stops in fewer iterations than 10 um,
    within a tenth of a millimetre of its RMS."""
    rng = np.random.default_rng(7)
    true = _true_pose(rng, limits, 0.2)
    trans = np.array([0.0, 0.1, 2.4])
    ids = select_markers(toy)
    target = toy.forward(true, None, trans).vertices[0, ids] + rng.normal(size=(len(ids), 3)) * 0.01
    start = limits.clamp(true + rng.normal(size=72) * 0.1)
    tight = solve_ik(toy, target, ids, start, np.zeros(10), trans, IKParams(tol_m=1e-5), limits=limits)
    loose = solve_ik(toy, target, ids, start, np.zeros(10), trans, IKParams(tol_m=1e-3), limits=limits)
    assert tight.rms_m > 5e-3  # the noise: neither reaches the targets
    assert loose.n_iter < tight.n_iter
    assert loose.rms_m - tight.rms_m < 1e-4


def test_a_shape_prior_holds_betas_the_targets_leave_free(toy, limits):
    """``betas_prior_m``: with solve_betas, a shape coefficient costs as much as a target
    coordinate that far off. The joints alone recover a known shape's bone lengths; a prior
    of the targets' own accuracy keeps the fit, and an overwhelming one holds the mean shape."""
    rng = np.random.default_rng(7)
    true = _true_pose(rng, limits, 0.2)
    betas = np.zeros(10)
    betas[:3] = [1.5, -1.0, 0.8]
    joints = toy.forward(true, betas, None).joints[0]
    free = solve_ik(toy, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(72), np.zeros(10), np.zeros(3),
                    IKParams(solve_betas=True, n_iter=50), joints_target=joints, limits=limits)
    held = solve_ik(toy, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(72), np.zeros(10), np.zeros(3),
                    IKParams(solve_betas=True, n_iter=50, betas_prior_m=0.002), joints_target=joints, limits=limits)
    stiff = solve_ik(toy, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(72), np.zeros(10), np.zeros(3),
                     IKParams(solve_betas=True, n_iter=50, betas_prior_m=10.0), joints_target=joints, limits=limits)
    assert free.rms_m < 2e-3 and held.rms_m < 5e-3  # rms_m counts the joints alone, not the prior's rows
    assert np.linalg.norm(held.betas) <= np.linalg.norm(free.betas) + 1e-9
    assert np.abs(stiff.betas).max() < 0.05 and stiff.rms_m > 5 * held.rms_m
    # without solve_betas the prior has nothing to hold: the same solve as with none
    plain = solve_ik(toy, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(72), np.zeros(10), np.zeros(3),
                     IKParams(n_iter=10), joints_target=joints, limits=limits)
    plain_p = solve_ik(toy, np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(72), np.zeros(10), np.zeros(3),
                       IKParams(n_iter=10, betas_prior_m=0.5), joints_target=joints, limits=limits)
    assert np.array_equal(plain.pose, plain_p.pose) and plain.rms_m == plain_p.rms_m
