"""meshops' batched normals and visibility: the same answers as pose by pose, bit for bit."""

import numpy as np
import pytest
import scipy.sparse
import trimesh

from stages.track.meshops import vertex_normals, vertex_normals_batch, visible_vertex_mask, visible_vertex_masks


def two_spheres(rng, k):
    """K poses of one mesh (camera frame, metres): a big sphere 2 m away that stays put and a
    small one in front of it, moved about from pose to pose (over and off the big one)."""
    big = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    small = trimesh.creation.icosphere(subdivisions=2, radius=0.08)
    faces = np.r_[big.faces, small.faces + len(big.vertices)]
    poses = []
    for i in range(k):
        at = [rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3), 1.5] if i else [0.0, 0.0, 1.5]
        poses.append(np.r_[big.vertices + [0.0, 0.0, 2.0], small.vertices + at])
    return np.stack(poses), faces, len(big.vertices)


def test_batched_normals_and_visibility_equal_the_single_pose_ones():
    rng = np.random.default_rng(0)
    v, f, n_big = two_spheres(rng, 12)
    normals = vertex_normals_batch(v, f)
    single = np.stack([vertex_normals(p, f) for p in v])
    assert np.array_equal(normals, single)
    masks = visible_vertex_masks(v, f, normals)
    assert np.array_equal(masks, np.stack([visible_vertex_mask(p, f, n) for p, n in zip(v, single)]))
    # pose 0 puts the small sphere on the camera's axis, in front of the big one: the big
    # sphere's vertices behind it are hidden, and the ones beside it are not
    big = v[0, :n_big]
    behind = np.abs(big[:, :2]).max(axis=1) < 0.03
    beside = (np.abs(big[:, 0]) > 0.15) & (big[:, 2] < 2.0 - 0.2)
    assert behind.any() and beside.any()
    assert not masks[0, :n_big][behind].any()
    assert masks[0, :n_big][beside].all()
    assert 0 < masks[1:, :n_big].sum() and len({m.tobytes() for m in masks[:, :n_big]}) > 1  # it hid different parts


def test_batched_visibility_with_nothing_or_everything_moving():
    rng = np.random.default_rng(1)
    v, f, _ = two_spheres(rng, 3)
    same = np.repeat(v[:1], 4, axis=0)  # every pose alike: one scene for all
    masks = visible_vertex_masks(same, f, vertex_normals_batch(same, f))
    assert np.array_equal(masks, np.repeat(visible_vertex_mask(v[0], f, vertex_normals(v[0], f))[None], 4, axis=0))
    moved = v + rng.normal(0.0, 0.01, size=(len(v), 1, 3))  # every vertex moves: a scene per pose
    masks = visible_vertex_masks(moved, f, vertex_normals_batch(moved, f))
    assert np.array_equal(masks, np.stack([visible_vertex_mask(p, f, vertex_normals(p, f)) for p in moved]))


