"""The consensus-mesh stages chained on a clothed toy body seen by a depth camera."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from runner.types import Mesh
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.cmesh import arap, fusion, poisson, retrieve
from stages.cmesh.arap import surface_distance
from stages.cmesh.poisson import is_closed_manifold, vertex_normals
from stages.cmesh.skinning import PosedBody
from stages.seq.camera import KINECT_V2
from stages.seq.render import depth_to_mm, render_depth
from stages.track.triangulate import triangulate_depth

R_CAM_FROM_MODEL = Rotation.from_rotvec([np.pi, 0.0, 0.0])
CLOTH_M = 0.015  # the "clothes": the body surface pushed out by 1.5 cm
TRANS = np.array([0.0, 0.1, 2.5])


def clothed(model, pose, betas, trans, bare=None):
    """The body pushed out by CLOTH_M, except at the ``bare`` (N,) bool vertices."""
    v = model.forward(pose, betas, trans).vertices[0]
    off = CLOTH_M if bare is None else np.where(bare, 0.0, CLOTH_M)[:, None]
    return v + off * vertex_normals(v, model.faces)


def sequence(model, betas, turns_rad, rng, bare=None):
    """Ground-truth states (used as the 'tracked' body) and depth point-cloud meshes."""
    states, clouds = [], []
    for ang in turns_rad:
        pose = np.zeros(72)
        pose[3:] = rng.normal(size=69) * 0.03
        pose[16 * 3 + 2], pose[17 * 3 + 2] = -1.1, 1.1   # arms down, an A pose
        pose[:3] = (Rotation.from_rotvec([0.0, ang, 0.0]) * R_CAM_FROM_MODEL).as_rotvec()
        out = model.forward(pose, betas, TRANS)
        depth = render_depth(clothed(model, pose, betas, TRANS, bare), model.faces, KINECT_V2).depth_m
        v, f, n, _ = triangulate_depth(depth_to_mm(depth), KINECT_V2.to_json())
        states.append({"pose": pose, "betas": betas, "trans": TRANS, "joints": out.joints[0],
                       "flagged": np.array(False)})
        clouds.append(Mesh(v, f, vertex_normals=n))
    return states, clouds


def build(arrays, states, clouds, kind, **poisson_params):
    meta = {"s": {"kind": kind, "camera": KINECT_V2.to_json(), "subject": "toy"}}
    r = retrieve.run(retrieve.RetrieveParams(n_frames=3), state={"s": states}, meta=meta)
    fu = fusion.run(fusion.FusionParams(), cloud={"s": clouds}, state={"s": states}, meta=meta,
                    model=arrays, canon=r["canon"], selection=r["selection"])
    params = poisson.PoissonParams(**({"depth": 7, "target_vertices": 3000} | poisson_params))
    cm = poisson.run(params, front=fu["front"], back=fu["back"], model=arrays, canon=r["canon"])["cmesh"]
    return r, fu, cm


def distances_to(points, vertices, faces):
    return surface_distance(points, PosedBody(vertices, np.zeros((len(vertices), 3, 3)), faces))


@pytest.fixture(scope="module")
def toy():
    arrays = make_toy_model(n_around=10, n_rings=5)
    return arrays, BodyModel.from_arrays(arrays), np.random.default_rng(0).normal(size=10) * 0.3


def test_turntable_consensus_mesh_is_closed_and_fits_the_clothes(toy):
    arrays, model, betas = toy
    rng = np.random.default_rng(1)
    states, clouds = sequence(model, betas, np.linspace(0, 2 * np.pi, 12, endpoint=False), rng)
    r, fu, cm = build(arrays, states, clouds, "turntable")
    assert [f for _, f in r["selection"]["back"]][0] == 6
    assert fu["back"] is not None
    assert is_closed_manifold(cm.vertices, cm.faces)
    # the side views (frames 3 and 9, a quarter turn each way) check the back's placement (with
    # side_align; off by default: the paper's fusion); with the true states and rigid clothes it
    # was already right: the estimate stays within half a TSDF voxel
    assert not fu["alignment"]["applied"] and fu["alignment"]["sides"] == []
    meta = {"s": {"kind": "turntable", "camera": KINECT_V2.to_json(), "subject": "toy"}}
    al = fusion.run(fusion.FusionParams(side_align=True), cloud={"s": clouds}, state={"s": states}, meta=meta,
                    model=arrays, canon=r["canon"], selection=r["selection"])["alignment"]
    assert sorted(side[0][1] for side in al["side_frames"]) == [3, 9] and len(al["sides"]) == 2
    assert np.linalg.norm(al["shift_m"]) < 0.5 * fusion.FusionParams().voxel_m, al
    c = r["canon"]
    gt = clothed(model, c["front_pose"], c["betas"], c["trans"])
    body = model.forward(c["front_pose"], c["betas"], c["trans"]).vertices[0]
    d_cmesh = np.median(distances_to(cm.vertices, gt, model.faces))
    d_body = np.median(distances_to(body, gt, model.faces))
    assert d_cmesh < 0.5 * d_body  # the consensus mesh is nearer the clothes than the body model
    # reposed to another frame, it stays near that frame's clothes
    t = 4
    posed = arap.run(arap.ArapParams(), cmesh=cm, canon=c, state=states[t], model=arrays)["cmesh_posed"]
    gt_t = clothed(model, states[t]["pose"], betas, TRANS)
    assert np.median(distances_to(posed.vertices, gt_t, model.faces)) < 0.5 * CLOTH_M
    np.testing.assert_array_equal(posed.faces, cm.faces)


def test_motion_only_subject_still_gets_a_consensus_mesh(toy):
    """Issue 6: a subject with only a motion sequence still gets a consensus mesh."""
    arrays, model, betas = toy
    rng = np.random.default_rng(2)
    states, clouds = sequence(model, betas, np.deg2rad([0, 10, -10, 20, -20, 5]), rng)
    r, fu, cm = build(arrays, states, clouds, "motion")
    assert r["selection"]["source"] == "motion" and r["selection"]["back"] == []
    assert fu["back"] is None
    assert is_closed_manifold(cm.vertices, cm.faces)
    c = r["canon"]
    gt = clothed(model, c["front_pose"], c["betas"], c["trans"])
    front = cm.vertices[:, 2] < TRANS[2] - 0.05   # the side the camera saw
    assert np.median(distances_to(cm.vertices[front], gt, model.faces)) < 0.5 * CLOTH_M


def test_consensus_mesh_in_the_body_topology_beats_the_body_on_the_figures(default_model_arrays):
    """Issue 6 on the default body model (closed): the consensus mesh takes the body's topology,
    is one closed 2-manifold, and is nearer a clothed turntable's surface than the body, also
    reposed to another pose (outputs.md figures, ground-truth states)."""
    from stages.evaluate.evaluate import evaluate_gt

    arrays = default_model_arrays
    model = BodyModel.from_arrays(arrays)
    rng = np.random.default_rng(3)
    betas = np.zeros(10)
    bare = poisson.extremity_mask(model.weights, [model.joint_names.index(j) for j in poisson.EXTREMITY_JOINTS],
                                  0.5)                                  # hands and feet: no clothes
    states, clouds = sequence(model, betas, np.linspace(0, 2 * np.pi, 12, endpoint=False), rng, bare)
    r, fu, cm = build(arrays, states, clouds, "turntable", topology="body")
    assert fu["back"] is not None
    np.testing.assert_array_equal(cm.faces, model.faces)
    assert is_closed_manifold(cm.vertices, cm.faces)
    c = r["canon"]
    gt = clothed(model, c["front_pose"], c["betas"], c["trans"], bare)
    err = np.linalg.norm(cm.vertices - gt, axis=1)   # vertex i over body vertex i: a direct comparison
    assert np.median(err[~bare]) < 0.25 * CLOTH_M and np.median(err[bare]) == 0.0
    # reposed to two other frames (snap_m=0: keep every offset; these clothes are 1.5 cm everywhere)
    frames = [2, 7]
    posed = [arap.run(arap.ArapParams(snap_m=0.0), cmesh=cm, canon=c, state=states[t], model=arrays)
             ["cmesh_posed"].vertices for t in frames]
    body = [model.forward(states[t]["pose"], betas, TRANS).vertices[0] for t in frames]
    truth = [clothed(model, states[t]["pose"], betas, TRANS, bare) for t in frames]
    m = evaluate_gt(body, posed, truth)
    red = m["reduction_pct"]
    assert red["50"] > 50 and red["75"] > 50 and red["95"] > 15, red


def test_surface_step_puts_the_posed_mesh_back_on_the_frames_depth(toy):
    """A tracked body 1 cm off in depth carries the reposed consensus mesh 1 cm off; the
    surface step moves its camera-facing side back onto the frame's clothes and leaves the
    far side of every frame (seen in none of them) where ARAP put it."""
    from stages.cmesh import surface
    from stages.track.meshops import vertex_normals as unit_normals

    arrays, model, betas = toy
    rng = np.random.default_rng(4)
    states, clouds = sequence(model, betas, np.linspace(0, 2 * np.pi, 12, endpoint=False), rng)
    r, fu, cm = build(arrays, states, clouds, "turntable")
    frames = [0, 1, 11]  # facing the camera, give or take 30 degrees
    off = [dict(states[t], trans=TRANS + [0.0, 0.0, 0.01]) for t in frames]  # tracked 1 cm too far
    posed = [arap.run(arap.ArapParams(), cmesh=cm, canon=r["canon"], state=s, model=arrays)["cmesh_posed"]
             for s in off]
    fitted = surface.run(surface.SurfaceParams(), cmesh_posed=posed, cloud=[clouds[t] for t in frames])["cmesh_posed"]
    far = np.all([np.einsum("ij,ij->i", unit_normals(p.vertices, p.faces), p.vertices) > 0 for p in posed], axis=0)
    assert far.sum() > 0.2 * len(far)
    for t, p, f in zip(frames, posed, fitted):
        np.testing.assert_array_equal(f.faces, p.faces)
        gt_t = clothed(model, states[t]["pose"], betas, TRANS)
        n = unit_normals(p.vertices, p.faces)
        facing = np.einsum("ij,ij->i", n, p.vertices) < -0.5 * np.linalg.norm(p.vertices, axis=1)  # squarely seen
        before = np.median(distances_to(p.vertices[facing], gt_t, model.faces))
        after = np.median(distances_to(f.vertices[facing], gt_t, model.faces))
        assert before > 0.006 and after < 0.3 * before, (t, before, after)
        np.testing.assert_allclose(f.vertices[far], p.vertices[far], atol=1e-9)


def test_consensus_mesh_beats_the_body_against_ground_truth_with_its_own_vertices(default_model_arrays):
    """Issue 6's figures with the default (the Poisson surface's own vertices) against a
    clothed truth remeshed with vertices of its own, as real ground truth has them (the
    synthesis tools' default, stages/seq/remesh.py): every figure better than the body's,
    H50 by more than 20 %, reposed to other poses (ground-truth states). (The body's topology
    scores H75 / H95 24 / 13 % here against the default's 54 / 27 %.)"""
    from stages.evaluate.evaluate import evaluate_gt
    from stages.seq.remesh import isotropic_map

    arrays = default_model_arrays
    model = BodyModel.from_arrays(arrays)
    rng = np.random.default_rng(3)
    betas = np.zeros(10)
    bare = poisson.extremity_mask(model.weights, [model.joint_names.index(j) for j in poisson.EXTREMITY_JOINTS],
                                  0.5)
    states, clouds = sequence(model, betas, np.linspace(0, 2 * np.pi, 12, endpoint=False), rng, bare)
    r, fu, cm = build(arrays, states, clouds, "turntable", target_vertices=8000)
    assert is_closed_manifold(cm.vertices, cm.faces) and len(cm.vertices) != model.n_verts
    smap = isotropic_map(clothed(model, np.zeros(72), betas, np.zeros(3), bare), model.faces, 0.018)
    frames = [2, 7]
    posed = [arap.run(arap.ArapParams(), cmesh=cm, canon=r["canon"], state=states[t], model=arrays)
             ["cmesh_posed"].vertices for t in frames]
    body = [model.forward(states[t]["pose"], betas, TRANS).vertices[0] for t in frames]
    truth = [smap.carry(clothed(model, states[t]["pose"], betas, TRANS, bare)) for t in frames]
    red = evaluate_gt(body, posed, truth)["reduction_pct"]
    assert red["50"] > 20 and red["75"] > 40 and red["95"] > 20, red


def test_side_frames_with_no_surface_leave_the_back_where_it_is(toy):
    """A side view that fuses to nothing (here its clouds are emptied) is skipped, not fatal;
    with side_align off the alignment does not run at all."""
    arrays, model, betas = toy
    rng = np.random.default_rng(1)
    states, clouds = sequence(model, betas, np.linspace(0, 2 * np.pi, 12, endpoint=False), rng)
    meta = {"s": {"kind": "turntable", "camera": KINECT_V2.to_json(), "subject": "toy"}}
    r = retrieve.run(retrieve.RetrieveParams(n_frames=3), state={"s": states}, meta=meta)
    side_frames = {f for side in r["selection"]["sides"] for _, f in side}
    empty = Mesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
    holed = [empty if t in side_frames else c for t, c in enumerate(clouds)]
    args = dict(cloud={"s": holed}, state={"s": states}, meta=meta, model=arrays, canon=r["canon"],
                selection=r["selection"])
    fu = fusion.run(fusion.FusionParams(side_align=True), **args)
    assert fu["back"] is not None and fu["alignment"]["sides"] == [] and not fu["alignment"]["applied"]
    assert fu["alignment"]["side_frames"]  # it ran, and found no side surface
    off = fusion.run(fusion.FusionParams(side_align=False), **args)
    # the same surface (the fused mesh comes in a canonical order: the same arrays)
    np.testing.assert_array_equal(off["back"].vertices, fu["back"].vertices)
    np.testing.assert_array_equal(off["back"].faces, fu["back"].faces)
    assert off["alignment"] == {"shift_m": [0.0, 0.0, 0.0], "applied": False, "sides": []}


def _upper_half_only(v, f):
    """A cleanup that lost the legs (as a surface split in two once did): the faces above the
    middle of the surface's height (OpenCV y points down), largest piece."""
    v, f = poisson.largest_component(v, f)
    keep = (v[f, 1] < np.median(v[:, 1])).all(axis=1)
    return poisson.largest_component(v, f[keep])


def test_a_cleanup_that_loses_a_body_part_falls_back_to_the_displaced_body(default_model_arrays, monkeypatch,
                                                                           caplog):
    arrays = default_model_arrays
    model = BodyModel.from_arrays(arrays)
    rng = np.random.default_rng(5)
    states, clouds = sequence(model, np.zeros(10), np.linspace(0, 2 * np.pi, 8, endpoint=False), rng)
    monkeypatch.setattr(poisson, "clean_closed", _upper_half_only)
    with caplog.at_level("WARNING", logger="stages.cmesh.poisson"):
        r, _, cm = build(arrays, states, clouds, "turntable")
    assert "does not cover body parts" in caplog.text and "left_knee" in caplog.text  # a lost part, by name
    np.testing.assert_array_equal(cm.faces, model.faces)  # the body model moved onto the fused surfaces
    assert is_closed_manifold(cm.vertices, cm.faces)
    c = r["canon"]
    body = model.forward(c["front_pose"], c["betas"], c["trans"]).vertices[0]
    assert abs(np.ptp(cm.vertices[:, 1]) - np.ptp(body[:, 1])) < 0.03


def test_a_lost_body_part_is_an_error_when_the_body_is_not_closed(toy, monkeypatch):
    arrays, model, betas = toy
    states, clouds = sequence(model, betas, np.deg2rad([0, 180, 90, 270]), np.random.default_rng(6))
    monkeypatch.setattr(poisson, "clean_closed", _upper_half_only)
    with pytest.raises(poisson.LostPartsError, match="does not cover body parts"):
        build(arrays, states, clouds, "turntable")
