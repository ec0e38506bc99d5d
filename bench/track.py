"""Benchmark: the per-frame tracking chain (issue 5), speed, accuracy and memory.

Each sequence is synthesised (stages/seq/synth.py: clothed body-model motions, procedural
or CMU motion capture from ../shared/data/motion (cmu_kick, cmu_hop, cmu_walk; cmu_arms and
cmu_walk_side, motions nothing was tuned on); a name
ending in ``_side`` (``demo_side``) is that procedural motion seen side-on, in ``_away`` with the
subject's back to the camera; or the
real mesh sequences of ../shared/data/meshseq rendered as Kinect v2 depth, 512x424),
then run frame by frame through the chain exactly as the pipeline wires it: triangulate,
sihks, align (M_t-1 -> M_t with SIHKS landmarks), track (frame 0: initialisation from
markers.json or automatic; then coarse IK, fine NRICP, IK, refinement). One worker,
single-threaded BLAS.

Printed per sequence and per "markers" setting (with markers.json / without, i.e.
automatic initialisation; mesh sequences have no markers):

- time per frame, median wall and CPU seconds, for the whole chain and per stage, and
  inside ``track`` per step (coarse IK, fine NRICP, second IK, refinement);
- accuracy of the tracked body mesh against the ground-truth clothed surface, as
  specs/outputs.md defines it (stages/evaluate/metrics.py): mean |drift|, mean 50 / 95
  percentile Hausdorff distance, the worst frame's 95 percentile; on body-model
  sequences the mean joint error against the true joints; flagged frames;
- the floor of those figures: frame 0's body carried through the frames by the ground
  truth's own part motion (stages/evaluate/floor.py), what a perfect articulated tracker
  from that frame 0 would score; its drift is the part of the drift that comes from the
  ground truth moving non-rigidly (clothes and skin sliding over the body).

``--rss`` instead prints the peak RSS of a chain run over 60 and over 300 frames (each
in its own process; the input is a 60-frame sequence played forward and back, so that
the input's own size is the same for both).

    nice -n 5 .venv/bin/python bench/track.py [--frames 30] [--sequences demo kick turn pdance pjump]
    nice -n 5 .venv/bin/python bench/track.py --rss

``--betas B ...`` gives the body-model subjects a shape other than the default model's mean
(the first coefficient sets the stature: -2 is 1.48 m, +2 1.90 m), ``--random-shape SEED``
one drawn from the model's population (every coefficient standard normal); each run then
also prints the tracked shape's stature and its RMS distance from the true one, in the
rest pose. ``--parts`` also prints each body part's error and its share of the drift.

``--seeds N`` runs each sequence with N sensor-noise draws (seeds 0 .. N-1, or from
``--first-seed``) and prints each figure's median too: on the real sequences one draw's
figures say little (docs/tracking.md).

As the pipeline does by default, the chain runs three times (``--passes``): forward
(``track``); backward in time from the forward pass's last state (``track_back``), each
frame moved from the next one by the forward pass's alignment turned round (its "backward
chain" time counts that and the chain's step); and forward again from the backward pass's
fit of frame 0 (``track_again``, on the forward pass's alignments: its "again chain" time
is the chain's step). The pipeline's ``smooth`` fuses the last two frame by frame
(stages/track/passes.py: each joint's rotation half way between the passes') and smooths
them: the figures of each pass alone (smoothed) and of the fusion are printed, and the
summary's are the fusion's, the pipeline's output; its "all s" adds the passes' CPU per
frame (each later pass's median step times the share of the frames it covers). ``--passes 2`` fuses the forward and backward passes, the early frames leaning on
the backward pass (the pipeline's ``--set track_again.enabled=false``); ``--passes 1``
(or ``--forward-only``) runs the forward pass alone (``--set track_back.enabled=false``),
and the summary's figures are then the forward pass's, smoothed.

As the pipeline does (``track_back.window_frames``), the backward and third passes cover
the first 60 frames (``--window N``; 0: all), the backward pass starting at the 60th from
the forward pass's fit there, and after them the output is the forward pass's; each later
pass's figures are then its window's ("backward, first 60").

The backward and third passes run with the chain's parameters and their own, as
pipeline.yaml gives the ``track_back`` and ``track_again`` nodes (read from it: the two must
agree); ``--set`` reaches all three passes except where those nodes set their own, as
``--set track.x=...`` does in the pipeline, and ``--later-set`` overrides the later passes'.

``--parts`` also prints where the output is wrong: each body part's mean distance to the
ground truth, over all frames and at the three worst frames (a lost hand, a twisted head).

``--distance M`` puts every sequence's subject M metres from the camera (the Kinect v2 sees
0.5-4.5 m; the sequences' own distances are 2.4 m, pjump 3.0, cmu_walk 1.7).

``--floor-bleed PX`` bleeds each frame's segmentation onto the floor around the feet (PX
pixels wide, ``stages/seq/noise.py floor_bleed``), and ``--triangulate-set
leftover_gap_px=0 floor_tol_m=0`` turns the triangulate stage's leftover removal off: the
two together say what the removal is worth. ``--bystander M`` keeps a second person standing
M metres behind the subject in every frame (``SynthParams.bystander_m``), as a segmentation
by depth alone would; ``--triangulate-set leftover_behind_m=0`` leaves them in.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import ast  # noqa: E402
import contextlib  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from stages.body.build_default import load_or_build_default  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402
from stages.body.names import BODY_PARTS, vertex_parts  # noqa: E402
from stages.evaluate.conflict import free_space_share  # noqa: E402
from stages.evaluate.floor import carried_by_reference  # noqa: E402
from stages.evaluate.metrics import drift_per_pair, mean_abs_drift, sequence_figures, sequence_hausdorff  # noqa: E402
from stages.evaluate.report import SPREAD_WARN_M  # noqa: E402
from stages.seq.synth import SynthParams, run as synth_run  # noqa: E402
from stages.track import chain  # noqa: E402
from stages.track.nricp import AlignParams, run_align  # noqa: E402
from stages.track.passes import BackwardParams, backward_start, inverted_alignment  # noqa: E402
from stages.track.rig import RigParams, run as rig_run  # noqa: E402
from stages.track.sihks import SihksParams, run as sihks_run  # noqa: E402
from stages.track.smooth import SmoothParams, journeys, run as smooth_run  # noqa: E402
from stages.track.freespace import depth_view  # noqa: E402
from stages.track.triangulate import TriangulateParams, run as tri_run  # noqa: E402

MESHSEQ_DIR = REPO.parent / "shared" / "data" / "meshseq"
MODEL_CACHE = REPO / "bench" / "out" / "default_body.npz"
# what track_sequence keeps of each frame's state (the last frame's is kept whole)
KEPT_KEYS = ("pose", "betas", "trans", "joints", "flagged", "residual_m", "chain_step")

# Mesh sequences, rendered as the synthesis tools do (Kinect v2 noise, 512x424): their own
# frames have the subject side-on to +Z, so a yaw of 90 degrees turns it to the camera's
# axis (pjump faces the camera; at pdance's frame 24 the dancer has its back to it, arms
# reaching forward, away from the camera: docs/tracking.md);
# they start at a frame where the subject stands (the automatic initialisation's premise:
# standing, arms down to T pose, facing the camera or away; pdance's frame 0 is a wide
# dance pose, pjump's a crouch), and pjump (which jumps toward the camera) 3 m away so that
# it stays in view. pjump's ground truth has no head: the tracked body's head counts in the
# body -> ground-truth direction of the percentile Hausdorff distance.
# ``pdance_front`` is the same frames seen from the other side (yaw -90: the dancer faces the
# camera, the usual capture set-up): with its back to the camera, pdance's arms reach out
# where the camera cannot see them (behind the body from the camera; docs/tracking.md), so
# the two views separate what the tracker does from what a single view cannot show.
# Their scale is not a person's (pdance is 1.98 m tall, headless pjump 1.95 m): they are
# scaled about their first frame's feet to 1.75 m (pdance) and 1.52 m (pjump, a 1.75 m
# person without the head), inside the default body model's shape space.
# ``pdance_oblique`` and ``pjump_oblique`` are pdance_front and pjump turned 30 degrees from
# the camera (yaw -60 and 60): a subject who does not quite face the camera, as in many real
# recordings, and a view nothing was tuned on (docs/tracking.md, "Oblique views").
MESHSEQ = {"pdance": {"meshseq_start": 24, "yaw_deg": 90.0, "distance_m": 2.4},
           "pdance_front": {"meshseq_start": 24, "yaw_deg": -90.0, "distance_m": 2.4},
           "pjump": {"meshseq_start": 96, "yaw_deg": 90.0, "distance_m": 3.0},
           "pdance_oblique": {"meshseq_start": 24, "yaw_deg": -60.0, "distance_m": 2.4},
           "pjump_oblique": {"meshseq_start": 96, "yaw_deg": 60.0, "distance_m": 3.0}}
MESHSEQ_FILE = {"pdance": "pdance", "pdance_front": "pdance", "pjump": "pjump", "pdance_oblique": "pdance",
                "pjump_oblique": "pjump"}
MESHSEQ_HEIGHT_M = {"pdance": 1.75, "pjump": 1.52}
# Motion capture (CMU, ../shared/data/motion) on the clothed body model: real human motion
# with known joints. (file, first frame, frame stride, synthesis options); the first frame
# counts from the motion's start (the "daz" clips' leading T-pose reference frames are
# skipped, stages/seq/bvh.py); the walk heads away from the camera, every 3rd frame (0.75 x
# real speed) so that 60 frames end inside the Kinect v2's 4.5 m range
BVH_DIR = REPO.parent / "shared" / "data" / "motion"
BVH = {"cmu_kick": ("cmu_10_01_daz.bvh", 0, 1, {}), "cmu_hop": ("cmu_131_03.bvh", 0, 4, {}),
       "cmu_walk": ("cmu_02_02_daz.bvh", 0, 3, {"yaw_deg": 180.0, "distance_m": 1.7}),
       # motions nothing was tuned on: steps with wide arm movements, and a walk seen side-on
       "cmu_arms": ("cmu_131_01.bvh", 240, 4, {}),
       "cmu_walk_side": ("cmu_12_03_daz.bvh", 0, 3, {"yaw_deg": 90.0, "distance_m": 3.0})}


class StageClock:
    """Wall and CPU seconds per named step, one entry per call."""

    def __init__(self) -> None:
        self.rows: dict[str, list[tuple[float, float]]] = {}

    @contextlib.contextmanager
    def time(self, name: str):
        w, c = time.perf_counter(), time.process_time()
        yield
        self.rows.setdefault(name, []).append((time.perf_counter() - w, time.process_time() - c))

    def wrap(self, fn, name_of):
        def timed(*a, **k):
            with self.time(name_of()):
                return fn(*a, **k)
        return timed


@contextlib.contextmanager
def timed_chain_steps(clock: StageClock):
    """Time the chain's inner steps by wrapping its module-level helpers (bench only)."""
    saved = {k: getattr(chain, k) for k in ("_ik", "nricp", "_refine")}
    ik_calls = {"n": 0}

    def ik_name():
        ik_calls["n"] += 1
        return "  track: coarse IK" if ik_calls["n"] % 2 else "  track: IK again"

    chain._ik = clock.wrap(saved["_ik"], ik_name)
    chain.nricp = clock.wrap(saved["nricp"], lambda: "  track: fine NRICP")
    chain._refine = clock.wrap(saved["_refine"], lambda: "  track: refine")
    try:
        yield
    finally:
        for k, v in saved.items():
            setattr(chain, k, v)


