"""Free space of a segmented depth frame (stages/track/freespace.py) and the refinement's
free-space term E4 (stages/track/refine.py)."""

import numpy as np
import pytest

from stages.body.limits import load_joint_limits
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.seq.camera import Camera
from stages.seq.render import depth_to_mm, render_depth
from stages.track.freespace import depth_view, free_space_targets
from stages.track.refine import (FreeSpace, RefineParams, energy_and_gradient, make_pairs, normal_system, refine,
                                 residuals_and_jacobian)

CAM = Camera(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)


def _wall(hole: bool = False) -> np.ndarray:
    """A 2 m deep rectangle over columns 20-43, rows 10-37 (mm), optionally with a 1-pixel hole."""
    d = np.zeros((48, 64), np.uint16)
    d[10:38, 20:44] = 2000
    if hole:
        d[20, 30] = 0
    return d


def _at(row: float, col: float, z: float) -> np.ndarray:
    """The camera-frame point at depth z through pixel (row, col)'s centre (whole coordinates,
    as ``Camera.rays`` has the depth's pixels)."""
    return np.array([(col - CAM.cx) / CAM.fx * z, (row - CAM.cy) / CAM.fy * z, z])


def test_targets_in_front_outside_and_behind():
    view = depth_view(_wall(), CAM)
    v = np.stack([_at(20, 30, 1.5),    # in front of the wall: pushed back along its ray
                  _at(20, 30, 2.5),    # behind it: hidden, says nothing
                  _at(20, 10, 2.0),    # left of the silhouette: to its nearest column (20)
                  _at(20, 21, 2.0),    # on the wall, inside: nothing
                  _at(20, 30, -1.0),   # behind the camera: nothing
                  _at(20, 90, 2.0)])   # outside the image: nothing
    idx, tgt = free_space_targets(view, v, tol_m=0.02)
    assert idx.tolist() == [0, 2]
    np.testing.assert_allclose(tgt[0], v[0] * (1.98 / 1.5))  # the same ray, at the wall less the tolerance
    uv = CAM.project(tgt[1:2])[0]
    np.testing.assert_allclose(uv, [20.0, 20.0], atol=1e-4)  # through the nearest silhouette pixel's centre
    assert tgt[1, 2] == pytest.approx(2.0)  # at the vertex's depth
    # 10 pixels out at 2 m is 0.4 m sideways: beyond max_m it says nothing (a limb far off)
    assert free_space_targets(view, v, tol_m=0.02, max_m=0.5)[0].tolist() == [0, 2]
    assert free_space_targets(view, v, tol_m=0.02, max_m=0.3)[0].tolist() == [0]


def test_max_m_measures_each_axis_by_its_own_focal_length():
    """A camera whose pixels are not square (fy = 2 fx): 10 rows above the wall are half as
    far sideways as 10 columns beside it. Before 25 Dec (thirty-eighth) both were scaled by
    fx, and the vertex above counted as 0.4 m out."""
    cam = Camera(width=64, height=48, fx=50.0, fy=100.0, cx=32.0, cy=24.0)
    view = depth_view(_wall(), cam)
    at = lambda row, col, z: np.array([(col - cam.cx) / cam.fx * z, (row - cam.cy) / cam.fy * z, z])  # noqa: E731
    beside, above = at(20, 10, 2.0), at(0, 30, 2.0)  # 10 px left of column 20; 10 px above row 10
    assert view.outside_px[20, 10] == pytest.approx(10.0) and view.outside_px[0, 30] == pytest.approx(10.0)
    # beside: 10 / 50 x 2 m = 0.4 m out; above: 10 / 100 x 2 m = 0.2 m
    assert free_space_targets(view, np.stack([beside, above]), max_m=0.3)[0].tolist() == [1]
    assert free_space_targets(view, np.stack([beside, above]), max_m=0.5)[0].tolist() == [0, 1]


