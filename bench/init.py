"""Benchmark: automatic initialisation of frame 0 (stages/track/init.py, issue 5) over many starts.

Each start is one synthesised clothed depth frame (stages/seq/synth.py, Kinect v2 noise,
512x424) of the default body model: standing stances of the procedural motions (the
peak of a kick, of an arm raise; A pose; turned away; at 20, 60, 90 and 120 degrees; standing
so close, 1.3 and 1.2 m, that the image cuts off the feet and the top of the head; 1.0 and
1.1 m from a camera aimed at the chest, the image ending at the waist (``upper_*``); with the
segmentation bled onto the floor around the feet, ``noise.floor_bleed``; subjects 1.48 and
1.90 m tall, the default model's first shape coefficient at -2 and +2; two builds drawn from the
whole population, ``random_shape_1`` and ``_4``), the first
frames of CMU motion capture clips from ../shared/data/motion (skipped when absent; one of
them the T-pose reference frame a clip opens with), and
the renderings of ../shared/data/meshseq/pdance.npz and pjump.npz that bench/track.py
uses, and pdance's first frame side-on to the camera, as its own frames have it. For each: the chain's frame-0 state without markers.json (``chain.initial_frame``:
the hypotheses, the heading search, the limb search and the final refinement), its mean
joint error against the true joints (body-model starts; ``seen``: over the true joints
inside the image alone), the angle between the fitted and
the true facing direction, the 50 / 95 percentile Hausdorff distance of the body against
the clothed ground truth (specs/outputs.md), the CPU time, and the heading margin (the
other told heading's two-sided residual over the chosen one's: near 1, front and back were
hard to tell apart; NaN when another heading won), the fit's residual, and its free-space
share (``stages.evaluate.conflict``: the share of the body in the image that the depth frame
says is empty; fit.json's figure, which the report warns of over 5 %), and the fitted
shape's height less the subject's (``BodyModel.stature_m``, body-model starts). A start counts as
failed when its mean joint error is over 60 mm. Also the 12 real Kinect v1 frames of
../shared/data/kinect_v1 (``kinect_v1_00`` ...; 640x480, upper body only, 1.2-1.4 m; frames
10 and 11 hold a second person beside the first, whom the segmentation kept): no ground truth,
so only their residual and free-space share.

    nice -n 5 .venv/bin/python bench/init.py [--starts kick arm_raise ...]
    nice -n 5 .venv/bin/python bench/init.py --headings   # the A-pose start at 12 headings
    nice -n 5 .venv/bin/python bench/init.py --score --starts a_pose pdance_front   # the limb search's score alone

``--score`` times only the limb search's sub-body score (``init._SubBodyScore``): every
limb's fine candidates (``init.limb_candidates``) around the start's first finalist, CPU
per scored pose, the median of 5 repeats.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import track as bench_track  # noqa: E402
from stages.body.limits import load_joint_limits  # noqa: E402
from stages.body.model import BodyModel, facing  # noqa: E402
from stages.evaluate.conflict import free_space_share  # noqa: E402
from stages.evaluate.report import FREE_SPACE_WARN  # noqa: E402
from stages.evaluate.metrics import sequence_hausdorff  # noqa: E402
from stages.seq.camera import Camera  # noqa: E402
from stages.seq.synth import SynthParams, run as synth_run  # noqa: E402
from stages.track import chain  # noqa: E402
from stages.track import init as track_init  # noqa: E402
from stages.track.bodyfit import in_view, make_sub_body, posed_mesh  # noqa: E402
from stages.track.freespace import depth_view  # noqa: E402
from stages.track.triangulate import TriangulateParams, run as tri_run  # noqa: E402

MOTION = REPO.parent / "shared" / "data" / "motion"
KINECT_V1 = REPO.parent / "shared" / "data" / "kinect_v1" / "skeltrack_depth.npz"
KINECT_V1_CAMERA = {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}  # data/README.md
FAIL_M = 0.06


def starts() -> dict[str, tuple[SynthParams | None, int]]:
    """{name: (SynthParams or None for a bench/track.py mesh sequence, frame index)}."""
    # (file, first frame, stride, options); the first frame counts from the motion's start
    # (the "daz" clips' leading reference frames skipped), except for cmu_t_pose: the T pose
    # with the wrists bent up that cmu_10_01 opens with
    bvh = {"cmu_t_pose": ("cmu_10_01_daz.bvh", 0, 1, {"bvh_skip_reference": False}),
           "cmu_kick": ("cmu_10_01_daz.bvh", 0, 1, {}),
           "cmu_walk": ("cmu_02_02_daz.bvh", 0, 4, {}), "cmu_hop": ("cmu_131_03.bvh", 0, 4, {}),
           "cmu_walk_away": ("cmu_02_02_daz.bvh", 0, 3, {"yaw_deg": 180.0, "distance_m": 1.7}),
           "cmu_12_03": ("cmu_12_03_daz.bvh", 3, 4, {}), "cmu_131_01": ("cmu_131_01.bvh", 0, 4, {}),
           # bench/track.py's cmu_walk_side: a walk seen side-on, 3 m away (the far arm hidden)
           "cmu_walk_side": ("cmu_12_03_daz.bvh", 0, 3, {"yaw_deg": 90.0, "distance_m": 3.0})}
    out: dict[str, tuple[SynthParams | None, int]] = {
        # procedural motions of 3 frames: frame 1 is the motion's peak (kick, arms up)
        "kick_peak": (SynthParams(motion="kick", n_frames=3, seed=3), 1),
        "arms_up_peak": (SynthParams(motion="arm_raise", n_frames=3, seed=3), 1),
        "a_pose": (SynthParams(motion="still", n_frames=3, seed=3), 0),
        "away": (SynthParams(motion="demo", n_frames=3, seed=3, yaw_deg=180.0), 0),
        "yaw_20": (SynthParams(motion="demo", n_frames=3, seed=5, yaw_deg=20.0), 0),
        "away_dress": (SynthParams(motion="demo", n_frames=3, seed=6, yaw_deg=190.0, garment="dress"), 0),
        "yaw_120": (SynthParams(motion="demo", n_frames=3, seed=3, yaw_deg=120.0), 0),
        "yaw_60": (SynthParams(motion="demo", n_frames=3, seed=4, yaw_deg=60.0), 0),
        "yaw_90": (SynthParams(motion="demo", n_frames=3, seed=4, yaw_deg=90.0), 0),
        # standing close: the image border cuts off the feet and the top of the head
        "close_1.3m": (SynthParams(motion="demo", n_frames=3, seed=3, distance_m=1.3), 0),
        "close_1.2m": (SynthParams(motion="demo", n_frames=3, seed=4, distance_m=1.2), 0),
        # a close camera aimed at the chest (the principal point below the image: the image
        # ends at the waist, as the real Kinect v1 frames of ../shared/data/kinect_v1 see)
        "upper_1.0m": (SynthParams(motion="demo", n_frames=3, seed=3, distance_m=1.0, cy=470.0), 0),
        "upper_arms_up": (SynthParams(motion="arm_raise", n_frames=3, seed=4, distance_m=1.1, cy=470.0), 1),
        # the segmentation bled onto the floor around the feet, 4 and 12 pixels wide
        "floor_4px": (SynthParams(motion="demo", n_frames=3, seed=3, floor_bleed_px=4), 0),
        "floor_12px": (SynthParams(motion="demo", n_frames=3, seed=4, floor_bleed_px=12), 0),
        "floor_12px_away": (SynthParams(motion="demo", n_frames=3, seed=3, yaw_deg=180.0, floor_bleed_px=12), 0),
        # subjects shorter and taller than the default model's mean shape (1.69 m): the first
        # shape coefficient at -2 and +2 (the fits start from the mean shape)
        "short_1.48m": (SynthParams(motion="demo", n_frames=3, seed=3, betas=(-2.0,) + (0.0,) * 9), 0),
        "tall_1.90m": (SynthParams(motion="demo", n_frames=3, seed=0, betas=(2.0,) + (0.0,) * 9), 0),
        "tall_1.90m_away": (SynthParams(motion="demo", n_frames=3, seed=4, yaw_deg=180.0,
                                        betas=(2.0,) + (0.0,) * 9), 0),
        # builds drawn from the whole population (bench/track.py --random-shape 1 and 4: 1.72
        # and 1.62 m, every shape coefficient off the mean)
        "random_shape_1": (SynthParams(motion="demo", n_frames=3, seed=0, betas=tuple(bench_track.random_shape(1))), 0),
        "random_shape_4": (SynthParams(motion="demo", n_frames=3, seed=0, betas=tuple(bench_track.random_shape(4))), 0),
    }
    for name, (f, first, step, opts) in bvh.items():
        if (MOTION / f).is_file():
            out[name] = (SynthParams(motion="bvh", bvh=MOTION / f, bvh_start=first, bvh_step=step, n_frames=3, seed=0,
                                     **opts), 0)
    for name in ("pdance", "pdance_front", "pjump"):
        out[name] = (None, 0)
    # the real Kinect v1 frames (no ground truth: their figures are the residual and the free-space share)
    if KINECT_V1.is_file():
        with np.load(KINECT_V1, allow_pickle=False) as z:
            for i in range(len(z["depth_mm"])):
                out[f"kinect_v1_{i:02d}"] = (None, i)
    # pdance's first frame as its own frames have it: side-on to the camera (the first frame
    # of bench/cmesh.py's pdance turntable and motion)
    pdance = bench_track.MESHSEQ_DIR / "pdance.npz"
    if pdance.is_file():
        out["pdance_side"] = (SynthParams(meshseq=bench_track.scaled_meshseq(pdance, bench_track.MESHSEQ_HEIGHT_M["pdance"]),
                                          n_frames=1, seed=1, subject="pdance"), 0)
    return out


def start_frame(table: dict, name: str, model: dict, tri_params: TriangulateParams) -> tuple[dict, int, dict] | None:
    """Start ``name`` of ``table`` (:func:`starts`): (its synthesised sequence, the frame
    index, that frame's triangulate result), or None when its mesh sequence is absent."""
    params, k = table[name]
    if name.startswith("kinect_v1_"):
        with np.load(KINECT_V1, allow_pickle=False) as z:
            depth = {"depth_mm": z["depth_mm"][k]}
        seq = {"depth": {k: depth}, "meta": {"camera": KINECT_V1_CAMERA, "fps": 30.0}, "gt": None}
        return seq, k, tri_run(tri_params, depth=depth, meta=seq["meta"])
    seq = synth_run(params, model=model, sequence=name) if params is not None else \
        bench_track.synthesise(name, 1, model)
    if seq is None:
        return None
    return seq, k, tri_run(tri_params, depth=seq["depth"][k], meta=seq["meta"])


def score_report(bm: BodyModel, model: dict, table: dict, names: list[str], tri_params: TriangulateParams,
                 repeats: int = 5) -> None:
    """Print, per start, the limb search's sub-body score's CPU per pose (median of ``repeats``)."""
    limits = load_joint_limits()
    sub = make_sub_body(bm, track_init.SCORE_VERTICES)
    print(f"{'start':14s} {'poses':>6s} {'ms/pose':>8s}  (sub-body score, median of {repeats})")
    for name in names:
        frame = start_frame(table, name, model, tri_params)
        if frame is None:
            continue
        seq, k, tri = frame
        pts = np.asarray(tri["mesh_sub"].vertices, np.float64)
        pose, betas, trans = track_init.automatic_finalists(bm, pts, refine_iters=2)[0]
        score = track_init._SubBodyScore(bm, pts, sub, Camera.from_meta(seq["meta"]["camera"]))
        cands = [track_init.limb_candidates(bm, pose, betas, limb, limits, fine=True) for limb in track_init.LIMBS]
        n = sum(len(c) for c in cands)
        cpus = []
        for _ in range(repeats):
            c0 = time.process_time()
            for c in cands:
                score(c, betas, trans)
            cpus.append(time.process_time() - c0)
        print(f"{name:14s} {n:6d} {1e3 * np.median(cpus) / n:8.3f}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", nargs="+", default=None, help="names (default: all)")
    ap.add_argument("--headings", action="store_true",
                    help="instead: the demo's first frame (A pose) at 12 headings, 30 degrees apart")
    ap.add_argument("--score", action="store_true",
                    help="instead: CPU per pose of the limb search's sub-body score on each start")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override TrackParams fields, e.g. free_space_init_weight=0 (values parsed as Python literals)")
    ap.add_argument("--triangulate-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override TriangulateParams fields, e.g. leftover_gap_px=0 floor_tol_m=0 (no leftover removal)")
    args = ap.parse_args()
    overrides = bench_track.parse_overrides(args.set)
    track_params = replace(chain.TrackParams(), **overrides)
    tri_params = replace(TriangulateParams(), **bench_track.parse_overrides(args.triangulate_set))
    model = bench_track.load_or_build_default(bench_track.MODEL_CACHE)
    bm = BodyModel.from_arrays(model)
    table = starts()
    if args.headings:
        table = {f"heading_{d:03d}": (SynthParams(motion="demo", n_frames=3, seed=3, yaw_deg=float(d)), 0)
                 for d in range(0, 360, 30)}
    names = args.starts or list(table)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    if args.score:
        score_report(bm, model, table, names, tri_params)
        return
    if overrides:
        print(f"TrackParams overrides: {overrides}")
    if args.triangulate_set:
        print(f"TriangulateParams overrides: {tri_params}")
    print(f"{'start':14s} {'joint mm':>8s} {'seen mm':>7s} {'heading':>7s} {'H50 mm':>7s} {'H95 mm':>7s} {'cpu s':>6s} {'margin':>6s} "
          f"{'resid mm':>8s} {'fs %':>5s} {'height mm':>9s}")
    errors, cpus, shares, heights = [], [], {}, []
    for name in names:
        frame = start_frame(table, name, model, tri_params)
        if frame is None:
            continue
        seq, k, tri = frame
        c0 = time.process_time()
        view = (depth_view(tri["depth"]["depth_mm"], seq["meta"]["camera"])
                if track_params.free_space_init_weight > 0 else None)
        state = chain.initial_frame(bm, tri["mesh_sub"], None, 0, track_params, view)
        cpu = time.process_time() - c0
        body, joints = posed_mesh(bm, state["pose"], state["betas"], state["trans"])
        h = np.full(2, np.nan)
        if seq.get("gt") is not None:
            h = sequence_hausdorff({"b": [body.vertices]}, [np.asarray(seq["gt"][k].vertices, np.float64)],
                                   percentiles=(50, 95))["b"][0]
        # the share of the body in the image that the depth says is empty (evaluate's fit.json figure)
        fs = free_space_share(depth_view(tri["depth"]["depth_mm"], seq["meta"]["camera"]), body.vertices, bm.faces)
        shares[name] = fs
        joint = heading = seen = height = float("nan")
        if seq.get("gt_params") is not None:
            # the fitted shape's stature less the subject's (rest pose, soles to crown)
            height = bm.stature_m(state["betas"]) - bm.stature_m(seq["gt_params"]["betas"])
            heights.append(height)
            true_joints = seq["gt_params"]["joints"][k]
            joint_err = np.linalg.norm(joints - true_joints, axis=1)
            joint = float(joint_err.mean())
            inside = in_view(Camera.from_meta(seq["meta"]["camera"]), true_joints)
            seen = float(joint_err[inside].mean()) if inside.any() else float("nan")
            true_front, front = facing(seq["gt_params"]["pose"][k]), facing(state["pose"])
            heading = float(np.degrees(np.arccos(np.clip(true_front @ front, -1.0, 1.0))))
            errors.append(joint)
        cpus.append(cpu)
        print(f"{name:14s} {joint * 1e3:8.0f} {seen * 1e3:7.0f} {heading:7.0f} {h[0] * 1e3:7.1f} {h[1] * 1e3:7.0f} {cpu:6.1f} "
              f"{float(state['heading_margin']):6.3f} {float(state['residual_m']) * 1e3:8.1f} {100 * fs:5.1f} "
              f"{height * 1e3:+9.0f}", flush=True)
    if errors:
        e = np.array(errors)
        print(f"\nbody-model starts: median joint error {np.median(e) * 1e3:.0f} mm, "
              f"failed (> {FAIL_M * 1e3:.0f} mm) {int((e > FAIL_M).sum())} of {len(e)}; "
              f"median CPU {np.median(cpus):.1f} s per start; fitted height minus the subject's: mean "
              f"{np.mean(heights) * 1e3:+.0f} mm, median {np.median(heights) * 1e3:+.0f}")
    real = [v for n, v in shares.items() if n.startswith("kinect_v1_")]
    if real:
        r = np.array(real)
        print(f"real Kinect v1 frames: free-space share median {100 * np.median(r):.1f} %, over "
              f"{100 * FREE_SPACE_WARN:.0f} % (the report's warning) at {int((r > FREE_SPACE_WARN).sum())} of {len(r)}")


if __name__ == "__main__":
    main()
