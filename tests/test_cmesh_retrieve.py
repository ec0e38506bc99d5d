import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.body.names import JOINT_INDEX
from stages.body.toy import make_toy_model
from stages.cmesh.retrieve import (RetrieveParams, nearest_frames, retrieve, run, source_sequences,
                                   turn_root, up_axis, well_fitted)

# The body model's frame is Y up, the camera's y down: turning 180 degrees about x stands
# the body upright in the camera frame, facing the camera.
R_CAM_FROM_MODEL = Rotation.from_rotvec([np.pi, 0.0, 0.0])


def turntable_states(model, n_frames, rng, trans=(0.0, 0.1, 2.5)):
    """States of a body turning once about the camera's vertical axis, arms jittering."""
    states = []
    betas = rng.normal(size=10) * 0.5
    for t in range(n_frames):
        pose = np.zeros(72)
        pose[3:] = rng.normal(size=69) * 0.02
        turn = Rotation.from_rotvec([0.0, 2 * np.pi * t / n_frames, 0.0])
        pose[:3] = (turn * R_CAM_FROM_MODEL).as_rotvec()
        out = model.forward(pose, betas, np.array(trans))
        states.append({"pose": pose, "betas": betas, "trans": np.array(trans), "joints": out.joints[0],
                       "flagged": np.array(False)})
    return states


@pytest.fixture(scope="module")
def model():
    return BodyModel.from_arrays(make_toy_model())


def test_turntable_retrieves_frames_nearest_front_and_back(model):
    rng = np.random.default_rng(0)
    states = turntable_states(model, 36, rng)
    canon, sel = retrieve({"tt": states, "walk": states[:3]},
                          {"tt": {"kind": "turntable"}, "walk": {"kind": "motion"}}, RetrieveParams())
    assert sel["source"] == "turntable" and sel["sequences"] == ["tt"]
    front = [f for s, f in sel["front"]]
    back = [f for s, f in sel["back"]]
    assert front[0] == 0 and set(front) == {0, 1, 35, 2, 34}
    assert back[0] == 18 and set(back) == {16, 17, 18, 19, 20}
    np.testing.assert_allclose(canon["front_pose"], states[0]["pose"])
    # the back canonical joints are the body model's joints for the back pose
    out = model.forward(canon["back_pose"], canon["betas"], canon["trans"])
    np.testing.assert_allclose(canon["back_joints"], out.joints[0], atol=1e-9)
    # the two side poses (root turned by +-90 degrees) get the frames a quarter turn away
    sides = [sorted(f for _, f in side) for side in sel["sides"]]
    assert sorted(map(tuple, sides)) == [(7, 8, 9, 10, 11), (25, 26, 27, 28, 29)]
    assert canon["side_poses"].shape == (2, 72) and canon["side_joints"].shape == (2, 24, 3)
    for pose, joints in zip(canon["side_poses"], canon["side_joints"]):
        np.testing.assert_allclose(joints, model.forward(pose, canon["betas"], canon["trans"]).joints[0], atol=1e-9)


def test_side_poses_can_be_turned_off(model):
    states = turntable_states(model, 36, np.random.default_rng(0))
    canon, sel = retrieve({"tt": states}, {"tt": {"kind": "turntable"}}, RetrieveParams(side_angle_deg=0))
    assert sel["sides"] == [] and "side_poses" not in canon
    with pytest.raises(ValueError, match="side_angle_deg"):
        RetrieveParams(side_angle_deg=180)


def test_flagged_frames_are_not_retrieved(model):
    rng = np.random.default_rng(1)
    states = turntable_states(model, 36, rng)
    states[1] = {**states[1], "flagged": np.array(True)}
    _, sel = retrieve({"tt": states}, {"tt": {"kind": "turntable"}}, RetrieveParams(n_frames=3))
    front = [f for _, f in sel["front"]]
    assert front[0] == 0 and len(front) == 3 and 1 not in front and set(front) <= {0, 2, 34, 35}