def scaled_meshseq(path: Path, height_m: float) -> Path:
    """A copy of a meshseq npz (Y up) scaled so that its first frame is ``height_m`` tall
    (bench/out, written once)."""
    out = MODEL_CACHE.parent / f"{path.stem}_{height_m:.2f}m.npz"
    if not out.exists():
        with np.load(path, allow_pickle=False) as z:
            v, f = np.asarray(z["vertices"], np.float64), np.asarray(z["faces"], np.int32)
        s = height_m / np.ptp(v[0, :, 1])
        np.savez(out, vertices=(v * s).astype(np.float32), faces=f)
    return out


def frozen(arrays: dict) -> dict:
    """The model's arrays read-only, as the runner hands a cached artifact to a step (the
    body model then takes them without a copy: ``BodyModel.from_arrays``)."""
    out = {}
    for k, a in arrays.items():
        a = np.array(a)
        a.setflags(write=False)
        out[k] = a
    return out


def synthesise(name: str, frames: int, model: dict, garment: str = "shirt_trousers", yaw: float | None = None,
               seed: int = 0, floor_bleed_px: int = 0, gt_edge_m: float | None = None,
               distance_m: float | None = None, bystander_m: float = 0.0,
               betas: tuple[float, ...] = ()) -> dict | None:
    """A sequence by name: a procedural motion of the body model, a CMU motion (BVH) of it, or pdance
    (pdance_front) / pjump; ``seed`` draws the sensor noise (and markers.json's); ``floor_bleed_px``
    bleeds the segmentation onto the floor around the feet (``SynthParams.floor_bleed_px``);
    ``gt_edge_m``: body-model subjects' ground truth remeshed at this edge (``SynthParams.gt_edge_m``;
    None: its default; 0: the body model's own vertices); ``distance_m``: the subject's distance from
    the camera (``SynthParams.distance_m``; None: the sequence's own); ``bystander_m``: a second
    person that far behind the subject, kept by the segmentation (``SynthParams.bystander_m``);
    ``betas``: body-model subjects' shape (``SynthParams.betas``, up to 10 values, the rest 0;
    empty: the model's mean shape, 1.69 m tall; mesh sequences keep their own)."""
    if name in MESHSEQ:
        path = MESHSEQ_DIR / f"{MESHSEQ_FILE[name]}.npz"
        if not path.exists():
            print(f"{name}: {path} absent, skipped")
            return None
        opts = dict(MESHSEQ[name], **({} if yaw is None else {"yaw_deg": yaw}))
        p = SynthParams(meshseq=scaled_meshseq(path, MESHSEQ_HEIGHT_M[MESHSEQ_FILE[name]]), n_frames=frames, seed=seed, subject=name,
                        **opts)
    elif name in BVH:
        path = BVH_DIR / BVH[name][0]
        if not path.exists():
            print(f"{name}: {path} absent, skipped")
            return None
        p = SynthParams(motion="bvh", bvh=path, bvh_start=BVH[name][1], bvh_step=BVH[name][2], n_frames=frames,
                        seed=seed, garment=garment, **BVH[name][3])
    elif name.endswith("_near"):  # a procedural motion 1.4 m away: the head and feet leave the image
        p = SynthParams(motion=name.removesuffix("_near"), n_frames=frames, seed=seed, garment=garment, distance_m=1.4)
    elif name.endswith("_side"):  # a procedural motion seen side-on (the subject's left away from the camera)
        p = SynthParams(motion=name.removesuffix("_side"), n_frames=frames, seed=seed, garment=garment, yaw_deg=90.0)
    elif name.endswith("_away"):  # a procedural motion with the subject's back to the camera
        p = SynthParams(motion=name.removesuffix("_away"), n_frames=frames, seed=seed, garment=garment, yaw_deg=180.0)
    else:
        p = SynthParams(motion=name, n_frames=frames, seed=seed, garment=garment)
    if betas and name not in MESHSEQ:
        p = replace(p, betas=tuple(float(b) for b in betas) + (0.0,) * (10 - len(betas)))
    p = replace(p, floor_bleed_px=floor_bleed_px, bystander_m=bystander_m,
                **({} if gt_edge_m is None else {"gt_edge_m": gt_edge_m}),
                **({} if distance_m is None else {"distance_m": distance_m}))
    return synth_run(p, model=model, sequence=name)


