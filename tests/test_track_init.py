"""Automatic initialisation (stages/track/init.py): any heading about the vertical."""

from dataclasses import replace

import numpy as np
import pytest
from pykdtree.kdtree import KDTree
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel, facing
from stages.seq.synth import SynthParams, run as synth_run
from stages.track import chain
from stages.body.limits import load_joint_limits
from stages.seq.camera import Camera
from stages.seq.render import depth_to_mm, render_depth
from stages.track.bodyfit import fit_residual, in_view, make_sub_body, posed_mesh, visible_ids
from stages.track.meshops import vertex_normals, visible_vertex_mask
from stages.track.init import (
    BODY_HALF_DEPTH_M,
    LIMBS,
    R_CAM_FROM_MODEL_AWAY,
    R_CAM_FROM_MODEL_FACING,
    SCORE_VERTICES,
    _SubBodyScore,
    FINAL_ITERS,
    arms_pose,
    automatic_finalists,
    centre_in_view,
    limb_candidates,
    limb_hypotheses,
    limb_search,
    mirror_hidden_limbs,
    mirrored,
    place,
    placements,
    r_cam_from_model,
    two_sided_residual,
)
from stages.track.triangulate import TriangulateParams, run as tri_run


def test_headings_start_at_facing_and_away():
    np.testing.assert_allclose(r_cam_from_model(0.0), R_CAM_FROM_MODEL_FACING, atol=1e-12)
    np.testing.assert_allclose(r_cam_from_model(180.0), R_CAM_FROM_MODEL_AWAY, atol=1e-12)
    R = r_cam_from_model(90.0)
    np.testing.assert_allclose(R @ [0.0, 1.0, 0.0], [0.0, -1.0, 0.0], atol=1e-12)  # still upright
    np.testing.assert_allclose(np.linalg.det(R), 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("yaw", [120.0, 240.0])
def test_automatic_init_finds_a_subject_turned_obliquely(default_model_arrays, yaw):
    """Facing-or-away hypotheses alone left these at 150-170 mm mean joint error."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, yaw_deg=yaw), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, chain.TrackParams())
    err = np.linalg.norm(state["joints"] - seq["gt_params"]["joints"][0], axis=1).mean()
    assert err < 0.06, f"yaw {yaw}: mean joint error {err * 1000:.0f} mm"
    true_front = Rotation.from_rotvec(seq["gt_params"]["pose"][0][:3]).as_matrix()[:, 2]
    front = Rotation.from_rotvec(state["pose"][:3]).as_matrix()[:, 2]
    assert front @ true_front > np.cos(np.deg2rad(30.0)), f"yaw {yaw}: heading off by more than 30 degrees"


@pytest.mark.slow
def test_a_side_on_start_also_offers_its_mirror_image_the_other_way_round(default_model_arrays):
    """Side-on, another heading than facing or away wins; its fit turned 180 degrees about
    the vertical is fitted too and offered beside it, as facing and away are: a side-on
    view hardly says which way the subject faces (bench/init.py's side-on walk: 249 -> 28
    mm mean joint error, the walk away from the camera 343 -> 82)."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=4, yaw_deg=90.0), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    fits = automatic_finalists(bm, np.asarray(tri["mesh_sub"].vertices), refine_iters=chain.TrackParams().init_screen_iters)
    assert len(fits) == 2
    fronts = [facing(pose) for pose, _, _ in fits]
    assert fronts[0] @ fronts[1] < -0.5, "the two finalists should face opposite ways"
    for pose, _, _ in fits:  # neither is one of the told headings' fits: both are the side-on pair
        assert abs(facing(pose)[0]) > np.sin(np.deg2rad(30.0))


def _bone_direction(model: BodyModel, pose, root: str, mid: str) -> np.ndarray:
    j = model.forward(pose, np.zeros(10), np.zeros(3)).joints[0]
    d = j[model.joint_names.index(mid)] - j[model.joint_names.index(root)]
    return d / np.linalg.norm(d)


def test_limb_candidates_stay_in_limits_and_reach_up_and_forward(default_model_arrays):
    bm = BodyModel.from_arrays(default_model_arrays)
    limits = load_joint_limits()
    start = arms_pose(bm, 80.0)
    for limb in LIMBS:
        cand = limb_candidates(bm, start, np.zeros(10), limb, limits)
        assert limits.contains(cand).all(), f"{limb[0]}: a candidate outside the joint limits"
        changed = np.flatnonzero(np.any(cand != start, axis=0))
        allowed = {3 * bm.joint_names.index(limb[0]) + k for k in range(3)} | {
            3 * bm.joint_names.index(limb[1]) + k for k in range(3)}
        assert set(changed.tolist()) <= allowed, f"{limb[0]}: other joints changed"
    # the model frame: Y up, Z front; the left arm can be aimed up and forward, the right leg forward
    left_arm = limb_candidates(bm, start, np.zeros(10), LIMBS[0], limits)
    dirs = np.array([_bone_direction(bm, p, "left_shoulder", "left_elbow") for p in left_arm])
    assert (dirs @ [0.0, 1.0, 0.0]).max() > np.cos(np.deg2rad(25.0))
    assert (dirs @ [0.0, 0.0, 1.0]).max() > np.cos(np.deg2rad(25.0))
    right_leg = limb_candidates(bm, start, np.zeros(10), LIMBS[3], limits)
    dirs = np.array([_bone_direction(bm, p, "right_hip", "right_knee") for p in right_leg])
    assert (dirs @ [0.0, 0.0, 1.0]).max() > np.cos(np.deg2rad(30.0))


def test_limb_search_finds_a_raised_arm_and_a_lifted_leg(default_model_arrays):
    """Points of the visible body with the right arm raised and the left thigh lifted; the
    search starts from arms and legs down and must re-aim those two limbs, not the others."""
    bm = BodyModel.from_arrays(default_model_arrays)
    true = arms_pose(bm, 80.0)
    true[3 * bm.joint_names.index("right_shoulder"):][:3] = [0.0, 0.0, np.deg2rad(-70.0)]  # raised 70 above level
    true[3 * bm.joint_names.index("left_hip")] = np.deg2rad(-70.0)  # thigh forward
    true[3 * bm.joint_names.index("left_knee")] = np.deg2rad(60.0)
    start = arms_pose(bm, 80.0)
    true_pose, trans = place(bm, true, R_CAM_FROM_MODEL_FACING, np.array([0.0, 0.0, 2.4]))
    start_pose, _ = place(bm, start, R_CAM_FROM_MODEL_FACING, np.array([0.0, 0.0, 2.4]))
    body, true_joints = posed_mesh(bm, true_pose, np.zeros(10), trans)
    pts = body.vertices[visible_ids(body)]
    found = limb_search(bm, pts, start_pose, np.zeros(10), trans)
    joints = bm.forward(found, np.zeros(10), trans).joints[0]
    err = np.linalg.norm(joints - true_joints, axis=1)
    err_start = np.linalg.norm(bm.forward(start_pose, np.zeros(10), trans).joints[0] - true_joints, axis=1)
    names = bm.joint_names
    for name in ("right_wrist", "left_ankle"):  # the grid is coarse (about 40 degrees): refinement follows
        assert err_start[names.index(name)] > 0.3
        assert err[names.index(name)] < 0.2, f"{name}: {err[names.index(name)] * 1000:.0f} mm off"
    for name in ("left_wrist", "right_ankle"):  # already right: left alone
        assert err[names.index(name)] < 0.03, f"{name} moved: {err[names.index(name)] * 1000:.0f} mm off"
    assert load_joint_limits().contains(found)
    before = two_sided_residual(bm, pts, start_pose, np.zeros(10), trans)
    assert two_sided_residual(bm, pts, found, np.zeros(10), trans) < 0.5 * before


def test_fine_limb_candidates_also_rest_the_distal_joints(default_model_arrays):
    """The fine grid: more candidates than the coarse one, within the limits, changing only
    the limb's root, middle and distal joints; half of them with the distal joints at rest."""
    bm = BodyModel.from_arrays(default_model_arrays)
    limits = load_joint_limits()
    start = arms_pose(bm, 80.0)
    start[3 * bm.joint_names.index("right_ankle"):][:3] = [0.3, 0.2, -0.1]
    start[3 * bm.joint_names.index("left_wrist"):][:3] = [0.4, 0.0, 0.2]
    for limb, distal in ((LIMBS[0], ("left_wrist", "left_hand")), (LIMBS[3], ("right_ankle", "right_foot"))):
        coarse = limb_candidates(bm, start, np.zeros(10), limb, limits)
        fine = limb_candidates(bm, start, np.zeros(10), limb, limits, fine=True)
        assert len(fine) > 2 * len(coarse)
        assert limits.contains(fine).all()
        joints = (limb[0], limb[1]) + distal
        allowed = {3 * bm.joint_names.index(j) + k for j in joints for k in range(3)}
        assert set(np.flatnonzero(np.any(fine != start, axis=0)).tolist()) <= allowed
        d = [3 * bm.joint_names.index(j) + k for j in distal for k in range(3)]
        kept, rested = fine[: len(fine) // 2], fine[len(fine) // 2:]
        np.testing.assert_array_equal(rested[:, d], 0.0)
        np.testing.assert_array_equal(kept[:, d], np.broadcast_to(limits.clamp(start)[d], kept[:, d].shape))


def test_limb_hypotheses_recover_a_leg_that_the_greedy_search_misses(default_model_arrays):
    """The right thigh back 20 degrees and the knee bent 100 (the shin behind, as a dancer's
    leg), the start with that leg across onto the left one's points. The greedy limb search
    alone, refined, left the right ankle 0.26 m off; with each limb's own best candidates
    also refined and judged, the chain's frame-0 step ends on the true pose."""
    bm = BodyModel.from_arrays(default_model_arrays)
    n = bm.joint_names
    true, start = arms_pose(bm, 80.0), arms_pose(bm, 80.0)
    true[3 * n.index("right_hip")] = np.deg2rad(20.0)
    true[3 * n.index("right_knee")] = np.deg2rad(100.0)
    start[3 * n.index("right_hip") + 2] = np.deg2rad(15.0)
    true_pose, trans = place(bm, true, R_CAM_FROM_MODEL_FACING, np.array([0.0, 0.0, 2.4]))
    start_pose, _ = place(bm, start, R_CAM_FROM_MODEL_FACING, np.array([0.0, 0.0, 2.4]))
    body, true_joints = posed_mesh(bm, true_pose, np.zeros(10), trans)
    pts = body.vertices[visible_ids(body)]
    hyps = limb_hypotheses(bm, pts, start_pose, np.zeros(10), trans, per_limb=2)
    assert len(hyps) >= 2
    np.testing.assert_array_equal(hyps[0], limb_search(bm, pts, start_pose, np.zeros(10), trans))
    assert load_joint_limits().contains(np.array(hyps)).all()
    greedy_only = limb_hypotheses(bm, pts, start_pose, np.zeros(10), trans, per_limb=0)
    assert len(greedy_only) == 1 and np.array_equal(greedy_only[0], hyps[0])
    (pose, betas, trans_fit, score), runner_up = chain._initial_limbs_and_runner_up(
        bm, pts, start_pose, np.zeros(10), trans, chain.TrackParams(init_limb_per_limb=2))
    ankle = n.index("right_ankle")
    err = np.linalg.norm(bm.forward(pose, betas, trans_fit).joints[0][ankle] - true_joints[ankle])
    assert err < 0.03, f"right ankle {err * 1000:.0f} mm off"
    assert score < 0.5 * two_sided_residual(bm, pts, start_pose, np.zeros(10), trans)
    # the runner-up: another refined hypothesis, its two-sided residual its own and no lower
    # than the kept fit's (nothing was mirrored here)
    r_pose, r_betas, r_trans, r_score = runner_up
    assert not np.array_equal(r_pose, pose) and r_score >= score
    assert r_score == two_sided_residual(bm, pts, r_pose, r_betas, r_trans)


@pytest.mark.slow
def test_automatic_init_finds_a_kick_start(default_model_arrays):
    """A subject who starts mid-kick (right thigh 70 degrees up, knee bent 40): before the
    limb search the right foot ended about 1 m off (the leg left standing)."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="kick", n_frames=3, seed=3), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][1], meta=seq["meta"])  # frame 1: the kick's peak
    state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, chain.TrackParams())
    err = np.linalg.norm(state["joints"] - seq["gt_params"]["joints"][1], axis=1)
    for name in ("right_knee", "right_ankle", "left_ankle"):
        assert err[bm.joint_names.index(name)] < 0.15, f"{name}: {err[bm.joint_names.index(name)] * 1000:.0f} mm off"


@pytest.mark.parametrize("drop", [0.0, 45.0])
def test_place_puts_the_body_where_its_depth_points_are(default_model_arrays, drop):
    """The depth points of a standing body (T pose, A pose) and the hypothesis placed on
    them: across and up within 3 cm of the truth. The default model's vertices crowd the
    head and hands, so their plain mean put the T pose about 10 cm too low."""
    bm = BodyModel.from_arrays(default_model_arrays)
    true_trans = np.array([0.1, -0.05, 2.5])
    pose = arms_pose(bm, drop)
    pose[:3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING).as_rotvec()
    body = bm.forward(pose, np.zeros(10), true_trans).vertices[0]
    depth = render_depth(body, bm.faces, Camera()).depth_m
    meta = {"camera": Camera().to_json(), "depth_scale": 1000.0}
    pts = np.asarray(tri_run(TriangulateParams(), depth={"depth_mm": depth_to_mm(depth)}, meta=meta)["mesh"].vertices)
    placed_pose, trans = place(bm, arms_pose(bm, drop), R_CAM_FROM_MODEL_FACING, pts.mean(axis=0))
    np.testing.assert_allclose(placed_pose, pose, atol=1e-9)
    err = trans - true_trans
    assert np.abs(err[:2]).max() < 0.03, f"placed {err * 1000} mm off"
    # depth: the hypotheses start BODY_HALF_DEPTH_M behind the points (4 cm deeper than the
    # visible surface's offset: measured to fit better), and the fits close it
    assert abs(err[2] - (BODY_HALF_DEPTH_M - 0.06)) < 0.015, f"placed {err * 1000} mm off"


def test_placements_with_the_camera_centre_the_part_in_the_image(default_model_arrays):
    """A subject 1 m from a camera aimed at its chest (the image ends at the waist): the
    points are of the upper body alone, and centring the whole body on them put the hips
    at the chest, about 30 cm too high. With the camera, the part of the body in the image
    is centred on them; a body wholly in the image is placed exactly as without it."""
    bm = BodyModel.from_arrays(default_model_arrays)
    cam = Camera()
    true_trans = np.array([0.0, 0.55, 1.0])
    pose = arms_pose(bm, 45.0)
    pose[:3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING).as_rotvec()
    body = bm.forward(pose, np.zeros(10), true_trans).vertices[0]
    assert 0.3 < in_view(cam, body).mean() < 0.8  # the legs are out of the image
    depth = render_depth(body, bm.faces, cam).depth_m
    meta = {"camera": cam.to_json(), "depth_scale": 1000.0}
    pts = np.asarray(tri_run(TriangulateParams(), depth={"depth_mm": depth_to_mm(depth)}, meta=meta)["mesh"].vertices)
    starts = placements(bm, arms_pose(bm, 45.0), R_CAM_FROM_MODEL_FACING, pts.mean(axis=0), cam)
    assert len(starts) == 2
    (_, whole), (_, seen) = starts
    np.testing.assert_array_equal(whole, place(bm, arms_pose(bm, 45.0), R_CAM_FROM_MODEL_FACING, pts.mean(axis=0))[1])
    assert whole[1] - true_trans[1] < -0.2, f"without the camera {(whole - true_trans) * 1000} mm off"
    assert np.abs(seen - true_trans)[:2].max() < 0.05, f"with the camera {(seen - true_trans) * 1000} mm off"
    # far away, wholly in the image: the one placement, as without the camera, to the bit
    far = pts.mean(axis=0) + np.array([0.0, -0.55, 1.5])
    (only,) = placements(bm, pose, R_CAM_FROM_MODEL_FACING, far, cam)
    np.testing.assert_array_equal(only[1], place(bm, pose, R_CAM_FROM_MODEL_FACING, far)[1])


def _upper_body_points(bm: BodyModel) -> tuple[np.ndarray, np.ndarray, Camera]:
    """An A pose 1 m from a camera aimed at its chest: (points (P, 3), true trans, camera)."""
    cam = Camera()
    true_trans = np.array([0.0, 0.55, 1.0])
    pose = arms_pose(bm, 45.0)
    pose[:3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING).as_rotvec()
    body = bm.forward(pose, np.zeros(10), true_trans).vertices[0]
    meta = {"camera": cam.to_json(), "depth_scale": 1000.0}
    depth = depth_to_mm(render_depth(body, bm.faces, cam).depth_m)
    return np.asarray(tri_run(TriangulateParams(), depth={"depth_mm": depth}, meta=meta)["mesh"].vertices), true_trans, cam


def test_centre_in_view_settles_or_says_there_is_none(default_model_arrays):
    """The rounds stop when a round moves the placement less than a millimetre; a mesh no
    face of which is in the image, one whose faces in it have no area, and rounds that do
    not settle give no placement (None), not wherever the last round stopped."""
    bm = BodyModel.from_arrays(default_model_arrays)
    pts, _, cam = _upper_body_points(bm)
    pose = arms_pose(bm, 45.0)
    pose[:3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING).as_rotvec()
    v = bm.forward(pose, np.zeros(10), np.zeros(3)).vertices[0]
    (_, whole), (_, seen) = placements(bm, arms_pose(bm, 45.0), R_CAM_FROM_MODEL_FACING, pts.mean(axis=0), cam)
    target = pts.mean(axis=0) + np.array([0.0, 0.0, BODY_HALF_DEPTH_M])
    # settled: one more round from it moves it less than the tolerance
    again = centre_in_view(v, bm.faces, target, seen, cam, max_rounds=1)
    assert again is not None and np.linalg.norm(again - seen) < 1e-3
    assert centre_in_view(v, bm.faces, target, whole, cam, max_rounds=1) is None  # one round does not settle it
    blind = Camera(width=512, height=424, fx=365.0, fy=365.0, cx=-5000.0, cy=212.0)
    assert centre_in_view(v, bm.faces, target, whole, blind) is None
    flat = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0], [0.2, 0.0, 2.0], [5.0, 0.0, 2.0], [5.0, 1.0, 2.0],
                     [6.0, 0.0, 2.0]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])  # in the image: a face of no area
    with np.errstate(all="raise"):
        assert centre_in_view(flat, faces, np.array([0.0, 0.0, 2.0]), np.zeros(3), cam) is None


def test_each_placement_of_a_cut_off_start_is_converged(default_model_arrays, monkeypatch):
    """A start the image cuts off has two placements per hypothesis; each placement's best
    brief fit is fitted to convergence for each told heading (4 converged fits, and the
    other headings' best two: 6), where a subject wholly in view has 2 + 2, as before."""
    import stages.track.init as init_mod
    bm = BodyModel.from_arrays(default_model_arrays)
    pts, _, cam = _upper_body_points(bm)
    calls = []
    real = init_mod.refine

    def counted(model, points, pose, betas, trans, params):
        calls.append(params.max_iter)
        return real(model, points, pose, betas, trans, params)

    monkeypatch.setattr(init_mod, "refine", counted)
    sample = pts[:: max(1, len(pts) // 400)]
    automatic_finalists(bm, sample, refine_iters=1, camera=cam)
    assert calls.count(FINAL_ITERS) == 6
    calls.clear()
    automatic_finalists(bm, sample, refine_iters=1)  # without the camera: one placement each
    assert calls.count(FINAL_ITERS) == 4


def _side_on_a_pose(bm: BodyModel, far_arm_down: bool) -> tuple[np.ndarray, np.ndarray]:
    """A pose turned 90 degrees (the subject's left side away from the camera), 2.5 m off;
    optionally the far (left) arm hanging at the side instead: (pose, trans)."""
    pose = arms_pose(bm, 45.0)
    if far_arm_down:
        pose[3 * bm.joint_names.index("left_shoulder") + 2] = -np.deg2rad(80.0)
    pose[:3] = Rotation.from_matrix(r_cam_from_model(90.0)).as_rotvec()
    return pose, np.array([0.0, 0.0, 2.5])


def test_mirrored_reflects_a_limb_through_the_sagittal_plane(default_model_arrays):
    """The right arm given the left arm's mirrored rotations lands at the left arm's mirror
    image (x -> -x in the model frame; the default model is symmetric within 1 cm)."""
    bm = BodyModel.from_arrays(default_model_arrays)
    pose = np.zeros(72)
    left = [bm.joint_names.index(n) for n in ("left_shoulder", "left_elbow")]
    right = [bm.joint_names.index(n) for n in ("right_shoulder", "right_elbow")]
    pose.reshape(24, 3)[left] = [[0.3, -0.8, -0.6], [0.1, -1.2, 0.2]]
    pose.reshape(24, 3)[right] = mirrored(pose, left).reshape(-1, 3)
    j = bm.forward(pose, np.zeros(10), np.zeros(3)).joints[0]
    for name in ("wrist", "elbow"):
        a, b = j[bm.joint_names.index(f"left_{name}")], j[bm.joint_names.index(f"right_{name}")]
        np.testing.assert_allclose(b, a * [-1.0, 1.0, 1.0], atol=0.01)


def test_mirror_hidden_limbs_sets_the_far_arm_side_on(default_model_arrays):
    """Side-on, a far arm left hanging (hidden behind the body) takes the near arm's mirror
    image and the near arm stays as it was; facing the camera, nothing changes."""
    bm = BodyModel.from_arrays(default_model_arrays)
    pose, trans = _side_on_a_pose(bm, far_arm_down=True)
    truth, _ = _side_on_a_pose(bm, far_arm_down=False)
    out = mirror_hidden_limbs(bm, pose, np.zeros(10), trans)
    j_out = bm.forward(out, np.zeros(10), trans).joints[0]
    j_true = bm.forward(truth, np.zeros(10), trans).joints[0]
    j_start = bm.forward(pose, np.zeros(10), trans).joints[0]
    w = bm.joint_names.index("left_wrist")
    assert np.linalg.norm(j_start[w] - j_true[w]) > 0.2  # the start is clearly off
    assert np.linalg.norm(j_out[w] - j_true[w]) < 0.02
    near = [bm.joint_names.index(n) for n in ("right_shoulder", "right_elbow", "right_wrist")]
    np.testing.assert_array_equal(out.reshape(24, 3)[near], pose.reshape(24, 3)[near])
    facing = pose.copy()
    facing[:3] = Rotation.from_matrix(R_CAM_FROM_MODEL_FACING).as_rotvec()
    np.testing.assert_array_equal(mirror_hidden_limbs(bm, facing, np.zeros(10), trans), facing)


def test_told_heading_is_taken_and_checked(default_model_arrays):
    """init_heading: the user's word for the heading replaces the search (here against the
    points: the subject faces the camera, and "away" still fits it turned away)."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
    for told, expected in (("facing", R_CAM_FROM_MODEL_FACING), ("away", R_CAM_FROM_MODEL_AWAY)):
        (pose, _, _), = automatic_finalists(bm, pts, refine_iters=6, heading=told)
        front = Rotation.from_rotvec(pose[:3]).as_matrix()[:, 2]
        assert front @ expected[:, 2] > 0.7, f"{told}: front axis {front}"
    with pytest.raises(ValueError, match="heading must be one of"):
        automatic_finalists(bm, pts, heading="sideways")


def test_in_view_keeps_what_the_image_holds():
    cam = Camera(width=512, height=424, fx=365.0, fy=365.0, cx=256.0, cy=212.0)
    z = 2.0
    px = np.array([[256.0, 212.0], [1.0, 212.0], [3.0, 212.0], [600.0, 212.0], [256.0, 422.5], [256.0, 419.0]])
    pts = np.c_[(px - [cam.cx, cam.cy]) / [cam.fx, cam.fy] * z, np.full(len(px), z)]
    behind = np.array([[0.0, 0.0, -1.0]])
    got = in_view(cam, np.r_[pts, behind])
    # centre in; 1 px from the left border out (margin 2 px), 3 px in; off the image out;
    # 1.5 px from the bottom out, 4 px in; behind the camera out
    np.testing.assert_array_equal(got, [True, False, True, False, False, True, False])
    np.testing.assert_array_equal(in_view(cam, pts, margin_px=0.0), [True, True, True, False, True, True])


def test_two_sided_residual_ignores_body_parts_outside_the_image(default_model_arrays):
    """A subject standing close, cut off by the image: with the camera, the true fit's
    two-sided residual is the points' own distance again, not the cut-off legs' 0.5 m each."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, distance_m=1.2, noise=False),
                    model=default_model_arrays, sequence="t")
    cam = Camera(**seq["meta"]["camera"])
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
    g = seq["gt_params"]
    body, _ = posed_mesh(bm, g["pose"][0], g["betas"], g["trans"][0])
    vis = body.vertices[visible_ids(body)]
    assert (~in_view(cam, vis)).mean() > 0.1  # the feet and the head's top are off the image
    with_cam = two_sided_residual(bm, pts, g["pose"][0], g["betas"], g["trans"][0], cam)
    without = two_sided_residual(bm, pts, g["pose"][0], g["betas"], g["trans"][0])
    # the same subject wholly in view (2.4 m) scores the same either way: the level to compare with
    far = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, noise=False), model=default_model_arrays,
                    sequence="t")
    gf = far["gt_params"]
    p = np.asarray(tri_run(TriangulateParams(), depth=far["depth"][0], meta=far["meta"])["mesh_sub"].vertices)
    level = two_sided_residual(bm, p, gf["pose"][0], gf["betas"], gf["trans"][0], cam)
    assert level == pytest.approx(two_sided_residual(bm, p, gf["pose"][0], gf["betas"], gf["trans"][0]), rel=1e-12)
    assert with_cam < 1.5 * level and without > 2.0 * level, (with_cam, without, level)
    # no body vertex in view at all: the second term takes its cap (0.5 m), as the limb
    # search's sub-body score does, not infinity
    blind = Camera(width=512, height=424, fx=365.0, fy=365.0, cx=-5000.0, cy=212.0)
    assert not in_view(blind, vis).any()
    got = two_sided_residual(bm, pts, g["pose"][0], g["betas"], g["trans"][0], blind)
    assert got == pytest.approx(fit_residual(pts, vis) + 0.5, rel=1e-12)


@pytest.mark.slow
def test_automatic_init_of_a_subject_cut_off_by_the_image(default_model_arrays):
    """Standing 1.3 m from the camera, feet and the top of the head out of the image: the
    start compared its fits with the cut-off parts counted as missed and chose the fit
    turned away (mean joint error about 390 mm)."""
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0, distance_m=1.3), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    out = chain.run(chain.TrackParams(), model=default_model_arrays, markers=None, cloud=tri["mesh_sub"],
                    cloud_prev=None, aligned=None, state_prev=None, frame=0, depth=seq["depth"][0], meta=seq["meta"])
    err = np.linalg.norm(out["state"]["joints"] - seq["gt_params"]["joints"][0], axis=1)
    assert np.median(err) < 0.03 and err.mean() < 0.06, f"joint error median {np.median(err) * 1e3:.0f} mm, " \
                                                        f"mean {err.mean() * 1e3:.0f} mm"


@pytest.mark.slow
def test_automatic_init_of_a_subject_seen_from_the_waist_up(default_model_arrays):
    """1 m from a camera aimed at the chest (the image ends at the waist, as the real
    Kinect v1 frames have it): the hypotheses were centred on the points by their whole
    surface, the hips at the chest, and the start drew a leg up into the picture (mean
    error over the joints in the image 259 mm). The joints the image holds are now fitted;
    the legs outside it are not scored."""
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, distance_m=1.0, cy=470.0),
                    model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    out = chain.run(chain.TrackParams(), model=default_model_arrays, markers=None, cloud=tri["mesh_sub"],
                    cloud_prev=None, aligned=None, state_prev=None, frame=0, depth=seq["depth"][0], meta=seq["meta"])
    truth = seq["gt_params"]["joints"][0]
    seen = in_view(Camera.from_meta(seq["meta"]["camera"]), truth)
    assert 8 <= seen.sum() <= 20  # the legs are out of the image
    err = np.linalg.norm(out["state"]["joints"] - truth, axis=1)[seen]
    assert err.mean() < 0.04, f"joints in the image {err.mean() * 1e3:.0f} mm off (mean)"


