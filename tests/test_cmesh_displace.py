import numpy as np
import pytest

from stages.cmesh.displace import displaced, edge_graph, free_length, harmonic_fill, ray_offsets
from stages.o3d import o3d


def grid(n=9):
    """A regular triangulated n x n grid in the z = 2 plane (all diagonals one way)."""
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    v = np.stack([x.ravel() * 0.01, y.ravel() * 0.01, np.full(n * n, 2.0)], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def test_harmonic_fill_recovers_a_linear_field_from_the_border():
    v, f = grid()
    truth = 3.0 * v[:, 0] - 2.0 * v[:, 1] + 0.5
    xy = v[:, :2] / 0.01
    known = (xy.min(axis=1) == 0) | (xy.max(axis=1) == 8)
    values = np.where(known, truth, 99.0)
    copy = values.copy()
    out = harmonic_fill(values, known, f)
    np.testing.assert_array_equal(values, copy)               # input untouched
    np.testing.assert_allclose(out, truth, atol=1e-9)         # linear = harmonic on this grid
    vec = harmonic_fill(np.stack([values, -values], 1), known, f)
    np.testing.assert_allclose(vec[:, 1], -truth, atol=1e-9)
    with pytest.raises(ValueError, match="no known"):
        harmonic_fill(values, np.zeros(len(v), bool), f)


def test_harmonic_fill_gives_zero_to_an_unreachable_component():
    v, f = grid(4)
    f2 = np.concatenate([f, f + len(v)])
    known = np.zeros(2 * len(v), bool)
    known[0] = True
    out = harmonic_fill(np.full(2 * len(v), 7.0), known, f2)
    np.testing.assert_allclose(out[: len(v)], 7.0)
    np.testing.assert_allclose(out[len(v):], 0.0)
    A = edge_graph(f, len(v))
    assert (A != A.T).nnz == 0 and set(np.unique(A.data)) == {1.0}
    assert A.nnz == 2 * (2 * 4 * 3 + 3 * 3)                  # 4x4 grid: 24 axis edges + 9 diagonals
    with pytest.raises(ValueError, match="faces index"):
        edge_graph(f, 3)


def test_ray_offsets_find_a_concentric_shell_and_skip_inward_facing_surfaces():
    s = o3d.geometry.TriangleMesh.create_sphere(0.3, 40)
    v = np.asarray(s.vertices) + [0.0, 0.0, 2.0]
    f = np.asarray(s.triangles)
    n = (v - [0.0, 0.0, 2.0]) / 0.3
    shell = (v - [0.0, 0.0, 2.0]) * (0.32 / 0.3) + [0.0, 0.0, 2.0]
    d, hit = ray_offsets(v, n, [(shell, f)], inside_m=0.03, outside_m=0.1, min_cos=0.5)
    assert hit.all()
    np.testing.assert_allclose(d, 0.02, atol=1e-3)            # chords of the shell's facets: < 1 mm
    np.testing.assert_allclose(displaced(v, n, d), shell, atol=1e-3)
    # the same shell wound inwards faces against the rays: no hit
    d2, hit2 = ray_offsets(v, n, [(shell, f[:, ::-1])], 0.03, 0.1, 0.5)
    assert not hit2.any() and not d2.any()
    # beyond outside_m: no hit
    _, hit3 = ray_offsets(v, n, [(shell, f)], 0.03, 0.01, 0.5)
    assert not hit3.any()
    with pytest.raises(ValueError, match="matching"):
        ray_offsets(v, n[:5], [(shell, f)], 0.03, 0.1, 0.5)


def test_free_length_is_the_gap_to_the_mesh_itself():
    """Two parallel facing plates 4 cm apart: a plate's normal rays meet the other (larger) one at 4 cm."""
    v, f = grid(5)
    centre = v.mean(axis=0)
    top = (v - centre) * 1.5 + centre + [0.0, 0.0, 0.04]
    verts = np.concatenate([v, top])
    faces = np.concatenate([f[:, ::-1], f + len(v)])        # lower plate faces +z, upper faces -z
    normals = np.concatenate([np.tile([0.0, 0.0, 1.0], (len(v), 1)), np.tile([0.0, 0.0, -1.0], (len(v), 1))])
    gap = free_length(verts, normals, faces)
    np.testing.assert_allclose(gap[: len(v)], 0.04, atol=1e-6)
    assert np.isinf(free_length(v, np.tile([0.0, 0.0, -1.0], (len(v), 1)), f)).all()  # nothing below
