"""The dressed ground truth: away from the body (over 1 cm on the torso), never far (under 10 cm)."""

from __future__ import annotations

import numpy as np
import pytest

from stages.body.model import BodyModel
from stages.body.names import JOINT_INDEX
from stages.body.toy import make_toy_model
from stages.o3d import o3d
from stages.seq.clothing import ClothingParams, animate, dress_rest
from stages.seq.motion import procedural

TORSO = [JOINT_INDEX[j] for j in ("spine1", "spine2", "spine3")]


@pytest.fixture(scope="module")
def body():
    bm = BodyModel.from_arrays(make_toy_model(n_around=12, n_rings=6))
    J = bm.rest_joints(np.zeros(10))[0]
    motion = procedural("demo", 12, J)
    out = bm.forward(motion.pose)
    return bm, J, out


def _surface_distance(v_body: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v_body.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


@pytest.mark.parametrize("garment", ["shirt_trousers", "dress"])
def test_clothed_surface_is_off_the_body_but_close(body, garment):
    bm, J, out = body
    params = ClothingParams(garment=garment, seed=3)
    g = dress_rest(bm.forward(np.zeros(72)).vertices[0], bm.faces, bm.weights, J, params)
    cloth = animate(g, out.T_world_from_rest, params, out.vertices)
    torso = np.isin(bm.weights.argmax(1), TORSO)
    assert torso.sum() > 50
    for t in range(0, len(cloth), 3):
        d = _surface_distance(out.vertices[t], bm.faces, cloth[t])
        assert d[torso].mean() > 0.01, (t, d[torso].mean())
        assert d.max() < 0.10, (t, d.max())


def test_garment_does_not_follow_the_body_exactly(body):
    bm, J, out = body
    params = ClothingParams(garment="shirt_trousers", seed=1)
    g = dress_rest(bm.forward(np.zeros(72)).vertices[0], bm.faces, bm.weights, J, params)
    cloth = animate(g, out.T_world_from_rest, params)
    # Offset of each vertex in its own bone's frame changes over time: cloth slides and lags.
    bone = bm.weights.argmax(1)
    T = out.T_world_from_rest
    Tb = T[:, bone]
    R, tr = Tb[..., :3, :3], Tb[..., :3, 3]
    local = np.einsum("tnba,tnb->tna", R, cloth - tr)  # back to the rest frame of the vertex's bone
    spread = local.std(axis=0).max(axis=1)
    covered = g.covered > 0.9
    assert np.median(spread[covered]) > 0.002
    assert np.median(spread[g.covered == 0]) < 1e-6  # uncovered skin (head, hands) is the body


def test_no_garment_is_the_body(body):
    bm, J, out = body
    params = ClothingParams(garment="none")
    g = dress_rest(bm.forward(np.zeros(72)).vertices[0], bm.faces, bm.weights, J, params)
    np.testing.assert_allclose(animate(g, out.T_world_from_rest, params), out.vertices, atol=1e-9)


def test_unknown_garment_refused():
    with pytest.raises(ValueError, match="garment must be one of .* got 'toga'"):
        ClothingParams(garment="toga")


def test_garment_stays_outside_and_tethered_to_its_body_vertex(body):
    from stages.seq.clothing import vertex_normals

    bm, J, out = body
    params = ClothingParams(garment="dress", max_offset_m=0.05, seed=2)
    g = dress_rest(bm.forward(np.zeros(72)).vertices[0], bm.faces, bm.weights, J, params)
    cloth = animate(g, out.T_world_from_rest, params, out.vertices)
    off = cloth - out.vertices
    assert np.linalg.norm(off, axis=-1).max() <= 0.05 + 1e-9
    along = (off * vertex_normals(out.vertices, bm.faces)).sum(-1)
    covered = g.covered == 1.0
    assert along[:, covered].min() > 0  # never inside its own body vertex (tether only shortens)
    assert np.percentile(along[:, covered], 5) > params.min_gap_m - 1e-9
