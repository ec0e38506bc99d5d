"""Offscreen renders (issue 7): known depths, shading, splats, the contact sheet."""

import cv2
import numpy as np
import pytest

from runner.types import Mesh
from stages.evaluate import render
from stages.o3d import o3d

CAM = render.Camera(width=128, height=106, fx=91.0, fy=91.0, cx=64.0, cy=53.0)
META = {"camera": {"width": 128, "height": 106, "fx": 91.0, "fy": 91.0, "cx": 64.0, "cy": 53.0}}


def _sphere(centre, radius=0.3):
    s = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=30)
    return Mesh(np.asarray(s.vertices) + centre, np.asarray(s.triangles))


def _plane(z):
    v = np.array([[-5, -5, z], [5, -5, z], [5, 5, z], [-5, 5, z]], np.float64)
    return Mesh(v, np.array([[0, 1, 2], [0, 2, 3]]))


def test_raycast_depth_is_z_of_a_fronto_parallel_plane():
    depth, normals = render.raycast(_plane(2.0), CAM)
    np.testing.assert_allclose(depth, 2.0, rtol=1e-6)
    np.testing.assert_allclose(np.abs(normals[..., 2]), 1.0, atol=1e-6)


def test_shaded_sphere_is_brightest_at_its_centre_and_background_outside():
    img = render.render_mesh(_sphere([0, 0, 2.0]), CAM, render.BODY_BGR)
    depth, _ = render.raycast(_sphere([0, 0, 2.0]), CAM)
    assert depth[53, 64] == pytest.approx(1.7, abs=2e-3)  # 2 m minus the radius, along the optical axis
    assert (img[0, 0] == render.BACKGROUND).all()
    grey = img.astype(float).sum(-1)
    hit = np.isfinite(depth)
    assert grey[53, 64] >= grey[hit].max() - 3
    rim = hit & ~cv2.erode(hit.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert grey[rim].mean() < grey[53, 64] - 100


def test_splat_depth_keeps_the_nearest_point_per_pixel():
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 1.5], [0.5, 0.0, 2.0], [0.0, 0.0, -1.0]])
    d = render.splat_depth(pts, CAM)
    assert d[53, 64] == pytest.approx(1.5)
    assert d[53, round(0.5 / 2.0 * 91 + 64)] == pytest.approx(2.0)
    assert np.isfinite(d).sum() == 2


def test_depth_colour_near_is_blue_far_is_red():
    depth = np.full((10, 10), np.inf, np.float32)
    depth[5, :] = np.linspace(1.0, 3.0, 10)
    img = render.depth_colour(depth)
    b, g, r = img[5, 0].astype(int)
    assert b > r
    b, g, r = img[5, 9].astype(int)
    assert r > b


