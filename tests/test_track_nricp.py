"""nricp: known deformations, the normal and visibility rules, landmarks, SIHKS matching."""

import numpy as np
import pytest
import scipy.sparse as sp
from pykdtree.kdtree import KDTree

from runner.types import Mesh
from stages.track.meshops import vertex_normals, visible_vertex_mask
from stages.track.nricp import NricpParams, nricp, sihks_landmarks
from stages.track.triangulate import grid_faces


def surface(nu, nv, z0=2.0, shift=(0.0, 0.0)):
    """A bumpy camera-facing height field, 0.6 m x 0.5 m, about z0 metres away."""
    x, y = np.meshgrid(np.linspace(-0.3, 0.3, nu) + shift[0], np.linspace(-0.25, 0.25, nv) + shift[1])
    z = (z0 - 0.08 * np.exp(-((x - 0.1) ** 2 + (y + 0.05) ** 2) / 0.01)
         - 0.06 * np.exp(-((x + 0.12) ** 2 + (y - 0.08) ** 2) / 0.006) + 0.1 * (x**2 + y**2))
    pts = np.stack([x, y, z], -1)
    faces = grid_faces(pts.astype(np.float32), np.ones((nv, nu), bool), 1.0)
    return pts.reshape(-1, 3), faces


def deform(p):
    """A smooth non-rigid motion: 4 degree tilt, 2 cm shift, a 3 cm bend (mostly along the
    surface normal: tangential sliding is what the landmarks are for)."""
    c, s = np.cos(0.07), np.sin(0.07)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    q = (p - [0, 0, 2.0]) @ R.T + [0.005, -0.005, 2.02]
    q[:, 2] += 0.03 * np.sin(4.0 * p[:, 0])
    return q


def surface_distance(pts, target_v, target_f):
    """Distance to the target surface, first order: to the tangent plane at the nearest vertex."""
    n = vertex_normals(target_v, target_f)
    _, j = KDTree(target_v).query(pts)
    return np.abs(np.einsum("ij,ij->i", pts - target_v[j], n[j]))


@pytest.fixture(scope="module")
def pair():
    sv, sf = surface(30, 26)
    tv, tf = surface(75, 64)
    return sv, sf, deform(tv), tf, deform(sv)


def test_recovers_a_known_smooth_deformation(pair):
    sv, sf, tv, tf, gt = pair
    src = Mesh(sv.copy(), sf.copy())
    out, diag = nricp(src, Mesh(tv, tf))
    assert np.array_equal(src.vertices, sv) and np.array_equal(src.faces, sf)  # inputs untouched
    initial = np.linalg.norm(gt - sv, axis=1).mean()
    err = np.linalg.norm(out - gt, axis=1)
    assert np.median(surface_distance(out, tv, tf)) < 0.001
    assert err.mean() < 0.35 * initial, (err.mean(), initial)
    centre = err.reshape(26, 30)[8:18, 8:22]  # away from the borders, where only stiffness acts
    assert centre.mean() < 0.2 * initial, (centre.mean(), initial)
    res = diag["residual_m"]
    assert res[-1] < 0.2 * res[0] and diag["final_residual_m"] <= res[-1] + 1e-4
    assert len(res) == len(diag["n_valid"]) == len(diag["alpha"]) <= 5 * 3


def test_coarse_to_fine_recovers_the_deformation_as_well(pair):
    """coarse_vertices: the schedule on a decimated source, then full-resolution solves at
    the final stiffness (issue 5: 10x faster than trimesh on a 7k-vertex body)."""
    sv, sf, tv, tf, gt = pair
    out, diag = nricp(Mesh(sv, sf), Mesh(tv, tf), params=NricpParams(coarse_vertices=250, fine_iters=2))
    initial = np.linalg.norm(gt - sv, axis=1).mean()
    assert np.median(surface_distance(out, tv, tf)) < 0.001
    assert np.linalg.norm(out - gt, axis=1).mean() < 0.35 * initial
    assert 2 < len(diag["residual_m"]) <= 5 * 3 + 2  # the coarse schedule, then at most 2 full solves
    assert diag["alpha"][-1] == NricpParams().alpha_end


def test_target_border_matches_pull_an_overhang_onto_the_border(pair):
    """A target cropped at x < 0.15 m (a silhouette): the source overhangs it. target_border
    "point" pulls the overhang onto the border vertices, "drop" (Amberg) leaves it to the
    stiffness, "plane" pulls it only along the border's normal."""
    sv, sf, tv, tf, _ = pair
    keep = tv[tf].mean(axis=1)[:, 0] < 0.15
    used, inv = np.unique(tf[keep], return_inverse=True)
    cv, cf = tv[used], inv.reshape(-1, 3)
    overhang = sv[:, 0] > 0.2  # (the crop is 5 cm inside: no target near these)
    over = {}
    for rule in ("point", "plane", "drop"):
        out, diag = nricp(Mesh(sv, sf), Mesh(cv, cf), params=NricpParams(target_border=rule))
        d, _ = KDTree(cv).query(out)
        over[rule] = d[overhang].mean()  # distance of the overhang to the target
        if rule == "drop":
            n_drop = diag["n_valid"][0]
        else:
            n_kept = diag["n_valid"][0]
    assert n_kept > n_drop
    assert over["point"] < 0.7 * over["drop"] and over["point"] < 0.7 * over["plane"], over


