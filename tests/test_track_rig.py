"""The rig stage: the body model's sub-body and IK markers, made once for the chain's steps."""

from pathlib import Path

import numpy as np
import pytest

from runner.spec import load_pipeline
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.registry import REGISTRY
from stages.track.bodyfit import make_sub_body
from stages.track.ik import select_markers
from stages.track.rig import Rig, RigParams, make_rig, rig_for, run

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline.yaml"


@pytest.fixture(scope="module")
def toy():
    return BodyModel.from_arrays(make_toy_model())


def test_the_rig_is_the_sub_body_and_markers_the_chain_would_make(toy):
    p = RigParams(sub_body_vertices=200, markers_per_bone=4)
    arrays = run(p, model=make_toy_model())["rig"]
    rig = Rig.from_arrays(arrays)
    sub = make_sub_body(toy, 200)
    assert np.array_equal(rig.sub.ids, sub.ids) and np.array_equal(rig.sub.faces, sub.faces)
    assert np.array_equal(rig.markers, select_markers(toy, 4))
    assert rig.params == p and rig.n_verts == toy.n_verts
    back = Rig.from_arrays(rig.to_arrays())  # the artifact round trip
    assert np.array_equal(back.sub.ids, rig.sub.ids) and np.array_equal(back.markers, rig.markers)


def test_a_rig_made_for_other_parameters_is_not_used(toy):
    rig = make_rig(toy, RigParams(200, 4))
    assert rig_for(toy, 200, 4, rig) is rig
    other = rig_for(toy, 300, 4, rig)  # the chain's own parameters win: a rig of its own
    assert other is not rig and other.params == RigParams(300, 4)
    assert np.array_equal(other.sub.ids, make_sub_body(toy, 300).ids)
    assert rig_for(toy, 200, 5, rig).params.markers_per_bone == 5
    assert rig_for(toy, 200, 4, None).params == RigParams(200, 4)
    # another model of the same size (its template moved): not this rig's
    arrays = make_toy_model()
    other_model = BodyModel.from_arrays({**arrays, "v_template": arrays["v_template"] * 1.1})
    assert other_model.n_verts == toy.n_verts and not rig.fits(other_model, 200, 4)
    assert rig_for(other_model, 200, 4, rig) is not rig


def test_bad_rig_arrays_raise(toy):
    arrays = make_rig(toy, RigParams(200, 4)).to_arrays()
    with pytest.raises(ValueError, match="needs"):
        Rig.from_arrays({k: v for k, v in arrays.items() if k != "markers"})
    with pytest.raises(ValueError, match="markers out of range"):
        Rig.from_arrays({**arrays, "markers": np.array([0, toy.n_verts])})
    with pytest.raises(ValueError, match="sub_faces out of range"):
        Rig.from_arrays({**arrays, "sub_faces": np.array([[0, 1, len(arrays["sub_ids"])]])})
    with pytest.raises(ValueError, match="sub_body_vertices"):
        RigParams(sub_body_vertices=2)


def test_the_pipeline_makes_one_rig_with_the_chains_parameters():
    pipe = load_pipeline(PIPELINE, REGISTRY, overrides=["track.sub_body_vertices=1200"])
    rig = pipe.nodes["rig"]
    assert rig.scope == "global" and rig.params.sub_body_vertices == 1200
    assert pipe.nodes["track"].params.sub_body_vertices == 1200
    for stage in ("track", "track_back"):
        assert str(pipe.nodes[stage].inputs["rig"]) == "rig.rig"


def test_both_passes_hand_the_rig_to_the_chains_step(toy, monkeypatch):
    from runner.types import Mesh
    from stages.track import chain, passes

    got = []
    j0 = toy.forward(np.zeros(72), np.zeros(10), np.zeros(3)).joints[0]
    state = chain._state(np.zeros(72), np.zeros(10), np.zeros(3), j0, 0.01, [0.01], False, 10)
    monkeypatch.setattr(chain, "track_frame", lambda *a, **k: got.append(k["rig"]) or state)
    monkeypatch.setattr(passes, "track_frame", lambda *a, **k: got.append(k["rig"]) or state)
    arrays = make_rig(toy, RigParams(200, 4)).to_arrays()
    cloud = Mesh(np.zeros((1, 3)), np.zeros((0, 3), np.int32))
    chain.run(chain.TrackParams(), model=make_toy_model(), markers=None, cloud=cloud, cloud_prev=cloud, aligned=None,
              state_prev=state, frame=1, rig=arrays)
    passes.run_backward(passes.BackwardParams(), model=make_toy_model(), cloud=cloud, cloud_next=cloud,
                        aligned_next=None, state_next=state, forward=state, rig=arrays)
    chain.run(chain.TrackParams(), model=make_toy_model(), markers=None, cloud=cloud, cloud_prev=cloud, aligned=None,
              state_prev=state, frame=1)
    assert len(got) == 3 and got[2] is None
    for rig in got[:2]:
        assert isinstance(rig, Rig) and np.array_equal(rig.markers, arrays["markers"])
