"""stages.evaluate.conflict: the share of a fitted surface that lies in the space the depth saw empty."""

import numpy as np
import pytest

from stages.evaluate import conflict
from stages.seq.camera import Camera
from stages.track.freespace import depth_view
from stages.track.meshops import cotangent_laplacian, vertex_areas

CAM = Camera(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)


def grid(z: float, x0: float = -0.4, x1: float = 0.4, y0: float = -0.3, y1: float = 0.3, n: int = 21):
    """A flat grid mesh in the plane z (metres, camera frame), n x n vertices."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    v = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    return v, np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])


def wall(z_m: float, cols: slice = slice(None)) -> np.ndarray:
    """(H, W) uint16 depth: a wall at z_m over the columns ``cols``, nothing elsewhere."""
    d = np.zeros((CAM.height, CAM.width), np.uint16)
    d[:, cols] = int(round(1000 * z_m))
    return d


def test_vertex_areas_sum_to_the_surface_area_and_are_the_laplacians_mass():
    v, f = grid(2.0)
    area = vertex_areas(v, f)
    np.testing.assert_allclose(area.sum(), 0.8 * 0.6, rtol=1e-12)
    np.testing.assert_array_equal(area, cotangent_laplacian(v, f)[1])


def test_a_surface_on_the_depth_or_behind_it_is_consistent():
    view = depth_view(wall(2.0), CAM)
    for z in (2.0, 2.02, 2.3):  # on the wall, within the sensor's tolerance behind it, well behind (hidden)
        v, f = grid(z)
        assert conflict.free_space_share(view, v, f) == 0.0


def test_a_surface_in_front_of_the_depth_is_in_free_space():
    view = depth_view(wall(2.0), CAM)
    v, f = grid(1.9)  # 10 cm nearer than the measured wall: the camera saw through it
    assert conflict.free_space_share(view, v, f) == pytest.approx(1.0)
    v, f = grid(1.98)  # 2 cm: inside the 3 cm tolerance, but not inside 1 cm
    assert conflict.free_space_share(view, v, f) == 0.0
    assert conflict.free_space_share(view, v, f, tol_m=0.01) == pytest.approx(1.0)


def test_the_part_outside_the_silhouette_counts_by_its_area():
    # the subject fills the left half of the image only; the grid spans both halves
    view = depth_view(wall(1.0, slice(0, 32)), CAM)
    v, f = grid(1.0)
    in_image, hit = conflict.free_space_mask(view, v)
    assert in_image.all()
    # the right half is outside the silhouette: a pixel of column c >= 32 lies c - 31 pixels
    # from it, (c - 31) * 2 cm at 1 m; within the 3 cm tolerance (column 32) it does not count
    col = np.floor(v[:, 0] * CAM.fx / 1.0 + CAM.cx)
    np.testing.assert_array_equal(hit, (col >= 32) & ((col - 31) * 1.0 / CAM.fx > 0.03))
    assert hit[col == 34].all() and (col == 34).any() and not hit[col == 32].any() and (col == 32).any()
    area = vertex_areas(v, f)
    assert conflict.free_space_share(view, v, f) == pytest.approx(area[hit].sum() / area.sum())
    assert 0.4 < conflict.free_space_share(view, v, f) < 0.5


def test_only_the_part_in_the_image_is_weighed():
    view = depth_view(wall(2.0), CAM)
    # a grid reaching far past the image's right edge, on the wall where it is in the image
    v, f = grid(2.0, x0=-0.4, x1=4.0)
    in_image, hit = conflict.free_space_mask(view, v)
    assert not in_image.all() and not hit.any()
    assert conflict.free_space_share(view, v, f) == 0.0
    v, f = grid(2.0, x0=5.0, x1=6.0)  # wholly outside the image: nothing to weigh
    assert np.isnan(conflict.free_space_share(view, v, f))
    v, f = grid(-1.0)  # behind the camera
    assert np.isnan(conflict.free_space_share(view, v, f))


def test_the_sideways_distance_takes_each_axis_focal_length():
    # fx 50, fy 100 px: at 1 m a row is 1 cm, a column 2 cm; the subject fills the top half
    cam = Camera(width=64, height=48, fx=50.0, fy=100.0, cx=32.0, cy=24.0)
    d = np.zeros((48, 64), np.uint16)
    d[:24] = 1000
    view = depth_view(d, cam)
    # vertices at 1 m below the silhouette's last row (23) by 1, 2, 3 and 5 rows: 1, 2, 3, 5 cm
    rows = np.array([24, 25, 26, 28])
    v = np.stack([np.zeros(4), (rows - cam.cy) / cam.fy, np.ones(4)], axis=1)
    _, hit = conflict.free_space_mask(view, v, tol_m=0.03)
    np.testing.assert_array_equal(hit, [False, False, False, True])
    # across the columns the same offsets in pixels are twice as far: 2, 4, 6, 10 cm
    d2 = np.zeros((48, 64), np.uint16)
    d2[:, :32] = 1000
    cols = np.array([32, 33, 34, 36])
    v2 = np.stack([(cols - cam.cx) / cam.fx, np.zeros(4), np.ones(4)], axis=1)
    _, hit2 = conflict.free_space_mask(depth_view(d2, cam), v2, tol_m=0.03)
    np.testing.assert_array_equal(hit2, [False, True, True, True])


def test_a_vertex_projects_to_the_pixel_whose_centre_is_nearest():
    # the depth's own back-projected points land on their own pixels (Camera.rays: centres at integers)
    d = np.full((CAM.height, CAM.width), 2000, np.uint16)
    pts = CAM.unproject(d / 1000.0).reshape(-1, 3)
    from stages.track.freespace import pixels_of
    ids, r, c, _ = pixels_of(CAM, pts)
    rr, cc = np.divmod(np.arange(CAM.height * CAM.width), CAM.width)
    assert len(ids) == len(pts)
    np.testing.assert_array_equal(r, rr)
    np.testing.assert_array_equal(c, cc)


def test_a_non_finite_vertex_is_left_out_not_the_frame():
    view = depth_view(wall(2.0), CAM)
    v, f = grid(1.9)
    v[5] = np.nan
    v[7, 2] = np.inf
    in_image, hit = conflict.free_space_mask(view, v)
    assert not in_image[[5, 7]].any() and not hit[[5, 7]].any()
    share = conflict.free_space_share(view, v, f)
    assert np.isfinite(share) and share == pytest.approx(1.0)


def test_an_empty_frame_says_nothing():
    view = depth_view(np.zeros((CAM.height, CAM.width), np.uint16), CAM)
    v, f = grid(2.0)
    assert np.isnan(conflict.free_space_share(view, v, f))


def test_inputs_are_not_mutated():
    view = depth_view(wall(2.0), CAM)
    v, f = grid(1.9)
    v0, f0 = v.copy(), f.copy()
    conflict.free_space_share(view, v, f)
    np.testing.assert_array_equal(v, v0)
    np.testing.assert_array_equal(f, f0)