def track_sequence(model: dict, seq: dict, use_markers: bool, clock: StageClock, order=None,
                   keep_bodies: bool = True, params: chain.TrackParams = chain.TrackParams(),
                   tri_params: TriangulateParams = TriangulateParams(), head: int = 6,
                   start: dict | None = None, alignments: dict | None = None,
                   reuse_alignments: bool = False, keep_whole: tuple[int, ...] = ()) -> tuple[list, list]:
    """Run triangulate, sihks, align and track over the frames (``order``: frame indices).

    As pipeline.yaml wires it: the first frame's track step also gets the first ``head``
    frames' meshes, clouds, alignments and depth images (``@head:6``), so those frames'
    triangulate, sihks and align run before it; each frame's time counts its own steps.
    ``start``: the state of the first frame of ``order``, taken as it is (no
    initialisation; a backward pass starts from the forward pass's last state). The
    returned states keep pose, betas, trans, joints, flagged and residual_m, except the
    last, which is the chain's whole state (its velocity, visible vertices and residual
    history: what a backward pass starts from), and the states at the positions
    ``keep_whole`` of ``order`` (where a backward pass's journeys start).
    ``alignments``: a dict, filled with each frame's ``align`` result {frame: aligned} when
    ``order`` is time order; for a backward pass (``order`` reversed), the forward pass's,
    turned round as the pipeline's ``track_back`` does (:func:`inverted_alignment`):
    then neither sihks nor align runs, and a frame's time counts the inversion and the
    chain's step (the pipeline reads triangulate's result from its cache).
    ``reuse_alignments``: in time order, take each frame's ``align`` result from
    ``alignments`` (a pass after the first, as the pipeline's ``track_again`` reads the
    cached ones): neither sihks nor align runs, and a frame's time is the chain's step."""
    meta = seq["meta"]
    markers = seq["markers"] if use_markers else None
    order = list(range(len(seq["depth"])) if order is None else order)
    # made once, as the pipeline's rig stage does (scope global)
    rig = rig_run(RigParams(params.sub_body_vertices, params.markers_per_bone), model=model)["rig"]
    backward = alignments is not None and len(order) > 1 and order[1] < order[0]
    states, bodies = [], []
    prep: dict[int, tuple] = {}  # position in order -> (tri, sihks, aligned), kept while needed
    spent = {}  # position -> [wall, cpu] of its triangulate, sihks and align (backward: the inversion)

    def prepare(i: int) -> tuple:
        if i not in prep:
            before = prepare(i - 1) if i else None
            w, c = time.perf_counter(), time.process_time()
            with clock.time("triangulate"):
                tri = tri_run(tri_params, depth=seq["depth"][order[i]], meta=meta)
            tri_spent = [time.perf_counter() - w, time.process_time() - c]
            w, c = time.perf_counter(), time.process_time()
            if reuse_alignments and not backward:
                prep[i] = (tri, None, alignments.get(order[i]) if i else None)
                spent[i] = [0.0, 0.0]
                return prep[i]
            if backward:
                with clock.time("align (the forward one, turned round)"):
                    aligned = None if before is None else inverted_alignment(
                        tri["mesh_sub"], before[0]["mesh_sub"], alignments[order[i - 1]])
                prep[i] = (tri, None, aligned)
                spent[i] = [time.perf_counter() - w, time.process_time() - c]
                return prep[i]
            with clock.time("sihks"):
                s = sihks_run(SihksParams(), mesh=tri["mesh_sub"])["sihks"]
            with clock.time("align"):
                aligned = run_align(AlignParams(), mesh=tri["mesh"], mesh_sub=tri["mesh_sub"], sihks=s,
                                    mesh_sub_prev=None if before is None else before[0]["mesh_sub"],
                                    sihks_prev=None if before is None else before[1])["aligned"]
            prep[i] = (tri, s, aligned)
            if alignments is not None:
                alignments[order[i]] = aligned
            spent[i] = [time.perf_counter() - w + tri_spent[0], time.process_time() - c + tri_spent[1]]
        return prep[i]

    prev = None
    with timed_chain_steps(clock):
        for i in range(len(order)):
            tri, _, aligned = prepare(i)
            heads = {}
            if i == 0 and start is not None:
                prev = start
                states.append({k: prev[k] for k in KEPT_KEYS if k in prev})
                if keep_bodies:
                    bodies.append(np.asarray(BodyModel.from_arrays(model).forward(
                        prev["pose"], prev["betas"], prev["trans"]).vertices[0], np.float64))
                continue
            if i == 0 and head > 0:
                ahead = [prepare(j) for j in range(min(head, len(order)))]
                heads = {"mesh_head": [ahead[0][0]["mesh"]], "cloud_head": [a[0]["mesh_sub"] for a in ahead],
                         "aligned_head": [a[2] for a in ahead], "depth_head": [a[0]["depth"] for a in ahead]}
            w, c = time.perf_counter(), time.process_time()
            with clock.time("track (frame 0: init)" if i == 0 else "track"):
                out = chain.run(params, model=model, markers=markers, cloud=tri["mesh_sub"],
                                cloud_prev=None if i == 0 else prep[i - 1][0]["mesh_sub"], aligned=aligned,
                                state_prev=prev, frame=i, depth=tri["depth"], meta=meta, rig=rig, **heads)
            if i:
                clock.rows.setdefault("chain, frames >= 1", []).append(
                    (time.perf_counter() - w + spent[i][0], time.process_time() - c + spent[i][1]))
            prev = out["state"]
            for j in [j for j in prep if j < i]:  # frame i+1 needs frame i's results only
                del prep[j], spent[j]
            states.append(dict(prev) if i in keep_whole else {k: prev[k] for k in KEPT_KEYS if k in prev})
            if keep_bodies:
                bodies.append(np.asarray(out["body"].vertices, np.float64))
    if states and prev is not None:
        # the last frame's state whole: a backward pass starts from it (backward_start), as
        # the pipeline's track_back gets the forward pass's whole state, velocity included
        # (the others keep only what the figures and the smoothing read)
        states[-1] = dict(prev)
    return states, bodies


