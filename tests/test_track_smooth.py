"""Zero-phase smoothing of the tracked trajectory (stages/track/smooth.py)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.track.smooth import SmoothParams, run, smooth_rotations, smooth_states


def _states(pose: np.ndarray, trans: np.ndarray, flagged=None) -> list[dict]:
    T = len(pose)
    flagged = np.zeros(T, bool) if flagged is None else np.asarray(flagged, bool)
    return [{"pose": pose[t].reshape(72).copy(), "trans": trans[t].copy(), "betas": np.zeros(10),
             "joints": np.zeros((24, 3)), "flagged": np.asarray(bool(flagged[t])), "residual_m": np.asarray(0.01)}
            for t in range(T)]


def _trajectory(T: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A smooth motion: every joint turning at a constant rate about its own axis (at most
    1.5 degrees a frame), the root moving on a parabola (metres)."""
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(24, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    rate = np.deg2rad(rng.uniform(-1.5, 1.5, 24))
    t = np.arange(T, dtype=np.float64)
    pose = axes[None] * (rate[None, :] * t[:, None])[:, :, None]  # (T, 24, 3)
    trans = np.stack([0.01 * t, -0.002 * t**2 / 10, 2.5 + 0.0005 * t**2], axis=1)
    return pose, trans


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees((Rotation.from_rotvec(a.reshape(-1, 3)).inv() * Rotation.from_rotvec(b.reshape(-1, 3))).magnitude())


def test_smoothing_keeps_a_smooth_motion_and_removes_jitter():
    pose, trans = _trajectory()
    # a smooth trajectory comes back (order 2 keeps the parabola exactly)
    out = smooth_states(_states(pose, trans))
    np.testing.assert_allclose(np.stack([s["trans"] for s in out]), trans, atol=1e-9)
    assert _angle_deg(np.stack([s["pose"] for s in out]), pose).max() < 0.05
    # jitter (1 degree per joint, 3 mm per axis) falls to about 0.58 of itself: the noise gain
    # of a 7-frame order-2 Savitzky-Golay filter at its centre, sqrt(1/3)
    rng = np.random.default_rng(1)
    noisy_pose = np.stack([(Rotation.from_rotvec(rng.normal(size=(24, 3)) * np.deg2rad(1.0) / np.sqrt(3))
                            * Rotation.from_rotvec(p)).as_rotvec() for p in pose])
    noisy_trans = trans + rng.normal(scale=0.003, size=trans.shape)
    out = smooth_states(_states(noisy_pose, noisy_trans))
    err_in = _angle_deg(noisy_pose, pose).mean()
    err_out = _angle_deg(np.stack([s["pose"] for s in out]), pose).mean()
    assert err_out < 0.65 * err_in, f"rotation error {err_in:.2f} -> {err_out:.2f} deg"
    t_out = np.stack([s["trans"] for s in out])
    assert np.abs(t_out - trans).mean() < 0.65 * np.abs(noisy_trans - trans).mean()


def test_rotations_across_the_quaternion_sign_flip():
    """A joint turning through 180 degrees (where scipy's quaternion changes sign) stays smooth."""
    angle = np.deg2rad(np.linspace(150.0, 210.0, 21))
    rotvec = Rotation.from_euler("z", angle[:, None]).as_rotvec()[:, None, :]  # (21, 1, 3)
    out = smooth_rotations(rotvec, 7, 2)
    assert _angle_deg(out, rotvec).max() < 0.05


def test_flagged_frames_are_kept_and_cut_the_trajectory():
    """A lost frame (flagged) with a wild state: kept as it is, and its neighbours are not
    pulled towards it (each run of unflagged frames is filtered on its own)."""
    pose, trans = _trajectory(30)
    wild_pose, wild_trans = pose.copy(), trans.copy()
    wild_pose[15] += 1.0
    wild_trans[15] += 0.5
    flags = np.zeros(30, bool)
    flags[15] = True
    states = _states(wild_pose, wild_trans, flags)
    out = smooth_states(states)
    np.testing.assert_array_equal(out[15]["pose"], states[15]["pose"])
    np.testing.assert_array_equal(out[15]["trans"], states[15]["trans"])
    t_out = np.stack([s["trans"] for s in out])
    keep = np.arange(30) != 15
    np.testing.assert_allclose(t_out[keep], trans[keep], atol=1e-9)
    # the inputs are not modified
    np.testing.assert_array_equal(states[14]["trans"], wild_trans[14])


def test_short_runs_and_off():
    pose, trans = _trajectory(4)
    states = _states(pose + 0.01, trans)
    out = smooth_states(states, SmoothParams(window=1))
    for a, b in zip(out, states):
        np.testing.assert_array_equal(a["pose"], b["pose"])
    # 4 frames: filtered with a 3-frame window (order 2 on 3 points returns them as they are)
    out = smooth_states(states, SmoothParams(window=7, order=2))
    np.testing.assert_allclose(np.stack([s["trans"] for s in out]), trans, atol=1e-12)
    with pytest.raises(ValueError, match="window must be odd"):
        SmoothParams(window=6)


def test_run_recomputes_joints_and_bodies(default_model_arrays):
    pose, trans = _trajectory(9)
    out = run(SmoothParams(), state=_states(pose * 0.2, trans), model=default_model_arrays)
    assert len(out["state"]) == len(out["body"]) == 9
    from stages.body.model import BodyModel

    bm = BodyModel.from_arrays(default_model_arrays)
    fk = bm.forward(out["state"][4]["pose"], np.zeros(10), out["state"][4]["trans"])
    np.testing.assert_allclose(out["state"][4]["joints"], fk.joints[0], atol=1e-12)
    np.testing.assert_allclose(out["body"][4].vertices, fk.vertices[0], atol=1e-9)


# The free-space gate (gated_weights): the toy body 2.5 m from the camera, its left arm
# (shoulder, joint 16) pointing at the camera in truth. A pass that holds the arm pointing
# away (hidden behind the true arm, a small free-space share) and the true pass fuse, at
# half weight, to the arm held out sideways, in space the camera saw empty.
GATE_CAM = {"width": 160, "height": 120, "fx": 120.0, "fy": 120.0, "cx": 80.0, "cy": 60.0}


def _arm_pose(ry: float) -> np.ndarray:
    p = np.zeros(72)
    p[:3] = [np.pi, 0.0, 0.0]  # y down: upside up, facing the camera
    p[16 * 3:16 * 3 + 3] = [0.0, ry, 0.0]  # -90 degrees: the arm to the front, +90: to the back
    return p


@pytest.fixture(scope="module")
def gate_scene():
    from stages.body.model import BodyModel
    from stages.body.toy import make_toy_model
    from stages.seq.camera import Camera
    from stages.seq.render import depth_to_mm, render_depth
    from stages.track.freespace import depth_view

    arrays = make_toy_model()
    toy = BodyModel.from_arrays(arrays)
    v = toy.forward(_arm_pose(-np.pi / 2), np.zeros(10), np.array([0.0, 0.0, 2.5])).vertices[0]
    depth_mm = depth_to_mm(render_depth(v, toy.faces, Camera.from_meta(GATE_CAM)).depth_m)
    return arrays, toy, depth_mm, depth_view(depth_mm, GATE_CAM)


def _arm_states(ry: np.ndarray) -> list[dict]:
    pose = np.stack([_arm_pose(r) for r in ry])
    return _states(pose, np.tile([0.0, 0.0, 2.5], (len(ry), 1)))


def _gate(toy, view, first_ry, second_ry, params=SmoothParams()):
    from stages.track.smooth import gated_weights, pass_spread

    first, second = _arm_states(first_ry), _arm_states(second_ry)
    planned = np.full(len(first), 0.5)
    spread = pass_spread(toy, first, second)
    w, moved = gated_weights(toy, first, second, planned, spread, [view] * len(first), params)
    assert np.array_equal(planned, np.full(len(first), 0.5))  # the input is not modified
    return w, moved


def test_the_gate_takes_the_pass_the_camera_can_have_seen(gate_scene):
    _, toy, _, view = gate_scene
    true, away = np.full(12, -np.pi / 2), np.full(12, -np.pi / 2)
    away[4:8] = np.pi / 2  # frames 4-7: one pass holds the arm to the back
    for first, second, target in ((true, away, 0.0), (away, true, 1.0)):  # either pass can be the right one
        w, moved = _gate(toy, view, first, second)
        assert moved.tolist() == [False] * 4 + [True] * 4 + [False] * 4
        np.testing.assert_allclose(w[4:8], target)
        # back to the planned 0.5 over 3 frames on each side
        ramp = target + (0.5 - target) * np.array([0.25, 0.5, 0.75])
        np.testing.assert_allclose(w[[3, 2, 1]], ramp)
        np.testing.assert_allclose(w[[8, 9, 10]], ramp)
        assert w[0] == w[11] == 0.5
    # off, and a lone frame (under gate_min_frames): the weights as planned
    assert np.all(_gate(toy, view, true, away, SmoothParams(gate_margin=float("inf")))[0] == 0.5)
    lone = true.copy()
    lone[5] = np.pi / 2
    w, moved = _gate(toy, view, true, lone)
    assert not moved.any() and np.all(w == 0.5)
    assert _gate(toy, view, true, lone, SmoothParams(gate_min_frames=1))[0][5] == 0.0


def test_nearby_runs_ramp_into_each_other_and_kept_and_lost_frames_stay(gate_scene):
    from stages.track.smooth import gated_weights, pass_spread

    _, toy, _, view = gate_scene
    fwd, back = -np.pi / 2, np.pi / 2
    first_ry = np.full(12, fwd)
    second_ry = np.full(12, fwd)
    second_ry[2:4] = back  # frames 2-3: the first pass is right
    first_ry[8:10] = back  # frames 8-9: the second pass is right
    first, second = _arm_states(first_ry), _arm_states(second_ry)
    spread = pass_spread(toy, first, second)
    planned = np.full(12, 0.5)
    w, moved = gated_weights(toy, first, second, planned, spread, [view] * 12, SmoothParams())
    assert np.flatnonzero(moved).tolist() == [2, 3, 8, 9]
    # the two runs' pulls add up between them: 0 -> 1 in steps of a quarter, no jump
    np.testing.assert_allclose(w[2:10], [0.0, 0.0, 0.125, 0.375, 0.625, 0.875, 1.0, 1.0])
    np.testing.assert_allclose(w[[1, 0, 10, 11]], [0.125, 0.25, 0.875, 0.75])
    # a kept frame (where the output meets the forward pass's fit) and a frame lost in one
    # pass keep their planned weight, and a lost frame is not counted as gated
    second[3] = {**second[3], "flagged": np.asarray(True)}
    keep = np.zeros(12, bool)
    keep[1] = True
    w, moved = gated_weights(toy, first, second, planned, spread, [view] * 12, SmoothParams(gate_min_frames=1),
                             keep)
    assert w[1] == 0.5 and w[3] == 0.5 and not moved[3] and moved[2] and w[2] == 0.0


def test_the_gate_leaves_a_fusion_that_is_no_worse_than_both_passes(gate_scene):
    """Two passes 18 degrees apart, both with the arm to the front: their mean lies between
    them, in free space no more than the worse of them; and passes that agree are not tested."""
    _, toy, _, view = gate_scene
    a = np.full(8, -np.pi / 2)
    b = a.copy()
    b[2:6] = -0.4 * np.pi
    w, moved = _gate(toy, view, a, b, SmoothParams(gate_spread_m=0.0))
    assert not moved.any() and np.all(w == 0.5)
    w, moved = _gate(toy, view, a, a)
    assert not moved.any() and np.all(w == 0.5)


def test_run_gates_with_the_depth_frames(gate_scene):
    arrays, toy, depth_mm, _ = gate_scene
    true, away = np.full(10, -np.pi / 2), np.full(10, -np.pi / 2)
    away[3:7] = np.pi / 2
    depth = [{"depth_mm": depth_mm}] * 10
    meta = {"camera": GATE_CAM}
    params = SmoothParams(window=1, start_decay_frames=0.0)  # no smoothing, the backward pass at 0.5 throughout
    out = run(params, state=_arm_states(true), backward=_arm_states(away), model=arrays,
              depth=depth, meta=meta)
    assert [bool(s["gated"]) for s in out["state"]] == [False] * 3 + [True] * 4 + [False] * 3
    for t in range(3, 7):  # the gated frames are the forward pass's, the true arm
        assert _angle_deg(out["state"][t]["pose"], _arm_pose(-np.pi / 2)).max() < 1e-6
        assert float(out["state"][t]["backward_weight"]) == 0.0
    # a tiled backward pass (journeys over frames 0-5 and 6-11): the later tile's first frame,
    # where the output meets the tile before, keeps its weight 0 next to a gated run
    fwd_ry = np.full(12, -np.pi / 2)
    fwd_ry[8:10] = np.pi / 2
    tiled = [{**s, "chain_step": np.asarray(5 - t % 6)} for t, s in enumerate(_arm_states(np.full(12, -np.pi / 2)))]
    out_t = run(replace(params, tile_ramp_frames=2.0), state=_arm_states(fwd_ry), backward=tiled, model=arrays,
                depth=[{"depth_mm": depth_mm}] * 12, meta=meta)
    w_t = np.array([float(s["backward_weight"]) for s in out_t["state"]])
    assert np.flatnonzero([bool(s["gated"]) for s in out_t["state"]]).tolist() == [8, 9]
    assert w_t[6] == 0.0 and w_t[8] == w_t[9] == 1.0 and 0.5 < w_t[7] < 1.0
    plain = run(params, state=_arm_states(true), backward=_arm_states(away), model=arrays)
    assert not any(bool(s["gated"]) for s in plain["state"])
    assert _angle_deg(plain["state"][4]["pose"], _arm_pose(0.0)).max() < 1e-6  # the mean: the arm out sideways
    with pytest.raises(ValueError, match="9 depth frames for 10"):
        run(SmoothParams(), state=_arm_states(true), backward=_arm_states(away), model=arrays, depth=depth[:9],
            meta=meta)
    with pytest.raises(ValueError, match="without the sequence's meta camera"):
        run(SmoothParams(), state=_arm_states(true), backward=_arm_states(away), model=arrays, depth=depth)