def test_batched_visibility_casts_only_the_rays_a_moving_part_can_block():
    """The moving faces are cast against only the rays that can meet them before their
    vertex (image box, depth): the same masks as pose by pose, with the part in front,
    behind, beside and straddling the camera plane."""
    from stages.track.meshops import _rays_that_may_hit

    rng = np.random.default_rng(2)
    v, f, n_big = two_spheres(rng, 6)
    at = np.array([[0.0, 0.0, 1.5], [0.0, 0.0, 2.6], [0.6, 0.0, 2.0], [0.2, 0.1, 1.2], [0.0, 0.0, 0.05],
                   [-0.1, 0.05, 1.9]])
    v = v.copy()
    small = v[:, n_big:] - v[:, n_big:].mean(axis=1, keepdims=True)
    v[:, n_big:] = small + at[:, None]  # pose 4's small sphere straddles z = 0
    normals = vertex_normals_batch(v, f)
    masks = visible_vertex_masks(v, f, normals)
    assert np.array_equal(masks, np.stack([visible_vertex_mask(p, f, n) for p, n in zip(v, normals)]))
    assert masks[1, :n_big].sum() == masks[2, :n_big].sum()  # behind or beside: the big sphere all seen
    assert masks[0, :n_big].sum() < masks[1, :n_big].sum()   # in front: some of it hidden

    dist = np.linalg.norm(v, axis=2)
    direction = (v / dist[..., None]).astype(np.float32)
    ask = np.ones(len(v[0]), bool)
    corners = v[:, n_big:]
    behind = _rays_that_may_hit(corners[1], direction[1], dist[1] - 0.01, ask)
    assert np.all(dist[1, behind] - 0.01 > corners[1][:, 2].min() - 1e-5)  # only rays reaching past it
    assert n_big > len(np.setdiff1d(behind, np.arange(n_big, len(ask))))  # most of the big sphere skipped
    front = _rays_that_may_hit(corners[0], direction[0], dist[0] - 0.01, ask)
    uv = direction[0, front, :2] / direction[0, front, 2:]
    box = corners[0][:, :2] / corners[0][:, 2:]
    assert np.all((uv >= box.min(0) - 1e-4) & (uv <= box.max(0) + 1e-4))  # only rays through its image box
    assert 0 < len(front) < len(ask)
    assert np.array_equal(_rays_that_may_hit(corners[4], direction[4], dist[4] - 0.01, ask), np.arange(len(ask)))


