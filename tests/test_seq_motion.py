"""Procedural motions and BVH retargeting onto the 24 SMPL joints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stages.body.model import BodyModel
from stages.body.names import JOINT_INDEX as I
from stages.body.toy import make_toy_model
from stages.seq.bvh import leading_reference_frames, load_bvh_motion, parse_bvh, retarget, smpl_mapping
from stages.seq.motion import PROCEDURAL, procedural

SHARED_MOTION = Path(__file__).resolve().parents[2] / "shared" / "data" / "motion"


@pytest.fixture(scope="module")
def bm():
    return BodyModel.from_arrays(make_toy_model())


@pytest.fixture(scope="module")
def rest(bm):
    return bm.rest_joints(np.zeros(10))[0]


def _joints(bm, motion):
    return bm.forward(motion.pose, None, motion.root_offset).joints


def test_every_motion_starts_in_the_same_a_pose(bm, rest):
    first = [_joints(bm, procedural(name, 5, rest))[0] for name in PROCEDURAL]
    for j in first[1:]:
        np.testing.assert_allclose(j, first[0], atol=1e-9)
    arm = first[0][I["left_elbow"]] - first[0][I["left_shoulder"]]
    assert np.rad2deg(np.arctan2(-arm[1], arm[0])) == pytest.approx(45.0, abs=0.5)  # 45 deg below horizontal


def test_arm_raise_lifts_the_wrists_above_the_head(bm, rest):
    j = _joints(bm, procedural("arm_raise", 21, rest))
    assert j[10, I["left_wrist"], 1] > j[10, I["head"], 1] and j[10, I["right_wrist"], 1] > j[10, I["head"], 1]
    np.testing.assert_allclose(j[-1], j[0], atol=1e-9)


def test_squat_keeps_the_feet_on_the_floor(bm, rest):
    j = _joints(bm, procedural("squat", 21, rest))
    ankles = j[:, [I["left_ankle"], I["right_ankle"]], 1]
    assert np.abs(ankles - ankles[0]).max() < 0.02
    assert j[10, 0, 1] < j[0, 0, 1] - 0.2  # the pelvis goes down


def test_kick_swings_the_right_foot_forward(bm, rest):
    j = _joints(bm, procedural("kick", 21, rest))
    assert j[10, I["right_ankle"], 2] - j[0, I["right_ankle"], 2] > 0.4  # +Z is the subject's front
    np.testing.assert_allclose(j[:, I["left_ankle"]], j[:1, I["left_ankle"]].repeat(21, 0), atol=1e-9)


def test_bend_brings_the_head_forward_and_down(bm, rest):
    j = _joints(bm, procedural("bend", 21, rest))
    assert j[10, I["head"], 2] - j[0, I["head"], 2] > 0.2 and j[10, I["head"], 1] < j[0, I["head"], 1] - 0.1


def test_turn_and_turntable_rotate_about_the_vertical(bm, rest):
    for name, total in (("turn", 180.0), ("turntable", 360.0 * 11 / 12)):
        j = _joints(bm, procedural(name, 12, rest))
        hips = j[:, I["left_hip"]] - j[:, I["right_hip"]]
        yaw = np.rad2deg(np.unwrap(np.arctan2(-hips[:, 2], hips[:, 0])))
        assert abs(yaw[-1] - yaw[0]) == pytest.approx(total, abs=1.0)
        np.testing.assert_allclose(j[:, 0], j[:1, 0].repeat(12, 0), atol=1e-9)


def _bvh_text(arm_z_deg, n: int = 3) -> str:
    """A small CMU-named skeleton in a T pose (Y up, facing +Z, centimetres); the left arm
    at ``arm_z_deg`` (one value, or one per frame)."""
    arm = np.broadcast_to(np.asarray(arm_z_deg, np.float64), (n,))
    joints = [("Hips", None, (0, 100, 0)), ("LeftUpLeg", 0, (10, -5, 0)), ("LeftLeg", 1, (0, -45, 0)),
              ("LeftFoot", 2, (0, -45, 0)), ("RightUpLeg", 0, (-10, -5, 0)), ("RightLeg", 4, (0, -45, 0)),
              ("RightFoot", 5, (0, -45, 0)), ("Spine", 0, (0, 20, 0)), ("Neck", 7, (0, 30, 0)),
              ("Head", 8, (0, 10, 0)), ("LeftArm", 7, (18, 25, 0)), ("LeftForeArm", 10, (28, 0, 0)),
              ("LeftHand", 11, (25, 0, 0))]
    lines = ["HIERARCHY"]
    order = []

    def emit(i, level):
        name, parent, off = joints[i]
        pad = "  " * level
        lines.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {off[0]} {off[1]} {off[2]}")
        ch = "6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if parent is None else "3 Zrotation Xrotation Yrotation"
        lines.append(f"{pad}  CHANNELS {ch}")
        order.append(i)
        kids = [k for k, j in enumerate(joints) if j[1] == i]
        for k in kids:
            emit(k, level + 1)
        if not kids:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 -5 0", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {n}", "Frame Time: 0.0333333"]
    for t in range(n):
        row = []
        for i in order:
            if i == 0:
                row += [0.0, 100.0, 10.0 * t, 0.0, 0.0, 0.0]
            elif joints[i][0] == "LeftArm":
                row += [arm[t], 0.0, 0.0]
            else:
                row += [0.0, 0.0, 0.0]
        lines.append(" ".join(f"{x:.4f}" for x in row))
    return "\n".join(lines) + "\n"


def test_bvh_parse_and_map():
    bvh = parse_bvh(_bvh_text(-60.0))
    assert bvh.names[:3] == ("Hips", "LeftUpLeg", "LeftLeg") and bvh.motion.shape == (3, 6 + 12 * 3)
    mp = smpl_mapping(bvh.names)
    assert bvh.names[mp[I["left_shoulder"]]] == "LeftArm" and bvh.names[mp[I["spine1"]]] == "Spine"


def test_bvh_retarget_copies_bone_directions(bm, rest):
    bvh = parse_bvh(_bvh_text(-60.0))  # left arm 60 degrees down from horizontal
    motion = retarget(bvh, rest, np.arange(3))
    j = _joints(bm, motion)
    arm = j[0, I["left_elbow"]] - j[0, I["left_shoulder"]]
    arm /= np.linalg.norm(arm)
    np.testing.assert_allclose(arm, [np.cos(np.deg2rad(60)), -np.sin(np.deg2rad(60)), 0.0], atol=0.02)
    legs = j[0, I["left_ankle"]] - j[0, I["left_hip"]]
    np.testing.assert_allclose(legs / np.linalg.norm(legs), [0, -1, 0], atol=0.02)
    # root moves 10 cm per frame along +Z in the file, scaled by leg length (toy 0.77 m / file 0.90 m)
    leg_model = np.linalg.norm(rest[I["left_knee"]] - rest[I["left_hip"]]) + np.linalg.norm(rest[I["left_ankle"]] - rest[I["left_knee"]])
    np.testing.assert_allclose(motion.root_offset[2], [0, 0, 0.2 * leg_model / 90.0 * 100], atol=1e-6)


def test_bvh_errors_name_the_file(tmp_path, rest):
    bad = tmp_path / "broken.bvh"
    bad.write_text("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0\n")
    with pytest.raises(ValueError, match="broken.bvh: not a readable BVH file"):
        load_bvh_motion(bad, rest, 5)
    with pytest.raises(ValueError, match="missing.bvh: cannot read BVH file"):
        load_bvh_motion(tmp_path / "missing.bvh", rest, 5)


def test_leading_reference_frames_are_found_and_skipped(tmp_path, bm, rest):
    """A clip opening with a T-pose frame, then a 90-degree jump in one frame (2700 deg/s at
    30 fps) into a motion whose arm moves 2 degrees a frame."""
    arm = np.r_[0.0, -90.0 + 2.0 * np.arange(9)]
    bvh = parse_bvh(_bvh_text(arm, n=10))
    assert leading_reference_frames(bvh) == 1
    assert leading_reference_frames(parse_bvh(_bvh_text(-90.0 + 2.0 * np.arange(10), n=10))) == 0
    path = tmp_path / "ref.bvh"
    path.write_text(_bvh_text(arm, n=10))

    def arm_drop_deg(motion):
        j = _joints(bm, motion)[0]
        a = j[I["left_elbow"]] - j[I["left_shoulder"]]
        return np.degrees(np.arcsin(-a[1] / np.linalg.norm(a)))

    skipped = load_bvh_motion(path, rest, 3)
    assert skipped.pose.shape[0] == 3
    assert arm_drop_deg(skipped) == pytest.approx(90.0, abs=3.0)  # frame 0 is the motion's first
    kept = load_bvh_motion(path, rest, 3, skip_reference=False)
    assert arm_drop_deg(kept) == pytest.approx(0.0, abs=3.0)  # the T pose
    with pytest.raises(ValueError, match="ref.bvh: no frames from 10"):
        load_bvh_motion(path, rest, 3, start=9)


@pytest.mark.shared
@pytest.mark.skipif(not SHARED_MOTION.is_dir(), reason="../shared/data/motion is absent")
def test_cmu_reference_frames():
    """The "daz" clips open with a T pose (and cmu_02_02 with a blend into the walk); the others do not."""
    found = {n: leading_reference_frames(parse_bvh((SHARED_MOTION / n).read_text()))
             for n in ("cmu_10_01_daz.bvh", "cmu_02_02_daz.bvh", "cmu_12_03_daz.bvh", "cmu_131_03.bvh")}
    assert found == {"cmu_10_01_daz.bvh": 1, "cmu_02_02_daz.bvh": 4, "cmu_12_03_daz.bvh": 1, "cmu_131_03.bvh": 0}


@pytest.mark.shared
@pytest.mark.skipif(not SHARED_MOTION.is_dir(), reason="../shared/data/motion is absent")
@pytest.mark.parametrize("name", ["cmu_131_03.bvh", "cmu_12_03_daz.bvh", "cmu_02_02_daz.bvh"])
def test_cmu_bvh_retargets_to_a_standing_body(bm, rest, name):
    motion = load_bvh_motion(SHARED_MOTION / name, rest, 20, 0, 6)
    j = _joints(bm, motion)
    up = j[:, I["head"], 1] - j[:, 0, 1]
    assert np.all(up > 0.4)  # upright throughout
    assert np.all(j[:, 0, 1] - j[:, [I["left_ankle"], I["right_ankle"]], 1].min(1) > 0.5)


@pytest.mark.parametrize("name", [n for n in PROCEDURAL if n not in ("still", "turntable")])
def test_procedural_motions_are_smooth(bm, rest, name):
    j = _joints(bm, procedural(name, 60, rest))
    step = np.linalg.norm(np.diff(j, axis=0), axis=-1)  # (59, 24) metres per frame
    accel = np.linalg.norm(np.diff(j, 2, axis=0), axis=-1)
    assert step.max() < 0.08 and accel.max() < 0.02, (step.max(), accel.max())