@pytest.mark.slow
def test_automatic_init_with_the_segmentation_bled_onto_the_floor(default_model_arrays):
    """The body index bled 12 px onto the floor around the feet: kept, the floor pulled the
    feet and the start turned the subject round (about 400 mm mean joint error); the
    triangulate stage drops it, and the start is as on a clean frame."""
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=2, floor_bleed_px=12), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    assert (tri["depth"]["depth_mm"] > 0).sum() < (seq["depth"][0]["depth_mm"] > 0).sum() - 1000
    out = chain.run(chain.TrackParams(), model=default_model_arrays, markers=None, cloud=tri["mesh_sub"],
                    cloud_prev=None, aligned=None, state_prev=None, frame=0, depth=tri["depth"], meta=seq["meta"])
    assert int(out["state"]["leftover_px"]) == int(tri["depth"]["leftover_px"]) > 1000
    err = np.linalg.norm(out["state"]["joints"] - seq["gt_params"]["joints"][0], axis=1)
    assert np.median(err) < 0.03 and err.mean() < 0.04, f"joint error median {np.median(err) * 1e3:.0f} mm, " \
                                                        f"mean {err.mean() * 1e3:.0f} mm"


def test_sub_body_score_of_a_batch_equals_pose_by_pose(default_model_arrays):
    # the batch shares what its poses have in common (ray-casting scene, nearest vertices):
    # each pose scores as it would alone
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
    pose, trans = place(bm, arms_pose(bm, 60.0), r_cam_from_model(0.0), pts.mean(axis=0))
    cand = limb_candidates(bm, pose, np.zeros(10), LIMBS[0], load_joint_limits())[::7]
    sub, camera = make_sub_body(bm, SCORE_VERTICES), Camera.from_meta(seq["meta"]["camera"])
    # the image cut below the hips too: parts of the body fall outside it
    cut = Camera.from_meta({**seq["meta"]["camera"], "height": int(round(camera.cy)) + 20})

    def alone(p, cam):  # the score's definition, pose by pose
        v = bm.forward(p, np.zeros(10), trans, vertex_ids=sub.ids).vertices[0]
        vis = v[visible_vertex_mask(v, sub.faces, vertex_normals(v, sub.faces))]
        seen = vis[in_view(cam, vis)]
        return fit_residual(pts, vis) + np.minimum(KDTree(pts).query(seen, k=1)[0], 0.5).mean()

    turned = np.repeat(pose[None], 4, axis=0)  # the root turned: every vertex moves, nothing in common
    turned[:, 1] += np.deg2rad([0.0, 5.0, 10.0, 15.0])
    of_cand = []
    for cam in (camera, cut):
        score = _SubBodyScore(bm, pts, sub, cam)
        for poses in (cand, turned):
            batch = score(poses, np.zeros(10), trans)
            assert len(set(batch.tolist())) > 1
            assert np.array_equal(batch, [alone(p, cam) for p in poses])
            if poses is cand:
                of_cand.append(batch)
    assert not np.array_equal(*of_cand)  # the cut image leaves parts out: other scores


