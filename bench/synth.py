"""Benchmark: synthesis of one 512x424 frame (pose, dress, render, noise, write).

Prints the median over repeats of each step and of their sum, for the body model given
with --model (an SMPL-layout .npz), --toy (the toy model at about 7k vertices) or, by
default, the default model built from the anny data (a few seconds, cold). Then the
pipeline's own path: the embedded demo's 60-frame motion sequence synthesised in one
call (``synthesise``: batched pose, dressing, rendering with noise; no files), per frame.
Figures depend on the machine's load (it is shared); CPU (process time, all threads) is
printed beside wall time. On a loaded machine OpenBLAS's threads make small matrix
products 100x slower; compare with OPENBLAS_NUM_THREADS=1.

    OPENBLAS_NUM_THREADS=1 nice -n 5 .venv/bin/python bench/synth.py [--model MODEL.npz | --toy] [--repeats 30]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script from anywhere (make bench)

from runner.types import Mesh  # noqa: E402
from stages.body.build_default import BodyModelParams, build_default_model  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402
from stages.body.toy import make_toy_model  # noqa: E402
from stages.seq.camera import KINECT_V2  # noqa: E402
from stages.seq.clothing import ClothingParams, animate, dress_rest  # noqa: E402
from stages.seq.motion import procedural  # noqa: E402
from stages.seq.noise import KinectNoise, kinect_depth  # noqa: E402
from stages.seq.render import depth_to_mm  # noqa: E402
from stages.seq.synth import R_CAM_FROM_MODEL, SynthParams, synthesise  # noqa: E402
from stages.seq.writer import write_depth_png, write_ply  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="SMPL-layout .npz (default: build the default model)")
    ap.add_argument("--toy", action="store_true", help="the toy model at about 7k vertices instead")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    if args.model:
        arrays = dict(np.load(args.model, allow_pickle=False))
    elif args.toy:
        arrays = make_toy_model(n_around=24, n_rings=10)
    else:
        arrays = build_default_model(BodyModelParams())
    bm = BodyModel.from_arrays(arrays)
    J = bm.rest_joints(np.zeros(10))[0]
    v_rest = bm.forward(np.zeros(72)).vertices[0]
    clothing = ClothingParams(garment="shirt_trousers")
    t0 = time.perf_counter()
    garment = dress_rest(v_rest, bm.faces, bm.weights, J, clothing)
    t_dress_once = time.perf_counter() - t0
    motion = procedural("demo", args.repeats, J)
    pose = motion.pose.copy()
    from scipy.spatial.transform import Rotation

    pose[:, :3] = Rotation.from_matrix(R_CAM_FROM_MODEL @ Rotation.from_rotvec(pose[:, :3]).as_matrix()).as_rotvec()
    trans = np.array([0.0, 0.1, 2.4]) - J[0]
    names = ("pose", "dress", "render+noise", "write")
    wall = {k: [] for k in names}
    cpu = {k: [] for k in names}
    clocks = (time.perf_counter, time.process_time)
    with tempfile.TemporaryDirectory() as tmp:
        for t in range(args.repeats):
            marks = [tuple(c() for c in clocks)]
            out = bm.forward(pose[t], None, trans)
            marks.append(tuple(c() for c in clocks))
            surf = animate(garment, out.T_world_from_rest, clothing, out.vertices)[0]
            marks.append(tuple(c() for c in clocks))
            depth = depth_to_mm(kinect_depth(surf, bm.faces, KINECT_V2, np.random.default_rng([0, t]), KinectNoise()))
            marks.append(tuple(c() for c in clocks))
            write_depth_png(Path(tmp) / f"{t:06d}.png", depth)
            write_ply(Path(tmp) / f"{t:06d}.ply", Mesh(surf.astype(np.float32), bm.faces))
            marks.append(tuple(c() for c in clocks))
            for i, k in enumerate(names):
                wall[k].append(marks[i + 1][0] - marks[i][0])
                cpu[k].append(marks[i + 1][1] - marks[i][1])
    print(f"synthesis of one {KINECT_V2.width}x{KINECT_V2.height} frame, {bm.n_verts} vertices, "
          f"median of {args.repeats} (shared machine: wall time varies with its load; CPU = process time, all threads)")
    print(f"  {'step':13s} {'wall':>9s} {'CPU':>9s}")
    for k in names:
        print(f"  {k:13s} {1e3 * np.median(wall[k]):6.1f} ms {1e3 * np.median(cpu[k]):6.1f} ms")
    tw = np.sum([wall[k] for k in names], axis=0)
    tc = np.sum([cpu[k] for k in names], axis=0)
    print(f"  {'total':13s} {1e3 * np.median(tw):6.1f} ms {1e3 * np.median(tc):6.1f} ms   (target < 50 ms)")
    print(f"  dress (once per sequence) {1e3 * t_dress_once:.1f} ms")
    demo = SynthParams(motion="demo", n_frames=60, seed=0, subject="demo")
    walls, cpus = [], []
    for _ in range(3):
        t, c = time.perf_counter(), time.process_time()
        synthesise(demo, arrays)
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    print(f"demo motion sequence (60 frames, synthesise, median of 3): wall {np.median(walls):.2f} s, "
          f"CPU {np.median(cpus):.2f} s = {1e3 * np.median(walls) / 60:.1f} / {1e3 * np.median(cpus) / 60:.1f} ms per frame")


if __name__ == "__main__":
    main()
