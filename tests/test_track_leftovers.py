"""Segmentation leftovers: pieces apart from the subject in the image, and the floor.

The frames are ray-cast from primitives (a standing "subject" of vertical cylinders on a
floor, seen by a 512x424 camera), so the true owner of every pixel is known.
"""

import numpy as np
import pytest

from stages.track.leftovers import LeftoverParams, depth_surfaces, drop_behind, floor_plane, main_piece, subject_mask
from stages.track.triangulate import TriangulateParams, backproject, run, triangulate_depth

CAM = {"fx": 365.0, "fy": 365.0, "cx": 256.0, "cy": 205.0, "width": 512, "height": 424}
H, W = 424, 512
FLOOR_Y = 0.85  # metres below the camera (a level camera at a standing subject's mid-height)


def _scene_from_camera(tilt_deg: float) -> np.ndarray:
    """(3, 3) rotation of a camera pitched down by tilt_deg: x_scene = R @ x_camera."""
    a = np.deg2rad(tilt_deg)
    return np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])


def _rays(tilt_deg: float = 0.0) -> np.ndarray:
    """(H, W, 3) pixel rays in the scene frame (camera-frame rays (x, y, 1), rotated)."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d = np.stack([(u - CAM["cx"]) / CAM["fx"], (v - CAM["cy"]) / CAM["fy"], np.ones_like(u)], -1)
    return d @ _scene_from_camera(tilt_deg).T


def _cylinder(d: np.ndarray, x0: float, z0: float, r: float, y0: float, y1: float) -> np.ndarray:
    """Ray parameter of the first hit with a vertical cylinder (inf where none)."""
    a = d[..., 0] ** 2 + d[..., 2] ** 2
    b = -2 * (d[..., 0] * x0 + d[..., 2] * z0)
    c = x0**2 + z0**2 - r**2
    disc = b**2 - 4 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2 * a)
    y = t * d[..., 1]
    return np.where((disc > 0) & (t > 0) & (y >= y0) & (y <= y1), t, np.inf)


def _horizontal(d: np.ndarray, h: float, inside) -> np.ndarray:
    """Ray parameter of the hit with the plane y = h where ``inside(x, z)`` (inf elsewhere)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 1] * h > 0, h / d[..., 1], np.inf)
        x, z = t * d[..., 0], t * d[..., 2]
    return np.where(np.isfinite(t) & inside(x, z), t, np.inf)