def test_vertex_normals_of_a_sphere_point_outwards_and_a_lone_vertex_at_the_camera():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    centre = np.array([0.1, -0.05, 2.0])
    v = np.r_[np.asarray(m.vertices) + centre, [[0.3, 0.4, 1.2]]]  # the last vertex is in no face
    n = vertex_normals(v, m.faces)
    radial = (v[:-1] - centre) / np.linalg.norm(v[:-1] - centre, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.einsum("ij,ij->i", n[:-1], radial).min() > 0.99
    np.testing.assert_allclose(n[-1], -v[-1] / np.linalg.norm(v[-1]))
    toward = vertex_normals(v, m.faces, toward_camera=True)
    assert np.all(np.einsum("ij,ij->i", toward, v) <= 0)  # each faces the camera at the origin
    np.testing.assert_array_equal(np.abs(toward), np.abs(n))


def test_normals_through_the_incidence_are_the_same_to_the_bit():
    """A fixed connectivity's incidence (stages.incidence) sums each vertex's faces in the
    order bincount does: the same normals from meshops, refine and the body model's own."""
    from stages.body.model import BodyModel
    from stages.body.toy import make_toy_model
    from stages.incidence import face_incidence
    from stages.track import refine

    rng = np.random.default_rng(1)
    v, f, _ = two_spheres(rng, 3)
    inc = face_incidence(f, v.shape[1])
    assert inc.shape == (v.shape[1], len(f)) and inc.nnz == 3 * len(f)
    assert np.array_equal(vertex_normals_batch(v, f, incidence=inc), vertex_normals_batch(v, f))
    assert np.array_equal(vertex_normals(v[1], f, incidence=inc), vertex_normals(v[1], f))
    assert np.array_equal(refine.vertex_normals(v[2], f, inc), refine.vertex_normals(v[2], f))
    toy = BodyModel.from_arrays(make_toy_model())
    posed = toy.forward(rng.normal(size=72) * 0.3, np.zeros(10), np.array([0.0, 0.0, 2.0])).vertices[0]
    assert toy.face_incidence is toy.face_incidence  # made once per model
    assert np.array_equal(vertex_normals(posed, toy.faces, incidence=toy.face_incidence),
                          vertex_normals(posed, toy.faces))
    with pytest.raises(ValueError, match="incidence must be"):  # another mesh's
        vertex_normals(posed, toy.faces, incidence=inc)
    # the sums are the incidence's: one without the first face changes its corners' normals
    # (and only theirs), so a path that ignored it would fail here
    cut = (inc @ scipy.sparse.diags(np.r_[0.0, np.ones(len(f) - 1)])).tocsr()
    cut.sort_indices()  # each row's faces ascending, as face_incidence makes them
    corners = np.unique(f[0])
    for got, full in ((vertex_normals(v[1], f, incidence=cut), vertex_normals(v[1], f)),
                      (refine.vertex_normals(v[2], f, cut), refine.vertex_normals(v[2], f))):
        changed = np.flatnonzero(np.any(got != full, axis=1))
        assert set(changed) <= set(corners) and len(changed) > 0


def test_row_norms_are_numpys_to_the_bit_and_lone_vertices_face_the_camera_in_every_pose():
    """row_norms is np.linalg.norm over the last axis, bit for bit; in a batch, a vertex in
    no face (or only in degenerate faces) gets the unit vector toward the camera in each pose,
    and one at the camera centre gets (0, 0, -1)."""
    from stages.track.meshops import face_normals, row_norms

    rng = np.random.default_rng(3)
    for shape in [(7, 3), (4, 50, 3), (0, 3), (5, 2)]:
        x = rng.normal(size=shape) * 10.0 ** rng.uniform(-8, 3, size=shape)
        assert np.array_equal(row_norms(x), np.linalg.norm(x, axis=-1))
    v, f, _ = two_spheres(rng, 3)
    n = v.shape[1]
    lone = rng.normal(size=(3, 2, 3)) + [0.0, 0.0, 2.0]
    lone[1, 0] = 0.0  # pose 1's first lone vertex at the camera centre
    vv = np.concatenate([v, lone], axis=1)
    ff = np.r_[f, [[n + 1, n + 1, 0]]]  # a degenerate face on the second lone vertex
    normals = vertex_normals_batch(vv, ff)
    assert np.array_equal(normals[:, :n], vertex_normals_batch(v, f))
    want = -lone / np.linalg.norm(lone, axis=2, keepdims=True).clip(1e-300)
    want[1, 0] = [0.0, 0.0, -1.0]
    np.testing.assert_allclose(normals[:, n:], want, atol=1e-15)
    assert np.array_equal(normals, np.stack([vertex_normals(p, ff) for p in vv]))
    fn, area = face_normals(v[0], f)
    cross = np.cross(v[0, f[:, 1]] - v[0, f[:, 0]], v[0, f[:, 2]] - v[0, f[:, 0]])
    assert np.array_equal(area, 0.5 * np.linalg.norm(cross, axis=1))
    assert np.array_equal(fn, cross / np.linalg.norm(cross, axis=1, keepdims=True))


def test_face_cross_is_twice_the_area_along_the_right_hand_normal_in_every_pose():
    """stages.incidence.face_cross: a known triangle's (its area doubled, along +z for
    counter-clockwise corners seen from +z, reversed when the order is), zero for a
    degenerate face, and each pose of a batch the same as alone; the normals that start
    from it (meshops', refine's, the clothing's) keep its direction."""
    from stages.incidence import face_cross, face_incidence
    from stages.seq.clothing import vertex_normals as clothing_normals
    from stages.track import refine

    v = np.array([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0], [0.0, 0.2, 2.0], [0.1, 0.1, 2.0]])
    f = np.array([[0, 1, 2], [0, 2, 1], [3, 3, 0]])
    np.testing.assert_allclose(face_cross(v, f), [[0, 0, 0.06], [0, 0, -0.06], [0, 0, 0]], atol=1e-15)
    rng = np.random.default_rng(4)
    vs, fs, _ = two_spheres(rng, 3)
    batch = face_cross(vs, fs)
    assert batch.shape == (3, len(fs), 3)
    assert all(np.array_equal(batch[k], face_cross(vs[k], fs)) for k in range(3))
    inc = face_incidence(fs, vs.shape[1])
    unit = vertex_normals_batch(vs, fs)
    for got in (clothing_normals(vs, fs, inc), np.stack([refine.vertex_normals(p, fs) for p in vs])):
        got = got / np.linalg.norm(got, axis=-1, keepdims=True)
        np.testing.assert_allclose(got, unit, atol=1e-12)


