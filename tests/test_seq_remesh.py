"""Ground truth with its own vertices: the isotropic remesh and its map onto the old surface."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from stages.body.toy import make_toy_model
from stages.evaluate.evaluate import cloud_to_surface
from runner.types import Mesh
from stages.seq.remesh import isotropic_map
from stages.seq.synth import SynthParams, run

SMALL = dict(width=128, height=106, fx=91.25, fy=91.25, cx=64.0, cy=51.25)


@pytest.fixture(scope="module")
def sphere():
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)   # 642 vertices, edges about 1.2 cm
    return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)


def edge_lengths(v, f):
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def test_the_remesh_has_its_own_uniform_vertices_on_the_surface(sphere):
    v, f = sphere
    smap = isotropic_map(v, f, 0.02)
    new = smap.carry(v)
    # its own vertex set, about the count a 2 cm edge gives a sphere of radius 10 cm
    # (area 4 pi r^2 over sqrt(3)/2 e^2 per vertex: about 363)
    assert 200 < len(new) < 550 and len(new) != len(v)
    assert np.median(edge_lengths(new, smap.faces)) == pytest.approx(0.02, rel=0.3)
    np.testing.assert_allclose(np.linalg.norm(new, axis=1), 0.1, atol=2e-3)   # on the (faceted) sphere
    w = smap.weights
    assert w.shape == (len(new), len(v)) and np.all(np.diff(w.indptr) == 3)
    np.testing.assert_allclose(np.asarray(w.sum(axis=1)).ravel(), 1.0)
    assert w.data.min() >= -1e-6
    tm = trimesh.Trimesh(new, smap.faces, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert np.all(np.ptp(new, axis=0) > 0.19)                                 # covers the whole sphere


def test_carried_vertices_are_fixed_points_of_the_moving_surface(sphere):
    """A rigid motion of the old mesh moves the new vertices by the same motion; a non-rigid
    one keeps them on the deformed surface."""
    v, f = sphere
    smap = isotropic_map(v, f, 0.02)
    R = Rotation.from_rotvec([0.3, -1.1, 0.4]).as_matrix()
    t = np.array([0.2, -0.1, 2.4])
    np.testing.assert_allclose(smap.carry(v @ R.T + t), smap.carry(v) @ R.T + t, atol=1e-12)
    bent = v * [1.0, 1.6, 1.0] + 0.05 * np.sin(8.0 * v[:, [1]])     # stretched and rippled
    d = cloud_to_surface(smap.carry(bent), Mesh(bent, f))
    assert d.max() < 1e-6


def test_isotropic_map_is_deterministic_and_checks_its_edge(sphere):
    v, f = sphere
    a, b = isotropic_map(v, f, 0.02), isotropic_map(v, f, 0.02)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert (a.weights != b.weights).nnz == 0
    with pytest.raises(ValueError, match="edge_m"):
        isotropic_map(v, f, 0.0)


def test_synthetic_ground_truth_is_the_clothed_surface_with_its_own_vertices():
    toy = make_toy_model(n_around=8, n_rings=4)
    common = dict(motion="demo", n_frames=3, seed=2, **SMALL)
    own = run(SynthParams(gt_edge_m=0.0, **common), model=toy, sequence="s")
    remeshed = run(SynthParams(gt_edge_m=0.03, **common), model=toy, sequence="s")
    np.testing.assert_array_equal(own["gt"][0].faces, toy["f"])
    for a, b in zip(own["depth"], remeshed["depth"]):       # the same sequence, rendered the same
        np.testing.assert_array_equal(a["depth_mm"], b["depth_mm"])
    faces = remeshed["gt"][0].faces
    assert len(remeshed["gt"][0].vertices) != len(own["gt"][0].vertices)
    for g_own, g in zip(own["gt"], remeshed["gt"]):
        np.testing.assert_array_equal(g.faces, faces)      # one topology: vertex i is one body point
        d = cloud_to_surface(np.asarray(g.vertices, np.float64), Mesh(np.asarray(g_own.vertices, np.float64),
                                                                      g_own.faces))
        assert d.max() < 1e-5                              # on that frame's clothed surface
    with pytest.raises(ValueError, match="gt_edge_m"):
        SynthParams(gt_edge_m=-0.01)
