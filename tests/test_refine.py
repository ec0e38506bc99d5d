"""Refinement energy (paper eq. 2-3): exact gradient, energy decreases, pose recovered (issue 5)."""

from dataclasses import replace

import numpy as np
import pytest

from stages.body.limits import load_joint_limits
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.track.refine import (Pairs, RefineParams, energy_and_gradient, make_pairs, normal_system, refine,
                                 residuals_and_jacobian)


@pytest.fixture(scope="module")
def toy():
    return BodyModel.from_arrays(make_toy_model())


@pytest.fixture(scope="module")
def limits():
    return load_joint_limits()


def _scene(toy, limits, seed):
    """A posed toy body 2.5 m in front of the camera and its visible points (with 2 mm noise)."""
    rng = np.random.default_rng(seed)
    pose = limits.clamp(rng.normal(size=72) * 0.2)
    pose[:3] = [np.pi, 0.0, 0.0]  # camera frame: y down, so turn the model upside up
    trans = np.array([0.0, 0.0, 2.5])
    betas = rng.normal(size=10) * 0.5
    pairs = make_pairs(toy, np.r_[pose, betas, trans], toy.forward(pose, betas, trans).vertices[0],
                       np.arange(toy.n_verts), max_pair_m=1e-9)
    points = pairs.points + rng.normal(size=pairs.points.shape) * 0.002
    return pose, betas, trans, points, rng


@pytest.mark.parametrize("tangential,temporal,prior,stature", [(1.0, (), (), 0.0),
                                                               (0.3, tuple(np.linspace(1.0, 30.0, 24)),
                                                                tuple(np.linspace(0.0, 5.0, 24)), 1.3)])
def test_gradient_matches_central_differences(toy, limits, tangential, temporal, prior, stature):
    pose, betas, trans, points, rng = _scene(toy, limits, 0)
    theta = np.r_[pose, betas, trans] + rng.normal(size=85) * 0.05
    theta[5] += 1.0  # push a component outside its limits so that E2 is active
    prev = pose + rng.normal(size=72) * 0.1
    params = RefineParams(tangential_weight=tangential, temporal_weights=temporal, pose_prior=prior,
                          stature_m=stature)
    pairs = make_pairs(toy, theta, points, np.arange(toy.n_verts), 0.2)
    assert len(pairs.points) > 50
    e, g = energy_and_gradient(theta, toy, pairs, limits, prev, params)
    h = 1e-6
    dirs = rng.normal(size=(12, 85))  # directional derivatives along random directions
    fd = np.array([(energy_and_gradient(theta + h * d, toy, pairs, limits, prev, params)[0]
                    - energy_and_gradient(theta - h * d, toy, pairs, limits, prev, params)[0]) / (2 * h)
                   for d in dirs])
    assert np.abs(dirs @ g - fd).max() / np.abs(fd).max() < 1e-5
    r, J = residuals_and_jacobian(theta, toy, pairs, limits, prev, params)  # same energy as squares
    np.testing.assert_allclose(r @ r, e, rtol=1e-12)
    np.testing.assert_allclose(2 * J.T @ r, g, rtol=1e-9, atol=1e-9 * np.abs(g).max())


def _assert_same_system(system, r, J):
    """normal_system's (A, g, E) against the multiplied-out residuals and Jacobian."""
    A, g, e = system
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-9, atol=1e-10 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-9, atol=1e-10 * np.abs(J.T @ r).max())
    np.testing.assert_allclose(e, r @ r, rtol=1e-10)


@pytest.mark.parametrize("tangential,temporal,prior,stature", [(1.0, (), (), 0.0),
                                                               (0.3, tuple(np.linspace(1.0, 30.0, 24)),
                                                                tuple(np.linspace(0.0, 5.0, 24)), 1.3)])