def test_motion_only_subject_uses_all_its_sequences(model):
    rng = np.random.default_rng(2)
    a, b = turntable_states(model, 12, rng), turntable_states(model, 12, rng, trans=(0.5, 0.1, 3.0))
    out = run(RetrieveParams(), state={"b": b, "a": a}, meta={"a": {"kind": "motion"}, "b": {}})
    sel = out["selection"]
    assert sel["source"] == "motion" and sel["sequences"] == ["a", "b"]
    # root-relative matching: b's frame 0 (same posture, elsewhere in the room) ranks high
    assert sel["front"][0] == ["a", 0]
    assert ["b", 0] in sel["front"][:3]
    assert {s for s, _ in sel["back"]} <= {"a", "b"}
    assert source_sequences({"x": {"kind": "turntable"}, "y": {}}) == ("turntable", ["x"])


def test_subject_that_never_turns_gets_no_back_frames(model):
    rng = np.random.default_rng(4)
    turning = turntable_states(model, 36, rng)  # frame t turned by 10 t degrees
    states = turning[:6] + turning[31:]          # never more than 50 degrees from the camera
    _, sel = retrieve({"m": states}, {"m": {"kind": "motion"}}, RetrieveParams(max_facing_deg=90.0))
    assert len(sel["front"]) == 5 and sel["back"] == []


def test_turn_root_is_a_rotation_about_the_pelvis(model):
    rng = np.random.default_rng(3)
    s = turntable_states(model, 1, rng)[0]
    pel = JOINT_INDEX["pelvis"]
    axis = up_axis(s["joints"], pel, JOINT_INDEX["neck"])
    assert axis[1] < -0.95  # up is -y in the camera frame
    pose_b, joints_b = turn_root(s["pose"], s["joints"], axis, np.pi, pel)
    np.testing.assert_allclose(joints_b[pel], s["joints"][pel])
    np.testing.assert_allclose(model.forward(pose_b, s["betas"], s["trans"]).joints[0], joints_b, atol=1e-9)
    np.testing.assert_allclose(pose_b[3:], s["pose"][3:])
    with pytest.raises(ValueError, match="coincide"):
        up_axis(np.zeros((24, 3)), pel, JOINT_INDEX["neck"])


def test_nearest_frames_validation():
    c = np.zeros((4, 24, 3))
    with pytest.raises(ValueError, match="no valid"):
        nearest_frames(c, c[0], 2, 0, valid=np.zeros(4, bool))
    with pytest.raises(ValueError, match="k must be"):
        nearest_frames(c, c[0], 0, 0)
    assert nearest_frames(c, c[0], 9, 0).tolist() == [0, 1, 2, 3]


def test_badly_fitted_frames_are_not_retrieved(model):
    """A frame the tracker fits several times worse than the sequence's good frames is left out."""
    rng = np.random.default_rng(5)
    states = turntable_states(model, 36, rng)
    for t, s in enumerate(states):
        s["residual_m"] = np.asarray(0.012 + 0.001 * (t % 3))
    states[1]["residual_m"] = np.asarray(0.04)
    states[17]["residual_m"] = np.asarray(0.05)
    _, sel = retrieve({"tt": states}, {"tt": {"kind": "turntable"}}, RetrieveParams())
    front, back = [f for _, f in sel["front"]], [f for _, f in sel["back"]]
    assert 1 not in front and 17 not in back and len(front) == len(back) == 5
    _, sel = retrieve({"tt": states}, {"tt": {"kind": "turntable"}}, RetrieveParams(max_residual_factor=0))
    assert 1 in [f for _, f in sel["front"]]
    assert well_fitted([None, 0.01, 0.05], np.ones(3, bool), 1.5).tolist() == [True, True, False]
    with pytest.raises(ValueError, match="max_residual_factor"):
        RetrieveParams(max_residual_factor=-1)
