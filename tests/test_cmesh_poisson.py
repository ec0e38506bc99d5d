import numpy as np
import pytest

from stages.cmesh.poisson import (PoissonParams, assemble_points, clean_closed, consensus_surface, decimate_closed,
                                  is_closed_manifold, largest_component, lost_parts, vertex_normals)
from stages.o3d import o3d

CENTRE = np.array([0.0, 0.0, 2.0])
AXES = np.array([0.25, 0.6, 0.15])  # an upright ellipsoid "body", metres


def ellipsoid(scale=1.0, res=40):
    s = o3d.geometry.TriangleMesh.create_sphere(1.0, res)
    u = np.asarray(s.vertices)
    v = u * AXES * scale + CENTRE
    n = u / (AXES * scale)
    return v, np.asarray(s.triangles), n / np.linalg.norm(n, axis=1, keepdims=True)


def test_is_closed_manifold_detects_holes_parts_and_flips():
    v, f, _ = ellipsoid(res=10)
    assert is_closed_manifold(v, f)
    assert not is_closed_manifold(v, f[1:])                         # a hole
    two_f = np.concatenate([f, f + len(v)])
    assert not is_closed_manifold(np.concatenate([v, v + 1.0]), two_f)  # two components
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not is_closed_manifold(v, flipped)                       # inconsistent winding
    lv, lf = largest_component(np.concatenate([v, v[:3] + 5.0]), np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]]))
    assert len(lv) == len(v) and is_closed_manifold(lv, lf)


def test_clean_closed_repairs_holes_flips_and_debris():
    v, f, _ = ellipsoid(res=20)
    broken = f[3:].copy()                       # a hole of three faces
    broken[10] = broken[10, ::-1]               # a face wound against its neighbours
    debris_v = np.concatenate([v, v[:3] + 2.0])
    debris_f = np.concatenate([broken, [[len(v), len(v) + 1, len(v) + 2]]])
    cv, cf = clean_closed(debris_v, debris_f)
    assert is_closed_manifold(cv, cf)
    assert len(cv) == len(v)


def test_vertex_normals_point_outwards_for_either_winding():
    v, f, n = ellipsoid(res=10)
    for faces in (f, f[:, ::-1]):
        assert np.mean(np.einsum("ij,ij->i", vertex_normals(v, faces), n) > 0) == 1.0


def test_assemble_points_fills_uncovered_body_and_takes_extremities_from_it():
    body_v, body_f, body_n = ellipsoid(0.9, res=20)
    cloth_v, _, cloth_n = ellipsoid(1.0, res=40)
    front = cloth_v[:, 2] < CENTRE[2] - 0.03
    extremity = body_v[:, 1] > 0.45                  # say the bottom is a "foot"
    P, N = assemble_points([(cloth_v[front], cloth_n[front])], body_v, body_n, extremity, 0.03)
    from pykdtree.kdtree import KDTree
    d, _ = KDTree(P).query(body_v)
    assert d[extremity].max() == 0.0                 # every foot vertex comes from the body
    back_body = (body_v[:, 2] > CENTRE[2] + 0.05)
    assert d[back_body].max() == 0.0                 # what the front does not cover is filled
    _, nearest_body = KDTree(body_v).query(P)
    assert not np.any(extremity[nearest_body] & ~np.isin(P, body_v).all(axis=1))  # no cloth point on the foot
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0)


def test_consensus_surface_is_one_closed_manifold_near_the_clothes():
    """Issue 6: the consensus mesh is one closed 2-manifold component."""
    body_v, body_f, _ = ellipsoid(0.92, res=20)
    cloth_v, _, cloth_n = ellipsoid(1.0, res=60)
    front = cloth_v[:, 2] < CENTRE[2] - 0.04
    back = cloth_v[:, 2] > CENTRE[2] + 0.04
    extremity = np.zeros(len(body_v), bool)
    params = PoissonParams(depth=6, target_vertices=1500)
    v, f = consensus_surface([(cloth_v[front], cloth_n[front]), (cloth_v[back], cloth_n[back])],
                             body_v, body_f, extremity, params)
    assert is_closed_manifold(v, f)
    assert 1000 < len(v) <= 1500
    r = np.linalg.norm((v - CENTRE) / AXES, axis=1)   # 1 on the clothes' ellipsoid
    front_part = v[:, 2] < CENTRE[2] - 0.06
    assert np.median(np.abs(r[front_part] - 1.0)) < 0.03
    from stages.o3d import o3d as _o3d
    m = _o3d.geometry.TriangleMesh(_o3d.utility.Vector3dVector(v), _o3d.utility.Vector3iVector(f))
    assert m.get_volume() > 0                        # wound outwards