def smoothed(model: dict, states: list, params: SmoothParams = SmoothParams()) -> tuple[list, list, float]:
    """The ``smooth`` stage over the chain's states, as the pipeline runs it after ``track``:
    (states, body vertex arrays, CPU seconds for the whole sequence)."""
    c = time.process_time()
    out = smooth_run(params, state=states, model=model)
    return out["state"], [np.asarray(b.vertices, np.float64) for b in out["body"]], time.process_time() - c


def accuracy(seq: dict, states: list, bodies: list) -> dict:
    gt = [np.asarray(m.vertices, np.float64) for m in seq["gt"]]
    drift, _ = mean_abs_drift(np.stack(bodies), np.stack(gt))
    h = sequence_hausdorff({"body": bodies}, gt, percentiles=(50, 95))["body"]
    out = {"drift": drift, "h50": float(h[:, 0].mean()), "h95": float(h[:, 1].mean()), "h95max": float(h[:, 1].max()),
           "h95_frames": h[:, 1],
           "flagged": int(sum(bool(s["flagged"]) for s in states)), "joint": float("nan")}
    if seq.get("gt_params") is not None:
        truth = seq["gt_params"]["joints"]
        out["joint"] = float(np.mean([np.linalg.norm(s["joints"] - truth[i], axis=1).mean() for i, s in enumerate(states)]))
    return out


def segmented_depth(seq: dict, tri_params: TriangulateParams) -> list[dict]:
    """triangulate's depth output per frame ({"depth_mm": (H, W) uint16}, the leftovers
    dropped), as the pipeline hands it to smooth's free-space gate and to evaluate."""
    return [tri_run(tri_params, depth=d, meta=seq["meta"])["depth"] for d in seq["depth"]]


def free_space_shares(model: dict, seq: dict, bodies: list, depth: list[dict]) -> np.ndarray:
    """(T,) each frame's share of the body's in-image surface that lies in seen free space
    (``stages.evaluate.conflict.free_space_share``, against triangulate's depth image
    ``depth`` (:func:`segmented_depth`), as the pipeline's evaluate step computes it)."""
    faces = np.asarray(model["f"])
    return np.array([free_space_share(depth_view(d["depth_mm"], seq["meta"]["camera"]), v, faces)
                     for d, v in zip(depth, bodies)])


def part_errors(model: dict, seq: dict, bodies: list) -> dict:
    """Where a tracked body is wrong, per body part (``stages.body.names.BODY_PARTS``):
    {part: (T,) metres}, each frame's mean distance from the part's body vertices to the
    nearest ground-truth vertex (``stages.evaluate.metrics.sequence_figures``, as the
    pipeline's parts.json), under ``"h95"`` each frame's 95 percentile Hausdorff
    distance, and under ``"drift"`` {part: (mean |drift| of the part's vertices, its share
    of the sequence's mean |drift|)} in metres (``stages.evaluate.metrics.drift_per_pair``:
    the part's pairs' sum over the sequence's pair count, so the shares add up to the
    sequence's figure). ``bodies``: T (V, 3) tracked body vertices, camera frame, metres."""
    gt = [np.asarray(m.vertices, np.float64) for m in seq["gt"]]
    labels = vertex_parts(model["weights"])
    hd, pm = sequence_figures({"body": list(bodies)}, gt, percentiles=(95,),
                              parts={"body": (labels, len(BODY_PARTS))})
    out = {part: pm["body"][:, k] for k, part in enumerate(BODY_PARTS)}
    out["h95"] = hd["body"][:, 0]
    drift = np.abs(drift_per_pair(np.stack(bodies), np.stack(gt)))
    out["drift"] = {part: ((float(drift[:, labels == k].mean()) if (labels == k).any() else 0.0),
                           float(drift[:, labels == k].sum() / max(drift.size, 1)))
                    for k, part in enumerate(BODY_PARTS)}
    return out


