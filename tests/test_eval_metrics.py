"""Metrics (issue 7): brute-force references, known cases, the evaluate stage's layout."""

import json
from pathlib import Path

import numpy as np
import pytest

from runner import codec
from runner.types import Mesh, Output
from stages.evaluate import evaluate, metrics


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def brute_nearest(P, Q):
    """(M,) min over q of |p - q|, by the full distance matrix."""
    return np.sqrt(((P[:, None, :] - Q[None, :, :]) ** 2).sum(-1)).min(axis=1)


def brute_hausdorff(P, Q, pct):
    return np.maximum(np.percentile(brute_nearest(P, Q), pct), np.percentile(brute_nearest(Q, P), pct))


def brute_drift(A, B):
    """Mean |drift| by explicit loops over transitions and pairs (paper section 6)."""
    corr = [int(np.argmin(np.linalg.norm(B[0] - a, axis=1))) for a in A[0]]
    per = []
    for t in range(len(A) - 1):
        vals = [abs(np.linalg.norm(A[t + 1, i] - B[t + 1, j]) - np.linalg.norm(A[t, i] - B[t, j]))
                for i, j in enumerate(corr)]
        per.append(np.mean(vals))
    return float(np.mean(per)), np.array(per)


def test_nearest_distance_matches_brute_force_exactly(rng):
    for _ in range(5):
        P = rng.normal(size=(int(rng.integers(1, 60)), 3))
        Q = rng.normal(size=(int(rng.integers(1, 60)), 3))
        np.testing.assert_array_equal(metrics.nearest_distance(P, Q), brute_nearest(P, Q))


def test_percentile_hausdorff_matches_brute_force_exactly(rng):
    pct = (0, 10, 50, 75, 95, 100)
    for _ in range(5):
        P = rng.normal(size=(int(rng.integers(2, 80)), 3))
        Q = rng.normal(size=(int(rng.integers(2, 80)), 3)) + 0.3
        np.testing.assert_array_equal(metrics.percentile_hausdorff(P, Q, pct), brute_hausdorff(P, Q, pct))


def test_sequence_hausdorff_shares_tree_and_matches(rng):
    T = 4
    ref = [rng.normal(size=(30 + t, 3)) for t in range(T)]
    a = [rng.normal(size=(20, 3)) for _ in range(T)]
    b = [rng.normal(size=(25, 3)) for _ in range(T)]
    out = metrics.sequence_hausdorff({"a": a, "b": b}, ref)
    for t in range(T):
        np.testing.assert_array_equal(out["a"][t], brute_hausdorff(a[t], ref[t], metrics.PERCENTILES))
        np.testing.assert_array_equal(out["b"][t], brute_hausdorff(b[t], ref[t], metrics.PERCENTILES))


def test_drift_matches_brute_force(rng):
    A = rng.normal(size=(5, 15, 3))
    B = rng.normal(size=(5, 22, 3))
    mean, per = metrics.mean_abs_drift(A, B)
    ref_mean, ref_per = brute_drift(A, B)
    np.testing.assert_allclose(per, ref_per, rtol=1e-12, atol=0)
    assert mean == pytest.approx(ref_mean, rel=1e-12)


def test_identical_meshes_give_zero(rng):
    A = rng.normal(size=(6, 40, 3))
    mean, per = metrics.mean_abs_drift(A, A)
    assert mean == 0.0 and np.all(per == 0.0)
    assert np.all(metrics.percentile_hausdorff(A[0], A[0], (50, 75, 95, 100)) == 0.0)


