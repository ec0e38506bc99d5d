"""Depth rendering geometry (pinhole model) and the Kinect v2 noise model."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from stages.seq.camera import KINECT_V2, Camera
from stages.seq.noise import KinectNoise, add_kinect_noise, axial_sigma_m, kinect_depth
from stages.seq.render import depth_to_mm, render_depth

CAM = Camera(width=128, height=106, fx=91.25, fy=91.25, cx=64.0, cy=51.25)


def _plane(z: float, half: float = 5.0, tilt_deg: float = 0.0):
    """A square plane facing the camera at depth z, tilted about the x axis."""
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    c, s = np.cos(np.deg2rad(tilt_deg)), np.sin(np.deg2rad(tilt_deg))
    v = v @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T + [0, 0, z]
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_fronto_parallel_plane_depth_is_exact():
    v, f = _plane(2.0)
    r = render_depth(v, f, CAM)
    np.testing.assert_allclose(r.depth_m, 2.0, atol=1e-6)
    np.testing.assert_allclose(r.cos_incidence[51, 64], 1.0, atol=1e-5)  # the ray nearest the axis


def test_tilted_plane_matches_pinhole():
    # plane through (0, 0, 2) with normal n: depth at (u, v) is 2 n_z / (n . ray(u, v))
    v, f = _plane(2.0, tilt_deg=30.0)
    r = render_depth(v, f, CAM)
    n = np.cross(v[1] - v[0], v[2] - v[0])
    rays = CAM.rays()
    expect = (n @ [0, 0, 2.0]) / (rays @ n)
    np.testing.assert_allclose(r.depth_m, expect, rtol=1e-5)
    cos = np.abs(rays @ n) / np.linalg.norm(n) / np.linalg.norm(rays, axis=-1)
    np.testing.assert_allclose(r.cos_incidence, cos, atol=1e-5)


def test_sphere_matches_pinhole_ray_intersection():
    centre, radius = np.array([0.1, -0.05, 2.5]), 0.3
    s = trimesh.creation.icosphere(subdivisions=6, radius=radius)
    r = render_depth(s.vertices + centre, s.faces, CAM)
    d = CAM.rays().astype(np.float64)  # z = 1 per ray: t is depth
    a = (d * d).sum(-1)
    b = -2 * d @ centre
    c = centre @ centre - radius**2
    disc = b * b - 4 * a * c
    miss2 = c + radius**2 - (d @ centre) ** 2 / a  # squared distance of the ray from the centre
    inside = miss2 < (0.9 * radius) ** 2  # away from the silhouette, where the tessellation dominates
    z = (-b - np.sqrt(np.where(disc > 0, disc, 0))) / (2 * a)
    assert inside.sum() > 200
    np.testing.assert_allclose(r.depth_m[inside], z[inside], atol=2e-3)  # icosphere chord error
    assert np.all(r.depth_m[disc < 0] == 0)
    assert np.all(r.triangle[disc < 0] == -1)


def test_unprojecting_a_render_lands_on_the_surface():
    v, f = _plane(1.5, tilt_deg=40.0)
    r = render_depth(v, f, CAM)
    p = CAM.unproject(r.depth_m).reshape(-1, 3)
    n = np.cross(v[1] - v[0], v[2] - v[0])
    n /= np.linalg.norm(n)
    np.testing.assert_allclose((p - v[0]) @ n, 0.0, atol=1e-5)


@pytest.mark.parametrize("z", [1.0, 2.0, 3.0])
def test_noise_spread_matches_model(z):
    v, f = _plane(z)
    noisy = kinect_depth(v, f, KINECT_V2, np.random.default_rng(int(z)), KinectNoise())
    inner = noisy[50:-50, 50:-50]
    assert np.all(inner > 0)
    sigma = axial_sigma_m(np.array(z), np.array(0.0))
    assert np.std(inner - z) == pytest.approx(sigma, rel=0.2)
    assert abs(np.mean(inner - z)) < 0.1 * sigma  # unbiased
    assert sigma == pytest.approx({1.0: 1.3e-3, 2.0: 1.7e-3, 3.0: 2.7e-3}[z])


def test_noise_grows_with_incidence_and_grazing_surfaces_drop_out():
    rng = np.random.default_rng(3)
    z = np.full((200, 200), 2.0, np.float32)
    from stages.seq.render import Render

    def spread(deg: float) -> tuple[float, float]:
        cos = np.full_like(z, np.cos(np.deg2rad(deg)))
        d = add_kinect_noise(Render(z, cos, np.zeros(z.shape, np.int64)), rng, KinectNoise())
        inner = d[5:-5, 5:-5]
        kept = inner[inner > 0]
        return (float(np.std(kept - 2.0)) if kept.size else 0.0), float(np.mean(inner == 0))

    s0, drop0 = spread(0.0)
    s60, drop60 = spread(60.0)
    _, drop_graze = spread(88.0)
    assert s60 > 1.5 * s0 and drop0 == 0 and drop60 == 0
    assert drop_graze == 1.0


def test_flying_pixels_only_at_silhouettes():
    v, f = _plane(2.0, half=0.3)
    clean = render_depth(v, f, KINECT_V2)
    noisy = add_kinect_noise(clean, np.random.default_rng(5), KinectNoise(flying_prob=1.0))
    far = (noisy - clean.depth_m) > 0.05
    assert far.sum() > 50
    rows, cols = np.nonzero(clean.depth_m > 0)
    inner = np.zeros_like(far)
    inner[rows.min() + 2 : rows.max() - 1, cols.min() + 2 : cols.max() - 1] = True
    assert not np.any(far & inner)


def test_depth_to_mm_rounds_and_clears_invalid():
    d = np.array([[0.0, 1.2344, 1.2346], [np.nan, 70.0, -1.0]])
    np.testing.assert_array_equal(depth_to_mm(d), [[0, 1234, 1235], [0, 0, 0]])


def test_coverage_mask_contains_every_pixel_the_mesh_covers():
    from stages.body.model import BodyModel
    from stages.body.toy import make_toy_model
    from stages.seq.render import coverage

    bm = BodyModel.from_arrays(make_toy_model(n_around=6, n_rings=3))  # long, thin triangles
    pose = np.random.default_rng(0).normal(scale=0.3, size=72)
    v = bm.forward(pose, None, [0.0, 0.1, 2.0]).vertices[0] * [1, -1, 1]
    full = np.nonzero(np.ones((CAM.height, CAM.width), bool))
    everywhere = render_depth(v, bm.faces, CAM, pixels=full)
    mask = coverage(v, bm.faces, CAM)
    assert (everywhere.depth_m > 0).sum() > 200
    assert not np.any((everywhere.depth_m > 0) & ~mask)
    assert mask.mean() < 0.6
    np.testing.assert_array_equal(render_depth(v, bm.faces, CAM).depth_m, everywhere.depth_m)


def test_neighbour_far_depth_matches_its_definition(rng):
    """The largest 4-neighbour depth, an empty neighbour counting as depth + tail (issue 4: rewritten for speed)."""
    from stages.seq.noise import _neighbour_far_depth

    z = rng.uniform(1.0, 3.0, (40, 50)).astype(np.float32)
    z[rng.random(z.shape) < 0.3] = 0.0
    tail = 0.4
    pad = np.pad(z, 1)
    ref = np.zeros_like(z)
    for i in range(z.shape[0]):
        for j in range(z.shape[1]):
            if z[i, j] > 0:
                nb = [pad[i, j + 1], pad[i + 2, j + 1], pad[i + 1, j], pad[i + 1, j + 2]]
                ref[i, j] = max(n if n > 0 else z[i, j] + np.float32(tail) for n in nb)
    out = _neighbour_far_depth(z, tail)
    assert out.dtype == np.float32 and np.array_equal(out, ref)
