"""triangulate: projection, the edge threshold, exact grid counts, the subsample, the stage."""

from pathlib import Path

import numpy as np
import pytest

from runner.types import Mesh
from stages.track.meshops import boundary_vertex_mask, component_labels, face_normals, unique_edges
from stages.track.triangulate import STAGE, TriangulateParams, run, subsample_mesh, triangulate_depth

CAM = {"fx": 500.0, "fy": 520.0, "cx": 3.0, "cy": 2.5}
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "kinect_v1" / "skeltrack_depth.npz"


def test_flat_plane_is_one_connected_grid():
    h, w = 6, 7
    v, f, n, px = triangulate_depth(np.full((h, w), 2000, np.uint16), CAM)
    assert len(v) == h * w
    assert len(f) == 2 * (h - 1) * (w - 1)
    assert len(unique_edges(f)) == h * (w - 1) + (h - 1) * w + (h - 1) * (w - 1)
    assert len(np.unique(component_labels(f, len(v)))) == 1
    assert boundary_vertex_mask(f, len(v)).sum() == 2 * (h + w) - 4
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, -1.0], (h * w, 1)), atol=1e-6)
    fn, area = face_normals(v, f)
    assert (area > 0).all() and np.allclose(fn[:, 2], -1.0)


def test_backprojection_follows_the_pinhole_model():
    rng = np.random.default_rng(0)
    d = rng.integers(1500, 1510, (5, 8)).astype(np.uint16)
    v, _, _, px = triangulate_depth(d, CAM)
    r, c = px // 8, px % 8
    z = d[r, c] * 1e-3
    expect = np.stack([(c - CAM["cx"]) * z / CAM["fx"], (r - CAM["cy"]) * z / CAM["fy"], z], 1)
    np.testing.assert_allclose(v, expect, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("step_mm, connected", [(40, True), (60, False)])
def test_edge_threshold_splits_a_depth_step(step_mm, connected):
    h, w = 5, 8
    d = np.full((h, w), 2000, np.uint16)
    d[:, w // 2 :] += step_mm  # 4 mm pixel spacing: the 3D edge across the step is ~step
    v, f, _, _ = triangulate_depth(d, CAM, max_edge_m=0.05)
    n_comp = len(np.unique(component_labels(f, len(v))))
    if connected:
        assert (n_comp, len(f)) == (1, 2 * (h - 1) * (w - 1))
    else:
        assert (n_comp, len(f)) == (2, 2 * 2 * (h - 1) * (w // 2 - 1))


def test_missing_pixel_is_bridged_by_the_other_diagonal():
    h, w = 6, 6
    d = np.full((h, w), 1800, np.uint16)
    d[2, 3] = 0
    v, f, _, px = triangulate_depth(d, CAM)
    assert len(v) == h * w - 1 and 2 * w + 3 not in px
    assert len(f) == 2 * (h - 1) * (w - 1) - 4
    assert boundary_vertex_mask(f, len(v)).sum() == 2 * (h + w) - 4 + 4


def test_isolated_pixel_is_dropped_and_empty_frame_is_empty():
    d = np.zeros((6, 6), np.uint16)
    d[1, 1] = 1000
    v, f, n, px = triangulate_depth(d, CAM)
    assert v.shape == (0, 3) and f.shape == (0, 3) and n.shape == (0, 3) and px.shape == (0,)


def test_subsample_keeps_a_connected_camera_facing_mesh():
    h, w = 60, 70
    u, vv = np.meshgrid(np.arange(w), np.arange(h))
    d = (2000 + 300 * np.exp(-((u - 35) ** 2 + (vv - 30) ** 2) / 400.0)).astype(np.uint16)
    v, f, _, _ = triangulate_depth(d, CAM, max_edge_m=0.5)
    vs, fs, ns = subsample_mesh(v, f, 800)
    assert 700 <= len(vs) <= 900
    assert np.array_equal(np.unique(fs), np.arange(len(vs)))
    assert len(np.unique(component_labels(fs, len(vs)))) == 1
    fn, _ = face_normals(vs, fs)
    assert (np.einsum("ij,ij->i", fn, vs[fs[:, 0]]) <= 0).all()
    assert (np.einsum("ij,ij->i", ns, vs) < 0).all()


def test_stage_returns_meshes_and_validates():
    d = np.full((6, 7), 2000, np.uint16)
    depth = {"depth_mm": d}
    before = d.copy()
    out = run(TriangulateParams(sub_target_vertices=20), depth=depth, meta={"camera": {**CAM, "width": 7, "height": 6}})
    assert set(out) == set(STAGE.outputs) == {"mesh", "mesh_sub", "depth"}
    assert isinstance(out["mesh"], Mesh) and len(out["mesh"].vertices) == 42
    assert 10 <= len(out["mesh_sub"].vertices) <= 30
    assert np.array_equal(d, before)
    with pytest.raises(ValueError, match="width is 8"):
        run(TriangulateParams(), depth=depth, meta={"camera": {**CAM, "width": 8}})
    with pytest.raises(ValueError, match="-1"):
        TriangulateParams(max_edge_m=-1)


@pytest.mark.shared
@pytest.mark.skipif(not SHARED.exists(), reason="../shared/data absent")
def test_real_kinect_v1_frames():
    frames = np.load(SHARED, allow_pickle=False)["depth_mm"][:3]
    cam = {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}
    for d in frames:
        v, f, n, _ = triangulate_depth(d, cam)
        assert 0.5 * (d > 0).sum() < len(v) <= (d > 0).sum()
        assert np.isfinite(v).all() and np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-4)
        assert (np.einsum("ij,ij->i", n, v) <= 0).all()
        vs, fs, _ = subsample_mesh(v, f, 3000)
        assert 2500 <= len(vs) <= 3500
        # their background was removed cleanly: the leftover removal finds nothing in the real noise
        out = run(TriangulateParams(), depth={"depth_mm": d}, meta={"camera": cam})
        assert int(out["depth"]["leftover_px"]) == 0 and len(out["mesh"].vertices) == len(v)