def test_a_vertex_reads_the_pixel_whose_centre_is_nearest():
    """Pixel c's depth is measured along the ray through u = c: a vertex projecting 0.4 px
    left of the wall's first column is on it, one 0.6 px left is outside and goes to that
    column's centre."""
    view = depth_view(_wall(), CAM)
    on, off = _at(20, 19.6, 2.0), _at(20, 19.4, 2.0)
    idx, tgt = free_space_targets(view, np.stack([on, off]), tol_m=0.02, margin_px=0.5)
    assert idx.tolist() == [1]
    np.testing.assert_allclose(CAM.project(tgt)[0], [20.0, 20.0], atol=1e-4)
    # in front of the wall by more than the tolerance, within half a pixel of its last column
    idx, _ = free_space_targets(view, np.stack([_at(20, 43.4, 1.9), _at(20, 43.6, 1.9)]), tol_m=0.02)
    assert idx.tolist() == [0]  # the second reads column 44, outside the wall by 1 px, within the margin


def test_tolerance_and_closed_holes():
    view = depth_view(_wall(hole=True), CAM)
    assert view.inside[20, 30]  # a sensor hole inside the subject is not free space
    idx, _ = free_space_targets(view, np.stack([_at(20, 30, 1.99), _at(20, 30, 1.97), _at(20, 30, 2.3)]), tol_m=0.02)
    assert idx.tolist() == [1]  # within the tolerance: allowed; nearer: in front; behind the hole: hidden
    with pytest.raises(ValueError, match="depth must be"):
        depth_view(np.zeros((10, 10), np.uint16), CAM)


def test_an_empty_frame_says_nothing():
    view = depth_view(np.zeros((48, 64), np.uint16), CAM)
    assert not view.inside.any()
    assert len(free_space_targets(view, np.stack([_at(20, 30, 2.0)]), max_m=np.inf)[0]) == 0


def test_run_gives_the_chain_the_frames_depth_view(toy, monkeypatch):
    """chain.run builds the DepthView from ``depth`` and ``meta`` (frame 0 and later frames),
    and builds none when the weight of that frame's term is 0; frame 0 gets the camera
    from ``meta`` either way."""
    from dataclasses import replace

    from runner.types import Mesh
    from stages.track import chain
    seen, cams = [], []
    state = {"pose": None, "betas": None, "trans": None, "flagged": np.asarray(False)}
    # initial_frame(model, cloud, markers, frame, params, view, camera)
    monkeypatch.setattr(chain, "initial_frame", lambda *a: cams.append(a[6]) or seen.append(("init", a[5])) or state)
    monkeypatch.setattr(chain, "track_frame", lambda *a, **k: seen.append(("track", a[6])) or state)
    monkeypatch.setattr(chain, "posed_mesh", lambda *a: (Mesh(np.zeros((1, 3)), np.zeros((0, 3), np.int32)), None))
    monkeypatch.setattr(chain.BodyModel, "from_arrays", staticmethod(lambda m: toy))
    cloud = Mesh(np.zeros((1, 3)), np.zeros((0, 3), np.int32))
    depth, meta = {"depth_mm": _wall()}, {"camera": CAM.to_json()}
    on, off = chain.TrackParams(), replace(chain.TrackParams(), free_space_weight=0.0, free_space_init_weight=0.0)
    for params in (on, off):
        for prev in (None, state):
            chain.run(params, model={}, markers=None, cloud=cloud, cloud_prev=None if prev is None else cloud,
                      aligned=None, state_prev=prev, frame=0, depth=depth, meta=meta)
    assert [w for w, _ in seen] == ["init", "track", "init", "track"]
    views = [v for _, v in seen]
    assert views[0] is not None and views[0].inside[20, 30] and not views[0].inside[0, 0]
    assert views[1] is not None
    assert views[2] is None and views[3] is None
    assert len(cams) == 2 and all(c == CAM for c in cams)


