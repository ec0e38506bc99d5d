"""Synthesis: round trip through the sequence directory, true parameters, meshseq placement."""

from __future__ import annotations

import numpy as np
import pytest

from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.seq.camera import Camera
from stages.seq.ingest import IngestParams, run as ingest
from stages.seq.synth import STAGE, SynthParams, load_meshseq, meta_for, run, synth_meshseq
from stages.seq.writer import write_sequence

SMALL = dict(width=128, height=106, fx=91.25, fy=91.25, cx=64.0, cy=51.25)


@pytest.fixture(scope="module")
def toy():
    return make_toy_model(n_around=8, n_rings=4)


@pytest.fixture(scope="module")
def demo(toy):
    params = SynthParams(motion="demo", n_frames=6, seed=4, **SMALL)
    return params, run(params, model=toy, sequence="demo_motion")


def test_round_trip_through_a_sequence_directory(tmp_path, demo):
    params, out = demo
    meta = out["meta"]
    path = write_sequence(tmp_path / "demo_motion", [d["depth_mm"] for d in out["depth"]], params.camera,
                          fps=meta["fps"], subject=meta["subject"], kind=meta["kind"],
                          markers=out["markers"], gt=out["gt"])
    back = ingest(IngestParams(), source=path)
    assert len(back["depth"]) == 6
    for a, b in zip(back["depth"], out["depth"]):
        np.testing.assert_array_equal(a["depth_mm"], b["depth_mm"])
    assert back["meta"] == meta
    assert back["meta"]["camera"] == Camera(**SMALL).to_json()
    assert back["markers"] == out["markers"]
    np.testing.assert_allclose(back["gt"][5].vertices, out["gt"][5].vertices, atol=1e-6)
    np.testing.assert_array_equal(back["gt"][5].faces, out["gt"][5].faces)


def test_depth_shows_the_subject_where_the_ground_truth_is(demo):
    params, out = demo
    cam = params.camera
    for d, gt in zip(out["depth"], out["gt"]):
        z = d["depth_mm"] / 1000.0
        assert (z > 0).sum() > 300
        uv = cam.project(gt.vertices)
        assert np.all(uv[:, 0] > 0) and np.all(uv[:, 0] < cam.width)
        assert np.all(uv[:, 1] > 0) and np.all(uv[:, 1] < cam.height)
        zin = z[z > 0]
        assert gt.vertices[:, 2].min() - 0.02 < np.median(zin) < gt.vertices[:, 2].max() + 0.02


def test_true_parameters_reproduce_the_joints_and_markers(toy, demo):
    params, out = demo
    p = out["gt_params"]
    assert p["pose"].shape == (6, 72) and p["trans"].shape == (6, 3) and p["joints"].shape == (6, 24, 3)
    again = BodyModel.from_arrays(toy).forward(p["pose"], p["betas"], p["trans"])
    np.testing.assert_allclose(again.joints, p["joints"], atol=1e-9)
    np.testing.assert_allclose(p["joints"][0, 0], [0.0, p["joints"][0, 0, 1], params.distance_m], atol=1e-9)
    head, pelvis = p["joints"][0, 15], p["joints"][0, 0]
    assert head[1] < pelvis[1] - 0.4  # y down: the head is above the pelvis
    m = np.array([out["markers"]["joints"][n] for n in ("pelvis", "head", "left_wrist")])
    err = np.linalg.norm(m - p["joints"][0, [0, 15, 20]], axis=1)
    assert np.all(err < 5 * params.markers_noise_m) and np.any(err > 1e-3)


def test_deterministic_given_seed(toy, demo):
    params, out = demo
    again = run(params, model=toy, sequence="demo_motion")
    assert all(np.array_equal(a["depth_mm"], b["depth_mm"]) for a, b in zip(again["depth"], out["depth"]))
    other = run(SynthParams(motion="demo", n_frames=6, seed=5, **SMALL), model=toy, sequence="x")
    assert not np.array_equal(other["depth"][0]["depth_mm"], out["depth"][0]["depth_mm"])