def test_weights_per_step_and_relaxed_resolves_converge_as_per_solve(pair):
    """reweight="step" (rules evaluated and the matrix factorised once per stiffness step)
    reaches the per-solve answer; over-relaxing the re-solves (relax 2) gets closer to the
    true deformation in the same number of solves than plain re-solves."""
    sv, sf, tv, tf, gt = pair
    err = {}
    for key, kw in {"iteration": dict(reweight="iteration", relax=1.0), "step": dict(relax=1.0),
                    "relaxed": dict()}.items():
        out, diag = nricp(Mesh(sv, sf), Mesh(tv, tf), params=NricpParams(**kw))
        err[key] = np.linalg.norm(out - gt, axis=1).mean()
        if key != "iteration":  # the weights change only at a step's first solve
            n_valid = diag["n_valid"].reshape(-1, NricpParams().iters_per_step)
            assert (n_valid == n_valid[:, :1]).all()
    assert abs(err["step"] - err["iteration"]) < 0.1 * err["iteration"], err
    assert err["relaxed"] < err["step"], err


def test_flipped_target_normals_give_no_correspondence(pair):
    sv, sf, tv, tf, _ = pair
    out, diag = nricp(Mesh(sv, sf), Mesh(tv, tf[:, ::-1]))  # normals face away from the source's
    assert (diag["n_valid"] == 0).all()
    np.testing.assert_allclose(out, sv, atol=1e-9)
    same, diag2 = nricp(Mesh(sv, sf), Mesh(tv, tf[:, ::-1]), params=NricpParams(max_normal_angle_deg=180))
    assert (diag2["n_valid"] > 0).all()  # the 45-degree rule, not something else, dropped them


def test_occluded_source_points_get_no_correspondence():
    fv, ff = surface(16, 14)
    bv, bf = surface(16, 14, z0=2.4)  # a second layer right behind the first
    sv, sf = np.concatenate([fv, bv]), np.concatenate([ff, bf + len(fv)])
    tv, tf = sv + [0.0, 0.0, 0.02], sf
    out, diag = nricp(Mesh(sv, sf), Mesh(tv, tf), params=NricpParams(max_distance_m=0.05))
    front = np.arange(len(fv))
    back = np.arange(len(fv), len(sv))
    assert np.median(out[front, 2] - sv[front, 2]) > 0.015
    np.testing.assert_allclose(out[back], sv[back], atol=1e-6)  # never visible: never matched
    seen, _ = nricp(Mesh(sv, sf), Mesh(tv, tf), params=NricpParams(max_distance_m=0.05, use_visibility=False))
    assert np.median(seen[back, 2] - sv[back, 2]) > 0.015


def test_visibility_mask_of_a_closed_surface():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.2)
    v = np.asarray(m.vertices) + [0.1, 0.0, 2.0]
    f = np.asarray(m.faces)
    vis = visible_vertex_mask(v, f, vertex_normals(v, f))
    facing = np.einsum("ij,ij->i", v - [0.1, 0.0, 2.0], -v) > 0
    margin = np.abs(np.einsum("ij,ij->i", (v - [0.1, 0, 2.0]) / 0.2, -v / np.linalg.norm(v, axis=1)[:, None])) > 0.1
    assert np.array_equal(vis[margin], facing[margin])


def test_landmarks_pull_the_source_to_their_targets(pair):
    sv, sf, _, _, _ = pair
    # no data term at all (target faces away): one landmark drags the whole patch rigidly
    offset = np.array([0.05, -0.03, 0.04])
    away = Mesh(sv + [0.0, 0.0, 5.0], sf[:, ::-1])
    out, diag = nricp(Mesh(sv, sf), away, landmarks=(np.array([400]), (sv[400] + offset)[None]))
    assert (diag["n_valid"] == 0).all()
    assert np.linalg.norm(out[400] - (sv[400] + offset)) < 0.002
    moved = out - sv
    assert np.linalg.norm(moved - moved.mean(axis=0), axis=1).max() < 0.1 * np.linalg.norm(offset)


def test_landmarks_resolve_a_tangential_shift():
    sv, sf = surface(30, 26)
    tv, tf = surface(75, 64)
    move = np.array([0.06, 0.03, 0.0])  # sliding the bumps sideways: hard for closest points alone
    tv, gt = tv + move, sv + move
    lm = np.arange(0, len(sv), 37)
    plain, _ = nricp(Mesh(sv, sf), Mesh(tv, tf))
    guided, _ = nricp(Mesh(sv, sf), Mesh(tv, tf), landmarks=(lm, gt[lm]))
    e_plain = np.linalg.norm(plain - gt, axis=1).mean()
    e_guided = np.linalg.norm(guided - gt, axis=1).mean()
    assert e_guided < 0.01 and e_guided < 0.5 * e_plain, (e_guided, e_plain)