def test_shift_by_one_cm_gives_one_cm_hausdorff_and_zero_drift(rng):
    # A point set with spacing much larger than 1 cm: its nearest neighbour after the shift
    # is its own shifted copy, so every directed distance is exactly the shift.
    grid = np.stack(np.meshgrid(*[np.arange(4) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)
    motion = np.cumsum(rng.normal(scale=0.02, size=(8, 1, 3)), axis=0)
    gt = grid[None] + motion
    tracked = gt + np.array([0.01, 0.0, 0.0])
    hd = metrics.sequence_hausdorff({"body": list(tracked)}, list(gt))["body"]
    np.testing.assert_allclose(hd, 0.01, rtol=0, atol=1e-12)
    mean, per = metrics.mean_abs_drift(tracked, gt)
    assert mean == pytest.approx(0.0, abs=1e-12) and len(per) == 7


def test_inputs_not_mutated_and_errors_name_value(rng):
    P = rng.normal(size=(10, 3))
    Q = rng.normal(size=(12, 3))
    P0, Q0 = P.copy(), Q.copy()
    metrics.percentile_hausdorff(P, Q)
    np.testing.assert_array_equal(P, P0)
    np.testing.assert_array_equal(Q, Q0)
    with pytest.raises(ValueError, match=r"\(0, 3\)"):
        metrics.percentile_hausdorff(np.zeros((0, 3)), Q)
    with pytest.raises(ValueError, match=r"\(10, 2\)"):
        metrics.nearest_distance(P[:, :2], Q)
    with pytest.raises(ValueError, match="101"):
        metrics.hausdorff_from_distances(np.ones(3), np.ones(3), (50, 101))


def _box_mesh(offset, n=3):
    v = np.stack(np.meshgrid(*[np.linspace(0, 0.3, n)] * 3, indexing="ij"), -1).reshape(-1, 3) + offset
    return v


def test_evaluate_stage_layout_with_gt(rng):
    T = 5
    motion = np.cumsum(rng.normal(scale=0.01, size=(T, 1, 3)), axis=0)
    gt_v = _box_mesh(np.array([0, 0, 2.0]))[None] + motion
    body = [Mesh(v + [0.02, 0, 0], np.zeros((0, 3))) for v in gt_v]
    cmesh = [Mesh(v + [0.01, 0, 0], np.zeros((0, 3))) for v in gt_v]
    gt = [Mesh(v, np.zeros((0, 3))) for v in gt_v]
    state = [{"residual_m": np.array(0.01), "flagged": np.array(False)} for _ in range(T)]
    m = evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=cmesh, gt=gt, state=state, cloud=body)["metrics"]
    json.dumps(m, allow_nan=False)
    assert codec.from_bytes(Output("json"), codec.to_bytes(Output("json"), m)) == m  # the runner stores it as is
    assert list(m) == ["frames", "body", "cmesh", "reduction_pct", "per_frame"]
    assert m["frames"] == T
    assert set(m["body"]) == {"drift_mean_abs_m", "hausdorff_m"}
    assert m["body"]["hausdorff_m"]["95"] == pytest.approx(0.02, abs=1e-12)
    assert m["cmesh"]["hausdorff_m"]["50"] == pytest.approx(0.01, abs=1e-12)
    assert m["reduction_pct"]["50"] == pytest.approx(50.0, abs=1e-6)
    b, c = m["body"]["drift_mean_abs_m"], m["cmesh"]["drift_mean_abs_m"]
    assert b < 1e-12 and c < 1e-12  # rigid offsets do not drift
    assert m["reduction_pct"]["drift"] is None  # no reduction of a numerical zero
    zero = evaluate.reduction_pct({"drift_mean_abs_m": 0.0, "hausdorff_m": m["body"]["hausdorff_m"]}, m["cmesh"])
    assert zero["drift"] is None and zero["95"] == pytest.approx(50.0)
    assert len(m["per_frame"]["body"]["drift_m"]) == T - 1
    assert len(m["per_frame"]["cmesh"]["hausdorff_m"]["75"]) == T
    m2 = evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt, state=state, cloud=body)["metrics"]
    assert list(m2) == ["frames", "body", "per_frame"] and list(m2["per_frame"]) == ["body"]


def _parted_grid(n_parts=3, per=9):
    """(n_parts * per, 3) points 10 cm apart and each one's part (grouped by part)."""
    v = np.stack(np.meshgrid(*[np.arange(3) * 0.1] * 3, indexing="ij"), -1).reshape(-1, 3)[:n_parts * per] + [0, 0, 2.0]
    return v, np.repeat(np.arange(n_parts), per)


