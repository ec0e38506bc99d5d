"""The joint-limit table: complete, mirror-symmetric, zero pose inside (issue 3)."""

import numpy as np
import pytest

from stages.body.limits import DEFAULT_LIMITS_CSV, load_joint_limits
from stages.body.names import JOINT_INDEX, mirror_joint_index


def test_table_is_complete_and_contains_the_rest_pose():
    lim = load_joint_limits()
    assert lim.lower.shape == (72,) and np.all(lim.lower < lim.upper)
    assert lim.contains(np.zeros(72))
    k = 3 * JOINT_INDEX["head"] + 1
    np.testing.assert_allclose(np.rad2deg([lim.lower[k], lim.upper[k]]), [-90, 90])  # the paper's example


def test_right_side_mirrors_left():
    lim = load_joint_limits()
    lo, hi = lim.lower.reshape(24, 3), lim.upper.reshape(24, 3)
    m = np.array(mirror_joint_index())
    # mirroring x -> -x maps an axis-angle (x, y, z) to (x, -y, -z)
    np.testing.assert_allclose(lo[m, 0], lo[:, 0])
    np.testing.assert_allclose(hi[m, 0], hi[:, 0])
    np.testing.assert_allclose(lo[m, 1:], -hi[:, 1:])
    np.testing.assert_allclose(hi[m, 1:], -lo[:, 1:])


def test_clamp_and_violation():
    lim = load_joint_limits()
    rng = np.random.default_rng(0)
    pose = rng.normal(size=(5, 72)) * 2
    copy = pose.copy()
    c = lim.clamp(pose)
    assert np.all(lim.contains(c)) and np.array_equal(pose, copy)
    np.testing.assert_allclose(lim.violation(pose), pose - c)
    assert np.all(lim.violation(c) == 0)


def test_bad_tables_raise(tmp_path):
    text = DEFAULT_LIMITS_CSV.read_text()
    (tmp_path / "a.csv").write_text(text.replace("head,y,-90,90\n", ""))
    with pytest.raises(ValueError, match="head/y"):
        load_joint_limits(tmp_path / "a.csv")
    (tmp_path / "b.csv").write_text(text.replace("head,y,-90,90", "head,y,90,-90"))
    with pytest.raises(ValueError, match="min"):
        load_joint_limits(tmp_path / "b.csv")
