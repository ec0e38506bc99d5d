"""The articulated floor of the figures (stages/evaluate/floor.py): known part motions are
recovered, and a body carried by a piecewise-rigid ground truth has no drift."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.evaluate.floor import carried_by_reference, part_transforms
from stages.evaluate.metrics import mean_abs_drift


def _parts_scene(seed: int, n_parts: int = 3, n: int = 300):
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, n_parts, n)
    x = rng.normal(size=(n, 3)) * 0.2 + labels[:, None] * 0.5  # parts 0.5 m apart
    R = Rotation.random(n_parts, random_state=seed).as_matrix()
    t = rng.normal(size=(n_parts, 3)) * 0.3
    y = np.einsum("nab,nb->na", R[labels], x) + t[labels]
    return labels, x, y, R, t


def test_part_transforms_recover_each_parts_motion():
    labels, x, y, R, t = _parts_scene(0)
    R_est, t_est = part_transforms(x, y, labels, 4)  # part 3 has no point: identity
    np.testing.assert_allclose(R_est[:3], R, atol=1e-9)
    np.testing.assert_allclose(t_est[:3], t, atol=1e-9)
    np.testing.assert_allclose(R_est[3], np.eye(3))
    assert np.allclose(np.linalg.det(R_est), 1.0)


def test_part_transforms_never_reflect():
    """Points mirrored through a plane: the best rotation, not the reflection, comes back."""
    labels, x, _, _, _ = _parts_scene(1, n_parts=1)
    y = x * np.array([1.0, 1.0, -1.0])
    R, _ = part_transforms(x, y, labels, 1)
    assert np.linalg.det(R[0]) == pytest.approx(1.0)


def test_a_body_carried_by_a_piecewise_rigid_reference_has_no_drift():
    """The reference moves part by part; the tracked frame 0 (off the reference by a few mm,
    its weights one-hot on the parts) carried by it keeps its distances to its pairs: no
    drift. Sliding noise added to the reference's frames makes drift appear."""
    rng = np.random.default_rng(2)
    labels, x, _, _, _ = _parts_scene(2)
    T = 6
    ref = [x]
    for k in range(1, T):
        R = Rotation.random(3, random_state=10 + k).as_matrix()
        t = rng.normal(size=(3, 3)) * 0.1
        ref.append(np.einsum("nab,nb->na", R[labels], x) + t[labels])
    ref = np.stack(ref)
    v0 = x[::2] + rng.normal(size=(len(x[::2]), 3)) * 0.005
    w = np.eye(3)[labels[::2]]
    carried = carried_by_reference(v0, w, ref)
    assert carried.shape == (T, len(v0), 3)
    np.testing.assert_allclose(carried[0], v0, atol=1e-12)
    assert mean_abs_drift(carried, ref)[0] < 1e-9
    noisy = ref + rng.normal(size=ref.shape) * 0.003
    noisy[0] = ref[0]
    assert mean_abs_drift(carried_by_reference(v0, w, noisy), noisy)[0] > 1e-3


def test_carried_by_reference_checks_shapes():
    with pytest.raises(ValueError, match="verts0"):
        carried_by_reference(np.zeros((5, 3)), np.ones((4, 2)) / 2, np.zeros((2, 5, 3)))