def test_render_stage_contact_sheet_rows_columns_and_png():
    T = 6
    body = [_sphere([0.05 * t, 0, 2.0]) for t in range(T)]
    cmesh = [_sphere([0.05 * t, 0, 2.0], 0.32) for t in range(T)]
    cloud = [Mesh(np.asarray(b.vertices)[np.asarray(b.vertices)[:, 2] < 2.0], np.zeros((0, 3))) for b in body]
    png = render.run(render.RenderParams(), cloud=cloud, body=body, cmesh_posed=cmesh, meta=META)["sheet"]
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None and img.shape[0] > 4 * 26 and img.shape[1] > 3 * 4
    np.testing.assert_array_equal(render.key_frames(T, 4), [0, 2, 3, 5])
    tile_h = (img.shape[0] - render.COLOUR_BAR_PX) // 4  # four rows over the depth legend
    assert img.shape[0] == 4 * tile_h + render.COLOUR_BAR_PX
    # three columns of equal width plus two 4-px gaps
    tile_w = (img.shape[1] - 8) // 3
    assert img.shape[1] == 3 * tile_w + 8
    for c in range(3):
        cell = img[26:tile_h, c * (tile_w + 4):c * (tile_w + 4) + tile_w]
        assert (cell != render.BACKGROUND).any(axis=-1).mean() > 0.05, f"column {c} is empty"
    again = render.run(render.RenderParams(), cloud=cloud, body=body, cmesh_posed=cmesh, meta=META)["sheet"]
    assert again == png
    two = render.run(render.RenderParams(n_key_frames=2), cloud=cloud, body=body, cmesh_posed=None, meta=META)
    img2 = cv2.imdecode(np.frombuffer(two["sheet"], np.uint8), cv2.IMREAD_COLOR)
    assert img2.shape[1] == 2 * ((img2.shape[1] - 4) // 2) + 4


def test_the_input_tiles_share_one_depth_scale_drawn_under_the_sheet():
    # two frames of a wall, at 2.0 and 2.5 m: on one scale the near one is blue, the far one red
    body = [_sphere([0, 0, 2.0]), _sphere([0, 0, 2.0])]
    cloud = [_plane(2.0), _plane(2.5)]
    png = render.run(render.RenderParams(n_key_frames=2, margin_px=0), cloud=cloud, body=body, cmesh_posed=None,
                     meta=META)["sheet"]
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
    tile_h = (img.shape[0] - render.COLOUR_BAR_PX) // 2
    near, far = img[26 + tile_h // 2 - 13, 10], img[tile_h + 26 + tile_h // 2 - 13, 10]
    assert near[0] > near[2] + 100 and far[2] > far[0] + 100  # BGR
    bar = img[-render.COLOUR_BAR_PX:]
    assert bar[10, 8][0] > bar[10, 8][2] + 100 and bar[10, -8][2] > bar[10, -8][0] + 100  # the ramp, near to far
    assert render.depth_range([np.full((2, 2), np.inf)]) is None
    lo, hi = render.depth_range([np.full((3, 3), 2.0, np.float32), np.full((3, 3), 2.5, np.float32)])
    assert lo == pytest.approx(2.0) and hi == pytest.approx(2.5)


def test_vertices_in_seen_free_space_are_drawn_red():
    """A sphere 2 m away before a wall measured at 2.5 m (the sphere lies in front of it: in
    the space the camera saw empty), and behind a wall at 1.5 m (hidden: consistent)."""
    body = [_sphere([0, 0, 2.0]), _sphere([0, 0, 2.0])]
    cloud = [_plane(2.5), _plane(1.5)]
    walls = [np.full((CAM.height, CAM.width), 2500, np.uint16), np.full((CAM.height, CAM.width), 1500, np.uint16)]

    def red(img):  # pixels drawn in MARK_BGR (shaded): red well above green and blue
        b, g, r = (img[..., i].astype(int) for i in range(3))
        return (r > g + 80) & (r > b + 80)

    marked = render.render_mesh(body[0], CAM, render.BODY_BGR,
                                np.asarray(body[0].vertices)[:, 2] < 2.5 - 0.03)
    plain = render.render_mesh(body[0], CAM, render.BODY_BGR)
    assert red(marked).sum() > 0.9 * (marked != render.BACKGROUND).any(-1).sum() and not red(plain).any()
    png = render.run(render.RenderParams(n_key_frames=2), cloud=cloud, body=body, cmesh_posed=None, meta=META,
                     depth=[{"depth_mm": w} for w in walls])["sheet"]
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    tile_h = (img.shape[0] - render.COLOUR_BAR_PX) // 2
    tile_w = (img.shape[1] - 4) // 2
    front, hidden = img[26:tile_h, tile_w + 4:], img[tile_h + 26:2 * tile_h, tile_w + 4:]
    assert red(front).sum() > 100 and not red(hidden).any()
    # without depth frames nothing is red
    plain_png = render.run(render.RenderParams(n_key_frames=2), cloud=cloud, body=body, cmesh_posed=None,
                           meta=META)["sheet"]
    plain_img = cv2.imdecode(np.frombuffer(plain_png, np.uint8), cv2.IMREAD_COLOR)
    assert not red(plain_img[:-render.COLOUR_BAR_PX, tile_w + 4:]).any()


def test_render_rejects_missing_camera_keys():
    with pytest.raises(ValueError, match=r"\['fx'\]"):
        render.Camera.from_meta({"width": 1, "height": 1, "fy": 1, "cx": 0, "cy": 0})
    with pytest.raises(ValueError, match="mapping"):
        render.Camera.from_meta(None)
    # one camera class for every stage: the meta's extra keys are ignored
    cam = render.Camera.from_meta({**CAM.to_json(), "model": "kinect"})
    assert cam == CAM and cam.rays().shape == (CAM.height, CAM.width, 3)


def test_smooth_normals_follow_the_sphere():
    # On a sphere, the interpolated normal at a hit point is close to the radial direction,
    # much closer than the facet normal on average.
    sph = _sphere([0, 0, 2.0])
    depth, smooth = render.raycast(sph, CAM, smooth=True)
    _, flat = render.raycast(sph, CAM, smooth=False)
    hit = np.isfinite(depth)
    pts = CAM.rays()[hit] * depth[hit][:, None]
    radial = (pts - [0, 0, 2.0]) / 0.3
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    err_s = 1 - np.abs((smooth[hit] * radial).sum(1))
    err_f = 1 - np.abs((flat[hit] * radial).sum(1))
    assert err_s.mean() < 0.5 * err_f.mean()
    np.testing.assert_allclose(np.linalg.norm(smooth[hit], axis=1), 1.0, atol=1e-5)


def test_the_legend_keeps_its_labels_apart_on_a_narrow_sheet():
    def ink(bar, y0, y1):  # dark text pixels on a line
        return (bar[y0:y1].astype(int).sum(-1) < 400).sum()

    def red(bar):
        b, g, r = (bar[..., i].astype(int) for i in range(3))
        return ((r > g + 80) & (r > b + 80))[20:].sum()  # under the ramp

    wide = render.colour_bar(800, (1.8, 2.6), "red: in the space the depth saw empty")
    assert wide.shape == (render.COLOUR_BAR_PX, 800, 3)
    assert ink(wide, 22, 38) > 0 and ink(wide, 40, 58) == 0 and red(wide) > 0  # one line: near, note, far
    narrow = render.colour_bar(240, (1.8, 2.6), "red: in the space the depth saw empty")
    assert ink(narrow, 40, 58) > 0  # the far label moved under the near one
    # each line's text within the bar, the far label right-aligned on the second line
    cols = np.flatnonzero((narrow[40:58].astype(int).sum(-1) < 400).any(axis=0))
    assert cols.max() < 240 - 4 and cols.min() > 240 // 3
    assert red(render.colour_bar(200, (1.8, 2.6), "red: in the space the depth saw empty")) == 0  # no room
    for w in (7, 60, 131):  # any width draws without error
        assert render.colour_bar(w, (1.0, 1.0), "note").shape == (render.COLOUR_BAR_PX, w, 3)
