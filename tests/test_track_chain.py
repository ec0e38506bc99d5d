"""The tracking chain (paper section 4) on short synthetic clothed sequences."""

from dataclasses import replace

import numpy as np
import pytest

from runner.types import Mesh
from stages.body.model import BodyModel
from stages.seq.camera import Camera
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


@pytest.mark.slow
def test_automatic_init_tells_front_from_back(default_model_arrays):
    # the heading is told by automatic_finalists, the refined finalists' two-sided residuals
    # and, after each told heading's limb search, the lower final residual (init_pick_final):
    # the pipeline's own settings, limb search included. Without the limb search
    # (init_limb_rounds=0, a quarter of the time) this draw turned away was fitted facing the
    # camera, at a margin of 1.12, since the free-space term reads the depth at the pixel
    # whose centre is nearest (12 draws of it: this one wrong, every other right)
    bm = BodyModel.from_arrays(default_model_arrays)
    params = chain.TrackParams()
    for yaw, expected in ((0.0, R_CAM_FROM_MODEL_FACING), (180.0, R_CAM_FROM_MODEL_AWAY)):
        seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3, yaw_deg=yaw), model=default_model_arrays,
                        sequence="t")
        tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
        view = depth_view(seq["depth"][0]["depth_mm"], seq["meta"]["camera"])  # as chain.run makes it
        state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, params, view)
        front = Rotation.from_rotvec(state["pose"][:3]).as_matrix()[:, 2]  # model Z (front) in the camera frame
        assert front @ expected[:, 2] > 0.7, f"yaw {yaw}: front axis {front}"
        err = np.linalg.norm(state["joints"] - seq["gt_params"]["joints"][0], axis=1).mean()
        assert err < 0.08
        # the other way round fits clearly worse, or ends the same way round: no heading warning
        margin = float(state["heading_margin"])
        assert np.isnan(margin) or margin > chain.HEADING_WARN_MARGIN, f"yaw {yaw}: margin {margin}"


def test_heading_margin_is_the_told_headings_residual_ratio_before_the_shape_restarts(default_model_arrays):
    # how the margin is made does not depend on how thorough the fits are: without the limb
    # search (init_limb_rounds=0) the four fits cost a quarter of the full ones
    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=3), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    view = depth_view(seq["depth"][0]["depth_mm"], seq["meta"]["camera"])
    quick = replace(chain.TrackParams(), init_limb_rounds=0, init_shape_restarts=1)
    state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, quick, view)
    assert np.isfinite(float(state["heading_margin"]))  # the two fits face opposite ways
    # the margin is the told headings' two-sided residuals, each start as init_heading gives it,
    # before the kept fit's shape restarts (which do not change it)
    pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
    plain = replace(quick, init_shape_restarts=0)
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
    # every step counts, the flagged one too: the frame's place in the slice (the backward pass's window)
    assert [int(s["chain_step"]) for s in (s0, s1, s2)] == [0, 1, 2]


def test_a_lost_frame_is_said_as_it_happens(default_model_arrays, caplog):
    """Through the stage entry point a flagged frame logs a warning (the runner keeps it in
    run.json and the report) naming the frame and why."""
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0, noise=False), model=default_model_arrays,
                    sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    params = chain.TrackParams()
    s0 = chain.initial_frame(BodyModel.from_arrays(default_model_arrays), tri["mesh_sub"], seq["markers"], 0, params)
    few = Mesh(tri["mesh_sub"].vertices[:10], np.zeros((0, 3), np.int32))
    with caplog.at_level("WARNING"):
        out = chain.run(params, model=default_model_arrays, markers=None, cloud=few, cloud_prev=tri["mesh_sub"],
                        aligned=None, state_prev=s0, frame=7)
    assert bool(out["state"]["flagged"])
    assert f"frame 7 flagged lost: 10 points (at least {params.min_points} needed)" in caplog.text


