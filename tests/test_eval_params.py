"""params.npz (issue 7): AMASS keys, and reposing the body model with it reproduces body/."""

import numpy as np
import pytest

from runner import codec
from runner.types import Mesh, Output
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.evaluate import params


def _tracked(model_arrays, T, rng, vary_betas=False):
    """Synthetic tracker output: states and the body meshes they pose (camera frame, ~2.5 m away)."""
    bm = BodyModel.from_arrays(model_arrays)
    betas = rng.normal(scale=0.5, size=10)
    state, body = [], []
    for t in range(T):
        pose = rng.normal(scale=0.3, size=72)
        trans = np.array([0.1, -0.2, 2.5]) + rng.normal(scale=0.05, size=3)
        b = betas + (rng.normal(scale=0.1, size=10) if vary_betas else 0.0)
        out = bm.forward(pose, b, trans)
        state.append({"pose": pose, "betas": b, "trans": trans, "joints": out.joints[0],
                      "flagged": np.array(t == 1), "residual_m": np.array(0.001 * t),
                      "heading_margin": np.array(1.25 if t == 0 else np.nan),
                      "leftover_px": np.array(7 * t, np.int64),
                      **({"init_lookahead_m": np.array([0.016, 0.015, 0.017]), "init_start": np.array(1),
                          "init_lookahead_from": np.array([0, 0, 1]), "init_lookahead_kind": np.array([0, 2, 0])}
                         if t == 0 else {})})
        body.append(Mesh(out.vertices[0], bm.faces))
    return state, body


@pytest.mark.parametrize("vary_betas", [False, True])
def test_params_npz_round_trip_reproduces_body_within_1e6(tmp_path, vary_betas):
    rng = np.random.default_rng(0)
    model = make_toy_model(with_posedirs=True)
    T = 5
    state, body = _tracked(model, T, rng, vary_betas)
    arrays = params.run(params.ExportParamsParams(), state=state, meta={"fps": 30.0}, model=model)["params"]
    # through the runner's own codecs, as the export writes params.npz and body/*.ply
    path = tmp_path / "params.npz"
    path.write_bytes(codec.to_bytes(Output("npz"), arrays))
    body_ply = [codec.from_bytes(Output("mesh"), codec.to_bytes(Output("mesh"), m)) for m in body]
    with np.load(path, allow_pickle=False) as z:
        p = {k: z[k] for k in z.files}
    assert p["poses"].shape == (T, 72) and p["betas"].shape == (10,) and p["trans"].shape == (T, 3)
    assert p["joints"].shape == (T, 24, 3) and p["mocap_framerate"].shape == () and p["model"].shape == ()
    assert float(p["mocap_framerate"]) == 30.0
    np.testing.assert_array_equal(p["flagged"], [False, True, False, False, False])
    np.testing.assert_array_equal(p["leftover_px"], [0, 7, 14, 21, 28])
    assert p["heading_margin"].shape == () and float(p["heading_margin"]) == 1.25  # frame 0's
    np.testing.assert_array_equal(p["init_lookahead_m"], [0.016, 0.015, 0.017])
    assert p["init_start"].shape == () and int(p["init_start"]) == 1
    np.testing.assert_array_equal(p["init_lookahead_from"], [0, 0, 1])
    np.testing.assert_array_equal(p["init_lookahead_kind"], [0, 2, 0])
    assert p["init_lookahead_from"].dtype == np.int64 and p["init_lookahead_kind"].dtype == np.int64
    assert ("frame_betas" in p) == vary_betas
    # the tracked shape's height, soles to crown in the rest pose (frame 0's betas)
    rest = BodyModel.from_arrays(model).forward(np.zeros(72), p["betas"]).vertices[0]
    assert p["stature_m"].shape == () and float(p["stature_m"]) == pytest.approx(np.ptp(rest[:, 1]))
    betas = p["frame_betas"] if vary_betas else p["betas"]
    out = BodyModel.from_arrays(model).forward(p["poses"], betas, p["trans"])
    for t in range(T):
        assert np.abs(out.vertices[t] - body_ply[t].vertices).max() < 1e-6
        np.testing.assert_array_equal(body_ply[t].faces, body[t].faces)
    assert np.abs(out.joints - p["joints"]).max() < 1e-6


def test_params_without_a_judged_start_say_so():
    model = make_toy_model()
    state, _ = _tracked(model, 2, np.random.default_rng(3), False)
    for key in ("init_lookahead_m", "init_start", "init_lookahead_from", "init_lookahead_kind"):
        del state[0][key]  # markers.json, or a one-frame slice
    p = params.run(params.ExportParamsParams(), state=state, meta={"fps": 30.0}, model=model)["params"]
    assert p["init_lookahead_m"].shape == (0,) and int(p["init_start"]) == -1
    assert p["init_lookahead_from"].shape == (0,) and p["init_lookahead_kind"].shape == (0,)


def test_params_carry_the_backward_pass_weights():
    model = make_toy_model()
    state, _ = _tracked(model, 3, np.random.default_rng(4), False)
    p = params.run(params.ExportParamsParams(), state=state, meta={"fps": 30.0}, model=model)["params"]
    assert p["backward_weight"].shape == (3,) and np.all(np.isnan(p["backward_weight"]))  # no backward pass
    fused = [{**s, "backward_weight": np.asarray(w)} for s, w in zip(state, (0.8, 0.7, 0.6))]
    p = params.run(params.ExportParamsParams(), state=fused, meta={"fps": 30.0}, model=model)["params"]
    np.testing.assert_array_equal(p["backward_weight"], [0.8, 0.7, 0.6])


def test_model_tag_names_the_model_and_hashes_its_content():
    model = make_toy_model()
    tag = params.model_tag(model, "toy")
    name, digest = tag.split(":")
    assert name == "toy" and len(digest) == 32
    assert params.model_tag(dict(reversed(list(model.items()))), "toy") == tag  # order-free
    changed = dict(model, v_template=model["v_template"] + 1e-9)
    assert params.model_tag(changed, "toy") != tag
    assert params.model_tag(dict(model, name=np.array("smpl_neutral")), "toy").startswith("smpl_neutral:")


def test_params_errors_name_the_observed_value():
    model = make_toy_model()
    state = [{"pose": np.zeros(72), "betas": np.zeros(10), "trans": np.zeros(3), "joints": np.zeros((24, 2))}]
    with pytest.raises(ValueError, match=r"\(24, 2\)"):
        params.run(params.ExportParamsParams(), state=state, meta={"fps": 30.0}, model=model)
    with pytest.raises(ValueError, match="-1"):
        params.params_arrays(state, -1.0, "x:y")
    with pytest.raises(ValueError, match="'fps'"):
        params.run(params.ExportParamsParams(), state=state, meta={"name": "s"}, model=model)
