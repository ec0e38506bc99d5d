import numpy as np
import pytest

from stages.cmesh.fusion import (FusionParams, camera_from_meta, canonical_order, fuse_clouds, integrate_depths,
                                 transfer_mesh)
from stages.cmesh.skinning import PosedBody
from stages.o3d import o3d
from stages.seq.camera import Camera
from stages.seq.render import render_depth

CAMERA = Camera(width=160, height=128, fx=120.0, fy=120.0, cx=80.0, cy=64.0)
CENTRE = np.array([0.0, 0.0, 1.5])


def sphere(radius=0.3, res=40):
    s = o3d.geometry.TriangleMesh.create_sphere(radius, res)
    return np.asarray(s.vertices) + CENTRE, np.asarray(s.triangles)


def identity_body(vertices, faces):
    return PosedBody(vertices, np.tile(np.eye(3), (len(vertices), 1, 1)), faces)


def test_integrate_depths_recovers_the_seen_surface():
    v, f = sphere()
    depth = render_depth(v, f, CAMERA).depth_m
    V, F, N = integrate_depths([depth] * 3, CAMERA, FusionParams(voxel_m=0.01))
    r = np.linalg.norm(V - CENTRE, axis=1)
    assert len(F) > 100
    err = np.abs(r - 0.3)
    assert np.percentile(err, 95) < 0.005 and err.max() < 0.01
    # no half-pixel shift between the renderer's rays and the TSDF's lookup (issue 6)
    signed = r - 0.3
    assert abs(np.median(signed[V[:, 0] < -0.1]) - np.median(signed[V[:, 0] > 0.1])) < 0.0015
    assert V[:, 2].max() < CENTRE[2] + 0.05  # only the half the camera sees
    # normals point out of the sphere, towards the camera
    assert np.mean(np.einsum("ij,ij->i", N, V - CENTRE) / r > 0.5) > 0.95
    with pytest.raises(ValueError, match="depth map must be"):
        integrate_depths([depth[:10]], CAMERA, FusionParams())
    with pytest.raises(ValueError, match="no depth map"):
        integrate_depths([], CAMERA, FusionParams())


def test_transfer_mesh_drops_torn_triangles():
    # two body vertices far apart; in dst the second one moves 0.3 m along x
    body_v = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]])
    src = identity_body(body_v, np.zeros((0, 3), int))
    dst = identity_body(body_v + [[0, 0, 0], [0.3, 0, 0]], np.zeros((0, 3), int))
    verts = np.array([[0.45, 0, 2], [0.55, 0, 2], [0.5, 0.02, 2],     # straddles both: torn
                      [0.9, 0, 2], [0.92, 0, 2], [0.91, 0.02, 2]])     # follows vertex 1 only
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    v_dst, f_kept = transfer_mesh(verts, faces, src, dst, max_edge_m=0.05)
    np.testing.assert_array_equal(f_kept, [[3, 4, 5]])
    np.testing.assert_allclose(v_dst[3:], verts[3:] + [0.3, 0, 0])


def test_fuse_clouds_in_a_static_pose_keeps_the_surface():
    v, f = sphere()
    depth = render_depth(v, f, CAMERA).depth_m
    from stages.track.triangulate import triangulate_depth
    cam_json = CAMERA.to_json()
    cv, cf, _, _ = triangulate_depth(np.rint(depth * 1000).astype(np.uint16), cam_json)
    body = identity_body(*sphere(0.28, 20))
    for n_frames in (2, 1):  # one frame alone fuses too (open3d's weight threshold, issue 6)
        V, F, _ = fuse_clouds([(cv, cf)] * n_frames, [body] * n_frames, body, CAMERA, FusionParams())
        assert len(F) > 100
        err = np.abs(np.linalg.norm(V - CENTRE, axis=1) - 0.3)
        assert np.percentile(err, 95) < 0.005 and err.max() < 0.02
    assert camera_from_meta({"camera": cam_json}) == CAMERA
    with pytest.raises(ValueError, match=r"camera lacks \['width', 'height', 'fy'"):
        camera_from_meta({"camera": {"fx": 1.0}})


def test_icp_align_recovers_a_small_rigid_misalignment():
    """The tracker's residual misalignment of a pose-aligned cloud, undone by ICP onto the first."""
    from scipy.spatial.transform import Rotation

    from stages.cmesh.fusion import icp_align
    s = o3d.geometry.TriangleMesh.create_sphere(1.0, 40)
    ref = np.asarray(s.vertices) * [0.25, 0.5, 0.15] + CENTRE       # an ellipsoid: no symmetry to slide along
    ref = ref[ref[:, 2] < CENTRE[2]]                                  # the half a camera sees
    R = Rotation.from_rotvec([0.0, 0.05, 0.02]).as_matrix()
    t = np.array([0.01, -0.005, 0.004])
    moved = (ref - CENTRE) @ R.T + CENTRE + t
    T = icp_align(moved, ref, 0.03)
    back = moved @ T[:3, :3].T + T[:3, 3]
    assert np.abs(back - ref).max() < 1e-3
    with pytest.raises(ValueError, match="icp"):
        FusionParams(icp_max_m=-0.01)


