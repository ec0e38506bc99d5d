"""The project's own pipeline.yaml: valid against the registry, and wired as docs/tracking.md says."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from runner.spec import SpecError, load_pipeline
from stages.registry import REGISTRY

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline.yaml"


def test_the_project_pipeline_is_valid_and_its_backward_pass_is_on_by_default():
    pipe = load_pipeline(PIPELINE, REGISTRY)
    back = pipe.nodes["track_back"]
    assert back.scope == "chain" and back.params.enabled
    wire = back.inputs["state_next"]
    assert (wire.node, wire.port, wire.next) == ("track_back", "state", True)  # it runs last frame to first
    assert str(back.inputs["forward"]) == "track.state"
    assert str(pipe.nodes["smooth"].inputs["backward"]) == "track_back.state"
    assert str(back.inputs["aligned_next"]) == "align.aligned@next"  # the forward alignment, turned round
    assert pipe.order.index("track") < pipe.order.index("track_back") < pipe.order.index("smooth")
    again = pipe.nodes["track_again"]  # the third pass: forward again, from track_back's first frame
    assert again.scope == "chain" and again.params.enabled
    wire = again.inputs["state_prev"]
    assert (wire.node, wire.port, wire.prev) == ("track_again", "state", True)
    assert str(again.inputs["backward"]) == "track_back.state" and str(again.inputs["aligned"]) == "align.aligned"
    assert str(pipe.nodes["smooth"].inputs["again"]) == "track_again.state"
    assert pipe.order.index("track_back") < pipe.order.index("track_again") < pipe.order.index("smooth")


def test_both_passes_take_the_chains_parameters_from_track():
    """--set track.x reaches the backward pass too (params_from: track); track_back.x is its own."""
    pipe = load_pipeline(PIPELINE, REGISTRY, overrides=["track.refine_iters=20"])
    assert pipe.nodes["track"].params.refine_iters == 20 and pipe.nodes["track_back"].params.refine_iters == 20
    assert pipe.nodes["track_again"].params.refine_iters == 20
    own = load_pipeline(PIPELINE, REGISTRY, overrides=["track.refine_iters=20", "track_back.refine_iters=9"])
    assert own.nodes["track"].params.refine_iters == 20 and own.nodes["track_back"].params.refine_iters == 9
    plain = load_pipeline(PIPELINE, REGISTRY)
    assert plain.nodes["track"].params.refine_iters != 20


def test_the_backward_pass_is_switched_off_from_the_command_line():
    pipe = load_pipeline(PIPELINE, REGISTRY, overrides=["track_back.enabled=false", "smooth.backward_weight=0.3"])
    assert not pipe.nodes["track_back"].params.enabled
    assert pipe.nodes["smooth"].params.backward_weight == 0.3
    with pytest.raises(SpecError, match="backward_weight"):
        load_pipeline(PIPELINE, REGISTRY, overrides=["smooth.backward_weight=2"])


@pytest.mark.slow
def test_the_project_pipeline_runs_end_to_end_with_three_passes_two_and_one(tmp_path):
    """pipeline.yaml itself over the embedded demo's first 3 frames (markers.json starts):
    every export is written, the motion is the third pass fused with the backward one (half
    and half), and the report says so; with the third pass off, the first two passes' steps
    are reused from the cache and fused with the early frames leaning on the backward pass;
    with the later passes over the first 2 frames alone, the third frame is the forward
    pass's; with the backward pass off too, the motion is the forward pass's."""
    def run(out, *extra):
        res = subprocess.run([sys.executable, "-m", "runner", "run", str(PIPELINE), "--frames", "0:3", "--out",
                              str(tmp_path / out), "--cache", str(tmp_path / "cache"), "--jobs", "2", *extra],
                             cwd=PIPELINE.parent, capture_output=True, text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-3000:]
        return res.stderr

    run("three")
    for seq in ("demo_motion", "demo_turntable"):
        d = tmp_path / "three" / seq
        for name in ("params.npz", "metrics.json", "track.mcap", "render.png", "cmesh.ply", "body/000002.ply",
                     "cmesh_posed/000002.ply"):
            assert (d / name).is_file(), f"{seq}/{name} not exported"
        with np.load(d / "params.npz", allow_pickle=False) as p:
            np.testing.assert_array_equal(p["backward_weight"], [0.5, 0.5, 0.5])
            assert int(p["passes"]) == 3
            three = p["poses"]
    assert "three passes" in (tmp_path / "three" / "report.html").read_text()
    log = run("both", "--set", "track_again.enabled=false")
    assert re.search(r"demo_motion / track: 3 cached", log) and re.search(r"demo_motion / track_back: 3 cached", log), \
        log[-3000:]
    with np.load(tmp_path / "both" / "demo_motion" / "params.npz", allow_pickle=False) as p:
        np.testing.assert_allclose(p["backward_weight"], 0.5 + 0.5 * np.exp(-np.arange(3) / 30.0))
        assert int(p["passes"]) == 2 and not np.array_equal(p["poses"][1:], three[1:])
    assert "forward and backward passes, fused" in (tmp_path / "both" / "report.html").read_text()
    # journeys of 2 frames: the backward pass starts at frame 1 from the forward pass's fit (its
    # weight 1 there), the third pass covers frames 0-1, and frame 2 starts the second tile
    # (the backward pass there the forward pass's fit, its weight 0)
    log = run("window", "--set", "track_back.window_frames=2")
    assert re.search(r"demo_motion / track: 3 cached", log), log[-3000:]
    with np.load(tmp_path / "window" / "demo_motion" / "params.npz", allow_pickle=False) as p:
        np.testing.assert_array_equal(p["backward_weight"], [0.5, 1.0, 0.0])
        assert int(p["passes"]) == 3 and not np.array_equal(p["poses"], three)
    assert "after the first 2 frames" in (tmp_path / "window" / "report.html").read_text()
    log = run("forward", "--set", "track_back.enabled=false")
    assert re.search(r"demo_motion / track: 3 cached", log), log[-3000:]
    with np.load(tmp_path / "forward" / "demo_motion" / "params.npz", allow_pickle=False) as p:
        assert np.all(np.isnan(p["backward_weight"])) and int(p["passes"]) == 1
    assert "one pass, forward in time" in (tmp_path / "forward" / "report.html").read_text()


def test_a_sequence_that_fails_late_leaves_its_subjects_consensus_mesh_to_the_others(tmp_path):
    """Two sequences of one subject; one has no points at all in frame 0 and no markers.json,
    so its tracking start fails after ingest. The subject's consensus mesh is made from the
    other (retrieve and fusion take ``members: succeeded``), which gets every export; the
    failed one none; the run exits 1 and says what was left out."""
    seqs = tmp_path / "in"
    subprocess.run([sys.executable, "-m", "stages.seq.synth", str(seqs / "good"), "--motion", "kick", "--frames", "2",
                    "--subject", "ann"], cwd=PIPELINE.parent, check=True, capture_output=True, timeout=300)
    shutil.copytree(seqs / "good", seqs / "empty_start")
    first = seqs / "empty_start" / "depth" / "000000.png"
    cv2.imwrite(str(first), np.zeros_like(cv2.imread(str(first), cv2.IMREAD_UNCHANGED)))
    (seqs / "empty_start" / "markers.json").unlink()
    res = subprocess.run([sys.executable, "-m", "runner", "run", str(PIPELINE), "--input", str(seqs / "good"),
                          "--input", str(seqs / "empty_start"), "--out", str(tmp_path / "out"),
                          "--cache", str(tmp_path / "cache"), "--jobs", "2"],
                         cwd=PIPELINE.parent, capture_output=True, text=True, timeout=900)
    assert res.returncode == 1, res.stderr[-3000:]
    assert re.search(r"FAILED track\[empty_start #0\]: .*needs at least 50 points, got 0", res.stderr), res.stderr[-3000:]
    assert "PARTIAL empty_start left out of retrieve[group ann]" in res.stderr
    good = tmp_path / "out" / "good"
    for name in ("params.npz", "metrics.json", "track.mcap", "render.png", "cmesh.ply", "cmesh_posed/000001.ply"):
        assert (good / name).is_file(), f"good/{name} not exported"
    assert not (tmp_path / "out" / "empty_start" / "cmesh.ply").exists()