def test_part_means_known_offsets_and_an_empty_part():
    v, parts = _parted_grid()
    offset = np.array([[0.001, 0, 0], [0, 0.003, 0], [0, 0, 0.005]])  # per part; well under half the spacing
    gt = v + offset[parts]
    _, pm = metrics.sequence_figures({"body": [v, v]}, [gt, v], parts={"body": (parts, 4)})
    d = pm["body"]
    assert d.shape == (2, 4)
    np.testing.assert_allclose(d[0, :3], [0.001, 0.003, 0.005], atol=1e-12)
    np.testing.assert_allclose(d[1, :3], 0.0, atol=1e-12)  # on the ground truth itself
    assert np.isnan(d[:, 3]).all()  # a part with no vertex
    with pytest.raises(ValueError, match="its parts"):
        metrics.sequence_figures({"body": [v]}, [gt], parts={"body": (parts[:-1], 3)})
    with pytest.raises(ValueError, match=r"\[0, 2\)"):
        metrics.sequence_figures({"body": [v]}, [gt], parts={"body": (parts, 2)})
    with pytest.raises(ValueError, match="1 frames but the reference has 2"):
        metrics.sequence_figures({"body": [v]}, [gt, gt], parts={"body": (parts, 3)})


def test_sequence_figures_share_the_queries_of_hausdorff_and_parts(rng):
    """The one-pass figures equal separate computations bit for bit: the Hausdorff figures
    sequence_hausdorff's, the part means those of a brute-force nearest distance."""
    v, parts = _parted_grid()
    frames = [v + rng.normal(scale=0.004, size=v.shape) for _ in range(4)]
    other = [v[::2] + rng.normal(scale=0.004, size=v[::2].shape) for _ in range(4)]
    ref = [v + rng.normal(scale=0.002, size=v.shape) for _ in range(4)]
    hd, pm = metrics.sequence_figures({"body": frames, "cmesh": other}, ref, parts={"body": (parts, 4)})
    assert set(pm) == {"body"} and pm["body"].shape == (4, 4)
    counts = np.bincount(parts, minlength=4).astype(np.float64)
    with np.errstate(invalid="ignore"):
        want = np.stack([np.bincount(parts, weights=brute_nearest(f, r), minlength=4) / counts
                         for f, r in zip(frames, ref)])
    np.testing.assert_array_equal(pm["body"], want)
    alone = metrics.sequence_hausdorff({"body": frames, "cmesh": other}, ref)
    for name in ("body", "cmesh"):
        np.testing.assert_array_equal(hd[name], alone[name])
    with pytest.raises(ValueError, match="not a tracked set"):
        metrics.sequence_figures({"body": frames}, ref, parts={"cmesh": (parts, 4)})
    with pytest.raises(ValueError, match="its parts"):
        metrics.sequence_figures({"body": other}, ref, parts={"body": (parts, 4)})


def test_vertex_parts_take_the_heaviest_joint():
    from stages.body.names import BODY_PARTS, SMPL_JOINTS, vertex_parts
    w = np.zeros((3, 24))
    w[0, SMPL_JOINTS.index("left_wrist")] = 0.7
    w[0, SMPL_JOINTS.index("left_elbow")] = 0.3
    w[1, SMPL_JOINTS.index("head")] = 1.0
    w[2, SMPL_JOINTS.index("right_knee")] = 0.6
    w[2, SMPL_JOINTS.index("right_ankle")] = 0.4
    names = list(BODY_PARTS)
    assert [names[k] for k in vertex_parts(w)] == ["left hand", "head", "right leg"]
    with pytest.raises(ValueError, match=r"\(N, 24\)"):
        vertex_parts(w[:, :23])