def print_part_errors(errors: dict) -> None:
    """``--parts``: each part's mean error over the frames and at the three worst frames (by
    H95), then its mean |drift| and its share of the sequence's."""
    worst = np.argsort(errors["h95"])[::-1][:3]
    print("    per body part, mean distance of its vertices to the ground truth (mm): over all frames; "
          + ", ".join(f"frame {t} (H95 {1e3 * errors['h95'][t]:.0f})" for t in worst)
          + "; then its mean |drift| and its share of the sequence's (mm)")
    for part in BODY_PARTS:
        e = errors[part]
        d, share = errors["drift"][part]
        print(f"      {part:11s} {1e3 * np.mean(e):6.1f}   " + "  ".join(f"{1e3 * e[t]:6.1f}" for t in worst)
              + f"   drift {1e3 * d:5.2f}, of the whole {1e3 * share:5.2f}")


BAD_FRAME_H95_M = 0.08  # a frame the spread should point at: its output's H95 over this


ORDER = ("triangulate", "sihks", "align", "track (frame 0: init)", "track", "  track: coarse IK", "  track: fine NRICP",
         "  track: IK again", "  track: refine", "chain, frames >= 1")


def floor_accuracy(model: dict, seq: dict, body0: np.ndarray) -> dict:
    """The figures of frame 0's body carried through the frames by the ground truth's own part
    motion (stages/evaluate/floor.py): what a perfect articulated tracker from that frame 0
    would score."""
    gt = np.stack([np.asarray(m.vertices, np.float64) for m in seq["gt"]])
    carried = carried_by_reference(body0, np.asarray(model["weights"]), gt)
    h = sequence_hausdorff({"body": list(carried)}, list(gt), percentiles=(50, 95))["body"]
    return {"drift": mean_abs_drift(carried, gt)[0], "h50": float(h[:, 0].mean()), "h95": float(h[:, 1].mean())}


def print_times(clock: StageClock) -> None:
    """Medians per step; ``track: refine`` includes frame 0's refinement."""
    for name in sorted(clock.rows, key=lambda k: ORDER.index(k) if k in ORDER else len(ORDER)):
        rows = clock.rows[name]
        a = np.array(rows)
        print(f"    {name:26s} wall {np.median(a[:, 0]):6.3f} s  cpu {np.median(a[:, 1]):6.3f} s  (median of {len(a)})")


def rss_child(frames: int, model_path: Path) -> None:
    """In a fresh process: track ``frames`` frames of a 60-frame sequence played forward and back."""
    model = load_or_build_default(model_path)
    seq = synth_run(SynthParams(motion="demo", n_frames=60, seed=0), model=model, sequence="rss")
    idx = np.arange(frames) % 118
    idx = np.where(idx < 60, idx, 118 - idx)
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    track_sequence(model, seq, False, StageClock(), order=idx, keep_bodies=False)
    print(f"RSS {frames} {rss_before} {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}")


def rss_report(model_path: Path) -> None:
    print("peak RSS (ru_maxrss) of one process tracking N frames (input: 60 frames, forward and back)")
    for n in (60, 300):
        r = subprocess.run([sys.executable, __file__, "--rss-child", str(n)], capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=str(REPO)))
        line = [x for x in r.stdout.splitlines() if x.startswith("RSS ")]
        if r.returncode or not line:
            print(r.stdout, r.stderr)
            raise SystemExit(f"child for {n} frames failed")
        _, _, before, after = line[0].split()
        print(f"  {n:4d} frames: peak RSS before tracking {int(before) / 1024:7.1f} MB, after {int(after) / 1024:7.1f} MB")


def later_pass_params(pipeline: Path = REPO / "pipeline.yaml") -> dict:
    """The backward and third passes' own parameters in pipeline.yaml (``params:`` of the
    ``track_back`` and ``track_again`` nodes, less ``enabled``), which they set over the
    ``track`` node's (``params_from: track``); the two nodes must agree."""
    stages = yaml.safe_load(pipeline.read_text())["stages"]
    own = [{k: v for k, v in ((stages.get(n) or {}).get("params") or {}).items() if k != "enabled"}
           for n in ("track_back", "track_again")]
    if own[0] != own[1]:
        raise SystemExit(f"{pipeline}: track_back's params {own[0]} and track_again's {own[1]} differ; "
                         "bench/track.py runs both later passes with one set")
    return own[0]


def median_step_cpu(clock: StageClock) -> float:
    """A pass's median CPU seconds per tracked frame (frames >= 1; NaN with none)."""
    cpu = np.array(clock.rows.get("chain, frames >= 1", [(np.nan, np.nan)]))[:, 1]
    return float(np.median(cpu))


def window_length(n_frames: int, window_frames: int) -> int:
    """How many of the first frames the later passes cover (``track_back.window_frames``; 0: all)."""
    return n_frames if window_frames <= 0 else min(window_frames, n_frames)


def tiles(n_frames: int, window_frames: int, tiled: bool = BackwardParams().tiled) -> list[tuple[int, int]]:
    """[(start, stop), ...]: the backward pass's journeys, as the pipeline's ``track_back``
    makes them (``track_back.window_frames``, ``track_back.tiled``): the first window, and
    when ``tiled`` every later tile of ``window_frames`` (the last one cut at the slice's
    end); each journey runs from stop - 1 back to start."""
    n = window_length(n_frames, window_frames)
    if not tiled or n >= n_frames:
        return [(0, n)]
    return [(a, min(a + n, n_frames)) for a in range(0, n_frames, n)]


def journey_ends(n_frames: int, window_frames: int, tiled: bool = BackwardParams().tiled) -> tuple[int, ...]:
    """The frames where the backward pass's journeys start (:func:`tiles`): the forward
    states :func:`track_sequence` must keep whole (``keep_whole``)."""
    return tuple(b - 1 for _, b in tiles(n_frames, window_frames, tiled))


def backward_pass(model: dict, seq: dict, forward: list[dict], alignments: dict, params: chain.TrackParams,
                  tri_params: TriangulateParams = TriangulateParams(), window_frames: int = 0,
                  tiled: bool = BackwardParams().tiled) -> tuple[list, float]:
    """The chain run backward in time in journeys (:func:`tiles`), each from the forward
    pass's state at its last frame (``forward``: its states in time order, those at the
    journeys' last frames whole, :func:`journey_ends`; ``alignments``: its ``align``
    results per frame, turned round as the pipeline's ``track_back`` does): (the backward
    pass's states in time order, None where no journey goes (after the first window when
    not ``tiled``), as the pipeline's; its median CPU seconds per tracked frame, the
    inversion and the chain's step)."""
    clock = StageClock()
    out: list = [None] * len(forward)
    for a, b in tiles(len(forward), window_frames, tiled):
        start = backward_start(forward[b - 1])  # as the pipeline's track_back starts
        states, _ = track_sequence(model, seq, False, clock, order=list(range(a, b))[::-1], keep_bodies=False,
                                   params=params, tri_params=tri_params, start=start, alignments=alignments)
        out[a:b] = states[::-1]
    return out, median_step_cpu(clock)


