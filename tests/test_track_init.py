"""Automatic initialisation (stages/track/init.py): any heading about the vertical."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stages.body.model import BodyModel
from stages.seq.synth import SynthParams, run as synth_run
from stages.track import chain
from stages.track.init import R_CAM_FROM_MODEL_AWAY, R_CAM_FROM_MODEL_FACING, r_cam_from_model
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