def test_evaluate_stage_parts_need_gt_and_model():
    from stages.body.names import BODY_PARTS, SMPL_JOINTS
    v, parts = _parted_grid()
    w = np.zeros((len(v), 24))
    joint = [SMPL_JOINTS.index(j) for j in ("head", "left_wrist", "right_foot")]  # parts head, left hand, right foot
    w[np.arange(len(v)), np.asarray(joint)[parts]] = 1.0
    shift = np.array([0.002, 0.0, 0.0])
    tri = np.array([[0, 1, 3]])  # one face: without ground truth the residuals need a surface
    body = [Mesh(v, tri), Mesh(v, tri)]
    gt = [Mesh(v + shift * (parts == 1)[:, None], np.zeros((0, 3))), Mesh(v, np.zeros((0, 3)))]
    state = [{"residual_m": np.array(0.0)}] * 2
    out = evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt, state=state, cloud=body,
                       model={"weights": w})
    p = out["parts"]
    json.dumps(p, allow_nan=False)
    assert p["frames"] == 2 and [r["name"] for r in p["parts"]] == list(BODY_PARTS)
    rows = {r["name"]: r for r in p["parts"]}
    assert rows["left hand"]["worst_frame"] == 0 and rows["left hand"]["worst_m"] == pytest.approx(0.002)
    assert rows["left hand"]["mean_m"] == pytest.approx(0.001) and rows["left hand"]["vertices"] == 9
    assert rows["head"]["mean_m"] == pytest.approx(0.0, abs=1e-12)
    assert rows["torso"]["vertices"] == 0 and rows["torso"]["mean_m"] is None
    assert rows["torso"]["per_frame_m"] == [None, None]
    # the metrics are those computed without the parts
    assert out["metrics"] == evaluate.evaluate_gt([m.vertices for m in body], None, [m.vertices for m in gt])
    # no parts without the model or without ground truth; a body that is not the model's is refused
    assert evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt, state=state,
                        cloud=body)["parts"] is None
    assert evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=None, state=state, cloud=body,
                        model={"weights": w})["parts"] is None
    with pytest.raises(ValueError, match="26 vertices"):
        evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt, state=state, cloud=body,
                     model={"weights": w[:-1]})


def test_evaluate_stage_varying_gt_topology_gives_null_drift(rng):
    gt = [Mesh(rng.normal(size=(20 + t, 3)), np.zeros((0, 3))) for t in range(3)]
    body = [Mesh(rng.normal(size=(15, 3)), np.zeros((0, 3))) for _ in range(3)]
    state = [{"residual_m": np.array(0.0)}] * 3
    m = evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt, state=state, cloud=body)["metrics"]
    assert m["body"]["drift_mean_abs_m"] is None and m["per_frame"]["body"]["drift_m"] == []
    with pytest.raises(ValueError, match="gt has 2 frames"):
        evaluate.run(evaluate.EvaluateParams(), body=body, cmesh_posed=None, gt=gt[:2], state=state, cloud=body)


