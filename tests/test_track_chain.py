"""The tracking chain (paper section 4) on short synthetic clothed sequences."""

from dataclasses import replace

import numpy as np
import pytest

from runner.types import Mesh
from stages.body.model import BodyModel
from stages.seq.synth import SynthParams, run as synth_run
from stages.track import chain
from stages.track.freespace import depth_view
from stages.track.init import R_CAM_FROM_MODEL_AWAY, R_CAM_FROM_MODEL_FACING, two_sided_residual
from stages.track.nricp import AlignParams, run_align
from stages.track.sihks import SihksParams, run as sihks_run
from stages.track.triangulate import TriangulateParams, run as tri_run
from scipy.spatial.transform import Rotation


def _track(model, seq, n, use_markers, params=chain.TrackParams()):
    meta = seq["meta"]
    states, prev, tri_prev, s_prev = [], None, None, None
    for i in range(n):
        tri = tri_run(TriangulateParams(), depth=seq["depth"][i], meta=meta)
        s = sihks_run(SihksParams(), mesh=tri["mesh_sub"])["sihks"]
        aligned = run_align(AlignParams(), mesh=tri["mesh"], mesh_sub=tri["mesh_sub"], sihks=s,
                            mesh_sub_prev=None if tri_prev is None else tri_prev["mesh_sub"], sihks_prev=s_prev)["aligned"]
        out = chain.run(params, model=model, markers=seq["markers"] if use_markers else None, cloud=tri["mesh_sub"],
                        cloud_prev=None if tri_prev is None else tri_prev["mesh_sub"], aligned=aligned,
                        state_prev=prev, frame=i, depth=tri["depth"], meta=meta)
        prev, tri_prev, s_prev = out["state"], tri, s
        states.append(prev)
    return states


@pytest.mark.slow
def test_chain_stays_on_track_with_and_without_markers(default_model_arrays):
    seq = synth_run(SynthParams(motion="demo", n_frames=4, seed=0), model=default_model_arrays, sequence="t")
    truth = seq["gt_params"]["joints"]
    for use_markers in (True, False):
        states = _track(default_model_arrays, seq, 4, use_markers)
        assert not any(bool(s["flagged"]) for s in states)
        assert all(int(s["leftover_px"]) == 0 for s in states)  # a clean segmentation: nothing dropped
        err = np.mean([np.linalg.norm(s["joints"] - truth[i], axis=1).mean() for i, s in enumerate(states)])
        assert err < 0.08, f"mean joint error {err * 1000:.0f} mm (markers={use_markers})"
        assert max(float(s["residual_m"]) for s in states) < 0.03


def test_automatic_init_tells_front_from_back(default_model_arrays):
    bm = BodyModel.from_arrays(default_model_arrays)
    for yaw, expected in ((0.0, R_CAM_FROM_MODEL_FACING), (180.0, R_CAM_FROM_MODEL_AWAY)):
        seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, yaw_deg=yaw), model=default_model_arrays,
                        sequence="t")
        tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
        view = depth_view(seq["depth"][0]["depth_mm"], seq["meta"]["camera"])  # as chain.run makes it
        state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, chain.TrackParams(), view)
        front = Rotation.from_rotvec(state["pose"][:3]).as_matrix()[:, 2]  # model Z (front) in the camera frame
        assert front @ expected[:, 2] > 0.7, f"yaw {yaw}: front axis {front}"
        err = np.linalg.norm(state["joints"] - seq["gt_params"]["joints"][0], axis=1).mean()
        assert err < 0.08
        # the other way round fits clearly worse, or ends the same way round: no heading warning
        margin = float(state["heading_margin"])
        assert np.isnan(margin) or margin > chain.HEADING_WARN_MARGIN, f"yaw {yaw}: margin {margin}"
        if yaw == 0.0:
            # the margin is the told headings' two-sided residuals, each start as init_heading gives it,
            # before the kept fit's shape restarts (which do not change it)
            pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
            plain = replace(chain.TrackParams(), init_shape_restarts=0)
            told = {h: chain.initial_frame(bm, tri["mesh_sub"], None, 0, replace(plain, init_heading=h), view)
                    for h in ("facing", "away")}
            res = {h: two_sided_residual(bm, pts, s["pose"], s["betas"], s["trans"]) for h, s in told.items()}
            np.testing.assert_allclose(float(state["heading_margin"]), res["away"] / res["facing"], rtol=1e-9)
            no_restarts = chain.initial_frame(bm, tri["mesh_sub"], None, 0, plain, view)
            np.testing.assert_allclose(told["facing"]["pose"], no_restarts["pose"])
            assert float(no_restarts["heading_margin"]) == float(state["heading_margin"])
            assert np.isnan(told["away"]["heading_margin"])  # told: nothing to compare