def _frame(parts: dict, d: np.ndarray, noise_m: float = 0.0, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Depth (mm, uint16) of the nearest part per pixel, and the owner's index (-1 none)."""
    ts = np.stack(list(parts.values()))
    owner = np.argmin(ts, axis=0)
    t = np.min(ts, axis=0)
    hit = np.isfinite(t)
    # the camera-frame ray is (x, y, 1), so the ray parameter t is the hit's depth
    z = t + np.random.default_rng(seed).normal(scale=noise_m, size=t.shape)
    depth = np.where(hit, np.round(z * 1e3), 0).astype(np.uint16)
    return depth, np.where(hit, owner, -1)


def _subject(d: np.ndarray, floor_ring_m: float, z0: float = 2.4) -> dict:
    """Two legs and a torso standing on the floor; the floor where it lies within
    ``floor_ring_m`` of the legs' bases (the body index's bleed); 0 = no floor."""
    parts = {
        "torso": _cylinder(d, 0.0, z0, 0.17, -0.75, 0.05),
        "left_leg": _cylinder(d, -0.1, z0, 0.07, 0.05, FLOOR_Y),
        "right_leg": _cylinder(d, 0.1, z0, 0.07, 0.05, FLOOR_Y),
    }
    if floor_ring_m > 0:
        def near_feet(x, z):
            return np.minimum(np.hypot(x + 0.1, z - z0), np.hypot(x - 0.1, z - z0)) < 0.07 + floor_ring_m
        parts["floor"] = _horizontal(d, FLOOR_Y, near_feet)
    return parts


def _mesh(depth: np.ndarray):
    return triangulate_depth(depth, CAM)


def _subject_mask(depth: np.ndarray, px: np.ndarray, n: np.ndarray, params: LeftoverParams = LeftoverParams()):
    points = backproject(depth, CAM["fx"], CAM["fy"], CAM["cx"], CAM["cy"])
    return subject_mask(points, depth > 0, px, n, params)


def test_main_piece_keeps_the_largest_and_joins_within_twice_the_gap():
    shape = (20, 30)
    mask = np.zeros(shape, bool)
    mask[2:12, 2:12] = True  # 100 px
    mask[2:5, 18:21] = True  # 9 px, 6 px away
    mask[15:18, 25:28] = True  # 9 px, far
    before = mask.copy()
    kept = main_piece(mask, gap_px=3)
    assert kept[2:12, 2:12].all() and kept[2:5, 18:21].all() and not kept[15:18, 25:28].any()
    assert kept.sum() == 109 and np.array_equal(mask, before)
    assert main_piece(mask, gap_px=2).sum() == 100  # 6 px apart > 2 * 2
    assert np.array_equal(main_piece(mask, gap_px=0), mask)
    assert not main_piece(np.zeros(shape, bool), 3).any()


def test_main_piece_takes_the_nearer_of_two_large_pieces():
    """A person 1 m behind the subject and apart from it in the image can show more pixels;
    with the points, the subject is the nearer of the large pieces (a fifth of the largest's
    pixels or more); without them, the largest. A small speck in front is no subject."""
    H_, W_ = 40, 120
    mask = np.zeros((H_, W_), bool)
    points = np.zeros((H_, W_, 3))
    points[..., 2] = 3.4
    mask[5:35, 5:30] = True  # the subject: 750 px at 2.4 m
    points[5:35, 5:30, 2] = 2.4
    mask[0:40, 70:100] = True  # behind: 1200 px at 3.4 m
    mask[0:3, 50:53] = True  # a 9 px speck at 1.0 m
    points[0:3, 50:53, 2] = 1.0
    kept = main_piece(mask, 2, points, 0.3)
    assert kept[5:35, 5:30].all() and kept.sum() == 750
    assert main_piece(mask, 2).sum() == 1200  # no points: the largest
    assert main_piece(mask, 2, points, 0.3, share=0.7).sum() == 1200  # 750 < 0.7 x 1200: not large


def test_main_piece_joins_pieces_near_in_3d():
    """A subject the sensor cut in two (a 20 px band of no return at the waist, 13 cm at
    2.4 m) stays whole; a patch 1 m behind it, as far apart in the image, does not."""
    d = _rays()
    depth, owner = _frame(_subject(d, floor_ring_m=0.0), d)
    v_waist = int(CAM["cy"] + CAM["fy"] * 0.05 / 2.4)
    depth[v_waist - 10 : v_waist + 10] = 0
    depth[60:90, 100:140] = 3400  # 1 m behind, 90+ px from the subject
    points = backproject(depth, CAM["fx"], CAM["fy"], CAM["cx"], CAM["cy"])
    valid = depth > 0
    kept = main_piece(valid, 4, points, link_m=0.3)
    assert np.array_equal(kept, valid & (owner >= 0))
    alone = main_piece(valid, 4)  # by the image alone the legs (the smaller piece) go too
    assert alone.sum() < kept.sum() and not alone[60:90, 100:140].any()
    assert np.array_equal(main_piece(valid, 4, points, link_m=1.5), valid)


def test_a_few_points_within_reach_do_not_keep_a_person_behind():
    """The subject's raised hand within reach of a person behind (0.3 m from its edge) keeps
    less than a fifth of that person within reach: the person goes; a person of whom most
    lies within reach stays."""
    H_, W_ = 60, 100
    points = np.zeros((H_, W_, 3))
    u, v = np.meshgrid(np.arange(W_) * 0.01, np.arange(H_) * 0.01)
    points[..., 0], points[..., 1], points[..., 2] = u, v, 2.4
    mask = np.zeros((H_, W_), bool)
    mask[:, :50] = True  # the subject
    person = (slice(0, 60), slice(50, 100))
    mask[person] = True
    points[person + (2,)] = 3.1  # 0.7 m behind, touching in the image
    hand = (slice(0, 10), slice(40, 50))
    points[hand + (2,)] = 2.75  # the hand, 0.35 m from the person: within reach of its edge
    out = drop_behind(mask, points, 0.45, 0.1)
    assert not out[person].any() and out[:, :50].all()
    close = points.copy()
    close[person + (2,)] = 2.8  # 0.4 m behind: all of it within reach
    assert np.array_equal(drop_behind(mask, close, 0.45, 0.1), mask)


def test_a_large_surface_apart_sideways_at_the_same_depth_is_judged_too():
    """The depth range alone does not bound how far apart two surfaces lie: a large board
    1 m to the side of the subject and 0.3 m deeper (as ``main_piece`` joins it through a
    chain of specks, each within ``link_m`` of the next) goes; moved within reach of the
    subject, it stays."""
    H_, W_ = 40, 120
    points = np.zeros((H_, W_, 3))
    u, v = np.meshgrid(np.arange(W_) * 0.02, np.arange(H_) * 0.02)
    points[..., 0], points[..., 1], points[..., 2] = u, v, 2.0
    mask = np.zeros((H_, W_), bool)
    mask[:, :30] = True  # the subject, 0.6 m wide, the largest surface
    board = (slice(0, 30), slice(80, 110))
    mask[board] = True
    points[board + (2,)] = 2.3
    assert np.array_equal(drop_behind(mask, points, 0.45, 0.1), mask & ~np.isin(np.arange(W_), range(80, 110))[None])
    near = points.copy()
    near[board + (0,)] -= 1.2  # now overlapping the subject sideways, 0.3 m behind it
    assert np.array_equal(drop_behind(mask, near, 0.45, 0.1), mask)


def test_depth_surfaces_part_at_depth_steps():
    z = np.full((6, 8), 2.0)
    z[:, 4:] = 2.2  # a 20 cm step between columns 3 and 4
    z[0, 0] = 2.05  # 5 cm: the same surface
    mask = np.ones(z.shape, bool)
    mask[5, :] = False
    n, lab = depth_surfaces(mask, z, 0.1)
    assert n == 2 and (lab[5] == -1).all()
    assert len(np.unique(lab[:5, :4])) == 1 and len(np.unique(lab[:5, 4:])) == 1 and lab[0, 0] != lab[0, 4]
    assert depth_surfaces(mask, z, 0.25)[0] == 1
    diag = np.zeros((4, 4), bool)
    diag[[0, 1, 2, 3], [0, 1, 2, 3]] = True  # 8-neighbours join
    assert depth_surfaces(diag, np.ones((4, 4)), 0.1)[0] == 1
    n, lab = depth_surfaces(np.pad(mask, 3), np.pad(z, 3), 0.1)  # away from the image's edges
    assert n == 2 and np.array_equal(lab[3:-3, 3:-3] >= 0, mask) and (lab[:3] == -1).all()
    n, lab = depth_surfaces(np.zeros((3, 3), bool), np.ones((3, 3)), 0.1)
    assert n == 0 and (lab == -1).all()


def test_a_surface_behind_the_subject_is_dropped_and_its_own_parts_are_kept():
    """A second person 0.8 m behind the subject, seen beside the torso and joined to it in
    the image, goes, though it lies within reach of the subject's far arm; that arm (0.25 m
    behind the torso's axis, beside it) and a hand held out in front (0.5 m nearer the
    camera) stay, as does every subject pixel."""
    d = _rays()
    parts = _subject(d, floor_ring_m=0.0)
    parts["far_arm"] = _cylinder(d, 0.2, 2.4 + 0.25, 0.04, -0.7, -0.1)
    parts["hand"] = _cylinder(d, -0.05, 1.9, 0.04, -0.4, -0.3)
    parts["other"] = _cylinder(d, 0.35, 3.2, 0.2, -0.8, FLOOR_Y)
    depth, owner = _frame(parts, d, noise_m=0.004)
    other = list(parts).index("other")
    points = backproject(depth, CAM["fx"], CAM["fy"], CAM["cx"], CAM["cy"])
    valid = depth > 0
    joined = main_piece(valid, 4, points, 0.3)
    assert joined[owner == other].all()  # the image joins the two people
    before = points.copy()
    kept = drop_behind(joined, points, 0.45, 0.1)
    assert np.array_equal(kept, valid & (owner != other)) and np.array_equal(points, before)
    assert (owner[kept] == list(parts).index("far_arm")).sum() > 100 and (owner[kept] == list(parts).index("hand")).any()
    assert np.array_equal(drop_behind(joined, points, 0.0, 0.1), joined)
    holed = points.copy()
    hole = np.zeros(owner.shape, bool)
    hole[::7, ::7] = owner[::7, ::7] == 0
    holed[hole] = np.nan  # a pixel with no point is no surface: it goes, and nothing fails
    assert np.array_equal(drop_behind(joined, holed, 0.45, 0.1), kept & ~hole) and hole.sum() > 50
    assert np.array_equal(drop_behind(joined, points, 1.0, 0.1), joined)  # 0.5-0.6 m apart: kept at 1 m
    # the stage drops it, and a frame without it passes unchanged
    out = run(TriangulateParams(), depth={"depth_mm": depth}, meta={"camera": CAM})["depth"]
    assert np.array_equal(out["depth_mm"] > 0, valid & (owner != other))
    assert int(out["leftover_px"]) == int((owner == other).sum())
    del parts["other"]
    alone, _ = _frame(parts, d, noise_m=0.004)
    assert int(run(TriangulateParams(), depth={"depth_mm": alone}, meta={"camera": CAM})["depth"]["leftover_px"]) == 0


@pytest.mark.parametrize("tilt_deg", [0.0, 10.0])
def test_the_floor_around_the_feet_is_found_and_dropped(tilt_deg):
    d = _rays(tilt_deg)
    depth, owner = _frame(_subject(d, floor_ring_m=0.08), d, noise_m=0.004)
    v, f, n, px = _mesh(depth)
    on_floor = owner.ravel()[px] == 3
    assert on_floor.sum() > 400
    plane = floor_plane(v, n)
    assert plane is not None
    normal, offset = plane
    down = _scene_from_camera(tilt_deg).T @ [0.0, 1.0, 0.0]  # the scene's down, camera frame
    np.testing.assert_allclose(normal, down, atol=0.02)
    # the camera's centre is FLOOR_Y above the floor, whatever the tilt
    assert offset == pytest.approx(FLOOR_Y, abs=0.005)
    keep = _subject_mask(depth, px, n)
    assert not keep[owner == 3].any()  # every floor pixel, in a triangle or not
    # the soles' last floor_tol_m go with the floor: 2 cm of 80 cm of legs, and never the torso
    assert keep[(owner >= 0) & (owner < 3)].mean() > 0.97
    assert keep[owner == 0].all()


def test_no_floor_is_found_on_a_subject_alone_or_beyond_the_tilt():
    d = _rays()
    depth, _ = _frame(_subject(d, floor_ring_m=0.0), d, noise_m=0.004)
    v, f, n, px = _mesh(depth)
    assert floor_plane(v, n) is None
    assert np.array_equal(_subject_mask(depth, px, n), depth > 0)
    d30 = _rays(30.0)
    depth, owner = _frame(_subject(d30, floor_ring_m=0.08), d30, noise_m=0.004)
    v, f, n, px = _mesh(depth)
    assert (owner.ravel()[px] == 3).sum() > 400
    assert floor_plane(v, n, LeftoverParams(floor_max_tilt_deg=20.0)) is None
    assert floor_plane(v, n, LeftoverParams(floor_max_tilt_deg=40.0)) is not None


def test_a_horizontal_surface_with_the_subject_below_it_is_not_floor():
    """A squatting subject's thighs (or a slice through the legs): up-facing and flat, but the
    shins and feet lie below it."""
    d = _rays()
    z0 = 2.4
    parts = _subject(d, floor_ring_m=0.08)
    parts["torso"] = _cylinder(d, 0.0, z0, 0.17, -0.75, 0.35)
    parts["thighs"] = _horizontal(d, 0.35, lambda x, z: (np.abs(x) < 0.2) & (z > z0 - 0.45) & (z < z0))
    parts["left_leg"] = _cylinder(d, -0.1, z0 - 0.45, 0.07, 0.35, FLOOR_Y)
    parts["right_leg"] = _cylinder(d, 0.1, z0 - 0.45, 0.07, 0.35, FLOOR_Y)
    del parts["floor"]
    depth, owner = _frame(parts, d, noise_m=0.004)
    v, f, n, px = _mesh(depth)
    assert (owner.ravel()[px] == 3).sum() > 2 * LeftoverParams().floor_min_points  # the thighs: enough up-facing points
    assert floor_plane(v, n) is None
    assert np.array_equal(_subject_mask(depth, px, n), depth > 0)


def test_an_up_facing_patch_with_the_subject_below_it_is_not_floor():
    """The tops of a tall subject's shoes, seen from above: enough points face up on a plane
    tilted 18 degrees, but the rest of the shoes lies below it (15 % as many points as on
    it; under a true floor, 0-1 %). With ``floor_max_below`` at 0.2 (before 25 Dec,
    thirty-eighth) it was taken for floor and the feet cut off."""
    rng = np.random.default_rng(4)
    a = np.deg2rad(18.0)
    down = np.array([0.0, np.cos(a), np.sin(a)])  # the patch's normal, pointing down (camera frame)
    e1, e2 = np.array([1.0, 0.0, 0.0]), np.cross(down, [1.0, 0.0, 0.0])
    centre = np.array([0.0, 0.85, 2.3])
    uv = rng.uniform(-0.12, 0.12, size=(400, 2))
    patch = centre + uv[:, :1] * e1 + uv[:, 1:] * e2 + rng.normal(scale=0.002, size=(400, 1)) * down
    # the shoes' fronts below the patch (normals toward the camera), and legs above it
    below = centre + rng.uniform(-0.12, 0.12, size=(60, 1)) * e1 + (0.05 + rng.uniform(0, 0.03, (60, 1))) * down
    legs = np.c_[rng.uniform(-0.15, 0.15, 3000), rng.uniform(0.0, 0.8, 3000), np.full(3000, 2.25)]
    v = np.r_[patch, below, legs]
    n = np.r_[np.tile(-down, (400, 1)), np.tile([0.0, 0.0, -1.0], (60 + 3000, 1))]
    assert floor_plane(v, n, LeftoverParams(floor_max_below=0.2)) is not None  # what the old threshold took
    assert floor_plane(v, n) is None
    # the same patch with nothing below it passes: a floor
    found = floor_plane(np.r_[patch, legs], np.r_[n[:400], n[460:]])
    assert found is not None and found[0] @ down > 0.999


def test_floor_detection_is_deterministic_and_leaves_its_inputs():
    d = _rays()
    depth, _ = _frame(_subject(d, floor_ring_m=0.08), d, noise_m=0.004, seed=3)
    v, f, n, px = _mesh(depth)
    v0, n0 = v.copy(), n.copy()
    a, b = floor_plane(v, n), floor_plane(v, n)
    assert np.array_equal(a[0], b[0]) and a[1] == b[1]
    assert np.array_equal(v, v0) and np.array_equal(n, n0)


def test_stage_drops_a_blob_and_the_floor_and_keeps_a_clean_frame():
    d = _rays()
    clean, _ = _frame(_subject(d, floor_ring_m=0.0), d, noise_m=0.004)
    dirty, owner = _frame(_subject(d, floor_ring_m=0.08), d, noise_m=0.004)
    dirty[20:50, 10:40] = 3500  # a patch of background, far from the subject in the image
    meta = {"camera": CAM}
    off = TriangulateParams(leftover_gap_px=0, floor_tol_m=0.0)
    out = run(TriangulateParams(), depth={"depth_mm": dirty}, meta=meta)
    raw = run(off, depth={"depth_mm": dirty}, meta=meta)
    assert len(out["mesh"].vertices) < len(raw["mesh"].vertices)
    # no vertex of the blob (z 3.5 m) or of the floor (y within 2 cm of it) is left
    v = out["mesh"].vertices
    assert (v[:, 2] < 3.0).all() and (v[:, 1] < FLOOR_Y - 0.015).all()
    kept = out["depth"]["depth_mm"]
    assert kept.dtype == np.uint16 and kept.shape == dirty.shape
    assert (kept[20:50, 10:40] == 0).all() and not (kept[owner == 3] > 0).any() and (kept[owner == 0] > 0).all()
    assert np.array_equal(kept[kept > 0], dirty[kept > 0])
    assert int(out["depth"]["leftover_px"]) == int((dirty > 0).sum() - (kept > 0).sum()) > 900 + 400
    assert (out["mesh_sub"].vertices[:, 2] < 3.0).all()
    # a clean frame passes through as it came
    a = run(TriangulateParams(), depth={"depth_mm": clean}, meta=meta)
    b = run(off, depth={"depth_mm": clean}, meta=meta)
    assert np.array_equal(a["mesh"].vertices, b["mesh"].vertices) and np.array_equal(a["mesh"].faces, b["mesh"].faces)
    assert np.array_equal(a["depth"]["depth_mm"], clean) and int(a["depth"]["leftover_px"]) == 0


def test_parameters_are_checked():
    with pytest.raises(ValueError, match="gap_px"):
        TriangulateParams(leftover_gap_px=-1)
    with pytest.raises(ValueError, match="floor_max_tilt_deg"):
        TriangulateParams(floor_max_tilt_deg=95.0)
    with pytest.raises(ValueError, match="floor_min_points"):
        LeftoverParams(floor_min_points=2)
    with pytest.raises(ValueError, match="link_m"):
        TriangulateParams(leftover_link_m=-0.1)
    with pytest.raises(ValueError, match="behind_m"):
        TriangulateParams(leftover_behind_m=-0.1)
    with pytest.raises(ValueError, match="behind_jump_m"):
        LeftoverParams(behind_jump_m=0.0)
    with pytest.raises(ValueError, match="large_share"):
        LeftoverParams(large_share=0.0)