@pytest.mark.parametrize("height_sd", [-2.0, 2.0])
def test_markers_give_the_shape_of_a_subject_shorter_or_taller_than_the_mean(default_model_arrays, height_sd):
    """from_markers solves the shape with the pose: markers.json's joints fix the bones'
    lengths. With the mean shape held (as before), a subject 1.90 m tall started at 1.69 m,
    56 mm of mean joint error, and the refinement never grew it."""
    from stages.body.names import SMPL_JOINTS
    from stages.track.init import from_markers

    bm = BodyModel.from_arrays(default_model_arrays)
    betas = np.zeros(10)
    betas[0] = height_sd  # the default model's stature: 1.48 m at -2, 1.90 m at +2
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0, betas=tuple(betas)), model=default_model_arrays,
                    sequence="t")
    true = seq["gt_params"]
    pose, fit_betas, trans = from_markers(bm, seq["markers"]["joints"], SMPL_JOINTS)  # 2 cm of noise per joint
    err = np.linalg.norm(bm.forward(pose, fit_betas, trans).joints[0] - true["joints"][0], axis=1).mean()
    stature = [np.ptp(bm.forward(np.zeros(72), b).vertices[0][:, 1]) for b in (true["betas"], fit_betas)]
    assert err < 0.035, f"mean joint error {err * 1e3:.0f} mm"
    # most of the way from the mean's 1.69 m (the shape prior shrinks it a little)
    assert abs(stature[1] - stature[0]) < 0.06, f"stature {stature[1]:.3f} m, true {stature[0]:.3f} m"
    # the mean shape held (track.markers_shape=false): 21 cm off, as before; a stronger prior
    # (rougher markers) lands between the two
    _, held, _ = from_markers(bm, seq["markers"]["joints"], SMPL_JOINTS, None)
    assert np.array_equal(held, np.zeros(10))
    _, firm, _ = from_markers(bm, seq["markers"]["joints"], SMPL_JOINTS, 0.1)
    firm_stature, mean_stature = (np.ptp(bm.forward(np.zeros(72), b).vertices[0][:, 1]) for b in (firm, np.zeros(10)))
    assert abs(stature[1] - stature[0]) < abs(firm_stature - stature[0]) < abs(mean_stature - stature[0])
    with pytest.raises(ValueError, match="markers_sd_m"):
        chain.TrackParams(markers_sd_m=-0.01)
    # and the chain's frame 0, refined from there against the points, the rest
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    s0 = chain.initial_frame(bm, tri["mesh_sub"], seq["markers"], 0, chain.TrackParams())
    err0 = np.linalg.norm(s0["joints"] - true["joints"][0], axis=1).mean()
    stature0 = np.ptp(bm.forward(np.zeros(72), s0["betas"]).vertices[0][:, 1])
    assert err0 < 0.03, f"frame 0: mean joint error {err0 * 1e3:.0f} mm"
    assert abs(stature0 - stature[0]) < 0.03, f"frame 0: stature {stature0:.3f} m, true {stature[0]:.3f} m"


def test_a_told_stature_gives_the_automatic_start_the_subjects_height(default_model_arrays):
    """One view leaves the height open: the automatic start of this subject (a build off the
    first shape direction, 1.72 m) comes out 2 cm short. Told the height, the fits after the
    hypotheses hold it."""
    bm = BodyModel.from_arrays(default_model_arrays)
    betas = np.random.default_rng(1).standard_normal(10)  # bench/track.py --random-shape 1
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0, betas=tuple(betas)), model=default_model_arrays,
                    sequence="t")
    true_h = bm.stature_m(seq["gt_params"]["betas"])
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    params = chain.TrackParams(init_lookahead_frames=0, init_shape_restarts=1)
    told = chain.initial_frame(bm, tri["mesh_sub"], None, 0, replace(params, stature_m=round(true_h, 3)))
    assert abs(bm.stature_m(told["betas"]) - true_h) < 0.005
    err = np.linalg.norm(told["joints"] - seq["gt_params"]["joints"][0], axis=1).mean()
    assert err < 0.03, f"mean joint error {err * 1e3:.0f} mm"