def test_depth_edge_is_not_free_space_beside_a_nearer_surface():
    d = _wall()
    d[10:38, 32:44] = 1500  # a nearer block over the right half: a depth edge at column 32
    view = depth_view(d, CAM)
    idx, _ = free_space_targets(view, np.stack([_at(20, 31, 1.6), _at(20, 24, 1.6)]), tol_m=0.02)
    assert idx.tolist() == [1]  # beside the edge the nearer surface counts; far from it, in front


@pytest.fixture(scope="module")
def toy():
    return BodyModel.from_arrays(make_toy_model())


def _scene(toy):
    """The toy body upright 2.5 m away, rendered (a 160 x 120 camera), its points and pose."""
    cam = Camera(width=160, height=120, fx=120.0, fy=120.0, cx=80.0, cy=60.0)
    pose = np.zeros(72)
    pose[:3] = [np.pi, 0.0, 0.0]  # y down: upside up
    betas, trans = np.zeros(10), np.array([0.0, 0.0, 2.5])
    v = toy.forward(pose, betas, trans).vertices[0]
    depth = render_depth(v, toy.faces, cam).depth_m
    rows, cols = np.nonzero(depth)
    pts = cam.rays_at(rows, cols).astype(np.float64) * depth[rows, cols, None]
    return cam, pose, betas, trans, depth_to_mm(depth), pts


def test_body_in_its_own_view_has_no_free_space_pairs_and_a_moved_one_does(toy):
    cam, pose, betas, trans, depth_mm, pts = _scene(toy)
    fs = FreeSpace(depth_view(depth_mm, cam), np.arange(toy.n_verts), weight=1.0)
    theta = np.r_[pose, betas, trans]
    assert make_pairs(toy, theta, pts, np.arange(toy.n_verts), 0.1, fs).n_data is None  # nothing added
    moved = theta.copy()
    moved[-3:] += [0.15, 0.0, -0.2]  # sideways and nearer: out of the silhouette, in front of the wall
    pairs = make_pairs(toy, moved, pts, np.arange(toy.n_verts), 0.1, fs)
    assert pairs.n_data is not None and len(pairs.points) > pairs.n_data
    assert np.all(pairs.weights[pairs.n_data:] == 1.0)


def test_gradient_with_free_space_pairs(toy):
    cam, pose, betas, trans, depth_mm, pts = _scene(toy)
    limits = load_joint_limits()
    rng = np.random.default_rng(3)
    theta = np.r_[pose, betas, trans] + rng.normal(size=85) * 0.05
    theta[-3:] += [0.1, 0.0, -0.1]
    params = RefineParams(tangential_weight=0.3)
    fs = FreeSpace(depth_view(depth_mm, cam), np.arange(toy.n_verts), weight=2.5)
    pairs = make_pairs(toy, theta, pts, np.arange(toy.n_verts), 0.2, fs)
    assert len(pairs.points) - pairs.n_data > 10
    e, g = energy_and_gradient(theta, toy, pairs, limits, None, params)
    h = 1e-6
    dirs = rng.normal(size=(8, 85))
    fd = np.array([(energy_and_gradient(theta + h * d, toy, pairs, limits, None, params)[0]
                    - energy_and_gradient(theta - h * d, toy, pairs, limits, None, params)[0]) / (2 * h) for d in dirs])
    assert np.abs(dirs @ g - fd).max() / np.abs(fd).max() < 1e-5
    r, J = residuals_and_jacobian(theta, toy, pairs, limits, None, params)
    np.testing.assert_allclose(r @ r, e, rtol=1e-12)
    np.testing.assert_allclose(2 * J.T @ r, g, rtol=1e-9, atol=1e-9 * np.abs(g).max())
    # the Gauss-Newton system formed without the Jacobian (E1 grouped per vertex, E4 per pair)
    A, g2, e2 = normal_system(theta, toy, pairs, limits, None, params)
    np.testing.assert_allclose(A, J.T @ J, rtol=1e-9, atol=1e-10 * np.abs(J.T @ J).max())
    np.testing.assert_allclose(2 * g2, g, rtol=1e-9, atol=1e-9 * np.abs(g).max())
    np.testing.assert_allclose(e2, e, rtol=1e-10)