def test_normal_system_equals_the_multiplied_out_jacobian(toy, limits, tangential, temporal, prior, stature):
    """E1's pairs grouped per vertex give the J^T J, J^T r and E of one row per pair, with
    every term on (a limit violated, the temporal term, the pose prior, a told stature)."""
    pose, betas, trans, points, rng = _scene(toy, limits, 1)
    theta = np.r_[pose, betas, trans] + rng.normal(size=85) * 0.05
    theta[5] += 1.0
    prev = pose + rng.normal(size=72) * 0.1
    params = RefineParams(tangential_weight=tangential, temporal_weights=temporal, pose_prior=prior,
                          stature_m=stature)
    pairs = make_pairs(toy, theta, points, np.arange(toy.n_verts), 0.2)
    assert len(pairs.points) > 1.5 * len(pairs.vertex_ids)  # vertices with several pairs: the grouping matters
    _assert_same_system(normal_system(theta, toy, pairs, limits, prev, params),
                        *residuals_and_jacobian(theta, toy, pairs, limits, prev, params))
    # pairs a caller made with a normal per point (not per vertex) are summed one by one
    per_point = pairs.normals + rng.normal(size=pairs.normals.shape) * 0.3
    odd = Pairs(pairs.vertex_ids, pairs.slot, pairs.points, per_point / np.linalg.norm(per_point, axis=1)[:, None])
    _assert_same_system(normal_system(theta, toy, odd, limits, prev, params),
                        *residuals_and_jacobian(theta, toy, odd, limits, prev, params))


@pytest.mark.parametrize("method,max_iter,tol_m", [("lbfgsb", 60, 0.012), ("least_squares", 10, 0.012),
                                                   ("gauss_newton", 15, 0.006)])  # tol_m: mean vertex error
def test_refine_lowers_the_energy_and_recovers_the_pose(toy, limits, method, max_iter, tol_m):
    pose, betas, trans, points, rng = _scene(toy, limits, 1)
    start_pose = limits.clamp(pose + rng.normal(size=72) * 0.05)
    start_trans = trans + rng.normal(size=3) * 0.02
    copies = start_pose.copy(), points.copy()
    params = RefineParams(n_outer=3, max_iter=max_iter, method=method)
    res = refine(toy, points, start_pose, betas, start_trans, params, pose_prev=pose, limits=limits)
    assert res.energy_end < 0.5 * res.energy_start
    assert np.array_equal(start_pose, copies[0]) and np.array_equal(points, copies[1])
    v_true = toy.forward(pose, betas, trans).vertices[0]
    err_start = np.linalg.norm(toy.forward(start_pose, betas, start_trans).vertices[0] - v_true, axis=1).mean()
    err_end = np.linalg.norm(toy.forward(res.pose, res.betas, res.trans).vertices[0] - v_true, axis=1).mean()
    assert err_end < 0.5 * err_start and err_end < tol_m  # re-pairing at every step converges further
    assert res.rms_m < 1.75 * tol_m  # nearest-vertex pairs on the coarse toy; the noise alone gives 3.5 mm


def test_single_outer_step_is_monotone_for_fixed_pairs(toy, limits):
    pose, betas, trans, points, rng = _scene(toy, limits, 2)
    start = np.r_[limits.clamp(pose + rng.normal(size=72) * 0.05), betas, trans]
    params = RefineParams(n_outer=1, max_iter=20, optimise_shape=False, method="lbfgsb")
    res = refine(toy, points, start[:72], start[72:82], start[82:], params, limits=limits)
    assert res.energy_end <= res.energy_start
    np.testing.assert_array_equal(res.betas, betas)  # shape held fixed


def test_limits_pull_the_pose_back(toy, limits):
    pose = np.zeros(72)
    pose[3 * 4] = -1.0  # left knee bent backwards, far outside its limits
    params = RefineParams(alpha=0.0, gamma=0.0, shape_prior=0.0, n_outer=1, max_iter=50, method="lbfgsb")
    res = refine(toy, np.zeros((0, 3)), pose, np.zeros(10), np.zeros(3), params, limits=limits)
    assert limits.contains(res.pose, tol=1e-4) and res.energy_end < 1e-6 < res.energy_start


def test_gauss_newton_holds_shape_and_respects_limits(toy, limits):
    pose, betas, trans, points, rng = _scene(toy, limits, 3)
    start = limits.clamp(pose + rng.normal(size=72) * 0.05)
    res = refine(toy, points, start, betas, trans, RefineParams(optimise_shape=False, max_iter=10), limits=limits)
    np.testing.assert_array_equal(res.betas, betas)
    assert res.energy_end < res.energy_start
    assert np.abs(limits.violation(res.pose)).max() < 0.05  # E2 is a soft penalty