def _kick_frame_5(arrays):
    """The body model, frames 5 and 6 of a 12-frame kick (triangulated), its ground truth, and
    frame 5's state at the true pose: a step of the chain from a known start."""
    bm = BodyModel.from_arrays(arrays)
    seq = synth_run(SynthParams(motion="kick", n_frames=12, seed=2), model=arrays, sequence="t")
    tris = [tri_run(TriangulateParams(), depth=seq["depth"][i], meta=seq["meta"]) for i in (5, 6)]
    truth = seq["gt_params"]
    j0 = bm.forward(truth["pose"][5], truth["betas"], truth["trans"][5]).joints[0]
    s0 = chain._state(truth["pose"][5], truth["betas"], truth["trans"][5], j0, 0.012, [0.012], False, 2000)
    return bm, tris, truth, s0


def test_a_wrong_flow_cannot_pull_the_fit_off(default_model_arrays):
    """A coherently wrong align flow (issue 5: on fast limbs the frame-to-frame NRICP flow is
    poor) ends, after NRICP, IK and refinement, within 5 mm of the fit without any flow."""
    bm, tris, truth, s0 = _kick_frame_5(default_model_arrays)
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


def test_a_state_carries_its_bodys_visible_vertices_to_the_next_step(default_model_arrays, monkeypatch):
    """Each fit keeps the ids of its body's visible vertices with the state; the next frame's
    step takes them instead of ray-casting that body again, with the same result to the bit,
    and only while the state's pose, shape and translation are the ones they belong to."""
    from stages.track.bodyfit import posed_mesh, visible_ids

    bm = BodyModel.from_arrays(default_model_arrays)
    seq = synth_run(SynthParams(motion="kick", n_frames=7, seed=2), model=default_model_arrays, sequence="t")
    tris = [tri_run(TriangulateParams(), depth=seq["depth"][i], meta=seq["meta"]) for i in (5, 6)]
    truth = seq["gt_params"]
    pts = np.asarray(tris[0]["mesh_sub"].vertices, np.float64)
    s0 = chain._frame0_state(bm, pts, truth["pose"][5], truth["betas"], truth["trans"][5], float("nan"))
    body, _ = posed_mesh(bm, s0["pose"], s0["betas"], s0["trans"])
    assert np.array_equal(s0["visible_ids"], visible_ids(body))
    assert np.array_equal(s0["visible_key"], chain.visibility_key(s0["pose"], s0["betas"], s0["trans"]))
    casts = []

    def counted(mesh, *a, **k):
        casts.append(1)
        return visible_ids(mesh, *a, **k)

    monkeypatch.setattr(chain, "visible_ids", counted)

    def step(prev):
        casts.clear()
        out = chain.track_frame(bm, prev, tris[0]["mesh_sub"], tris[1]["mesh_sub"], None, chain.TrackParams())
        return out, len(casts)

    carried, n_carried = step(s0)
    bare, n_bare = step({k: v for k, v in s0.items() if not k.startswith("visible_")})
    assert n_carried == n_bare - 1
    for k in ("pose", "betas", "trans", "residual_m", "visible_ids", "visible_key"):
        assert np.array_equal(carried[k], bare[k]), k
    assert np.array_equal(carried["visible_key"], chain.visibility_key(carried["pose"], carried["betas"],
                                                                       carried["trans"]))
    # the state moved (as fusing the passes moves it) while it keeps the old ids: they are not taken
    moved = {**s0, "trans": s0["trans"] + np.array([0.03, 0.0, 0.0])}
    stale, n_stale = step(moved)
    fresh, _ = step({k: v for k, v in moved.items() if not k.startswith("visible_")})
    assert n_stale == n_bare and np.array_equal(stale["pose"], fresh["pose"])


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


