"""Benchmark: synthesis of one 512x424 frame (pose, dress, render, noise, write).

Prints the median over repeats of each step and of their sum, for the body model given
with --model (an SMPL-layout .npz, e.g. the default model's arrays) or, without it, the
toy model at about 7k vertices. Figures depend on the machine's load (it is shared).

    .venv/bin/python bench/synth.py [--model MODEL.npz] [--repeats 30]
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
from stages.body.model import BodyModel
from stages.body.toy import make_toy_model
from stages.seq.camera import KINECT_V2
from stages.seq.clothing import ClothingParams, animate, dress_rest
from stages.seq.motion import procedural
from stages.seq.noise import KinectNoise, kinect_depth
from stages.seq.render import depth_to_mm
from stages.seq.synth import R_CAM_FROM_MODEL
from stages.seq.writer import write_depth_png, write_ply


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="SMPL-layout .npz (default: toy model, ~7k vertices)")
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    arrays = dict(np.load(args.model, allow_pickle=False)) if args.model else make_toy_model(n_around=24, n_rings=10)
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
    steps = {"pose": [], "dress": [], "render+noise": [], "write": []}
    cpu = []
    with tempfile.TemporaryDirectory() as tmp:
        for t in range(args.repeats):
            c0 = time.process_time()
            a = time.perf_counter()
            out = bm.forward(pose[t], None, trans)
            b = time.perf_counter()
            surf = animate(garment, out.T_world_from_rest, clothing)[0]
            c = time.perf_counter()
            depth = depth_to_mm(kinect_depth(surf, bm.faces, KINECT_V2, np.random.default_rng([0, t]), KinectNoise()))
            d = time.perf_counter()
            write_depth_png(Path(tmp) / f"{t:06d}.png", depth)
            write_ply(Path(tmp) / f"{t:06d}.ply", Mesh(surf.astype(np.float32), bm.faces))
            e = time.perf_counter()
            cpu.append(time.process_time() - c0)
            for k, dt in zip(steps, (b - a, c - b, d - c, e - d)):
                steps[k].append(dt)
    total = np.sum([steps[k] for k in steps], axis=0)
    print(f"synthesis of one {KINECT_V2.width}x{KINECT_V2.height} frame, {bm.n_verts} vertices, "
          f"median of {args.repeats} (shared machine: load varies)")
    for k, v in steps.items():
        print(f"  {k:13s} {1e3 * np.median(v):7.1f} ms")
    print(f"  {'total':13s} {1e3 * np.median(total):7.1f} ms wall   (target < 50 ms)")
    print(f"  {'total CPU':13s} {1e3 * np.median(cpu):7.1f} ms process CPU time (all threads)")
    print(f"  dress (once per sequence) {1e3 * t_dress_once:.1f} ms")


if __name__ == "__main__":
    main()