def again_pass(model: dict, seq: dict, back: list[dict], alignments: dict, use_markers: bool, params: chain.TrackParams,
               tri_params: TriangulateParams = TriangulateParams()) -> tuple[list, float]:
    """The third pass, as the pipeline's ``track_again`` runs it: the chain forward again
    from the backward pass's first frame over the frames the backward pass covers
    (``back``: its states in time order, frame 0's whole; frame 0's turned round by
    :func:`backward_start`) over the backward pass's first journey, on the forward pass's
    alignments (``alignments``): (its states in time order, None after the first journey;
    its median CPU seconds per tracked frame, the chain's step alone)."""
    clock = StageClock()
    n = journeys([b for b in back if b is not None])[0][1]  # the backward pass's first journey
    states, _ = track_sequence(model, seq, use_markers, clock, order=list(range(n)), keep_bodies=False, params=params,
                               tri_params=tri_params, start=backward_start(back[0]), alignments=alignments,
                               reuse_alignments=True)
    return states + [None] * (len(back) - n), median_step_cpu(clock)


def window_seq(seq: dict, n: int) -> dict:
    """The sequence's first ``n`` frames, as :func:`accuracy` reads it (ground truth and joints)."""
    out = {**seq, "gt": seq["gt"][:n]}
    if seq.get("gt_params") is not None:
        out["gt_params"] = {**seq["gt_params"], "joints": seq["gt_params"]["joints"][:n]}
    return out


def save_states(path: Path, passes: dict[str, list[dict]]) -> None:
    """``passes`` {name: T states} -> one npz: ``<name>_<key>`` (T, ...) for pose, betas,
    trans, flagged and residual_m (a later pass with a window: its window's frames; a
    temporary file renamed into place)."""
    arrays = {f"{name}_{k}": np.stack([np.asarray(s[k]) for s in states if s is not None])
              for name, states in passes.items() for k in ("pose", "betas", "trans", "flagged", "residual_m")}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)


def random_shape(seed: int) -> np.ndarray:
    """(10,) betas drawn from the default model's population: its shape directions are
    scaled to one standard deviation of the sampled subjects (docs/body_model.md), so each
    coefficient is standard normal; seeded."""
    return np.random.default_rng(seed).standard_normal(10)


def print_shape_error(model: dict, true_betas, betas) -> None:
    """Print how far the tracked shape is from the true one, both in the rest pose: their
    heights (metres) and the RMS distance of corresponding rest vertices (mm)."""
    bm = BodyModel.from_arrays(model)
    rest = [bm.forward(np.zeros(72), np.asarray(b, np.float64)).vertices[0] for b in (true_betas, betas)]
    tall = [bm.stature_m(b) for b in (true_betas, betas)]
    rms = float(np.sqrt(np.mean(np.sum((rest[1] - rest[0]) ** 2, axis=1))))
    print(f"    shape (rest pose): height {tall[1]:.3f} m against the true {tall[0]:.3f} m; vertices {rms * 1e3:.1f} mm "
          f"RMS from the true shape's")