def ellipsoid_points(n, rng, centre=(0.0, 0.0, 2.5), radii=(0.18, 0.30, 0.12)):
    """(n, 3) points and unit outward normals on an ellipsoid (a torso's proportions), metres."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.asarray(radii)
    normals = u / r
    return np.asarray(centre) + u * r, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def test_register_translation_recovers_a_known_shift_and_refuses_a_flat_overlap():
    from stages.cmesh.fusion import register_translation
    rng = np.random.default_rng(0)
    ref_p, ref_n = ellipsoid_points(20000, rng)
    p, n = ellipsoid_points(20000, rng)
    keep = p[:, 0] > 0  # a part of the surface only
    t_true = np.array([0.004, -0.006, 0.009])
    t, pairs = register_translation(p[keep] - t_true, n[keep], ref_p, ref_n, 0.02, 0.8, 100)
    assert pairs > 1000
    np.testing.assert_allclose(t, t_true, atol=5e-4)
    # a plane pins only the translation along its normal: no answer rather than a wrong one
    xy = rng.uniform(-0.2, 0.2, size=(5000, 2))
    plane = np.c_[xy, np.full(5000, 2.5)]
    up = np.tile([0.0, 0.0, -1.0], (5000, 1))
    t, _ = register_translation(plane + [0.003, 0.0, 0.002], up, plane[::-1].copy(), up, 0.02, 0.8, 100)
    assert t is None


def test_back_shift_places_a_misplaced_back_by_the_side_views():
    from stages.cmesh.fusion import back_shift
    rng = np.random.default_rng(1)

    def part(mask_fn, offset=(0.0, 0.0, 0.0)):
        p, n = ellipsoid_points(30000, rng)
        keep = mask_fn(n)
        return p[keep] + np.asarray(offset), n[keep]

    # camera at the origin looking along +z: the front faces -z; the back was fused 12 mm
    # too near the front (a body too thin), a little off sideways too
    offset = np.array([0.002, -0.003, -0.012])
    front = part(lambda n: n[:, 2] < -0.2)
    back = part(lambda n: n[:, 2] > 0.2, offset)
    sides = [part(lambda n: n[:, 0] > 0.3), part(lambda n: n[:, 0] < -0.3)]
    shift, info = back_shift(front, back, sides, FusionParams())
    assert info["applied"] and len(info["sides"]) == 2
    np.testing.assert_allclose(shift, -offset, atol=1e-3)
    # no side view: nothing moves
    shift, info = back_shift(front, back, [], FusionParams())
    assert not info["applied"] and np.all(shift == 0)
    # an estimate beyond the limit is not applied
    shift, info = back_shift(front, back, sides, FusionParams(side_max_shift_m=0.005))
    assert not info["applied"] and np.all(shift == 0) and np.linalg.norm(info["shift_m"]) > 0.01
    with pytest.raises(ValueError, match="side_min_cos"):
        FusionParams(side_min_cos=2.0)


def test_canonical_order_is_independent_of_the_input_order_and_keeps_the_surface():
    v, f = sphere(res=12)
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(v))
    inv = np.argsort(perm)
    f2 = inv[f][rng.permutation(len(f))]
    f2 = np.roll(f2, 1, axis=1)  # the same winding, another first vertex
    a = canonical_order(v, f)
    b = canonical_order(v[perm], f2)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    # the same triangles, wound the same way: every directed edge of one is an edge of the other
    def edges(vv, ff):
        return {(tuple(vv[i]), tuple(vv[j])) for t in ff for i, j in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
    assert edges(*a) == edges(v, f)


def test_integrate_depths_is_the_same_mesh_every_run():
    """open3d's hash map lists the extracted vertices in a new order each run; the fused
    surface, and so everything downstream, must not depend on it."""
    v, f = sphere()
    rng = np.random.default_rng(0)
    depths = [render_depth(v + rng.normal(0, 0.002, v.shape), f, CAMERA).depth_m for _ in range(3)]
    first = integrate_depths(depths, CAMERA, FusionParams(voxel_m=0.005))
    for _ in range(3):
        again = integrate_depths(depths, CAMERA, FusionParams(voxel_m=0.005))
        assert all(np.array_equal(x, y) for x, y in zip(first, again))
