"""Forward, backward and third (forward again) tracking passes fused frame by frame (stages/track/passes.py)."""

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from runner.types import Mesh
from stages.body.toy import make_toy_model
from stages.seq.synth import SynthParams, run as synth_run
from stages.track import chain
from stages.track import passes as passes_mod
from stages.track.nricp import AlignParams, run_align
from stages.track.passes import (STAGE, AgainParams, BackwardParams, backward_start, fuse_passes,
                                 inverted_alignment, journey_frames, pass_weights, run_again, run_backward)
from stages.track.sihks import SihksParams, run as sihks_run
from stages.track.smooth import SmoothParams, run as smooth_run
from stages.track.triangulate import TriangulateParams, run as tri_run


def _states(rng, t, flagged=()):
    out = []
    for k in range(t):
        out.append({"pose": rng.normal(size=72) * 0.3, "betas": np.full(10, 0.1), "trans": rng.normal(size=3),
                    "joints": np.zeros((24, 3)), "flagged": np.asarray(k in flagged), "residual_m": np.asarray(0.01 * k)})
    return out


def test_a_pass_fused_with_itself_is_itself():
    rng = np.random.default_rng(0)
    fwd = _states(rng, 4)
    copies = [{k: np.array(v, copy=True) for k, v in s.items()} for s in fwd]
    fused = fuse_passes(fwd, fwd)
    for f, s, c in zip(fused, fwd, copies):
        np.testing.assert_allclose(Rotation.from_rotvec(f["pose"].reshape(24, 3)).as_matrix(),
                                   Rotation.from_rotvec(s["pose"].reshape(24, 3)).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(f["trans"], s["trans"], atol=1e-15)
        assert "joints" not in f  # the caller recomputes them from the fused pose
        assert float(f["residual_m"]) == float(s["residual_m"])  # other keys: the forward pass's
        for k in c:  # inputs not modified
            np.testing.assert_array_equal(s[k], c[k])


def test_the_fused_turn_lies_half_way():
    """Known answer: the same joint turned 10 and 30 degrees about one axis -> 20 degrees
    at weight 0.5; weight 0 and 1 give either pass; translations average."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    fwd, back = [], []
    for a, tr in ((10.0, [0.0, 0.0, 2.0]), (30.0, [0.2, 0.0, 3.0])):
        pose = np.zeros(72)
        pose[3 * 5:3 * 6] = np.deg2rad(a) * axis
        (fwd if a == 10.0 else back).append({"pose": pose, "betas": np.zeros(10), "trans": np.array(tr),
                                            "flagged": np.asarray(False)})
    half = fuse_passes(fwd, back)[0]
    np.testing.assert_allclose(half["pose"][15:18], np.deg2rad(20.0) * axis, atol=1e-12)
    np.testing.assert_allclose(np.delete(half["pose"], range(15, 18)), 0.0, atol=1e-15)
    np.testing.assert_allclose(half["trans"], [0.1, 0.0, 2.5], atol=1e-15)
    np.testing.assert_allclose(fuse_passes(fwd, back, weight=0.0)[0]["pose"], fwd[0]["pose"], atol=1e-12)
    np.testing.assert_allclose(fuse_passes(fwd, back, weight=1.0)[0]["pose"], back[0]["pose"], atol=1e-12)


def test_one_rotation_written_two_ways_fuses_to_itself():
    """A turn of 3 rad and of 3 - 2 pi rad about the same axis are one rotation (their
    quaternions are q and -q): the fused rotation is that one, not the identity."""
    p, q = np.zeros(72), np.zeros(72)
    p[5], q[5] = 3.0, 3.0 - 2 * np.pi
    st = {"betas": np.zeros(10), "trans": np.zeros(3), "flagged": np.asarray(False)}
    fused = fuse_passes([{**st, "pose": p}], [{**st, "pose": q}])[0]
    np.testing.assert_allclose(Rotation.from_rotvec(fused["pose"][3:6]).as_matrix(),
                               Rotation.from_rotvec(p[3:6]).as_matrix(), atol=1e-12)


def test_a_frame_lost_in_one_pass_takes_the_other():
    rng = np.random.default_rng(1)
    fwd, back = _states(rng, 4, flagged=(1, 3)), _states(rng, 4, flagged=(2, 3))
    fused = fuse_passes(fwd, back)
    np.testing.assert_allclose(fused[1]["trans"], back[1]["trans"], atol=1e-15)  # forward lost: backward's
    np.testing.assert_allclose(fused[2]["trans"], fwd[2]["trans"], atol=1e-15)  # backward lost: forward's
    np.testing.assert_allclose(fused[3]["trans"], fwd[3]["trans"], atol=1e-15)  # both lost: forward's, flagged
    np.testing.assert_allclose(fused[0]["trans"], 0.5 * (fwd[0]["trans"] + back[0]["trans"]), atol=1e-15)
    assert [bool(f["flagged"]) for f in fused] == [False, False, False, True]


def test_bad_arguments():
    rng = np.random.default_rng(2)
    with pytest.raises(ValueError, match="differ in length"):
        fuse_passes(_states(rng, 3), _states(rng, 2))
    with pytest.raises(ValueError, match="weight"):
        fuse_passes(_states(rng, 2), _states(rng, 2), weight=1.5)
    assert fuse_passes([], []) == []


def test_backward_start_restarts_the_history_and_turns_the_velocity_round():
    last = {"pose": np.full(72, 0.1), "residual_m": np.asarray(0.004), "residual_history": np.array([0.01, 0.02]),
            "velocity": np.arange(75, dtype=np.float64)}
    start = backward_start(last)
    np.testing.assert_array_equal(start["residual_history"], [0.004])
    np.testing.assert_array_equal(start["velocity"], -np.arange(75))
    np.testing.assert_array_equal(start["pose"], last["pose"])
    np.testing.assert_array_equal(last["velocity"], np.arange(75))  # the input is not modified
    np.testing.assert_array_equal(last["residual_history"], [0.01, 0.02])


def _track_states(rng, t):
    return [{**s, "residual_history": np.asarray([0.01]), "velocity": np.zeros(75), "n_points": np.asarray(100)}
            for s in _states(rng, t)]


def test_smooth_keeps_the_forward_pass_when_the_backward_one_is_off():
    """track_back off: each frame's state is None, and smooth's output is the forward-only one."""
    model = make_toy_model()
    off = run_backward(BackwardParams(enabled=False), model=model, cloud=None, cloud_next=None, aligned_next=None,
                       state_next=None, forward={})
    assert off == {"state": None}
    fwd = _track_states(np.random.default_rng(1), 9)
    alone = smooth_run(SmoothParams(), state=fwd, model=model)
    with_off = smooth_run(SmoothParams(), state=fwd, model=model, backward=[None] * 9)
    for a, b in zip(alone["state"], with_off["state"]):
        for k in a:
            np.testing.assert_array_equal(a[k], b[k])


def test_smooth_fuses_the_backward_pass_before_smoothing():
    model = make_toy_model()
    rng = np.random.default_rng(2)
    fwd, back = _track_states(rng, 9), _track_states(rng, 9)
    raw = SmoothParams(window=1, start_decay_frames=0.0)  # no smoothing, no lean: the fused states themselves
    fused = fuse_passes(fwd, back, 0.25)
    got = smooth_run(replace(raw, backward_weight=0.25), state=fwd, model=model, backward=back)["state"]
    for g, f in zip(got, fused):
        np.testing.assert_allclose(g["pose"], f["pose"], atol=1e-12)
        np.testing.assert_allclose(g["trans"], f["trans"], atol=1e-12)
    alone = smooth_run(raw, state=fwd, model=model)["state"]
    assert not np.allclose(got[3]["trans"], alone[3]["trans"])
    weight0 = smooth_run(replace(raw, backward_weight=0.0), state=fwd, model=model, backward=back)["state"]
    np.testing.assert_allclose(weight0[3]["trans"], alone[3]["trans"], atol=1e-15)
    with pytest.raises(ValueError, match="no state for 1 of 9 frames"):
        smooth_run(raw, state=fwd, model=model, backward=back[:4] + [None] + back[5:])
    with pytest.raises(ValueError, match="backward_weight"):
        SmoothParams(backward_weight=1.5)


def test_smooth_fuses_the_third_pass_with_the_backward_one_and_keeps_the_forward_record():
    """With track_again: its states take the forward pass's place in the fusion, at
    backward_weight on every frame (no lean), while every other key (frame 0's record, the
    residuals) stays the forward pass's; a frame lost in both fused passes stays flagged."""
    model = make_toy_model()
    rng = np.random.default_rng(5)
    fwd, back, again = _track_states(rng, 9), _track_states(rng, 9), _track_states(rng, 9)
    fwd[0] = {**fwd[0], "heading_margin": np.asarray(1.3), "init_start": np.asarray(2)}
    back[4], again[4] = {**back[4], "flagged": np.asarray(True)}, {**again[4], "flagged": np.asarray(True)}
    raw = SmoothParams(window=1, backward_weight=0.25)  # no smoothing: the fused states themselves
    got = smooth_run(raw, state=fwd, model=model, backward=back, again=again)["state"]
    want = fuse_passes(again, back, 0.25)
    for t, (g, f, s) in enumerate(zip(got, want, fwd)):
        np.testing.assert_allclose(g["pose"], f["pose"], atol=1e-12)
        np.testing.assert_allclose(g["trans"], f["trans"], atol=1e-12)
        assert float(g["residual_m"]) == float(s["residual_m"]) and int(g["passes"]) == 3
        assert float(g["backward_weight"]) == 0.25  # the start's lean is for a forward pass from frame 0's fit
        assert bool(g["flagged"]) == (t == 4)
    assert float(got[0]["heading_margin"]) == 1.3 and int(got[0]["init_start"]) == 2
    two = smooth_run(raw, state=fwd, model=model, backward=back, again=[None] * 9)["state"]
    assert int(two[0]["passes"]) == 2 and float(two[0]["backward_weight"]) == 1.0  # the lean, as before
    assert not np.allclose(two[3]["trans"], got[3]["trans"])
    assert int(smooth_run(raw, state=fwd, model=model)["state"][0]["passes"]) == 1
    with pytest.raises(ValueError, match="third pass has no state for 1 of 9 frames"):
        smooth_run(raw, state=fwd, model=model, backward=back, again=again[:4] + [None] + again[5:])


def test_the_backward_pass_covers_its_window_and_starts_at_its_last_frame():
    """Frames after the slice's first window_frames (by the forward state's chain_step) get no
    state; the window's last frame starts from the forward pass's fit, its chain_step 0;
    window 0 covers every frame; a state without chain_step counts as inside."""
    model = make_toy_model()
    fwd = {**_track_states(np.random.default_rng(8), 1)[0], "velocity": np.arange(75.0)}
    args = dict(model=model, cloud=None, cloud_next=None, aligned_next=None, state_next=None)
    p = BackwardParams(window_frames=4, tiled=False)
    for step, inside in ((0, True), (3, True), (4, False), (50, False)):
        got = run_backward(p, forward={**fwd, "chain_step": np.asarray(step)}, **args)["state"]
        assert (got is not None) == inside, step
    start = run_backward(p, forward={**fwd, "chain_step": np.asarray(3)}, **args)["state"]
    np.testing.assert_array_equal(start["pose"], fwd["pose"])
    assert int(start["chain_step"]) == 0 and np.array_equal(start["velocity"], -np.arange(75.0))
    assert run_backward(BackwardParams(window_frames=0), forward={**fwd, "chain_step": np.asarray(500)},
                        **args)["state"] is not None
    assert run_backward(p, forward=fwd, **args)["state"] is not None
    with pytest.raises(ValueError, match="window_frames"):
        BackwardParams(window_frames=-1)


def test_a_tiled_backward_pass_covers_every_frame_in_journeys_the_runner_cuts(monkeypatch):
    """Tiled (the default): after the first window the chain still steps on from the next
    frame's state; its journeys are the runner's segments (journey_frames), which wire the
    next frame's values as None at each tile's last frame, where it starts from the forward
    pass's fit (pipeline.yaml end to end: tests/test_pipeline_yaml.py)."""
    model = make_toy_model()
    rng = np.random.default_rng(12)
    fwd = _track_states(rng, 1)[0]
    nxt = {**_track_states(rng, 1)[0], "chain_step": np.asarray(2)}
    cloud = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    p = BackwardParams(window_frames=4)
    calls = []
    monkeypatch.setattr(passes_mod, "_chain_step", lambda params, model, before, *a: calls.append(before) or {"stepped": 1})
    for step in (2, 4, 50):  # a step from the next frame's state, also after the first window
        got = run_backward(p, forward={**fwd, "chain_step": np.asarray(step)}, model=model, cloud=cloud,
                           cloud_next=cloud, aligned_next=None, state_next=nxt)["state"]
        assert got == {"stepped": 1}
    assert len(calls) == 3 and all(c is nxt for c in calls)
    assert journey_frames(p) == 4 and journey_frames(BackwardParams(window_frames=4, tiled=False)) == 0
    assert journey_frames(BackwardParams(enabled=False)) == 0 and journey_frames(BackwardParams(window_frames=0)) == 0
    assert STAGE.segment is journey_frames


def test_the_third_pass_stops_where_the_backward_pass_first_journey_ends(monkeypatch):
    """The third pass runs while the backward pass's state at the previous frame is not a
    journey's start; at the frame after one (its chain_step 0), and at every frame after, None."""
    model = make_toy_model()
    rng = np.random.default_rng(13)
    back = [{**s, "chain_step": np.asarray(c)} for s, c in zip(_track_states(rng, 6), (2, 1, 0, 2, 1, 0))]
    cloud = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    monkeypatch.setattr(passes_mod, "_chain_step",
                        lambda params, model, before, *a: {**before, "chain_step": before["chain_step"] + 1})
    got, prev = [], None
    for t in range(6):
        prev = run_again(AgainParams(), model=model, cloud=cloud, cloud_prev=None if t == 0 else cloud,
                         aligned=None, state_prev=prev, backward=back[t],
                         backward_prev=None if t == 0 else back[t - 1])["state"]
        got.append(prev)
    assert [g is not None for g in got] == [True, True, True, False, False, False]
    assert [int(g["chain_step"]) for g in got[:3]] == [0, 1, 2]


def _tiled_passes(rng):
    """Ten frames tracked three ways, the backward pass in journeys of 4 frames (by
    chain_step; each journey starts on the forward pass's fit at its tile's last frame, frames
    3, 7 and 9), the third pass over the first journey, smoothed without the time filter:
    (model, forward, backward, third, SmoothParams, smoothed states)."""
    model = make_toy_model()
    T = 10
    fwd, back, again = _track_states(rng, T), _track_states(rng, T), _track_states(rng, 4)
    steps = [3, 2, 1, 0, 3, 2, 1, 0, 1, 0]
    back = [{**(fwd[t] if c == 0 else b), "chain_step": np.asarray(c)} for t, (b, c) in enumerate(zip(back, steps))]
    raw = SmoothParams(window=1, backward_weight=0.5, handover_frames=2, tile_ramp_frames=2)
    st = smooth_run(raw, state=fwd, model=model, backward=back, again=again + [None] * (T - 4))["state"]
    return model, fwd, back, again, raw, st


def test_smooth_fuses_the_forward_pass_with_a_tiled_backward_pass_after_the_first_window():
    """Journeys of 4 frames over 10 (by chain_step): the first fused with the third pass, its
    last frames handing over; each later tile fused with the forward pass, the backward
    pass's weight rising from 0 at the tile's first frame; the output is continuous where
    the tiles meet (the backward pass is the forward pass's fit at each tile's last frame)."""
    model, fwd, back, again, raw, st = _tiled_passes(np.random.default_rng(14))
    T = len(fwd)
    w = np.array([float(s["backward_weight"]) for s in st])
    np.testing.assert_allclose(w, [0.5, 0.5, 0.75, 1.0, 0.0, 0.25, 0.5, 0.5, 0.0, 0.25])
    want = fuse_passes(again, back[:4], w[:4]) + fuse_passes(fwd[4:], back[4:], w[4:])
    for t in range(T):
        np.testing.assert_allclose(st[t]["pose"], want[t]["pose"], atol=1e-12)
        np.testing.assert_allclose(st[t]["trans"], want[t]["trans"], atol=1e-12)
    for t in (3, 4, 7, 8, 9):  # the tiles' ends and starts: the forward pass's own fit
        np.testing.assert_allclose(st[t]["pose"], fwd[t]["pose"], atol=1e-9)
    assert not np.allclose(st[5]["pose"], fwd[5]["pose"])
    # the same with two passes: the first tile leans on the backward pass as before
    two = smooth_run(replace(raw, start_decay_frames=0.0), state=fwd, model=model, backward=back)["state"]
    np.testing.assert_allclose([float(s["backward_weight"]) for s in two], [0.5] * 4 + w[4:].tolist())
    # steps that do not count down to a journey's start are refused
    broken = back[:5] + [{**back[5], "chain_step": np.asarray(5)}] + back[6:]
    with pytest.raises(ValueError, match="does not count down"):
        smooth_run(raw, state=fwd, model=model, backward=broken)
    with pytest.raises(ValueError, match="tile_ramp_frames"):
        SmoothParams(tile_ramp_frames=-1.0)


def test_smooth_hands_over_to_the_forward_pass_after_the_window():
    """Later passes covering the first n frames: those frames fused, the backward pass's weight
    rising to 1 over the last handover_frames (where it started from the forward pass's fit),
    the forward pass as it is after; the records say which frames were fused."""
    model = make_toy_model()
    rng = np.random.default_rng(9)
    T, n = 12, 7
    fwd, back, again = _track_states(rng, T), _track_states(rng, n), _track_states(rng, n)
    back[-1] = {**fwd[n - 1]}  # the backward pass starts from the forward pass's fit at the window's last frame
    raw = SmoothParams(window=1, backward_weight=0.5, handover_frames=3)
    got = smooth_run(raw, state=fwd, model=model, backward=back + [None] * (T - n), again=again + [None] * (T - n))
    st = got["state"]
    w = np.array([float(s["backward_weight"]) for s in st])
    np.testing.assert_allclose(w[:n], [0.5, 0.5, 0.5, 0.5, 2 / 3, 5 / 6, 1.0])
    assert np.isnan(w[n:]).all()
    assert all(int(s["passes"]) == 3 for s in st)
    want = fuse_passes(again, back, w[:n])
    for t in range(n):
        np.testing.assert_allclose(st[t]["pose"], want[t]["pose"], atol=1e-12)
    for t in range(n - 1, T):  # from the window's last frame on: the forward pass's own fit
        np.testing.assert_allclose(st[t]["pose"], fwd[t]["pose"], atol=1e-9)
        np.testing.assert_allclose(st[t]["trans"], fwd[t]["trans"], atol=1e-12)
    # two passes: the forward and backward ones fused over the window, the forward pass after
    two = smooth_run(replace(raw, start_decay_frames=0.0), state=fwd, model=model, backward=back + [None] * (T - n))
    np.testing.assert_allclose(two["state"][T - 1]["pose"], fwd[T - 1]["pose"], atol=1e-12)
    assert np.isfinite([float(s["backward_weight"]) for s in two["state"]]).tolist() == [True] * n + [False] * (T - n)
    # passes over different frames, or a gap inside the window, are refused
    with pytest.raises(ValueError, match="must cover the same frames"):
        smooth_run(raw, state=fwd, model=model, backward=back + [None] * (T - n),
                   again=again[:-1] + [None] * (T - n + 1))
    with pytest.raises(ValueError, match="not the frames after its window"):
        smooth_run(raw, state=fwd, model=model, backward=[None] + back[1:] + [None] * (T - n))
    with pytest.raises(ValueError, match="handover_frames"):
        SmoothParams(handover_frames=-1)


def test_the_third_pass_is_off_without_its_switch_or_a_backward_pass_and_starts_turned_round():
    model = make_toy_model()
    args = dict(model=model, cloud=None, cloud_prev=None, aligned=None, state_prev=None)
    back = {**_track_states(np.random.default_rng(6), 1)[0], "velocity": np.arange(75.0)}
    assert run_again(AgainParams(enabled=False), backward=back, **args) == {"state": None}
    assert run_again(AgainParams(), backward=None, **args) == {"state": None}
    first = run_again(AgainParams(), backward=back, **args)["state"]
    np.testing.assert_array_equal(first["pose"], back["pose"])
    np.testing.assert_array_equal(first["velocity"], -np.arange(75.0))  # forward in time again
    np.testing.assert_array_equal(first["residual_history"], [float(back["residual_m"])])
    np.testing.assert_array_equal(back["velocity"], np.arange(75.0))  # the input is not modified


@pytest.mark.slow
def test_the_backward_pass_runs_from_the_last_frame_and_stays_on_track(default_model_arrays):
    """The forward chain over 4 frames of a synthetic clothed motion, then track_back from its
    last frame to its first: the last frame is the forward fit, every frame stays on track."""
    seq = synth_run(SynthParams(motion="demo", n_frames=4, seed=0), model=default_model_arrays, sequence="t")
    meta, truth = seq["meta"], seq["gt_params"]["joints"]
    tri = [tri_run(TriangulateParams(), depth=d, meta=meta) for d in seq["depth"]]
    sih = [sihks_run(SihksParams(), mesh=t["mesh_sub"])["sihks"] for t in tri]
    fwd, prev, aligned_at = [], None, []
    for i in range(4):
        aligned = None if i == 0 else run_align(AlignParams(), mesh=tri[i]["mesh"], mesh_sub=tri[i]["mesh_sub"],
                                                sihks=sih[i], mesh_sub_prev=tri[i - 1]["mesh_sub"],
                                                sihks_prev=sih[i - 1])["aligned"]
        aligned_at.append(aligned)
        prev = chain.run(chain.TrackParams(), model=default_model_arrays, markers=seq["markers"],
                         cloud=tri[i]["mesh_sub"], cloud_prev=None if i == 0 else tri[i - 1]["mesh_sub"],
                         aligned=aligned, state_prev=prev, frame=i, depth=tri[i]["depth"], meta=meta)["state"]
        fwd.append(prev)
    back, nxt = [None] * 4, None
    for i in (3, 2, 1, 0):
        nxt = run_backward(BackwardParams(enabled=True), model=default_model_arrays, cloud=tri[i]["mesh_sub"],
                           cloud_next=None if i == 3 else tri[i + 1]["mesh_sub"],
                           aligned_next=None if i == 3 else aligned_at[i + 1], state_next=nxt, forward=fwd[i],
                           depth=tri[i]["depth"], meta=meta)["state"]
        back[i] = nxt
    np.testing.assert_array_equal(back[3]["pose"], fwd[3]["pose"])
    assert not any(bool(s["flagged"]) for s in back)
    for i in range(3):  # fitted anew, from the frame after
        assert not np.array_equal(back[i]["pose"], fwd[i]["pose"])
        err = np.linalg.norm(back[i]["joints"] - truth[i], axis=1).mean()
        assert err < 0.08, f"frame {i}: mean joint error {err * 1000:.0f} mm"
        assert float(back[i]["residual_m"]) < 0.03
    # the third pass: forward again from the backward pass's first frame, on align's alignments
    again, prev = [], None
    for i in range(4):
        prev = run_again(AgainParams(), model=default_model_arrays, cloud=tri[i]["mesh_sub"],
                         cloud_prev=None if i == 0 else tri[i - 1]["mesh_sub"], aligned=aligned_at[i],
                         state_prev=prev, backward=back[i], depth=tri[i]["depth"], meta=meta)["state"]
        again.append(prev)
    np.testing.assert_array_equal(again[0]["pose"], back[0]["pose"])
    for i in range(1, 4):
        assert not np.array_equal(again[i]["pose"], back[i]["pose"]) and not bool(again[i]["flagged"])
        err = np.linalg.norm(again[i]["joints"] - truth[i], axis=1).mean()
        assert err < 0.08, f"third pass, frame {i}: mean joint error {err * 1000:.0f} mm"


def test_per_frame_weights():
    rng = np.random.default_rng(3)
    fwd, back = _states(rng, 4, flagged=(3,)), _states(rng, 4)
    w = np.array([0.0, 0.5, 1.0, 0.0])
    fused = fuse_passes(fwd, back, w)
    np.testing.assert_allclose(fused[0]["trans"], fwd[0]["trans"], atol=1e-15)
    np.testing.assert_allclose(fused[3]["trans"], back[3]["trans"], atol=1e-15)  # lost forward: the other pass
    np.testing.assert_allclose(fused[1]["trans"], 0.5 * (fwd[1]["trans"] + back[1]["trans"]), atol=1e-15)
    np.testing.assert_allclose(fused[2]["trans"], back[2]["trans"], atol=1e-15)
    half = fuse_passes(fwd, back, 0.5)[1]
    np.testing.assert_allclose(fused[1]["pose"], half["pose"], atol=1e-15)
    np.testing.assert_array_equal(w, [0.0, 0.5, 1.0, 0.0])  # the caller's weights are not modified
    with pytest.raises(ValueError, match="one per frame"):
        fuse_passes(fwd, back, np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        fuse_passes(fwd, back, np.array([0.5, np.nan, 0.5, 0.5]))


def test_the_early_frames_lean_on_the_backward_pass():
    w = pass_weights(61, weight=0.5, decay_frames=30.0)
    np.testing.assert_allclose(w[[0, 30, 60]], [1.0, 0.5 + 0.5 * np.exp(-1.0), 0.5 + 0.5 * np.exp(-2.0)])
    assert np.all(np.diff(w) < 0) and np.all(w > 0.5)
    np.testing.assert_array_equal(pass_weights(5, weight=0.3, decay_frames=0.0), np.full(5, 0.3))  # no lean
    np.testing.assert_allclose(pass_weights(3, weight=0.0, decay_frames=1.0), np.exp(-np.arange(3.0)))
    with pytest.raises(ValueError, match="decay_frames"):
        pass_weights(5, decay_frames=-1.0)
    with pytest.raises(ValueError, match="weight"):
        pass_weights(5, weight=1.2)


def test_smooth_records_the_weights_it_fused_with():
    model = make_toy_model()
    rng = np.random.default_rng(5)
    fwd, back = _track_states(rng, 12), _track_states(rng, 12)
    got = smooth_run(SmoothParams(), state=fwd, model=model, backward=back)["state"]
    assert float(got[0]["backward_weight"]) == 1.0
    np.testing.assert_allclose(float(got[11]["backward_weight"]), 0.5 + 0.5 * np.exp(-11 / 30))
    alone = smooth_run(SmoothParams(), state=fwd, model=model)["state"]
    assert np.isnan(float(alone[0]["backward_weight"]))


def _grid_cloud(n: int = 12, spacing: float = 0.02, z: float = 2.0) -> Mesh:
    """An n x n grid of points 2 cm apart on the plane Z = ``z`` (camera frame, metres)."""
    u, v = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    pts = np.stack([u.ravel(), v.ravel(), np.full(n * n, z)], axis=1)
    return Mesh(pts, np.array([[0, 1, n]], np.int32))


def test_inverted_alignment_turns_a_known_motion_round():
    """M_t moved by a known smooth field onto frame t+1, and M_t+1 sampled elsewhere on the
    moved surface: turned round, each M_t+1 vertex goes back by its nearest moved vertex's
    motion (the field is smooth, so within the field's change over one grid step)."""
    cloud = _grid_cloud()
    x = cloud.vertices
    motion = np.stack([0.03 + 0.1 * x[:, 1], 0.01 * np.ones(len(x)), 0.02 * x[:, 0]], axis=1)
    moved = x + motion
    rng = np.random.default_rng(4)
    nxt_pts = moved[rng.choice(len(x), 60, replace=False)] + rng.normal(0, 0.003, (60, 3))
    nxt = Mesh(nxt_pts, np.array([[0, 1, 2]], np.int32))
    out = inverted_alignment(cloud, nxt, {"vertices": moved.astype(np.float32)})
    got = out["vertices"]
    assert got.shape == (60, 3) and got.dtype == np.float32
    # the inverse motion at each point, from the field at its nearest moved vertex
    nn = np.argmin(np.linalg.norm(nxt_pts[:, None] - moved[None], axis=2), axis=1)
    np.testing.assert_allclose(got, nxt_pts - motion[nn], atol=1e-6)
    # and that is the true inverse within the field's change over a grid step (0.1 x 2 cm)
    true_back = nxt_pts - np.stack([0.03 + 0.1 * (nxt_pts[:, 1] - 0.01), np.full(60, 0.01),
                                    0.02 * (nxt_pts[:, 0] - 0.03)], axis=1)
    assert np.abs(got - true_back).max() < 0.004
    assert not np.shares_memory(got, nxt.vertices)


def test_inverted_alignment_without_an_alignment_of_this_cloud():
    cloud, nxt = _grid_cloud(), _grid_cloud(z=2.1)
    assert inverted_alignment(cloud, nxt, None) is None
    wrong = {"vertices": np.zeros((5, 3), np.float32)}  # not this cloud's vertices moved
    assert inverted_alignment(cloud, nxt, wrong) is None
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    assert inverted_alignment(cloud, empty, {"vertices": cloud.vertices.astype(np.float32)}) is None


def test_the_chains_visible_ids_do_not_outlive_its_own_fits():
    """A tracked state's visible_ids (for the chain's next step) describe the chain's own
    fit: neither the fused states nor the smoothed output carry them on."""
    model = make_toy_model()
    rng = np.random.default_rng(4)
    fwd, back = _track_states(rng, 6), _track_states(rng, 6)
    tagged = [{**s, "visible_ids": np.arange(5, dtype=np.int32),
               "visible_key": chain.visibility_key(s["pose"], s["betas"], s["trans"])} for s in fwd]
    for s in fuse_passes(tagged, back, 0.5):
        assert "visible_ids" not in s and "visible_key" not in s and "joints" not in s
    for out in (smooth_run(SmoothParams(), state=tagged, model=model, backward=back)["state"],
                smooth_run(SmoothParams(), state=tagged, model=model)["state"]):
        assert all("visible_ids" not in s and "visible_key" not in s for s in out)
        assert all("joints" in s for s in out)


def test_pass_spread_is_how_far_apart_two_passes_hold_the_body():
    """The RMS over the body's vertices of their distance between two passes: a pass moved
    by a known translation lies exactly that far away, one rotated differs most where the
    body is far from the turn, and posing in blocks changes nothing."""
    from stages.body.model import BodyModel
    from stages.track.smooth import pass_spread

    bm = BodyModel.from_arrays(make_toy_model())
    rng = np.random.default_rng(21)
    first = _track_states(rng, 5)
    moved = [{**s, "trans": np.asarray(s["trans"]) + np.array([0.03, 0.0, 0.04])} for s in first]
    np.testing.assert_allclose(pass_spread(bm, first, first), 0.0, atol=1e-12)
    np.testing.assert_allclose(pass_spread(bm, first, moved), 0.05, atol=1e-12)
    turned = [{**s, "pose": np.asarray(s["pose"]) + np.r_[0.0, 0.3, 0.0, np.zeros(69)]} for s in first]
    d = pass_spread(bm, first, turned)
    assert np.all(d > 0.005)
    np.testing.assert_allclose(pass_spread(bm, turned, first), d, atol=1e-12)
    np.testing.assert_allclose(pass_spread(bm, first, turned, block=2), d, atol=1e-12)
    with pytest.raises(ValueError, match="differ in length"):
        pass_spread(bm, first, turned[:4])


def test_smooth_records_how_far_apart_the_fused_passes_were():
    """Each frame's spread is that of the two passes fused there, before the fusion: the
    third and backward passes over the first journey, the forward and backward passes over
    the later tiles (0 where a journey starts on the forward pass's fit); NaN with one pass;
    params.npz carries it."""
    from stages.body.model import BodyModel
    from stages.evaluate.params import params_arrays
    from stages.track.smooth import pass_spread

    model, fwd, back, again, raw, st = _tiled_passes(np.random.default_rng(22))
    bm = BodyModel.from_arrays(model)
    T = len(fwd)
    got = np.array([float(s["pass_spread_m"]) for s in st])
    want = np.r_[pass_spread(bm, again, back[:4]), pass_spread(bm, fwd[4:], back[4:])]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert got[3] > 0.0 and got[7] == 0.0 and got[9] == 0.0  # frame 3: the third pass against the forward fit
    assert np.all(got[[4, 5, 6, 8]] > 0.0)
    alone = smooth_run(raw, state=fwd, model=model)["state"]
    assert all(np.isnan(float(s["pass_spread_m"])) for s in alone)
    exported = params_arrays(st, 30.0, "toy")["pass_spread_m"]
    assert exported.shape == (T,) and exported.dtype == np.float64
    np.testing.assert_allclose(exported, got)