def run_one(model: dict, seq: dict, name: str, seed: int | None, use_markers: bool,
            params: chain.TrackParams, tri_params: TriangulateParams = TriangulateParams(),
            passes: int = 1, save: Path | None = None, later: chain.TrackParams | None = None,
            parts: bool = False, window_frames: int = 0, tiled: bool = BackwardParams().tiled) -> tuple:
    """Track one sequence, print its figures; (label, group, wall, cpu, chain figures,
    output figures, floor figures, CPU of all passes) for the summary (``group``: the label
    without the seed; the output: what the pipeline's ``smooth`` makes of the passes run).
    ``passes``: 1 the forward pass alone (smoothed); 2 also the chain backward from the
    last frame, the two fused (stages/track/passes.py, the early frames leaning on the
    backward pass); 3 (the pipeline's default) also the chain forward again from the
    backward pass's first frame, fused with the backward pass. Each pass's figures
    (smoothed) are printed too. ``save``: a folder for the states (:func:`save_states`).
    ``later``: the backward and third passes' parameters (None: ``params``). ``parts``: also
    print the output's error per body part (:func:`part_errors`). ``window_frames``: the
    backward pass's journeys and the third pass's frames (``track_back.window_frames``; 0:
    all); ``tiled``: the backward pass in journeys over every tile after the first
    (``track_back.tiled``), else the output is the forward pass's after the first window.
    Each later pass's figures are over the frames it covers."""
    later = params if later is None else later
    clock = StageClock()
    alignments: dict = {}
    n_win = window_length(len(seq["depth"]), window_frames)
    states, bodies = track_sequence(model, seq, use_markers, clock, params=params, tri_params=tri_params,
                                    alignments=alignments, keep_whole=journey_ends(len(seq["depth"]), window_frames,
                                                                                   tiled))
    raw = accuracy(seq, states, bodies)
    s_states, s_bodies, s_cpu = smoothed(model, states)
    acc = accuracy(seq, s_states, s_bodies)
    group = f"{name} ({len(bodies)} frames, {'markers.json' if use_markers else 'automatic init'})"
    label = group if seed is None else f"{group[:-1]}, seed {seed})"
    print(f"{label}:")
    print_times(clock)
    print(f"    smooth (whole sequence): cpu {s_cpu:6.3f} s")
    rows = [("chain", raw), ("smoothed", acc)]
    run = {"forward": states}
    cpus = {}
    part = "" if n_win == len(states) else f", first {n_win}"
    if passes >= 2:
        run["backward"], cpus["backward"] = backward_pass(model, seq, states, alignments, later, tri_params,
                                                          window_frames, tiled)
        n_back = sum(b is not None for b in run["backward"])
        rows.append((f"backward{', tiled' if n_back > n_win else part}",
                     accuracy(window_seq(seq, n_back), *smoothed(model, run["backward"][:n_back])[:2])))
    if passes >= 3:
        run["again"], cpus["again"] = again_pass(model, seq, run["backward"], alignments, use_markers, later, tri_params)
        rows.append((f"again{part}", accuracy(window_seq(seq, n_win), *smoothed(model, run["again"][:n_win])[:2])))
    out_bodies = s_bodies
    depth = segmented_depth(seq, tri_params)
    if passes >= 2:  # as the pipeline's smooth fuses them (the free-space gate reading the depth)
        out = smooth_run(SmoothParams(), state=states, model=model, backward=run["backward"], again=run.get("again"),
                         depth=depth, meta=seq["meta"])
        out_bodies = [np.asarray(b.vertices, np.float64) for b in out["body"]]
        rows.append(("fused", accuracy(seq, out["state"], out_bodies)))
        gated = np.flatnonzero([bool(s["gated"]) for s in out["state"]])
        if len(gated):  # what the free-space gate changed: the same fusion without it
            plain = smooth_run(replace(SmoothParams(), gate_margin=float("inf")), state=states, model=model,
                               backward=run["backward"], again=run.get("again"))
            rows.append(("fused, no gate", accuracy(seq, plain["state"],
                                                    [np.asarray(b.vertices, np.float64) for b in plain["body"]])))
        spread = np.array([float(s["pass_spread_m"]) for s in out["state"]])
        far, bad = spread > SPREAD_WARN_M, dict(rows)["fused"]["h95_frames"] > BAD_FRAME_H95_M
        print(f"    passes' spread (pass_spread_m): over {SPREAD_WARN_M * 1e3:.0f} mm at {int(far.sum())} of "
              f"{len(spread)} frames; at {int((far & bad).sum())} of the {int(bad.sum())} frames whose output H95 "
              f"is over {BAD_FRAME_H95_M * 1e3:.0f} mm")
        print(f"    free-space gate (smooth.gate_margin): one pass alone at {len(gated)} frames"
              + (f" ({', '.join(map(str, gated.tolist()))})" if len(gated) else ""))
    share = free_space_shares(model, seq, out_bodies, depth)
    print(f"    free-space share of the output (evaluate's fit.json): median {100 * np.median(share):.2f} %, "
          f"worst {100 * share.max():.2f} % (frame {int(np.argmax(share))}); frames over 1 / 2 / 5 %: "
          f"{int((share > 0.01).sum())} / {int((share > 0.02).sum())} / {int((share > 0.05).sum())}")
    if save is not None:
        init = "markers" if use_markers else "auto"
        save_states(save / f"{name}_s{seed or 0}_{init}.npz", run)
    for what, a in rows:
        print(f"    accuracy, {what:8s}: drift {a['drift'] * 1e3:5.2f} mm  H50 {a['h50'] * 1e3:5.1f} mm  H95 "
              f"{a['h95'] * 1e3:5.1f} mm  worst-frame H95 {a['h95max'] * 1e3:5.1f} mm  joint error "
              f"{a['joint'] * 1e3:5.1f} mm  flagged {a['flagged']}{'' if what in ('chain', 'smoothed') else ' (smoothed)'}",
              flush=True)
    if parts:
        print_part_errors(part_errors(model, seq, out_bodies))
    for what, cpu in cpus.items():
        print(f"    {what} chain: cpu {cpu:6.3f} s per frame (median)")
    if seq.get("gt_params") is not None:
        print_shape_error(model, seq["gt_params"]["betas"], out["state"][0]["betas"] if passes >= 2 else s_states[0]["betas"])
    floor = floor_accuracy(model, seq, s_bodies[0])
    print(f"    floor (frame 0's body moved by the ground truth's own part motion): drift "
          f"{floor['drift'] * 1e3:5.2f} mm  H50 {floor['h50'] * 1e3:5.1f} mm  H95 {floor['h95'] * 1e3:5.1f} mm")
    chain_rows = np.array(clock.rows.get("chain, frames >= 1", [(np.nan, np.nan)]))
    out = dict(rows)["fused"] if passes >= 2 else acc
    # each later pass's median step, times the share of the frames it covers (the third
    # pass covers the first window alone; a backward pass that is not tiled, too)
    cover = {k: sum(s is not None for s in run[k]) / len(states) for k in cpus}
    every = np.median(chain_rows[:, 1]) + sum(cpus[k] * cover[k] for k in cpus)
    return label, group, np.median(chain_rows[:, 0]), np.median(chain_rows[:, 1]), raw, out, floor, every


def print_summary_row(label: str, w: float, c: float, r: dict, a: dict, f: dict, every: float) -> None:
    print(f"  {label:54s} {w:7.3f} {c:7.3f} {every:7.3f} {a['drift'] * 1e3:6.2f} {a['h50'] * 1e3:6.1f} {a['h95'] * 1e3:6.1f} "
          f"{a['h95max'] * 1e3:7.1f} {a['joint'] * 1e3:6.1f} {a['flagged']:4d} {r['drift'] * 1e3:11.2f} "
          f"{f['drift'] * 1e3:11.2f}")


