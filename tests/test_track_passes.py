"""Forward and backward tracking passes fused frame by frame (stages/track/passes.py)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.track.passes import fuse_passes


@pytest.fixture(scope="module")
def toy():
    return BodyModel.from_arrays(make_toy_model())


def _states(rng, t, flagged=()):
    out = []
    for k in range(t):
        out.append({"pose": rng.normal(size=72) * 0.3, "betas": np.full(10, 0.1), "trans": rng.normal(size=3),
                    "joints": np.zeros((24, 3)), "flagged": np.asarray(k in flagged), "residual_m": np.asarray(0.01 * k)})
    return out


def test_a_pass_fused_with_itself_is_itself(toy):
    rng = np.random.default_rng(0)
    fwd = _states(rng, 4)
    copies = [{k: np.array(v, copy=True) for k, v in s.items()} for s in fwd]
    fused = fuse_passes(fwd, fwd, toy)
    for f, s, c in zip(fused, fwd, copies):
        np.testing.assert_allclose(Rotation.from_rotvec(f["pose"].reshape(24, 3)).as_matrix(),
                                   Rotation.from_rotvec(s["pose"].reshape(24, 3)).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(f["trans"], s["trans"], atol=1e-15)
        np.testing.assert_allclose(f["joints"], toy.forward(f["pose"], f["betas"], f["trans"]).joints[0], atol=1e-12)
        assert float(f["residual_m"]) == float(s["residual_m"])  # other keys: the forward pass's
        for k in c:  # inputs not modified
            np.testing.assert_array_equal(s[k], c[k])


def test_the_fused_turn_lies_half_way(toy):
    """Known answer: the same joint turned 10 and 30 degrees about one axis -> 20 degrees
    at weight 0.5; weight 0 and 1 give either pass; translations average."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    fwd, back = [], []
    for a, tr in ((10.0, [0.0, 0.0, 2.0]), (30.0, [0.2, 0.0, 3.0])):
        pose = np.zeros(72)
        pose[3 * 5:3 * 6] = np.deg2rad(a) * axis
        (fwd if a == 10.0 else back).append({"pose": pose, "betas": np.zeros(10), "trans": np.array(tr),
                                            "flagged": np.asarray(False)})
    half = fuse_passes(fwd, back, toy)[0]
    np.testing.assert_allclose(half["pose"][15:18], np.deg2rad(20.0) * axis, atol=1e-12)
    np.testing.assert_allclose(np.delete(half["pose"], range(15, 18)), 0.0, atol=1e-15)
    np.testing.assert_allclose(half["trans"], [0.1, 0.0, 2.5], atol=1e-15)
    np.testing.assert_allclose(fuse_passes(fwd, back, toy, weight=0.0)[0]["pose"], fwd[0]["pose"], atol=1e-12)
    np.testing.assert_allclose(fuse_passes(fwd, back, toy, weight=1.0)[0]["pose"], back[0]["pose"], atol=1e-12)


def test_one_rotation_written_two_ways_fuses_to_itself(toy):
    """A turn of 3 rad and of 3 - 2 pi rad about the same axis are one rotation (their
    quaternions are q and -q): the fused rotation is that one, not the identity."""
    p, q = np.zeros(72), np.zeros(72)
    p[5], q[5] = 3.0, 3.0 - 2 * np.pi
    st = {"betas": np.zeros(10), "trans": np.zeros(3), "flagged": np.asarray(False)}
    fused = fuse_passes([{**st, "pose": p}], [{**st, "pose": q}], toy)[0]
    np.testing.assert_allclose(Rotation.from_rotvec(fused["pose"][3:6]).as_matrix(),
                               Rotation.from_rotvec(p[3:6]).as_matrix(), atol=1e-12)


def test_a_frame_lost_in_one_pass_takes_the_other(toy):
    rng = np.random.default_rng(1)
    fwd, back = _states(rng, 4, flagged=(1, 3)), _states(rng, 4, flagged=(2, 3))
    fused = fuse_passes(fwd, back, toy)
    np.testing.assert_allclose(fused[1]["trans"], back[1]["trans"], atol=1e-15)  # forward lost: backward's
    np.testing.assert_allclose(fused[2]["trans"], fwd[2]["trans"], atol=1e-15)  # backward lost: forward's
    np.testing.assert_allclose(fused[3]["trans"], fwd[3]["trans"], atol=1e-15)  # both lost: forward's, flagged
    np.testing.assert_allclose(fused[0]["trans"], 0.5 * (fwd[0]["trans"] + back[0]["trans"]), atol=1e-15)
    assert [bool(f["flagged"]) for f in fused] == [False, False, False, True]


def test_bad_arguments(toy):
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match="differ in length"):
        fuse_passes(_states(rng, 3), _states(rng, 2), toy)
    with pytest.raises(ValueError, match="weight"):
        fuse_passes(_states(rng, 2), _states(rng, 2), toy, weight=1.5)
    assert fuse_passes([], [], toy) == []