def _arm_cut(toy, pose, betas, trans, pts, margin_m=0.0):
    """The toy's left arm (vertex mask), the points nearer the rest of the body than the
    arm by more than ``margin_m`` (the arm's points cut away, as when a limb is lost), and
    the pose with that arm raised 0.9 rad at the shoulder, into empty space."""
    v_true = toy.forward(pose, betas, trans).vertices[0]
    owner = np.argmax(np.asarray(toy.weights), axis=1)
    names = list(toy.joint_names)
    arm = np.isin(owner, [names.index(n) for n in ("left_shoulder", "left_elbow", "left_wrist", "left_hand")])
    d_arm = np.linalg.norm(pts[:, None, :] - v_true[arm][None, :, :], axis=2).min(axis=1)
    d_rest = np.linalg.norm(pts[:, None, :] - v_true[~arm][None, :, :], axis=2).min(axis=1)
    raised = pose.copy()
    j = names.index("left_shoulder")
    raised[3 * j:3 * j + 3] += [0.0, 0.0, 0.9]
    return arm, pts[d_rest < d_arm - margin_m], raised


def test_free_space_pulls_a_limb_that_no_point_sees(toy):
    """The points of one arm cut away (as when a limb is lost), the arm raised into empty
    space: without E4 no point pulls it back; with it the arm returns into the silhouette."""
    cam, pose, betas, trans, depth_mm, pts = _scene(toy)
    v_true = toy.forward(pose, betas, trans).vertices[0]
    arm, kept, start = _arm_cut(toy, pose, betas, trans, pts)
    assert len(kept) < len(pts) - 30
    view = depth_view(depth_mm, cam)
    params = dict(max_iter=15, optimise_shape=False, max_pair_m=0.05)
    off = refine(toy, kept, start, betas, trans, RefineParams(**params))
    on = refine(toy, kept, start, betas, trans, RefineParams(free_space_weight=1.0, **params), view=view)

    def violations(p, t):
        return len(free_space_targets(view, toy.forward(p, betas, t).vertices[0])[0])

    def arm_error(p, t):
        return np.linalg.norm(toy.forward(p, betas, t).vertices[0][arm] - v_true[arm], axis=1).mean()

    assert violations(start, trans) > 20
    assert violations(on.pose, on.trans) < 0.3 * violations(off.pose, off.trans)
    # one-sided: the arm may end anywhere the camera sees no free space, so nearer, not on it
    # (0.71 of it here: a pixel of this small camera is 2 cm at the body, so where on the
    # outline the arm is held shifts by whole centimetres with the pixel convention)
    assert arm_error(on.pose, on.trans) < 0.75 * arm_error(off.pose, off.trans)
    assert arm_error(off.pose, off.trans) > 0.95 * arm_error(start, trans)  # nothing else moved it


def test_free_space_ids_leave_out_the_named_joints(toy):
    from dataclasses import replace

    from stages.track import chain
    params = replace(chain.TrackParams(), sub_body_vertices=10_000)  # the toy's whole (face) vertex set
    every = chain._free_space_ids(toy, replace(params, free_space_skip=()))
    assert len(every) > 0.9 * toy.n_verts
    kept = chain._free_space_ids(toy, params)
    owner = np.argmax(np.asarray(toy.weights), axis=1)
    names = list(toy.joint_names)
    skipped = np.isin(owner[every], [names.index(n) for n in params.free_space_skip])
    assert skipped.any() and set(kept.tolist()) == set(every[~skipped].tolist())
    with pytest.raises(ValueError, match="unknown joints"):
        chain._free_space_ids(toy, replace(params, free_space_skip=("left_paw",)))