def test_vertex_normals_point_outwards():
    import trimesh

    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    from stages.track.refine import vertex_normals

    n = vertex_normals(np.asarray(box.vertices), np.asarray(box.faces))
    assert np.all(np.einsum("nc,nc->n", n, box.vertices) > 0)


def test_bad_points_shape(toy):
    with pytest.raises(ValueError, match="points"):
        refine(toy, np.zeros((4, 2)), np.zeros(72), np.zeros(10), np.zeros(3))


def test_point_to_plane_weight_discounts_only_the_tangential_error(toy, limits):
    """E1 with tangential_weight w: a shift along each pair's normal costs as at w = 1, a
    shift across it costs w times as much (known answer for fixed pairs)."""
    pose, betas, trans, points, rng = _scene(toy, limits, 4)
    theta = np.r_[pose, betas, trans]
    pairs = make_pairs(toy, theta, points, np.arange(toy.n_verts), 0.2)
    n = pairs.normals
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    exact = Pairs(pairs.vertex_ids, pairs.slot, toy.forward(pose, betas, trans).vertices[0][pairs.vertex_ids[pairs.slot]],
                  n)
    t = np.cross(n, rng.normal(size=n.shape))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    base = dict(beta=0.0, gamma=0.0, shape_prior=0.0)
    for w in (1.0, 0.3):
        p = RefineParams(tangential_weight=w, **base)
        e_n, _ = energy_and_gradient(theta, toy, Pairs(exact.vertex_ids, exact.slot, exact.points + 0.01 * n, n),
                                     limits, None, p)
        e_t, _ = energy_and_gradient(theta, toy, Pairs(exact.vertex_ids, exact.slot, exact.points + 0.01 * t, n),
                                     limits, None, p)
        np.testing.assert_allclose(e_n, p.alpha * 1e-4, rtol=1e-9)
        np.testing.assert_allclose(e_t, w * p.alpha * 1e-4, rtol=1e-9)


def test_pose_prior_holds_its_joints_at_rest(toy, limits):
    """Points of a pose with rotated ankles: a strong prior on the ankles keeps them near
    rest, the fit without it follows the points."""
    pose, betas, trans, points, rng = _scene(toy, limits, 3)
    start = pose + rng.normal(size=72) * 0.05
    start[:3] = pose[:3]
    prior = np.zeros(24)
    prior[[7, 8]] = 1e4  # the ankles
    res = refine(toy, points, start, betas, trans, RefineParams(method="gauss_newton", max_iter=15,
                                                                pose_prior=tuple(prior)), limits=limits)
    free = refine(toy, points, start, betas, trans, RefineParams(method="gauss_newton", max_iter=15), limits=limits)
    held = np.linalg.norm(res.pose.reshape(24, 3)[[7, 8]], axis=1)
    assert held.max() < 0.02  # radians: at rest
    assert np.linalg.norm(free.pose.reshape(24, 3)[[7, 8]], axis=1).max() > 5 * held.max()


def test_pose_prior_per_component_holds_only_its_components(toy, limits):
    """A (72,) prior on one axis of each ankle holds that axis at rest and leaves the ankles'
    other axes free to follow the points (a (24,) prior holds all three: the test above); a
    weight vector of another length is refused."""
    pose, betas, trans, points, rng = _scene(toy, limits, 3)
    start = pose + rng.normal(size=72) * 0.05
    start[:3] = pose[:3]
    held_k = [3 * 7 + 1, 3 * 8 + 1]  # the ankles' y components
    free_k = [3 * 7, 3 * 7 + 2, 3 * 8, 3 * 8 + 2]
    prior = np.zeros(72)
    prior[held_k] = 1e4
    params = RefineParams(method="gauss_newton", max_iter=15)
    res = refine(toy, points, start, betas, trans, replace(params, pose_prior=tuple(prior)), limits=limits)
    free = refine(toy, points, start, betas, trans, params, limits=limits)
    assert np.abs(res.pose[held_k]).max() < 0.02
    assert np.abs(free.pose[held_k]).max() > 5 * np.abs(res.pose[held_k]).max()
    # the ankles' other components are not held: they turn as the points say (0.3 rad here),
    # where the per-joint prior holds all three at rest
    assert np.abs(res.pose[free_k]).max() > 0.2
    assert np.abs(free.pose[free_k]).max() > 0.2
    with pytest.raises(ValueError, match="pose_prior"):
        refine(toy, points, start, betas, trans, replace(params, pose_prior=tuple(np.ones(25))), limits=limits)