def test_start_clouds_sample_frame_0_several_ways(default_model_arrays):
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=0), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    starts = chain.start_clouds(tri["mesh_sub"], tri["mesh"], (2400, 1700))
    assert starts[0] is tri["mesh_sub"] and len(starts) == 3
    for mesh, n in zip(starts[1:], (2400, 1700)):
        assert abs(len(mesh.vertices) - n) < 0.1 * n and len(mesh.faces) > n  # a mesh, decimated like mesh_sub
        assert np.all(np.einsum("ij,ij->i", mesh.vertex_normals, mesh.vertices) < 0.2)  # normals toward the camera
    again = chain.start_clouds(tri["mesh_sub"], tri["mesh"], (2400,))[1]
    assert np.array_equal(again.vertices, starts[1].vertices)  # deterministic
    assert chain.start_clouds(tri["mesh_sub"], None, (2400, 1700)) == [tri["mesh_sub"]]


def test_frame_0_keeps_the_candidate_whose_next_frames_fit_best(default_model_arrays, monkeypatch):
    """The choice itself, with stand-ins for the fits: start 0 offers its fit and a limb
    runner-up, which tracks best; start 2 ends in start 0's fit (tracked once, scored alike);
    the kept residual is measured on frame 0's cloud."""
    bm = BodyModel.from_arrays(default_model_arrays)
    rng = np.random.default_rng(0)
    clouds = [Mesh(rng.normal(size=(50, 3)) * 0.2 + [0, 0, 2.5], np.zeros((0, 3), np.int32)) for _ in range(4)]
    starts = [clouds[0], Mesh(clouds[0].vertices + 0.001, clouds[0].faces), Mesh(clouds[0].vertices - 0.001, clouds[0].faces)]
    fits_of = {id(starts[0]): ((chain.KEPT, 0.0), (chain.LIMB_RUNNER_UP, 0.3)), id(starts[1]): ((chain.KEPT, 0.2),),
               id(starts[2]): ((chain.KEPT, 0.0),)}
    tracked = []

    def fake_candidates(model, cloud, frame, params, view=None, camera=None, rivals=False):
        out = []
        for kind, a in fits_of[id(cloud)][:None if rivals else 1]:
            pose = np.zeros(72)
            pose[3] = a
            out.append((kind, chain._state(pose, np.zeros(10), np.array([0, 0, 2.5]), np.zeros((24, 3)), 0.05,
                                           [0.05], False, len(cloud.vertices), heading_margin=1.3 + a)))
        return out

    def fake_track(model, prev, cloud_prev, cloud, aligned, params=None, view=None, rig=None):
        tracked.append((float(prev["pose"][3]), aligned))
        r = 0.02 - 0.05 * float(prev["pose"][3]) + 0.001 * len(tracked)  # the larger pose[3], the better
        return chain._state(prev["pose"], prev["betas"], prev["trans"], prev["joints"], r, [r], False, 50)

    monkeypatch.setattr(chain, "automatic_candidates", fake_candidates)
    monkeypatch.setattr(chain, "track_frame", fake_track)
    state = chain.initial_frame_ahead(bm, starts, clouds, ["a0", "a1", "a2", "a3"], [None] * 4, 0, chain.TrackParams())
    assert len(tracked) == 9 and [a for _, a in tracked] == ["a1", "a2", "a3"] * 3  # three distinct fits, 3 frames each
    r = state["init_lookahead_m"]
    assert r.shape == (4,) and r[0] == r[3] and int(state["init_start"]) == int(np.argmin(r)) == 1
    np.testing.assert_array_equal(state["init_lookahead_from"], [0, 0, 1, 2])
    np.testing.assert_array_equal(state["init_lookahead_kind"], [chain.KEPT, chain.LIMB_RUNNER_UP, chain.KEPT, chain.KEPT])
    assert state["pose"][3] == 0.3 and float(state["heading_margin"]) == 1.6  # the runner-up's own margin
    # without rivals: one candidate per start, start 1 fits best
    tracked.clear()
    plain = chain.initial_frame_ahead(bm, starts, clouds, ["a0", "a1", "a2", "a3"], [None] * 4, 0,
                                      replace(chain.TrackParams(), init_lookahead_rivals=False))
    assert len(tracked) == 6 and int(plain["init_start"]) == 1 and plain["pose"][3] == 0.2
    np.testing.assert_array_equal(plain["init_lookahead_from"], [0, 1, 2])
    # better by less than the gain: a tie, frame 0's own cloud keeps it
    rp = plain["init_lookahead_m"]
    tracked.clear()
    tie = chain.initial_frame_ahead(bm, starts, clouds, ["a0", "a1", "a2", "a3"], [None] * 4, 0,
                                    replace(chain.TrackParams(), init_lookahead_rivals=False,
                                            init_lookahead_gain=1 - 1.01 * (1 - rp[1] / rp[0])))
    assert int(tie["init_start"]) == 0 and tie["pose"][3] == 0.0 and np.array_equal(tie["init_lookahead_m"], rp)
    body = bm.forward(state["pose"], state["betas"], state["trans"])
    from stages.track.bodyfit import fit_residual, posed_mesh, visible_ids
    b, _ = posed_mesh(bm, state["pose"], state["betas"], state["trans"])
    assert float(state["residual_m"]) == fit_residual(clouds[0].vertices, b.vertices[visible_ids(b)])
    np.testing.assert_allclose(state["joints"], body.joints[0])