def test_evaluate_stage_without_gt_reports_residuals():
    # A unit square in the plane z = 2, two triangles; cloud points 1 cm in front of it.
    v = np.array([[0, 0, 2.0], [1, 0, 2.0], [1, 1, 2.0], [0, 1, 2.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    sq = Mesh(v, f)
    pts = np.array([[0.2, 0.3, 1.99], [0.5, 0.5, 1.99], [0.7, 0.1, 1.99]])
    cloud = [Mesh(pts, np.zeros((0, 3))), Mesh(np.zeros((0, 3)), np.zeros((0, 3)))]
    state = [{"residual_m": np.array(0.004)}, {"residual_m": np.array(0.006)}]
    out = evaluate.run(evaluate.EvaluateParams(), body=[sq, sq], cmesh_posed=[sq, sq], gt=None, state=state, cloud=cloud)
    assert out["metrics"] is None and out["parts"] is None  # metrics.json is for sequences with gt/ (outputs.md)
    m = out["fit"]
    json.dumps(m, allow_nan=False)
    assert m["body"]["fit_residual_m"] == pytest.approx(0.005)
    assert m["body"]["cloud_distance_m"]["95"] == pytest.approx(0.01, abs=1e-6)
    assert m["per_frame"]["cmesh"]["cloud_distance_m"]["50"][1] is None
    assert "hausdorff_m" not in m["body"]
    # the runner hands an absent optional fanout port over as an empty list
    m2 = evaluate.run(evaluate.EvaluateParams(), body=[sq, sq], cmesh_posed=[], gt=[], state=state, cloud=cloud)
    assert list(m2["fit"]) == ["frames", "body", "per_frame"] and m2["metrics"] is None


def test_strided_subsample_is_even_and_bounded():
    pts = np.arange(30, dtype=float).reshape(10, 3)
    np.testing.assert_array_equal(evaluate.strided(pts, 4), pts[[0, 3, 6, 9]])
    np.testing.assert_array_equal(evaluate.strided(pts, 100), pts)
    with pytest.raises(ValueError, match="0"):
        evaluate.EvaluateParams(residual_points=0)


def test_sequence_hausdorff_does_not_depend_on_threads(rng):
    ref = [rng.normal(size=(50, 3)) for _ in range(7)]
    a = [rng.normal(size=(40, 3)) for _ in range(7)]
    one = metrics.sequence_hausdorff({"a": a}, ref, workers=1)["a"]
    three = metrics.sequence_hausdorff({"a": a}, ref, workers=3)["a"]
    np.testing.assert_array_equal(one, three)


SHARED_MESHSEQ = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshseq" / "pdance.npz"


@pytest.mark.shared
def test_metrics_on_a_real_mesh_sequence():
    """pdance (fixed topology): zero against itself; noise orders the figures as it should."""
    if not SHARED_MESHSEQ.is_file():
        pytest.skip(f"{SHARED_MESHSEQ} is absent (../shared/data)")
    with np.load(SHARED_MESHSEQ, allow_pickle=False) as z:
        v = np.asarray(z["vertices"][:12], np.float64)
    rng = np.random.default_rng(0)
    gt = [Mesh(f, np.zeros((0, 3))) for f in v]
    same = evaluate.evaluate_gt([m.vertices for m in gt], None, [m.vertices for m in gt])
    assert same["body"]["drift_mean_abs_m"] == 0.0
    assert all(x == 0.0 for x in same["body"]["hausdorff_m"].values())
    body = [f + rng.normal(scale=0.006, size=f.shape) for f in v]
    cmesh = [f + rng.normal(scale=0.002, size=f.shape) for f in v]
    m = evaluate.evaluate_gt(body, cmesh, list(v))
    for name in ("body", "cmesh"):
        h = m[name]["hausdorff_m"]
        assert 0 < h["50"] <= h["75"] <= h["95"]
    assert all(m["reduction_pct"][k] > 0 for k in ("drift", "50", "75", "95"))


def test_evaluate_stage_fit_figures_with_depth_and_with_gt():
    # A square 10 cm in front of a wall the camera measured at 2 m, in frame 1 only on it.
    cam = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0}
    f = np.array([[0, 1, 2], [0, 2, 3]])
    sq = [Mesh(np.array([[-0.3, -0.2, z], [0.3, -0.2, z], [0.3, 0.2, z], [-0.3, 0.2, z]]), f) for z in (1.9, 2.0)]
    depth = [{"depth_mm": np.full((48, 64), 2000, np.uint16)}] * 2
    cloud = [Mesh(np.array([[0.0, 0.0, 2.0]]), np.zeros((0, 3)))] * 2
    state = [{"residual_m": np.array(0.01)}] * 2
    out = evaluate.run(evaluate.EvaluateParams(), body=sq, cmesh_posed=None, gt=sq, state=state, cloud=cloud,
                       depth=depth, meta={"camera": cam})
    assert out["metrics"] is not None and out["fit"] is not None  # fit.json with gt/ too
    fit = out["fit"]
    json.dumps(fit, allow_nan=False)
    assert fit["per_frame"]["body"]["free_space_share"] == [pytest.approx(1.0), 0.0]
    assert fit["body"]["free_space_share"] == pytest.approx(0.5)
    assert fit["body"]["free_space_share_max"] == pytest.approx(1.0)
    assert fit["free_space_tol_m"] == evaluate.EvaluateParams().free_space_tol_m
    # a tolerance over the 10 cm: nothing in free space
    wide = evaluate.run(evaluate.EvaluateParams(free_space_tol_m=0.12), body=sq, cmesh_posed=None, gt=None,
                        state=state, cloud=cloud, depth=depth, meta={"camera": cam})["fit"]
    assert wide["per_frame"]["body"]["free_space_share"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="meta camera"):
        evaluate.run(evaluate.EvaluateParams(), body=sq, cmesh_posed=None, gt=None, state=state, cloud=cloud,
                     depth=depth, meta={})
    with pytest.raises(ValueError, match="depth has 1 frames"):
        evaluate.run(evaluate.EvaluateParams(), body=sq, cmesh_posed=None, gt=None, state=state, cloud=cloud,
                     depth=depth[:1], meta={"camera": cam})
    for bad in (-0.01, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="free_space_tol_m"):
            evaluate.EvaluateParams(free_space_tol_m=bad)