def test_gauss_newton_max_iter_counts_accepted_steps(toy, limits):
    """A far start with almost no damping: the first full Gauss-Newton steps overshoot and
    are rejected. Those cost one model evaluation each and must not use up max_iter (when
    they did, a 6-step fit of a T pose from a fair start was spent on rejections)."""
    pose, betas, trans, points, rng = _scene(toy, limits, 4)
    start = limits.clamp(pose + rng.normal(size=72) * 0.4)
    params = RefineParams(max_iter=6, damping=1e-9, optimise_shape=False, max_pair_m=0.3)
    res = refine(toy, points, start, betas, trans + [0.05, -0.08, 0.06], params, limits=limits)
    assert res.n_rejected > 0, "the scenario should provoke rejected steps"
    assert res.n_accepted == 6
    assert res.energy_end < 0.5 * res.energy_start


def test_forward_energy_matches_the_squares_with_every_term(toy, limits):
    """The Levenberg-Marquardt acceptance test (a forward pass only) sees the same energy as
    the residuals it minimises, pose prior and temporal term included."""
    from stages.track.refine import _energy
    pose, betas, trans, points, rng = _scene(toy, limits, 4)
    theta = np.r_[pose, betas, trans] + rng.normal(size=85) * 0.05
    params = RefineParams(tangential_weight=0.3, pose_prior=tuple(np.linspace(0.0, 5.0, 24)))
    prev = pose + rng.normal(size=72) * 0.1
    pairs = make_pairs(toy, theta, points, np.arange(toy.n_verts), 0.2)
    r, _ = residuals_and_jacobian(theta, toy, pairs, limits, prev, params)
    np.testing.assert_allclose(_energy(theta, toy, pairs, limits, prev, params), r @ r, rtol=1e-10)


def test_gauss_newton_rel_tol_stops_once_a_step_gains_little(toy, limits):
    """``rel_tol``: the refinement stops after the first accepted step that lowers the energy
    by under that fraction, at nearly the energy of running every step; 0 runs them all."""
    pose, betas, trans, points, rng = _scene(toy, limits, 5)
    start = limits.clamp(pose + rng.normal(size=72) * 0.05)
    base = RefineParams(max_iter=20, optimise_shape=False)
    full = refine(toy, points, start, betas, trans + 0.01, base, pose_prev=pose, limits=limits)
    short = refine(toy, points, start, betas, trans + 0.01, replace(base, rel_tol=1e-3), pose_prev=pose,
                   limits=limits)
    assert full.n_accepted == 20
    assert 1 < short.n_accepted < 20
    assert short.energy_end < 0.1 * short.energy_start
    assert short.energy_end < 1.05 * full.energy_end
    v_true = toy.forward(pose, betas, trans).vertices[0]
    err = np.linalg.norm(toy.forward(short.pose, short.betas, short.trans).vertices[0] - v_true, axis=1).mean()
    assert err < 0.006


def test_a_told_stature_holds_the_shape_where_the_points_leave_it_open(toy, limits):
    """With points on the lower body alone the height is free: the fit keeps the start's.
    Told the subject's height, the fit lands on it, and nearer the true shape."""
    pose, betas, trans, points, rng = _scene(toy, limits, 4)
    true_h = toy.stature_m(betas)
    low = points[points[:, 1] > np.median(points[:, 1])]  # camera y down: the lower half
    start = np.zeros(10)
    free = refine(toy, low, pose, start, trans, RefineParams(max_iter=15), limits=limits)
    told = refine(toy, low, pose, start, trans, RefineParams(max_iter=15, stature_m=true_h), limits=limits)
    assert abs(toy.stature_m(told.betas) - true_h) < 0.003
    assert abs(toy.stature_m(free.betas) - true_h) > 3 * abs(toy.stature_m(told.betas) - true_h)
    from stages.track.chain import TrackParams

    for bad in (3.5, -1.0, float("nan")):  # not a person's height; 0 is "not told"
        with pytest.raises(ValueError, match="stature_m"):
            TrackParams(stature_m=bad)
    assert TrackParams(stature_m=0.0).stature_m == 0.0