def test_chain_score_counts_free_space(toy):
    """The chain's candidate score (``chain._score``) adds the free-space term: an arm raised
    into seen free space, whose own points were cut away, explains the other points as well
    as the arm where it belongs, and only the free-space part tells the two apart."""
    from dataclasses import replace

    from stages.track import chain
    cam, pose, betas, trans, depth_mm, pts = _scene(toy)
    _, kept, raised = _arm_cut(toy, pose, betas, trans, pts, margin_m=0.02)
    params = replace(chain.TrackParams(), sub_body_vertices=10_000, free_space_skip=(), free_space_max_m=1.0)
    fs = chain._FreeSpaceScore(depth_view(depth_mm, cam), chain._free_space_ids(toy, params), params)
    plain = [chain._score(toy, kept, p, betas, trans) for p in (pose, raised)]
    with_fs = [chain._score(toy, kept, p, betas, trans, fs) for p in (pose, raised)]
    assert abs(plain[1] - plain[0]) < 0.002  # the points alone hardly tell them apart
    assert with_fs[0] == pytest.approx(plain[0])  # in its own rendering: nothing in free space
    v = toy.forward(raised, betas, trans).vertices[0][fs.ids]
    idx, tgt = free_space_targets(fs.view, v, params.free_space_tol_m, params.free_space_margin_px, 1.0)
    assert len(idx) > 20
    expected = plain[1] + params.free_space_weight * np.linalg.norm(v[idx] - tgt, axis=1).sum() / len(kept)
    assert with_fs[1] == pytest.approx(expected)
    assert with_fs[1] > with_fs[0] + 0.005
    off = replace(params, free_space_weight=0.0)
    assert chain._score(toy, kept, raised, betas, trans, chain._FreeSpaceScore(fs.view, fs.ids, off)) == plain[1]


def test_initial_shape_restarts_keep_only_what_fits_better(toy, monkeypatch):
    """Frame 0's shape restarts (``chain._shape_restarts``): each refit starts from the kept
    betas plus seeded noise and is kept only when ``chain._score`` falls; the same input gives
    the same result, and 0 restarts leave the fit as it was. (The refinement is replaced by
    the identity here, so that what is kept is decided by the score alone.)"""
    from dataclasses import replace

    from stages.track import chain
    cam, pose, betas, trans, depth_mm, pts = _scene(toy)
    monkeypatch.setattr(chain, "_refine", lambda model, p, po, b, t, *a, **k: (po, np.asarray(b, np.float64), t))
    view = depth_view(depth_mm, cam)
    start = betas.copy()
    start[:3] = [2.0, -1.5, 1.0]  # a shape away from the rendered one (betas 0)
    params = replace(chain.TrackParams(), sub_body_vertices=10_000, init_shape_restarts=12,
                     init_shape_restart_sd=0.7)
    fs = chain._FreeSpaceScore(view, chain._init_fs_ids(toy, params, view),
                               replace(params, free_space_weight=params.free_space_init_weight,
                                       free_space_max_m=float("inf")))
    tries = []
    real_score = chain._score
    monkeypatch.setattr(chain, "_score", lambda *a, **k: tries.append(real_score(*a, **k)) or tries[-1])
    out = chain._shape_restarts(toy, pts, pose, start, trans, params, view)
    assert len(tries) == 1 + params.init_shape_restarts
    kept = real_score(toy, pts, out[0], out[1], out[2], fs)
    assert kept == pytest.approx(min(tries))  # the best of the chain of kept refits
    assert kept < tries[0]  # some restart fitted better than the start's shape
    again = chain._shape_restarts(toy, pts, pose, start, trans, params, view)
    np.testing.assert_array_equal(again[1], out[1])  # seeded
    none = chain._shape_restarts(toy, pts, pose, start, trans, replace(params, init_shape_restarts=0), view)
    np.testing.assert_array_equal(none[1], start)