def parse_overrides(items: list[str]) -> dict:
    """``--set KEY=VALUE`` items -> {field: value}, values parsed as Python literals."""
    out = {}
    for kv in items:
        if "=" not in kv:
            raise SystemExit(f"--set {kv!r}: expected KEY=VALUE")
        k, v = kv.split("=", 1)
        out[k] = ast.literal_eval(v)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--sequences", nargs="+", default=["demo", "kick", "squat", "turn", "pdance", "pjump"])
    ap.add_argument("--garment", default="shirt_trousers", choices=["none", "shirt_trousers", "dress"])
    ap.add_argument("--yaw", type=float, default=None, help="mesh sequences: override the yaw (degrees)")
    ap.add_argument("--passes", type=int, choices=[1, 2, 3], default=3,
                    help="as the pipeline (the default, 3): forward, backward from the last frame, forward again "
                         "from the backward pass's first frame, the last two fused; 2: the pipeline's --set "
                         "track_again.enabled=false (forward and backward fused); 1: --set track_back.enabled=false "
                         "(forward only)")
    ap.add_argument("--forward-only", action="store_const", const=1, dest="passes", help="--passes 1")
    ap.add_argument("--save", type=Path, default=None, metavar="DIR",
                    help="write each run's tracked states (each pass's, before fusion and smoothing) to "
                         "DIR/<sequence>_s<seed>_<init>.npz, for offline study")
    ap.add_argument("--distance", type=float, default=None, metavar="M",
                    help="every sequence: the subject's distance from the camera (metres; default: each sequence's "
                         "own, 2.4 m, pjump 3.0, cmu_walk 1.7)")
    ap.add_argument("--markers", choices=["both", "yes", "no"], default="both")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override TrackParams fields, e.g. refine_iters=8 (values parsed as Python literals)")
    ap.add_argument("--later-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override TrackParams fields of the backward and third passes only, over --set and "
                         "pipeline.yaml's track_back / track_again params (e.g. fine_steps=3)")
    ap.add_argument("--seeds", type=int, default=1,
                    help="run each sequence with this many sensor-noise seeds (0, 1, ...) and print their medians: "
                         "frame 0's basin, and with it a real sequence's figures, moves with the noise")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="the first of the --seeds seeds (more draws after a run of 0 .. N-1)")
    ap.add_argument("--triangulate-set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override TriangulateParams fields, e.g. leftover_gap_px=0 floor_tol_m=0 (no leftover removal)")
    ap.add_argument("--floor-bleed", type=int, default=0, metavar="PX",
                    help="bleed the segmentation onto the floor around the feet, PX pixels wide (noise.floor_bleed)")
    ap.add_argument("--bystander", type=float, default=0.0, metavar="M",
                    help="a second person standing M metres behind the subject, kept by the segmentation "
                         "(SynthParams.bystander_m); with --triangulate-set leftover_behind_m=0 it stays in")
    ap.add_argument("--gt-edge", type=float, default=None, metavar="M",
                    help="body-model subjects: the ground truth remeshed at this edge length (metres; 0: the body "
                         "model's own vertices, the figures before 21 Dec, fourteenth; default SynthParams')")
    ap.add_argument("--betas", type=float, nargs="+", default=[], metavar="B",
                    help="body-model subjects: their shape, up to 10 coefficients (1 unit: one standard deviation of "
                         "the default model's population; the first sets the height, -2: 1.48 m, +2: 1.90 m), the rest "
                         "0; default the mean shape (1.69 m); the tracker starts from the mean shape either way")
    ap.add_argument("--random-shape", type=int, default=None, metavar="SEED",
                    help="body-model subjects: a shape drawn from the default model's population instead of --betas "
                         "(all 10 coefficients standard normal, numpy's default_rng(SEED)): a build off the first "
                         "coefficient's axis, as real people are")
    ap.add_argument("--window", type=int, default=BackwardParams().window_frames, metavar="N",
                    help="the backward pass's journeys and the third pass cover N frames (track_back.window_frames; "
                         "0: all; default "
                         "the pipeline's)")
    ap.add_argument("--tiled", choices=["yes", "no"], default="yes" if BackwardParams().tiled else "no",
                    help="the backward pass in journeys over every window after the first, fused with the forward "
                         "pass (track_back.tiled; default the pipeline's); no: the forward pass alone after the first")
    ap.add_argument("--parts", action="store_true",
                    help="also print the output's error per body part, over all frames and at the three worst")
    ap.add_argument("--rss", action="store_true")
    ap.add_argument("--rss-child", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    MODEL_CACHE.parent.mkdir(parents=True, exist_ok=True)
    if args.rss_child:
        return rss_child(args.rss_child, MODEL_CACHE)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared: wall times are upper bounds)")
    if args.rss:
        return rss_report(MODEL_CACHE)
    model = frozen(load_or_build_default(MODEL_CACHE))
    overrides = parse_overrides(args.set)
    params = replace(chain.TrackParams(), **overrides)
    if overrides:
        print(f"TrackParams overrides: {overrides}")
    later_own = {**later_pass_params(), **parse_overrides(args.later_set)}
    later = replace(params, **later_own)
    if args.passes > 1 and later_own:
        print(f"backward and third passes: {later_own} over those (pipeline.yaml's track_back / track_again"
              f"{' and --later-set' if args.later_set else ''})")
    tri_params = replace(TriangulateParams(), **parse_overrides(args.triangulate_set))
    if args.distance is not None:
        print(f"every subject {args.distance} m from the camera")
    if len(args.betas) > 10:
        ap.error(f"--betas takes at most 10 values, got {len(args.betas)}")
    if args.random_shape is not None:
        if args.betas:
            ap.error("give --betas or --random-shape, not both")
        args.betas = [round(float(b), 4) for b in random_shape(args.random_shape)]
    if args.betas:
        print(f"body-model subjects' shape: betas {args.betas} (the rest 0)")
    if args.triangulate_set or args.floor_bleed or args.bystander:
        print(f"{tri_params}; floor bleed {args.floor_bleed} px; bystander {args.bystander} m behind")
    summary = []
    for name in args.sequences:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            seq = synthesise(name, args.frames, model, args.garment, args.yaw, seed=seed, floor_bleed_px=args.floor_bleed,
                             gt_edge_m=args.gt_edge, distance_m=args.distance, bystander_m=args.bystander,
                             betas=tuple(args.betas))
            if seq is None:
                break
            settings = [False] if seq["markers"] is None else {"both": [True, False], "yes": [True], "no": [False]}[args.markers]
            for use_markers in settings:
                summary.append(run_one(model, seq, name, seed if args.seeds > 1 or args.first_seed else None, use_markers,
                                       params, tri_params, passes=args.passes, save=args.save, later=later,
                                       parts=args.parts, window_frames=args.window, tiled=args.tiled == "yes"))
    output = "the forward pass's" if args.passes == 1 else "the fused passes'"
    print(f"\nsummary (time: median per frame, frames >= 1, whole forward chain, and CPU of all {args.passes} passes "
          "(the forward chain's median plus the others', each times the share of the frames it covers); accuracy of the pipeline's output, "
          f"{output} smoothed trajectory, with the forward chain's own "
          "drift beside it, and the floor's: frame 0's body moved by the "
          "ground truth's own part motion)")
    header = (f"  {'sequence':54s} {'wall s':>7s} {'cpu s':>7s} {'all s':>7s} {'drift':>6s} {'H50':>6s} {'H95':>6s} {'maxH95':>7s} "
              f"{'joint':>6s} {'flag':>4s} {'chain drift':>11s} {'floor drift':>11s}   (mm)")
    print(header)
    for label, _, w, c, r, a, f, every in summary:
        print_summary_row(label, w, c, r, a, f, every)
    if args.seeds > 1:
        print(f"\nmedian over the {args.seeds} noise seeds, per sequence (each figure's own median)")
        print(header)
        for group in dict.fromkeys(row[1] for row in summary):
            rows = [row for row in summary if row[1] == group]
            med = [{k: float(np.median([row[i][k] for row in rows])) for k in rows[0][i]} for i in (4, 5, 6)]
            med[1]["flagged"] = int(np.median([row[5]["flagged"] for row in rows]))
            print_summary_row(group, float(np.median([row[2] for row in rows])), float(np.median([row[3] for row in rows])),
                              *med, float(np.median([row[7] for row in rows])))


if __name__ == "__main__":
    main()