def test_noise_off_renders_the_ground_truth_surface(toy):
    params = SynthParams(motion="still", n_frames=1, noise=False, garment="none", **SMALL)
    out = run(params, model=toy, sequence="s")
    z = out["depth"][0]["depth_mm"].astype(float) / 1000.0
    pts = params.camera.unproject(z)[z > 0]
    from stages.o3d import o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(out["gt"][0].vertices.astype(np.float32)),
                        o3d.core.Tensor(out["gt"][0].faces.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.percentile(d, 99) < 2e-3  # millimetre rounding, grazing pixels


def test_turntable_kind_and_meta(toy):
    params = SynthParams(motion="turntable", n_frames=4, **SMALL)
    out = run(params, model=toy, sequence="demo_turntable")
    assert out["meta"] == meta_for(params, "demo_turntable", 4) and out["meta"]["kind"] == "turntable"
    yaw = np.arctan2(out["gt_params"]["joints"][:, 1, 0] - out["gt_params"]["joints"][:, 2, 0],
                     out["gt_params"]["joints"][:, 1, 2] - out["gt_params"]["joints"][:, 2, 2])
    steps = np.rad2deg(np.diff(np.unwrap(yaw)))
    np.testing.assert_allclose(np.abs(steps), 90.0, atol=1.0)


def test_meshseq_is_placed_in_front_of_the_camera(tmp_path):
    rng = np.random.default_rng(2)
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    base = np.asarray(s.vertices) * [1.0, 3.0, 0.6] + [5.0, 10.9, -3.0]  # Y up, 1.8 m tall, off-centre
    verts = np.stack([base + [0.02 * t, 0.0, 0.0] for t in range(5)]).astype(np.float32)
    path = tmp_path / "blob.npz"
    np.savez(path, vertices=verts, faces=np.asarray(s.faces, np.int32))
    params = SynthParams(meshseq=path, n_frames=3, meshseq_step=2, seed=int(rng.integers(100)), **SMALL)
    out = synth_meshseq(*load_meshseq(path), params)
    assert len(out.gt) == 3 and out.markers is None and out.params is None
    v0 = out.gt[0].vertices
    np.testing.assert_allclose(0.5 * (v0.min(0) + v0.max(0)), [0.0, 0.0, params.distance_m], atol=1e-5)
    top = v0[np.argmax(verts[0][:, 1])]
    assert top[1] == pytest.approx(v0[:, 1].min())  # Y up becomes y down
    np.testing.assert_allclose(out.gt[1].vertices - v0, np.broadcast_to([0.04, 0, 0], v0.shape), atol=1e-5)
    assert all((d > 0).sum() > 100 for d in out.depth_mm)


def test_bad_params_refused():
    with pytest.raises(ValueError, match="motion must be one of .* got 'moonwalk'"):
        SynthParams(motion="moonwalk")
    with pytest.raises(ValueError, match="distance_m must exceed .* got 0.3"):
        SynthParams(distance_m=0.3)
    with pytest.raises(ValueError, match="needs the body model arrays"):
        run(SynthParams(n_frames=1), model=None, sequence="x")


def test_stage_declares_the_source_ports():
    assert STAGE.name == "synth" and STAGE.scope == "sequence" and STAGE.inputs == ("model",)
    assert set(STAGE.outputs) == {"depth", "meta", "markers", "gt", "gt_params"}
    assert STAGE.outputs["depth"].fanout and STAGE.outputs["gt"].fanout and STAGE.outputs["gt"].optional


def test_cli_writes_an_ingestible_sequence(tmp_path, capsys):
    from stages.seq.cli import main

    main([str(tmp_path / "kick3"), "--toy-model", "--motion", "kick", "--frames", "3", "--garment", "dress"])
    assert "wrote" in capsys.readouterr().out
    back = ingest(IngestParams(), source=tmp_path / "kick3")
    assert back["meta"]["name"] == "kick3" and back["meta"]["n_frames"] == 3
    assert back["meta"]["camera"] == {"width": 512, "height": 424, "fx": 365.0, "fy": 365.0, "cx": 256.0, "cy": 205.0}
    assert len(back["gt"]) == 3 and set(back["markers"]["joints"]) >= {"pelvis", "head"}
    main([str(tmp_path / "kick3_floor"), "--toy-model", "--motion", "kick", "--frames", "3", "--garment", "dress",
          "--floor-bleed", "4"])
    bled = ingest(IngestParams(), source=tmp_path / "kick3_floor")
    for a, b in zip(back["depth"], bled["depth"]):
        a, b = a["depth_mm"], b["depth_mm"]
        assert np.array_equal(b[a > 0], a[a > 0]) and ((b > 0) & (a == 0)).sum() > 50
    # --gt-edge 0: gt/ has the body model's own vertices (the toy's), the default its own remesh
    main([str(tmp_path / "kick3_own"), "--toy-model", "--motion", "kick", "--frames", "3", "--garment", "dress",
          "--gt-edge", "0"])
    own = ingest(IngestParams(), source=tmp_path / "kick3_own")
    n_toy = len(make_toy_model(n_around=16, n_rings=8)["v_template"])   # the CLI's toy
    assert len(own["gt"][0].vertices) == n_toy and len(back["gt"][0].vertices) != n_toy


def test_outputs_survive_the_runner_codec(demo):
    """Every port value encodes and decodes through runner.codec as its Output declares."""
    from runner.codec import from_bytes, to_bytes

    _, out = demo
    for port, spec in STAGE.outputs.items():
        value = out[port]
        items = value if spec.fanout else [value]
        for item in items[:2]:
            back = from_bytes(spec, to_bytes(spec, item), port)
            if spec.kind == "json":
                assert back == item
            elif spec.kind == "mesh":
                np.testing.assert_allclose(back.vertices, item.vertices)
                np.testing.assert_array_equal(back.faces, item.faces)
            else:
                assert set(back) == set(item)
                for k in item:
                    np.testing.assert_array_equal(back[k], item[k])


def test_floor_bleed_puts_the_floor_around_the_feet_only():
    from stages.seq.noise import floor_bleed

    cam = Camera()  # 512 x 424, level
    floor_y, z0 = 0.85, 2.4
    v_floor = int(cam.cy + cam.fy * floor_y / z0)  # the feet's last row
    d = np.zeros((cam.height, cam.width), np.float32)
    d[100 : v_floor + 1, 240:270] = z0  # a flat "subject" standing on the floor
    before = d.copy()
    out = floor_bleed(d, cam, floor_y, 4, np.random.default_rng(0))
    assert np.array_equal(d, before)
    added = (out > 0) & (d == 0)
    assert np.array_equal(out[d > 0], d[d > 0])
    assert added.sum() > 100
    rows, cols = np.nonzero(added)
    # within 4 px of the silhouette, below the horizon, beside or under the feet only
    assert (rows > cam.cy).all() and rows.min() >= v_floor - 4 * 5 and (np.abs(cols - 254.5) <= 15 + 4).all()
    assert rows.max() <= v_floor + 4
    # on the floor plane: the back-projected points' y is the floor's, within the sensor noise
    y = (rows - cam.cy) * out[rows, cols] / cam.fy
    assert np.abs(y - floor_y).max() < 0.02
    assert np.array_equal(floor_bleed(d, cam, floor_y, 0, np.random.default_rng(0)), d)
    # in the air (the feet 10 cm above the floor): no bleed
    assert np.array_equal(floor_bleed(d, cam, floor_y + 0.1, 4, np.random.default_rng(0)), d)


def test_floor_bleed_param_reaches_the_frames(toy):
    base = SynthParams(motion="still", n_frames=2, seed=1, **SMALL)
    clean = run(base, model=toy, sequence="s")["depth"]
    bled = run(SynthParams(motion="still", n_frames=2, seed=1, floor_bleed_px=3, **SMALL), model=toy, sequence="s")["depth"]
    for c, b in zip(clean, bled):
        c, b = c["depth_mm"], b["depth_mm"]
        assert np.array_equal(b[c > 0], c[c > 0]) and ((b > 0) & (c == 0)).sum() > 10
    with pytest.raises(ValueError, match="floor_bleed_px"):
        SynthParams(floor_bleed_px=-1)


def test_a_bystander_stands_behind_the_subject_outside_the_ground_truth(toy):
    """``bystander_m``: a second person (the subject's first frame, still) that far behind and
    ``bystander_side_m`` to the side, seen only where the subject is not; the subject's own
    pixels and the ground truth are those of the sequence without it."""
    base = SynthParams(motion="demo", n_frames=3, seed=2, **SMALL)
    clean = run(base, model=toy, sequence="s")
    with_other = run(SynthParams(motion="demo", n_frames=3, seed=2, bystander_m=0.8, bystander_side_m=0.3, **SMALL),
                     model=toy, sequence="s")
    for t, (c, b) in enumerate(zip(clean["depth"], with_other["depth"])):
        c, b = c["depth_mm"], b["depth_mm"]
        extra = (b > 0) & (c == 0)
        assert np.array_equal(b[c > 0], c[c > 0]) and extra.sum() > 50
        # the extra pixels are 0.8 m farther than the subject's first frame, and to its right
        z0 = np.asarray(clean["gt"][0].vertices)[:, 2]
        assert np.median(b[extra]) * 1e-3 > np.median(z0) + 0.6
        assert np.median(np.nonzero(extra)[1]) > np.median(np.nonzero(c > 0)[1])
        assert np.array_equal(np.asarray(with_other["gt"][t].vertices), np.asarray(clean["gt"][t].vertices))
    with pytest.raises(ValueError, match="bystander_m"):
        SynthParams(bystander_m=-0.1)