def test_closed_outward_tells_a_closed_outward_surface_from_open_inverted_and_torn_ones():
    from stages.incidence import closed_outward

    m = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    v, f = np.asarray(m.vertices) + [0.0, 0.0, 2.0], np.asarray(m.faces)
    assert closed_outward(v, f)
    assert not closed_outward(v, f[:, ::-1])  # closed and consistent, turned inward
    assert not closed_outward(v, f[1:])  # a hole
    one_flipped = f.copy()
    one_flipped[5] = one_flipped[5, ::-1]
    assert not closed_outward(v, one_flipped)  # inconsistent winding
    assert not closed_outward(v, np.r_[f, f[:1]])  # a face twice
    assert not closed_outward(v, np.zeros((0, 3), np.int64))


def test_culled_visibility_of_closed_meshes_is_the_full_casts_and_open_meshes_are_cast_whole():
    """``closed``: only the camera-facing faces go into the scene. On closed outward meshes
    (two spheres, one in front of the other, in several poses, pose by pose and batched)
    the masks are those of the whole mesh; on an open one the default casts every face,
    and a back face that hides a vertex still hides it."""
    from stages.track.meshops import camera_facing_faces

    rng = np.random.default_rng(3)
    v, f, n_big = two_spheres(rng, 8)
    normals = vertex_normals_batch(v, f)
    whole = visible_vertex_masks(v, f, normals)
    assert np.array_equal(visible_vertex_masks(v, f, normals, closed=True), whole)
    assert np.array_equal(np.stack([visible_vertex_mask(p, f, n, closed=True) for p, n in zip(v, normals)]), whole)
    assert not whole[0, :n_big].all()  # pose 0 hides part of the big sphere: the culled scene must hide it too
    facing = camera_facing_faces(v[0], f)
    assert 0.3 < facing.mean() < 0.7  # about half the faces cast

    # an open mesh: a square 1 m away whose front faces away from the camera, before a point
    # 2 m away on the axis; cast whole, the square hides the point
    quad = np.array([[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0]])
    pts = np.r_[quad, [[0.0, 0.0, 2.0], [0.0, 0.0, 1.9], [0.1, 0.0, 1.9]]]
    away = np.array([[0, 1, 2], [0, 2, 3]])  # right-hand normal +z: away from the camera
    tri = np.array([[4, 5, 6]])
    faces = np.r_[away, tri]
    assert not camera_facing_faces(pts, away).any()
    assert camera_facing_faces(pts, away[:, ::-1]).all()
    n = np.tile([0.0, 0.0, -1.0], (len(pts), 1))
    assert not visible_vertex_mask(pts, faces, n)[4]  # hidden by the back face
    assert visible_vertex_mask(pts, faces, n, closed=True)[4]  # what culling an open mesh would get wrong


def test_the_body_models_surface_is_closed_and_its_visibility_is_culled_without_change(default_model_arrays):
    from stages.body.model import BodyModel
    from stages.track.bodyfit import posed_mesh, visible_ids

    default_body = BodyModel.from_arrays(default_model_arrays)
    assert default_body.closed_surface
    rng = np.random.default_rng(4)
    for _ in range(6):
        pose = rng.normal(0.0, 0.15, 72)
        pose[:3] = [0.0, rng.uniform(-np.pi, np.pi), 0.0]
        body, _ = posed_mesh(default_body, pose, np.zeros(10), np.array([0.0, 0.2, 2.4]))
        seen = visible_ids(body, closed=True)
        assert np.array_equal(seen, visible_ids(body))
        assert 0.3 < len(seen) / default_body.n_verts < 0.7