def test_sihks_landmarks_match_within_the_neighbourhood():
    rng = np.random.default_rng(0)
    src = rng.uniform(-0.5, 0.5, (200, 3))
    desc = rng.normal(size=(200, 19))
    perm = rng.permutation(200)
    dst = src[perm] + rng.normal(0, 0.005, (200, 3))
    dst_desc = desc[perm] + rng.normal(0, 0.01, (200, 19))
    # a decoy with the same descriptor as source point 0, far away: outside the radius
    dst = np.concatenate([dst, src[:1] + [2.0, 0, 0]])
    dst_desc = np.concatenate([dst_desc, desc[:1]])
    si, di = sihks_landmarks(src, desc, dst, dst_desc, radius=0.1)
    assert np.array_equal(si, np.arange(200))
    assert np.array_equal(di, np.argsort(perm))
    valid = np.ones(len(dst), bool)
    valid[np.argsort(perm)[:10]] = False
    si, di = sihks_landmarks(src, desc, dst, dst_desc, radius=0.1, dst_valid=valid)
    assert not np.isin(di, np.argsort(perm)[:10]).any()
    si, di = sihks_landmarks(src + 5.0, desc, dst, dst_desc, radius=0.1)
    assert si.shape == di.shape == (0,)


def test_validation():
    sv, sf = surface(5, 5)
    with pytest.raises(ValueError, match="-1"):
        NricpParams(alpha_start=-1)
    with pytest.raises(ValueError, match="target_border"):
        NricpParams(target_border="keep")
    with pytest.raises(ValueError, match="reweight"):
        NricpParams(reweight="never")
    with pytest.raises(ValueError, match="relax"):
        NricpParams(relax=3.0)
    with pytest.raises(ValueError, match="25"):
        nricp(Mesh(sv, sf), Mesh(sv, sf), landmarks=(np.array([25]), np.zeros((1, 3))))
    with pytest.raises(ValueError, match="faces"):
        nricp(Mesh(sv, np.zeros((0, 3), int)), Mesh(sv, sf))


def test_align_stage_moves_the_previous_cloud_onto_the_current(pair):
    from stages.track.nricp import STAGE, AlignParams, run_align

    sv, sf, tv, tf, gt = pair
    rng = np.random.default_rng(3)
    desc = {"sihks": rng.normal(size=(len(sv), 19)).astype(np.float32), "valid": np.ones(len(sv), bool)}
    sub = Mesh(gt, sf)  # the current frame's subsample: the true positions, same descriptors
    first = run_align(AlignParams(), mesh=Mesh(tv, tf), mesh_sub=sub, sihks=desc, mesh_sub_prev=None, sihks_prev=None)
    assert first == {"aligned": None} and set(STAGE.outputs) == {"aligned"}
    # exact descriptors: landmarks at full weight (the default, 0.1, suits real SIHKS matches)
    out = run_align(AlignParams(landmark_weight=1.0), mesh=Mesh(tv, tf), mesh_sub=sub, sihks=desc,
                    mesh_sub_prev=Mesh(sv, sf), sihks_prev=desc)
    a = out["aligned"]
    assert np.array_equal(a["landmark_src"], a["landmark_dst"]) and len(a["landmark_src"]) > 30
    err = np.linalg.norm(a["vertices"] - gt, axis=1).mean()
    assert a["vertices"].shape == sv.shape and err < 0.2 * np.linalg.norm(gt - sv, axis=1).mean()


def test_full_normal_matrix_on_its_pattern_is_the_upper_triangle_mirrored():
    """The full symmetric matrix the solver multiplies by is the upper triangle plus its
    mirror, and its products are those of the matrix built directly, bit for bit (a vertex
    with no correspondence leaves zeros stored)."""
    from stages.track.meshops import unique_edges
    from stages.track.nricp import _NormalEquations

    rng = np.random.default_rng(5)
    v, f = surface(9, 8)
    vh = np.concatenate([v - v.mean(axis=0), np.ones((len(v), 1))], axis=1)
    system = _NormalEquations(vh, unique_edges(f), gamma=1.0)
    diag_w = rng.uniform(0.0, 2.0, len(v)) * (rng.uniform(size=len(v)) > 0.3)
    upper = system.matrix(0.7, diag_w, 1e-4)
    full = system.symmetric(upper)
    direct = (upper + upper.T - sp.diags(upper.diagonal())).tocsr()
    np.testing.assert_array_equal(full.toarray(), direct.toarray())
    X = rng.normal(size=(4 * len(v), 3))
    np.testing.assert_array_equal(full @ X, (upper + sp.triu(upper, 1, format="csc").T).tocsr() @ X)
    with pytest.raises(ValueError, match="entries"):
        system.symmetric(sp.triu(upper, 1, format="csc"))
