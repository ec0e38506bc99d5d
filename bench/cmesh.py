"""Benchmark of the consensus mesh (issue 6): quality against ground truth, build and ARAP times.

Subjects, each a turntable sequence (the consensus mesh is built from it) plus a motion
sequence (where it is evaluated), rendered as Kinect v2 depth (stages/seq/synth.py):

- ``demo``: the default body model in shirt and trousers, the pipeline's demo subject
  (turntable 36 frames, the ``demo`` motion);
- ``dress``: the default body model in a dress (turntable 36 frames, the ``demo`` motion);
- ``pdance``: ../shared/data/meshseq/pdance.npz (a real clothed mesh sequence, its own
  topology, at its own scale, 1.98 m), the turntable made from its first frame as the paper
  did with its ground truth, the motion every 2nd frame. Its first frame is a wide dance
  pose seen side-on, outside what the automatic start is built for (a standing subject):
  frame 0 is fitted with its 95th percentile 350 mm off, and the motion never recovers;
- ``pdance_back``: the same mesh sequence as bench/track.py's ``pdance`` (scaled to 1.75 m,
  from its frame 24, the dancer's back to the camera), the turntable made from that frame;
- ``pdance_front``: the same mesh sequence as bench/track.py's ``pdance_front`` (scaled to
  1.75 m, from its frame 24, the dancer facing the camera), the turntable made from that
  frame, the motion every frame from there;
- ``pjump``: ../shared/data/meshseq/pjump.npz as bench/track.py's ``pjump`` (from its frame
  96, side-on, 3 m away; its head is cut off), the turntable made from that frame.

The body states that drive retrieve/fusion/poisson/arap are either the true parameters
(``true``, body-model subjects only: isolates the consensus-mesh stages) or tracked
(``tracked``: the pipeline's tracking path, bench/track.py's ``track_sequence``: triangulate,
sihks, align and track per frame, frame 0 from markers.json when the sequence has one, else
automatic and judged by the frames after it; then, as the pipeline's default since 23 Dec
(nineteenth), the backward pass from the last frame, and since 24 Dec (twenty-sixth) the
third pass, forward again from the backward pass's first frame (``--passes 2`` or 1: not;
``--forward-only``: ``--passes 1``); then fused and smoothed over time by the ``smooth``
stage, as the pipeline does. Until 21 Dec
(fourteenth) this was the chain alone, without the ``align`` step and the look ahead).
Quality is the figures of specs/outputs.md as the evaluate stage computes them
(stages.evaluate.evaluate.evaluate_gt) for the tracked body versus the reposed consensus
mesh, on the motion sequence. Times: wall-clock medians over ``--repeats`` with this
process's CPU time beside them (the machine is shared: wall time includes others' load).

Usage: nice -n 5 .venv/bin/python bench/cmesh.py [--subjects demo dress pdance pdance_front pdance_back pjump]
       [--states true tracked] [--seeds 3] [--side-align off on]
       [--frames 60] [--repeats 3] [--snap 0.01 ...] [--icp 0.03] [--surface 15 7 1] [--topology poisson|body]
       [--gt-edge 0.018]

The body-model subjects' ground truth is their clothed surface remeshed with vertices of its
own (``SynthParams.gt_edge_m``, as real ground truth has them; ``--gt-edge 0``: the body
model's own vertices, the figures before 21 Dec, fourteenth).

Each consensus-mesh row comes twice: reposed by ARAP alone (``cmesh``) and then fitted to
each frame's depth along its normals by the ``surface`` stage (``fitN``, its offsets
smoothed over N frames; stages/cmesh/surface.py), the pipeline's output.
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

from stages.body.build_default import load_or_build_default  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402
from stages.cmesh import arap, fusion, poisson, retrieve, surface  # noqa: E402
from stages.cmesh.poisson import is_closed_manifold  # noqa: E402
from stages.evaluate.evaluate import evaluate_gt  # noqa: E402
from stages.seq.synth import SynthParams, run as synth_run  # noqa: E402
from stages.track import chain, smooth  # noqa: E402
from stages.track.passes import BackwardParams  # noqa: E402
from stages.track.triangulate import TriangulateParams, run as tri_run  # noqa: E402
import track as bench_track  # noqa: E402

MESHSEQ = REPO.parent / "shared" / "data" / "meshseq"
MODEL_CACHE = REPO / "bench" / "out" / "default_body.npz"


def subjects(n_frames: int, gt_edge_m: float = SynthParams().gt_edge_m) -> dict[str, dict[str, SynthParams]]:
    """{subject: {sequence name: SynthParams}}: the turntable first, then the motion
    (``gt_edge_m``: the body-model subjects' ground truth, ``SynthParams.gt_edge_m``)."""
    out = {}
    for subject, garment in (("demo", "shirt_trousers"), ("dress", "dress")):
        out[subject] = {
            f"{subject}_turntable": SynthParams(motion="turntable", n_frames=36, seed=1, subject=subject,
                                                kind="turntable", garment=garment, gt_edge_m=gt_edge_m),
            f"{subject}_motion": SynthParams(motion="demo", n_frames=n_frames, seed=0, subject=subject,
                                             garment=garment, gt_edge_m=gt_edge_m)}
    pdance = MESHSEQ / "pdance.npz"
    if pdance.is_file():
        out["pdance"] = {
            "pdance_turntable": SynthParams(meshseq=pdance, motion="turntable", n_frames=36, seed=1,
                                            subject="pdance", kind="turntable"),
            "pdance_motion": SynthParams(meshseq=pdance, motion="demo", meshseq_step=2, n_frames=n_frames, seed=0,
                                         subject="pdance")}
        # the frames and view of bench/track.py's pdance_front: scaled to 1.75 m, from its
        # frame 24, the dancer facing the camera 2.4 m away; the turntable spins that frame
        out["pdance_front"] = track_view("pdance_front", n_frames)
        # and bench/track.py's pdance: the same frames with the dancer's back to the camera
        out["pdance_back"] = track_view("pdance", n_frames)
    if (MESHSEQ / "pjump.npz").is_file():
        # bench/track.py's pjump (from its frame 96, side-on, 3 m away; the head cut off)
        out["pjump"] = track_view("pjump", n_frames)
    return out


def track_view(name: str, n_frames: int) -> dict[str, SynthParams]:
    """A subject seen as bench/track.py's mesh sequence ``name`` is (its scale, first frame,
    view): a turntable spun from that frame, then the motion from it."""
    opts = dict(bench_track.MESHSEQ[name])
    file = bench_track.MESHSEQ_FILE[name]
    scaled = bench_track.scaled_meshseq(MESHSEQ / f"{file}.npz", bench_track.MESHSEQ_HEIGHT_M[file])
    return {f"{name}_turntable": SynthParams(meshseq=scaled, motion="turntable", n_frames=36, seed=1, subject=name,
                                             kind="turntable", **opts),
            f"{name}_motion": SynthParams(meshseq=scaled, motion="demo", n_frames=n_frames, seed=0, subject=name,
                                          **opts)}


def timed(fn, repeats: int):
    """(result of the last call, median wall s, median CPU s)."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, float(np.median(walls)), float(np.median(cpus))


def sequence(model: dict, name: str, params: SynthParams) -> dict:
    s = synth_run(params, model=model, sequence=name)
    tri = [tri_run(TriangulateParams(), depth=d, meta=s["meta"]) for d in s["depth"]]
    return {"meta": s["meta"], "markers": s["markers"], "gt": s["gt"], "gt_params": s["gt_params"],
            "cloud": [t["mesh"] for t in tri], "cloud_sub": [t["mesh_sub"] for t in tri], "depth": s["depth"],
            "segmented": [t["depth"] for t in tri]}


def true_states(seq: dict) -> list[dict]:
    p = seq["gt_params"]
    return [{"pose": p["pose"][t], "betas": p["betas"], "trans": p["trans"][t], "joints": p["joints"][t],
             "flagged": np.array(False)} for t in range(len(seq["cloud"]))]


def tracked_states(seq: dict, model: dict, passes: int = 3) -> tuple[list[dict], float]:
    """The tracked states as the pipeline makes them (bench/track.py's ``track_sequence``:
    triangulate, sihks, align and track per frame, frame 0 from markers.json when the
    sequence has one, else automatic and judged by the frames after it; with ``passes`` 2
    also the backward pass, ``track_back``; with 3, the pipeline's default, the third pass
    too, ``track_again``; both later passes with pipeline.yaml's own parameters for them,
    :func:`bench_track.later_pass_params`, over the pipeline's window of first frames), then the ``smooth`` stage (which fuses the passes); (states,
    median CPU s per frame of the forward chain, frames >= 1)."""
    clock = bench_track.StageClock()
    alignments: dict = {}
    marked = seq["markers"] is not None
    window = BackwardParams().window_frames  # the later passes' window, as the pipeline's
    states, _ = bench_track.track_sequence(model, seq, marked, clock, keep_bodies=False, alignments=alignments,
                                           keep_whole=bench_track.journey_ends(len(seq["depth"]), window))
    later = replace(chain.TrackParams(), **bench_track.later_pass_params())  # as pipeline.yaml sets them
    back = bench_track.backward_pass(model, seq, states, alignments, later, window_frames=window)[0] if passes >= 2 else None
    again = bench_track.again_pass(model, seq, back, alignments, marked, later)[0] if passes >= 3 else None
    out = smooth.run(smooth.SmoothParams(), state=states, model=model, backward=back, again=again,
                     depth=seq["segmented"], meta=seq["meta"])["state"]  # as pipeline.yaml wires smooth
    return out, float(np.median([c for _, c in clock.rows["chain, frames >= 1"]]))


def build(model: dict, seqs: dict, states: dict, repeats: int, fusion_params: fusion.FusionParams,
          poisson_params: poisson.PoissonParams = poisson.PoissonParams()) -> tuple[dict, dict, object, dict]:
    """retrieve, fusion, poisson for one subject; (retrieve out, fusion out, cmesh, times)."""
    meta = {k: s["meta"] for k, s in seqs.items()}
    cloud = {k: s["cloud"] for k, s in seqs.items()}

    def once():
        r = retrieve.run(retrieve.RetrieveParams(), state=states, meta=meta)
        fu = fusion.run(fusion_params, cloud=cloud, state=states, meta=meta, model=model,
                        canon=r["canon"], selection=r["selection"])
        cm = poisson.run(poisson_params, front=fu["front"], back=fu["back"], model=model,
                         canon=r["canon"])["cmesh"]
        return r, fu, cm

    (r, fu, cm), wall, cpu = timed(once, repeats)
    return r, fu, cm, {"wall": wall, "cpu": cpu}


def evaluate(model: dict, bm: BodyModel, r: dict, cmesh, seq: dict, states: list[dict],
             params: arap.ArapParams, surface_params: surface.SurfaceParams | None = None
             ) -> tuple[dict, float, float, dict | None, float | None]:
    """outputs.md figures of body vs reposed consensus mesh; (metrics, ARAP median wall, CPU
    s/frame, metrics with the ``surface`` step after ARAP (None without ``surface_params``),
    its CPU s/frame)."""
    posed, walls, cpus = [], [], []
    for st in states:
        out, w, c = timed(lambda: arap.run(params, cmesh=cmesh, canon=r["canon"], state=st, model=model), 1)
        posed.append(out["cmesh_posed"])
        walls.append(w)
        cpus.append(c)
    body = [bm.forward(s["pose"], s["betas"], s["trans"]).vertices[0] for s in states]
    gt = [np.asarray(g.vertices, np.float64) for g in seq["gt"]]
    figs = evaluate_gt(body, [m.vertices for m in posed], gt)
    if surface_params is None:
        return figs, float(np.median(walls)), float(np.median(cpus)), None, None
    c = time.process_time()
    fitted = surface.fit_sequence(posed, seq["cloud_sub"], surface_params)
    fit_cpu = (time.process_time() - c) / max(len(posed), 1)
    return (figs, float(np.median(walls)), float(np.median(cpus)),
            evaluate_gt(body, [m.vertices for m in fitted], gt), fit_cpu)


def fmt(x, spec):
    return "   n/a" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", nargs="+", default=["demo", "dress", "pdance"])
    ap.add_argument("--states", nargs="+", default=["true", "tracked"], choices=["true", "tracked"])
    ap.add_argument("--frames", type=int, default=60, help="frames of each motion sequence")
    ap.add_argument("--passes", type=int, choices=[1, 2, 3], default=3,
                    help="tracking passes, as bench/track.py's --passes (3: the pipeline's default; 2: --set "
                         "track_again.enabled=false; 1: --set track_back.enabled=false)")
    ap.add_argument("--forward-only", action="store_const", const=1, dest="passes", help="--passes 1")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the build (median)")
    ap.add_argument("--snap", type=float, nargs="+", default=[arap.ArapParams().snap_m],
                    help="ArapParams.snap_m values to evaluate (metres)")
    ap.add_argument("--surface", type=int, nargs="*", default=[surface.SurfaceParams().window],
                    help="also evaluate the surface step after ARAP with these SurfaceParams.window values "
                         "(none: ARAP alone)")
    ap.add_argument("--fill-unseen", choices=["off", "on"], default="on" if surface.SurfaceParams().fill_unseen
                    else "off", help="SurfaceParams.fill_unseen: a vertex keeps its offset through the frames "
                                     "where no ray answered for it")
    ap.add_argument("--icp", type=float, default=fusion.FusionParams().icp_max_m,
                    help="FusionParams.icp_max_m (metres; 0: off)")
    ap.add_argument("--topology", choices=["poisson", "body"], default=poisson.PoissonParams().topology,
                    help="PoissonParams.topology: the Poisson surface's own vertices or the body model's")
    ap.add_argument("--gt-edge", type=float, default=SynthParams().gt_edge_m, metavar="M",
                    help="body-model subjects' ground truth remeshed at this edge (metres; 0: the body model's "
                         "own vertices)")
    ap.add_argument("--side-align", nargs="+", choices=["off", "on"], default=["off" if not
                    fusion.FusionParams().side_align else "on"], metavar="off|on",
                    help="FusionParams.side_align values to build with, each its own rows (place the back by "
                         "the side views; rows of the value that is not the default are labelled subject+side or "
                         "subject-side)")
    ap.add_argument("--seeds", type=int, default=1, metavar="N",
                    help="N sensor-noise draws per subject (draw k adds k to the turntable's and the motion's "
                         "seeds; draw 0 is the default), each a row, then the medians of reduction_pct")
    args = ap.parse_args()
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    MODEL_CACHE.parent.mkdir(parents=True, exist_ok=True)
    model = load_or_build_default(MODEL_CACHE)
    bm = BodyModel.from_arrays(model)
    base = subjects(args.frames, args.gt_edge)
    # one entry per draw: "subject" for draw 0 alone, "subject#k" with --seeds
    specs = {(name if args.seeds == 1 else f"{name}#{k}"): {n: replace(p, seed=p.seed + k) for n, p in seqs.items()}
             for name, seqs in base.items() for k in range(args.seeds)}
    wanted = [s for name in args.subjects for s in ([name] if args.seeds == 1 else
                                                    [f"{name}#{k}" for k in range(args.seeds)])]
    rows = []
    for subject in wanted:
        if subject not in specs:
            print(f"{subject}: skipped (no data)")
            continue
        seqs = {name: sequence(model, name, p) for name, p in specs[subject].items()}
        turntable, motion = list(seqs)
        for kind in args.states:
            if kind == "true" and seqs[motion]["gt_params"] is None:
                continue
            if kind == "true":
                states = {n: true_states(s) for n, s in seqs.items()}
                track_s = None
            else:
                tracked = {n: tracked_states(s, model, passes=args.passes) for n, s in seqs.items()}
                states = {n: st for n, (st, _) in tracked.items()}
                track_s = float(np.median([s for _, s in tracked.values()]))
            for side in args.side_align:
                rows += build_and_evaluate(args, model, bm, seqs, states, motion, subject, kind, side == "on",
                                           track_s)
    print_tables(rows, args.seeds)


def build_and_evaluate(args, model: dict, bm: BodyModel, seqs: dict, states: dict, motion: str, subject: str,
                       kind: str, side_align: bool, track_s: float | None) -> list[tuple]:
    """One consensus mesh of ``subject`` from ``states`` (``side_align`` as asked), evaluated
    on its motion sequence at every ``--snap`` and ``--surface``: the table rows."""
    rows = []
    if side_align != fusion.FusionParams().side_align:  # the draw's "#k" stays last
        name, _, draw = subject.partition("#")
        subject = f"{name}{'+side' if side_align else '-side'}" + (f"#{draw}" if draw else "")
    fusion_params = fusion.FusionParams(icp_max_m=args.icp, side_align=side_align)
    r, fu, cm, times = build(model, seqs, states, args.repeats, fusion_params,
                             poisson.PoissonParams(topology=args.topology))
    closed = is_closed_manifold(cm.vertices, cm.faces)
    sel = r["selection"]
    al = fu["alignment"]
    print(f"{subject} {kind}: back shift by the side views (mm) "
          f"{np.round(np.asarray(al['shift_m']) * 1000, 1).tolist()}, applied {al['applied']}, "
          f"pairs per side (to front, to back) {[row['pairs'] for row in al['sides']]}; consensus mesh "
          f"{len(cm.vertices)} vertices, {np.ptp(cm.vertices[:, 1]):.3f} m tall", flush=True)
    for snap in args.snap:
        figs, aw, ac, _, _ = evaluate(model, bm, r, cm, seqs[motion], states[motion],
                                      arap.ArapParams(snap_m=snap))
        rows.append((subject, kind, snap, "cmesh", figs, times, aw, ac, closed, len(sel["front"]),
                     len(sel["back"]), track_s, None))
        for window in args.surface:
            _, _, _, fit, fc = evaluate(model, bm, r, cm, seqs[motion], states[motion],
                                        arap.ArapParams(snap_m=snap),
                                        surface.SurfaceParams(window=window, fill_unseen=args.fill_unseen == "on"))
            rows.append((subject, kind, snap, f"fit{window}", fit, times, aw, ac, closed, len(sel["front"]),
                         len(sel["back"]), track_s, fc))
        print(f"done {subject} {kind} snap {snap}: {time.strftime('%H:%M:%S')}", file=sys.stderr, flush=True)
    return rows


def print_tables(rows: list[tuple], seeds: int) -> None:
    print("figures on the motion sequence (mm; red % = 100 (body - cmesh) / body, outputs.md reduction_pct)")
    print("(mesh: body = the tracked body; cmesh = ARAP alone; fitN = ARAP, then the surface step with a "
          "window of N frames)")
    print(f"{'subject':18} {'states':7} {'snap':>4} {'mesh':6} {'drift':>6} {'H50':>6} {'H75':>6} {'H95':>6}")
    for subject, kind, snap, label, figs, *_ in rows:
        for name in (("body", "cmesh") if label == "cmesh" else ("cmesh",)):
            f = figs[name]
            h = f["hausdorff_m"]
            print(f"{subject:18} {kind:7} {snap * 100:4.1f} {name if name == 'body' else label:6} "
                  f"{fmt(f['drift_mean_abs_m'] * 1000, '6.2f')} "
                  f"{h['50'] * 1000:6.2f} {h['75'] * 1000:6.2f} {h['95'] * 1000:6.2f}")
        red = figs["reduction_pct"]
        print(f"{subject:18} {kind:7} {snap * 100:4.1f} {'red %':6} " + " ".join(fmt(red[k], "6.1f")
                                                                            for k in ("drift", "50", "75", "95")))
    if seeds > 1:
        print(f"\nmedians over {seeds} noise draws (reduction_pct drift / 50 / 75 / 95; min .. max)")
        groups: dict = {}
        for subject, kind, snap, label, figs, *_ in rows:
            groups.setdefault((subject.split("#")[0], kind, snap, label), []).append(figs["reduction_pct"])
        for (subject, kind, snap, label), reds in groups.items():
            cells = []
            for k in ("drift", "50", "75", "95"):
                v = np.array([r[k] for r in reds], np.float64)
                cells.append(f"{np.median(v):+6.1f} ({v.min():+.1f} .. {v.max():+.1f})")
            print(f"{subject:18} {kind:7} {snap * 100:4.1f} {label:6} " + "  ".join(cells))
    print("\ntimes (s; medians; wall / CPU of this process)")
    print(f"{'subject':18} {'states':7} {'closed':>6} {'front':>5} {'back':>4} {'build wall':>10} {'build cpu':>9} "
          f"{'arap/frame':>10} {'arap cpu':>8} {'fit cpu':>7} {'track/frame':>11}")
    for subject, kind, snap, label, figs, times, aw, ac, closed, nf, nb, track_s, fc in rows:
        if label != "cmesh":
            continue
        fcs = [r[-1] for r in rows if r[:3] == (subject, kind, snap) and r[-1] is not None]
        print(f"{subject:18} {kind:7} {str(closed):>6} {nf:5d} {nb:4d} {times['wall']:10.2f} {times['cpu']:9.2f} "
              f"{aw:10.3f} {ac:8.3f} {fmt(float(np.median(fcs)) if fcs else None, '7.3f')} {fmt(track_s, '11.2f')}")


if __name__ == "__main__":
    main()