@pytest.mark.slow
def test_automatic_first_frame_through_run_is_judged_by_the_frames_after_it(default_model_arrays):
    """chain.run given the first frames (pipeline.yaml's @head wires): three starts, the kept
    one the best ahead, and its fit the one its own cloud gives; with markers.json the plain
    start."""
    seq = synth_run(SynthParams(motion="demo", n_frames=3, seed=1), model=default_model_arrays, sequence="t")
    meta = seq["meta"]
    params = replace(chain.TrackParams(), init_limb_rounds=0, init_shape_restarts=0, init_lookahead_frames=2)
    tris, aligned, s_prev = [], [], None
    for i in range(3):
        tris.append(tri_run(TriangulateParams(), depth=seq["depth"][i], meta=meta))
        s = sihks_run(SihksParams(), mesh=tris[-1]["mesh_sub"])["sihks"]
        aligned.append(run_align(AlignParams(), mesh=tris[-1]["mesh"], mesh_sub=tris[-1]["mesh_sub"], sihks=s,
                                 mesh_sub_prev=tris[-2]["mesh_sub"] if i else None, sihks_prev=s_prev)["aligned"])
        s_prev = s
    heads = {"mesh_head": [tris[0]["mesh"]], "cloud_head": [t["mesh_sub"] for t in tris], "aligned_head": aligned,
             "depth_head": [t["depth"] for t in tris]}

    def first(markers, **kw):
        return chain.run(params, model=default_model_arrays, markers=markers, cloud=tris[0]["mesh_sub"], cloud_prev=None,
                         aligned=aligned[0], state_prev=None, frame=0, depth=tris[0]["depth"], meta=meta, **kw)["state"]

    state = first(None, **heads)
    r, froms, kinds = state["init_lookahead_m"], state["init_lookahead_from"], state["init_lookahead_kind"]
    k = int(state["init_start"])
    assert len(r) >= 3 and len(froms) == len(kinds) == len(r) and set(froms.tolist()) == {0, 1, 2}
    assert np.all(r > 0) and np.all(r < 0.05) and int(kinds[0]) == chain.KEPT and int(froms[0]) == 0
    assert k == (int(np.argmin(r)) if r.min() < params.init_lookahead_gain * r[0] else 0)
    bm = BodyModel.from_arrays(default_model_arrays)
    kept = chain.start_clouds(tris[0]["mesh_sub"], tris[0]["mesh"], params.init_start_vertices)[int(froms[k])]
    view = depth_view(tris[0]["depth"]["depth_mm"], meta["camera"])
    own = dict(chain.automatic_candidates(bm, kept, 0, params, view, Camera.from_meta(meta["camera"]), rivals=True))
    np.testing.assert_array_equal(state["pose"], own[int(kinds[k])]["pose"])  # (own[KEPT] is initial_frame's)
    err = np.linalg.norm(state["joints"] - seq["gt_params"]["joints"][0], axis=1).mean()
    assert err < 0.08
    with_markers = first(seq["markers"], **heads)
    assert "init_lookahead_m" not in with_markers