def test_decimate_keeps_closed_and_params_validate():
    v, f, _ = ellipsoid(res=40)
    v2, f2 = decimate_closed(v, f, 500)
    assert len(v2) <= 500 and is_closed_manifold(v2, f2)
    v3, f3 = decimate_closed(v, f, 0)
    assert len(v3) == len(v)
    with pytest.raises(ValueError, match="depth"):
        PoissonParams(depth=20)


def test_clean_closed_cuts_a_non_manifold_fin_the_same_way_in_any_face_order():
    """Edges of four faces (marching cubes' ambiguous cells) are cut out and closed, and the
    result does not depend on the order of the faces (pymeshlab's repair alone did)."""
    v, f, _ = ellipsoid(res=20)
    u = (v - CENTRE) / AXES
    a, b = f[np.argmin(np.abs(u[f, 2]).max(axis=1)), :2]  # an edge on the equator, away from the poles' fans
    tip = len(v)
    fin_v = np.concatenate([v, [0.5 * (v[a] + v[b]) + np.array([0.0, 0.0, -0.05])]])
    fin_f = np.concatenate([f, [[a, b, tip], [b, a, tip]]])  # a flap on edge (a, b): four faces there
    assert not is_closed_manifold(fin_v, fin_f)
    results = []
    for seed in range(4):
        order = np.random.default_rng(seed).permutation(len(fin_f))
        cv, cf = clean_closed(fin_v, fin_f[order])
        assert is_closed_manifold(cv, cf)
        assert len(v) - 30 <= len(cv) <= len(v)  # a local repair: the fin and its two rings at most
        results.append(np.sort(cv.round(9), axis=0))
    assert all(np.array_equal(r, results[0]) for r in results[1:])


def test_lost_parts_names_the_parts_the_surface_left_out():
    v, f, _ = ellipsoid(res=20)
    parts = (v[:, 1] > CENTRE[1]).astype(np.int64) * 2  # parts 0 and 2 (1 has no vertex)
    assert lost_parts(v, parts, v, 0.01, 0.2).tolist() == []
    upper = v[v[:, 1] <= CENTRE[1]]
    assert lost_parts(v, parts, upper, 0.01, 0.2).tolist() == [2]
    # a part is kept when enough of it is near: here the surface is 3 cm off, inside the radius
    assert lost_parts(v, parts, v + [0.0, 0.0, 0.03], 0.05, 0.2).tolist() == []


@pytest.mark.parametrize("needed, levels, ok", [(1, 0, False), (1, 2, True), (0, 1, False), (0, 2, True)])
def test_a_lost_part_is_retaken_from_the_body_up_the_kinematic_tree(monkeypatch, caplog, needed, levels, ok):
    """Parts 0, 1, 2 stacked along y (parents -1, 0, 1). A stand-in for a Poisson surface
    that leaves the top part an island of its own (as a hand whose fused forearm was tracked
    off the body's): the real surface, cut apart at the top part's boundary, unless the
    points of part ``needed`` come from the body. The guard loses part 2; each retry takes
    the lost parts and one more level of their ancestors from the body, so part 1 is taken
    at the first retry and part 0 at the second."""
    from stages.cmesh import poisson

    body, f, n = ellipsoid(res=30)
    surf_v, _, surf_n = ellipsoid(scale=1.03, res=30)  # the "clothes", 5-18 mm out
    y = body[:, 1] - CENTRE[1]
    parts = np.digitize(y, [-0.2, 0.2])  # 0 below, 1 between, 2 above
    parents = np.array([-1, 0, 1])
    real = poisson.screened_poisson

    def island(points, normals, depth, backend="open3d"):
        v, faces = real(points, normals, depth, backend)
        if np.isclose(points[:, None, :], body[parts == needed][None, :, :]).all(axis=2).any():
            return v, faces  # the body's own points over part `needed`: the surface holds together
        band = np.abs(v[:, 1] - CENTRE[1] - 0.2) < 0.03
        return v, faces[~band[faces].any(axis=1)]

    monkeypatch.setattr(poisson, "screened_poisson", island)
    params = PoissonParams(depth=7, target_vertices=2000, retake_levels=levels)
    args = ([(surf_v, surf_n)], body, f, np.zeros(len(body), bool), params)
    kw = dict(body_parts=parts, parents=parents, part_names=["low", "mid", "top"])
    if not ok:
        with pytest.raises(poisson.LostPartsError, match=r"does not cover body parts \[2\] \(top\)") as err:
            consensus_surface(*args, **kw)
        assert err.value.parts == [2]
        return
    with caplog.at_level("WARNING", logger="stages.cmesh.poisson"):
        v, faces = consensus_surface(*args, **kw)
    assert is_closed_manifold(v, faces)
    assert lost_parts(body, parts, v, params.part_radius_m, params.part_min_share).tolist() == []
    assert np.ptp(v[:, 1]) > 0.9 * np.ptp(body[:, 1])  # the top is there
    taken = "mid, top" if needed == 1 else "low, mid, top"
    assert f"{taken} come from the (displaced) body" in caplog.text
