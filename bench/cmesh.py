"""Benchmark of the consensus mesh (issue 6): build time, ARAP time, and quality.

Synthetic clothed subjects from ``stages.seq.synth`` (the default MakeHuman body model,
Kinect v2 noise). The "tracked" body of every frame is the ground-truth body parameters
(``gt_params``): this measures the consensus mesh itself, not tracking. Subject "tt" has
a turntable and a motion sequence (the mesh comes from the turntable); subject "mo" has
only a motion sequence. Quality is on the motion sequences: the figures of
specs/outputs.md (stages.evaluate.evaluate.evaluate_gt) for the body model versus the
consensus mesh reposed by ARAP, against the clothed ground truth.

Usage: .venv/bin/python bench/cmesh.py [--repeats 3] [--frames 30]
Times are wall-clock medians over repeats, with CPU time of this process beside them
(the machine is shared with other engineers: wall time includes their load).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from runner.types import Mesh
from stages.body.build_default import build_default_model
from stages.cmesh import arap, fusion, poisson, retrieve
from stages.cmesh.poisson import is_closed_manifold
from stages.evaluate.evaluate import evaluate_gt
from stages.seq.synth import SynthParams, meta_for, synthesise
from stages.track.triangulate import triangulate_depth


def timed(fn, repeats):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return out, float(np.median(walls)), float(np.median(cpus))


def sequence(model, name, params):
    s = synthesise(params, model)
    meta = meta_for(params, name, len(s.depth_mm))
    clouds = []
    for d in s.depth_mm:
        v, f, n, _ = triangulate_depth(d, meta["camera"])
        clouds.append(Mesh(v, f, vertex_normals=n))
    p = s.params
    states = [{"pose": p["pose"][t], "betas": p["betas"], "trans": p["trans"][t], "joints": p["joints"][t],
               "flagged": np.array(False)} for t in range(len(clouds))]
    return {"meta": meta, "cloud": clouds, "state": states, "gt": s.gt}


def build(model, seqs, repeats):
    state = {k: s["state"] for k, s in seqs.items()}
    meta = {k: s["meta"] for k, s in seqs.items()}
    cloud = {k: s["cloud"] for k, s in seqs.items()}
    times = {}
    r, times["retrieve"], _ = timed(lambda: retrieve.run(retrieve.RetrieveParams(), state=state, meta=meta), repeats)
    fu, times["fusion"], c_f = timed(lambda: fusion.run(fusion.FusionParams(), cloud=cloud, state=state, meta=meta,
                                                         model=model, canon=r["canon"], selection=r["selection"]),
                                     repeats)
    cm, times["poisson"], c_p = timed(lambda: poisson.run(poisson.PoissonParams(), front=fu["front"], back=fu["back"],
                                                          model=model, canon=r["canon"])["cmesh"], repeats)
    times["cpu"] = c_f + c_p
    return r, fu, cm, times


def evaluate(model, canon, cmesh, seq, repeats):
    from stages.body.model import BodyModel
    bm = BodyModel.from_arrays(model)
    posed, walls, cpus = [], [], []
    for st in seq["state"]:
        out, w, c = timed(lambda: arap.run(arap.ArapParams(), cmesh=cmesh, canon=canon, state=st, model=model),
                          repeats)
        posed.append(out["cmesh_posed"].vertices)
        walls.append(w)
        cpus.append(c)
    body = [bm.forward(s["pose"], s["betas"], s["trans"]).vertices[0] for s in seq["state"]]
    gt = [np.asarray(g.vertices, np.float64) for g in seq["gt"]]
    return evaluate_gt(body, posed, gt), float(np.median(walls)), float(np.median(cpus))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=30, help="frames of each motion sequence")
    args = ap.parse_args()
    t0 = time.perf_counter()
    model = build_default_model()
    print(f"body model: {len(model['v_template'])} vertices (built in {time.perf_counter() - t0:.1f} s)")
    betas = (0.5, -0.3, 0.2, 0, 0, 0, 0, 0, 0, 0)
    subjects = {
        "tt": {"tt_turntable": SynthParams(motion="turntable", n_frames=60, subject="tt", betas=betas, seed=1),
               "tt_motion": SynthParams(motion="demo", n_frames=args.frames, subject="tt", betas=betas, seed=2)},
        "mo": {"mo_motion": SynthParams(motion="arm_raise", n_frames=args.frames, subject="mo", garment="dress",
                                        seed=3)},
    }
    print("tracked body = ground-truth parameters (tracking not in the loop)")
    print(f"{'subject':8} {'source':9} {'cmesh V':>8} {'closed':>6} {'retrieve s':>10} {'fusion s':>9} "
          f"{'poisson s':>9} {'build s':>8} {'cpu s':>6} {'arap s/frame':>12} {'arap cpu':>8}")
    rows = []
    for subject, specs in subjects.items():
        seqs = {name: sequence(model, name, p) for name, p in specs.items()}
        r, fu, cm, times = build(model, seqs, args.repeats)
        motion = next(n for n in seqs if "motion" in n)
        figs, arap_wall, arap_cpu = evaluate(model, r["canon"], cm, seqs[motion], 1)
        total = times["retrieve"] + times["fusion"] + times["poisson"]
        print(f"{subject:8} {r['selection']['source']:9} {len(cm.vertices):8d} "
              f"{str(is_closed_manifold(cm.vertices, cm.faces)):>6} {times['retrieve']:10.3f} {times['fusion']:9.2f} "
              f"{times['poisson']:9.2f} {total:8.2f} {times['cpu']:6.2f} {arap_wall:12.3f} {arap_cpu:8.3f}")
        rows.append((subject, motion, figs))
    print("\nquality on the motion sequences (metres; reduction_pct = 100 (body - cmesh) / body)")
    print(f"{'sequence':10} {'mesh':6} {'drift':>8} {'H50':>8} {'H75':>8} {'H95':>8}")
    for subject, motion, figs in rows:
        for name in ("body", "cmesh"):
            f = figs[name]
            h = f["hausdorff_m"]
            print(f"{motion:10} {name:6} {f['drift_mean_abs_m']:8.4f} {h['50']:8.4f} {h['75']:8.4f} {h['95']:8.4f}")
        red = figs["reduction_pct"]
        print(f"{motion:10} {'red %':6} {red['drift']:8.1f} {red['50']:8.1f} {red['75']:8.1f} {red['95']:8.1f}")


if __name__ == "__main__":
    main()