@pytest.mark.parametrize("field,value", [("init_lookahead_frames", -1), ("init_start_vertices", (2400, 3)),
                                         ("init_lookahead_gain", 0.0), ("init_lookahead_gain", 1.2)])
def test_lookahead_parameters_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        chain.TrackParams(**{field: value})


def test_without_fine_steps_the_step_skips_nricp_and_the_ik_after_it(default_model_arrays, monkeypatch):
    """``fine_steps`` 0: the step runs no fine NRICP and no second IK (one IK solve, none on
    the sub-body), and the coarse IK and the refinement still fit the frame."""
    bm, tris, truth, s0 = _kick_frame_5(default_model_arrays)
    calls = {"nricp": 0, "ik": 0}
    real_nricp, real_ik = chain.nricp, chain.solve_ik

    def nricp(*a, **k):
        calls["nricp"] += 1
        return real_nricp(*a, **k)

    def solve_ik(*a, **k):
        calls["ik"] += 1
        return real_ik(*a, **k)

    monkeypatch.setattr(chain, "nricp", nricp)
    monkeypatch.setattr(chain, "solve_ik", solve_ik)
    errs = []
    for steps in (3, 0):
        calls.update(nricp=0, ik=0)
        s1 = chain.track_frame(bm, s0, tris[0]["mesh_sub"], tris[1]["mesh_sub"], None,
                               replace(chain.TrackParams(), fine_steps=steps))
        assert calls == ({"nricp": 1, "ik": 2} if steps else {"nricp": 0, "ik": 1})
        assert not bool(s1["flagged"])
        errs.append(np.linalg.norm(s1["joints"] - truth["joints"][6], axis=1).mean())
    assert errs[1] < 0.03, f"joint error {errs[1] * 1e3:.1f} mm without the fine steps ({errs[0] * 1e3:.1f} with)"


def test_too_few_markers_are_set_aside_for_an_automatic_start(default_model_arrays, monkeypatch, caplog):
    """markers.json naming two joints (the input contract's own example): too few to place and
    turn the body, so frame 0 starts as without it, with a warning that says so."""
    seq = synth_run(SynthParams(motion="demo", n_frames=1, seed=1), model=default_model_arrays, sequence="t")
    tri = tri_run(TriangulateParams(), depth=seq["depth"][0], meta=seq["meta"])
    asked = []
    real = chain.initial_frame

    def spy(model, cloud, markers, frame, params, view=None, camera=None):
        asked.append(markers)  # the automatic start itself is tested above; here, a quick stand-in
        return real(model, cloud, seq["markers"], frame, params, view, camera)

    monkeypatch.setattr(chain, "initial_frame", spy)
    two = {"frame": 0, "joints": {k: seq["markers"]["joints"][k] for k in ("pelvis", "head")}}
    with caplog.at_level("WARNING"):
        out = chain.run(chain.TrackParams(), model=default_model_arrays, markers=two, cloud=tri["mesh_sub"],
                        cloud_prev=None, aligned=None, state_prev=None, frame=0, depth=tri["depth"], meta=seq["meta"])
    assert asked == [None] and "state" in out
    assert "markers.json names 2 joint(s) (head, pelvis); a start from markers needs at least 3" in caplog.text
    asked.clear()
    chain.run(chain.TrackParams(), model=default_model_arrays, markers=seq["markers"], cloud=tri["mesh_sub"],
              cloud_prev=None, aligned=None, state_prev=None, frame=0, depth=tri["depth"], meta=seq["meta"])
    assert asked == [seq["markers"]]