def test_lost_frame_is_flagged_and_tracking_goes_on(default_model_arrays):
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0, noise=False), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    params = chain.TrackParams()
    s0 = chain.initial_frame(bm, tri["mesh_sub"], seq["markers"], 0, params)
    assert np.isnan(s0["heading_margin"])  # from markers.json: no heading was chosen
    # a frame with almost nothing in it: flagged, predicted from the previous state
    few = Mesh(tri["mesh_sub"].vertices[:10], np.zeros((0, 3), np.int32))
    s1 = chain.track_frame(bm, s0, tri["mesh_sub"], few, None, params)
    assert bool(s1["flagged"])
    np.testing.assert_allclose(s1["pose"], s0["pose"])
    # the chain goes on from the prediction when the data come back
    s2 = chain.track_frame(bm, s1, few, tri["mesh_sub"], None, params)
    assert not bool(s2["flagged"])
    assert np.linalg.norm(s2["joints"] - seq["gt_params"]["joints"][0], axis=1).mean() < 0.08


def test_a_wrong_flow_cannot_pull_the_fit_off(default_model_arrays):
    """A coherently wrong align flow (issue 5: on fast limbs the frame-to-frame NRICP flow is
    poor) ends, after NRICP, IK and refinement, within 5 mm of the fit without any flow."""
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="kick", n_frames=12, seed=2), model=default_model_arrays, sequence="t")
    tris = [tri_run(TriangulateParams(), depth=seq["depth"][i], meta=seq["meta"]) for i in (5, 6)]
    truth = seq["gt_params"]
    j0 = bm.forward(truth["pose"][5], truth["betas"], truth["trans"][5]).joints[0]
    s0 = chain._state(truth["pose"][5], truth["betas"], truth["trans"][5], j0, 0.012, [0.012], False, 2000)
    prev_v = np.asarray(tris[0]["mesh_sub"].vertices, np.float64)
    # a coherent wrong flow: everything 12 cm to the side, the top half 8 cm forward as well
    garbage = {"vertices": prev_v + [0.12, 0.0, 0.0] + (prev_v[:, 1:2] < np.median(prev_v[:, 1])) * [0.0, 0.0, -0.08]}
    errs = []
    for aligned in (None, garbage):
        s1 = chain.track_frame(bm, s0, tris[0]["mesh_sub"], tris[1]["mesh_sub"], aligned, chain.TrackParams())
        assert not bool(s1["flagged"])
        errs.append(np.linalg.norm(s1["joints"] - truth["joints"][6], axis=1).mean())
    assert errs[1] < errs[0] + 0.005, f"joint error {errs[0] * 1e3:.1f} mm without flow, {errs[1] * 1e3:.1f} with garbage"
    assert errs[0] < 0.03


def test_pose_prior_weights_name_their_joints_and_axes():
    """The chain's pose prior: none by default; the hand prior on all three components of
    the wrists and hands; the twist prior on the neck's and head's vertical axis and the
    wrists' roll only, and the two add where they meet."""
    from stages.body.names import SMPL_JOINTS
    assert chain._pose_prior(chain.TrackParams()) == ()
    w = np.asarray(chain._pose_prior(chain.TrackParams(refine_twist_prior=2.0))).reshape(24, 3)
    expect = np.zeros((24, 3))
    for name, axis in (("neck", 1), ("head", 1), ("left_wrist", 0), ("right_wrist", 0)):
        expect[SMPL_JOINTS.index(name), axis] = 2.0
    np.testing.assert_array_equal(w, expect)
    both = np.asarray(chain._pose_prior(chain.TrackParams(refine_twist_prior=2.0, refine_hand_prior=3.0))).reshape(24, 3)
    hands = [SMPL_JOINTS.index(n) for n in chain.HANDS]
    np.testing.assert_array_equal(np.delete(both, hands, axis=0), np.delete(expect, hands, axis=0))
    np.testing.assert_array_equal(both[hands], 3.0 + expect[hands])
