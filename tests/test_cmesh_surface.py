import numpy as np
import pytest

from runner.types import Mesh
from stages.cmesh.surface import SurfaceParams, depth_offsets, fill_in_time, fit_sequence, run, smooth_offsets
from stages.track.meshops import vertex_normals
from stages.o3d import o3d

CENTRE = np.array([0.0, 0.0, 2.0])  # camera frame, metres: 2 m in front of the camera


def sphere(radius: float, resolution: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """A UV sphere about CENTRE, faces wound outwards: (V, 3) float64, (F, 3) int64."""
    s = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    return np.asarray(s.vertices, np.float64) + CENTRE, np.asarray(s.triangles, np.int64)


def front_cloud(radius: float, flip: bool = False) -> Mesh:
    """The camera-facing half of a sphere about CENTRE, as a depth mesh is: faces toward the camera."""
    v, f = sphere(radius, 60)
    keep = np.all(v[f][:, :, 2] < CENTRE[2], axis=1)
    f = f[keep]
    return Mesh(v, f[:, ::-1] if flip else f)


def radial(v: np.ndarray) -> np.ndarray:
    return np.linalg.norm(v - CENTRE, axis=1)


def test_offsets_reach_the_seen_surface_and_leave_the_far_side():
    """A template 1 cm inside the cloud: camera-facing vertices get +1 cm, far ones 0."""
    v, f = sphere(0.20)
    off, seen = depth_offsets(v, f, front_cloud(0.21))
    n = vertex_normals(v, f)
    facing = np.einsum("ij,ij->i", n, v) < 0
    # seen: most of the camera-facing side (the grazing rim may miss the half-sphere's edge)
    assert seen.sum() > 0.8 * facing.sum()
    assert not seen[~facing].any()
    np.testing.assert_allclose(off[seen], 0.01, atol=1e-3)
    moved = v + off[:, None] * n
    np.testing.assert_allclose(radial(moved[seen]), 0.21, atol=1e-3)
    assert np.all(off[~facing] == 0.0)
    # a template outside the cloud moves inwards
    off_out, seen_out = depth_offsets(v, f, front_cloud(0.19))
    np.testing.assert_allclose(off_out[seen_out], -0.01, atol=1e-3)


def test_offsets_respect_the_range_and_the_facing_rule():
    v, f = sphere(0.20)
    off, seen = depth_offsets(v, f, front_cloud(0.25))  # 5 cm away: beyond max_offset_m = 3 cm
    assert not seen.any() and np.all(off == 0.0)
    off, seen = depth_offsets(v, f, front_cloud(0.25), SurfaceParams(max_offset_m=0.06))
    np.testing.assert_allclose(off[seen], 0.05, atol=1e-3)
    # a cloud that faces the other way (the inner side of another limb) is not taken
    off, seen = depth_offsets(v, f, front_cloud(0.21, flip=True))
    assert not seen.any() and np.all(off == 0.0)
    # off
    off, seen = depth_offsets(v, f, front_cloud(0.21), SurfaceParams(max_offset_m=0.0))
    assert not seen.any() and np.all(off == 0.0)


def test_unseen_camera_facing_vertices_are_interpolated_between_seen_and_far():
    """A cloud with a hole: the hole's vertices get offsets between their neighbours'."""
    v, f = sphere(0.20)
    cloud = front_cloud(0.21)
    cv = np.asarray(cloud.vertices)
    centre_dir = cv[np.asarray(cloud.faces)].mean(axis=1) - CENTRE
    hole = np.linalg.norm(centre_dir[:, :2], axis=1) < 0.05  # the patch nearest the camera
    off, seen = depth_offsets(v, f, Mesh(cv, np.asarray(cloud.faces)[~hole]))
    n = vertex_normals(v, f)
    facing = np.einsum("ij,ij->i", n, v) < 0
    gap = facing & ~seen & (np.linalg.norm(v[:, :2], axis=1) < 0.03)
    assert gap.sum() > 3
    # surrounded by seen vertices at +1 cm: harmonic values stay within (0, 1 cm]
    assert np.all(off[gap] > 0.008) and np.all(off[gap] <= 0.01 + 1e-9)


def test_smoothing_keeps_smooth_motion_and_removes_noise():
    rng = np.random.default_rng(0)
    t = np.arange(40, dtype=float)[:, None]
    smooth = 0.002 + 1e-4 * t + 2e-6 * t ** 2 + np.zeros((1, 50))  # quadratic in time
    noisy = smooth + rng.normal(scale=0.003, size=smooth.shape)
    before = noisy.copy()
    np.testing.assert_allclose(smooth_offsets(smooth), smooth, atol=1e-12)
    out = smooth_offsets(noisy)
    assert np.array_equal(noisy, before)  # the input is not modified
    assert np.std(out - smooth) < 0.5 * np.std(noisy - smooth)
    assert np.array_equal(smooth_offsets(noisy, SurfaceParams(window=1)), noisy)
    # shorter than the window: the longest odd window; too short for the polynomial: as it is
    short = noisy[:6]
    np.testing.assert_allclose(smooth_offsets(short), smooth_offsets(short, SurfaceParams(window=5)))
    assert np.array_equal(smooth_offsets(noisy[:3]), noisy[:3])


def test_fit_sequence_moves_each_frame_onto_its_cloud_and_keeps_the_topology():
    v, f = sphere(0.20)
    shifts = [np.array([0.0, 0.0, 0.0]), np.array([0.05, 0.0, 0.1]), np.array([-0.03, 0.02, 0.05])]
    meshes = [Mesh(v + s, f) for s in shifts]
    clouds = []
    for s in shifts:
        c = front_cloud(0.21)
        clouds.append(Mesh(np.asarray(c.vertices) + s, c.faces))
    out = run(SurfaceParams(window=1), cmesh_posed=meshes, cloud=clouds)["cmesh_posed"]
    assert len(out) == 3
    n0 = vertex_normals(v, f)
    # the far side of every frame (never seen, so nothing is carried to it from another frame)
    never = np.all([np.einsum("ij,ij->i", n0, m.vertices) >= 0 for m in meshes], axis=0)
    assert never.sum() > 0.3 * len(v)
    for m, s, src in zip(out, shifts, meshes):
        assert np.array_equal(m.faces, src.faces) and m.vertices.shape == src.vertices.shape
        r = np.linalg.norm(m.vertices - CENTRE - s, axis=1)
        n = vertex_normals(src.vertices, f)
        facing = np.einsum("ij,ij->i", n, src.vertices) < 0
        near = facing & (np.einsum("ij,ij->i", n, -src.vertices / np.linalg.norm(src.vertices, axis=1,
                                                                                    keepdims=True)) > 0.5)
        np.testing.assert_allclose(r[near], 0.21, atol=1e-3)  # squarely seen: on the cloud
        np.testing.assert_allclose(r[never], 0.20, atol=1e-9)  # far side: where ARAP put it
    with pytest.raises(ValueError, match="one of each per frame"):
        fit_sequence(meshes, clouds[:2])
    with pytest.raises(ValueError, match="one topology"):
        fit_sequence([meshes[0], Mesh(v[:-1], f[np.all(f < len(v) - 1, axis=1)])], clouds[:2])
    assert fit_sequence([], []) == []


def test_fill_in_time_interpolates_between_measured_frames_and_holds_at_the_ends():
    o = np.array([[0.0, 9.0, 1.0],
                  [9.0, 9.0, 9.0],
                  [9.0, 9.0, 3.0],
                  [4.0, 9.0, 9.0],
                  [9.0, 9.0, 9.0]])
    m = np.array([[True, False, False],
                  [False, False, False],
                  [False, False, True],
                  [True, False, False],
                  [False, False, False]])
    before = o.copy()
    out = fill_in_time(o, m)
    assert np.array_equal(o, before)  # the input is not modified
    # column 0: measured at frames 0 (0) and 3 (4): 4/3 and 8/3 between, held at 4 after
    np.testing.assert_allclose(out[:, 0], [0.0, 4 / 3, 8 / 3, 4.0, 4.0])
    # column 1: never measured: as it was
    np.testing.assert_array_equal(out[:, 1], o[:, 1])
    # column 2: measured at frame 2 only: held before and after
    np.testing.assert_allclose(out[:, 2], [3.0, 3.0, 3.0, 3.0, 3.0])
    np.testing.assert_array_equal(fill_in_time(o, m, block=1), out)  # vertex blocks change nothing
    # random gaps: np.interp per vertex is the reference
    rng = np.random.default_rng(2)
    o2, m2 = rng.normal(size=(25, 40)), rng.random((25, 40)) < 0.3
    out2 = fill_in_time(o2, m2, block=16)
    for i in np.where(m2.any(axis=0))[0]:
        k = np.where(m2[:, i])[0]
        np.testing.assert_allclose(out2[:, i], np.interp(np.arange(25), k, o2[k, i]))
    with pytest.raises(ValueError, match="same"):
        fill_in_time(o, m[:, :2])
    with pytest.raises(ValueError, match="block"):
        fill_in_time(o, m, block=0)
    assert fill_in_time(np.zeros((0, 4)), np.zeros((0, 4), bool)).shape == (0, 4)


def test_fit_sequence_keeps_a_vertex_offset_through_frames_where_it_is_not_seen():
    """Frames 0 and 2 see the template 1 cm inside the subject; frame 1 sees nothing (its
    cloud is empty): with fill_unseen the seen vertices stay 1 cm out in frame 1 too, without
    it frame 1 is left where ARAP put it. The far side, never seen, is left in every frame."""
    v, f = sphere(0.20)
    meshes = [Mesh(v, f)] * 3
    c = front_cloud(0.21)
    empty = Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    clouds = [c, empty, c]
    n = vertex_normals(v, f)
    facing = np.einsum("ij,ij->i", n, v) < 0
    squarely = facing & (np.einsum("ij,ij->i", n, -v / np.linalg.norm(v, axis=1, keepdims=True)) > 0.5)
    kept = fit_sequence(meshes, clouds, SurfaceParams(window=1))
    dropped = fit_sequence(meshes, clouds, SurfaceParams(window=1, fill_unseen=False))
    for t in (0, 2):
        np.testing.assert_allclose(radial(kept[t].vertices[squarely]), 0.21, atol=1e-3)
        np.testing.assert_allclose(dropped[t].vertices, kept[t].vertices, atol=1e-12)
    np.testing.assert_allclose(radial(kept[1].vertices[squarely]), 0.21, atol=1e-3)
    np.testing.assert_allclose(dropped[1].vertices, v, atol=1e-12)
    for m in kept:
        np.testing.assert_allclose(radial(m.vertices[~facing]), 0.20, atol=1e-9)


def test_params_are_checked():
    for bad in ({"max_offset_m": -0.01}, {"min_cos": 1.5}, {"window": 4}, {"window": 0}, {"order": 31}, {"window": 5, "order": 5}):
        with pytest.raises(ValueError):
            SurfaceParams(**bad)
