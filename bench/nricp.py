"""Benchmark: our NRICP (stages/track/nricp.py) against trimesh.registration.nricp_amberg.

Same source and target for both, figures are medians over --repeats runs (wall and CPU
seconds: the machine is shared, CPU time is the steadier figure). The final residual is
measured the same way for both results: distance from each deformed source vertex to the
target surface (open3d RaycastingScene.compute_distance), mean and median; for the mesh
pair, whose vertices correspond, also the mean error against the true vertex positions.

Pairs (need ../shared/data/meshseq/pdance.npz):
  mesh   pdance frame 0 -> frame 2, whole 7061-vertex meshes (no camera: visibility off)
  depth  the same frames rendered at 2.5 m (512x424, Kinect v2 intrinsics), triangulated:
         mesh_sub of frame 0 (about 2000 vertices) -> full point-cloud mesh of frame 2

    .venv/bin/python bench/nricp.py [--repeats 3] [--pairs mesh depth]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")  # pykdtree uses OpenMP: one thread, as the chain runs per worker

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from runner.types import Mesh  # noqa: E402
from stages.o3d import o3d  # noqa: E402
from stages.track.meshops import vertex_normals  # noqa: E402
from stages.track.nricp import NricpParams, nricp  # noqa: E402
from stages.track.triangulate import subsample_mesh, triangulate_depth  # noqa: E402

PDANCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshseq" / "pdance.npz"
CAMERA = {"width": 512, "height": 424, "fx": 365.0, "fy": 365.0, "cx": 256.0, "cy": 205.0}


def to_camera(v: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """pdance (Y up, metres) to the camera frame: turned 180 degrees about x, the mean of
    the reference frame ``ref`` 2.5 m in front of the camera."""
    flip = np.array([1.0, -1.0, -1.0])
    return np.asarray(v, np.float64) * flip - (np.asarray(ref, np.float64) * flip).mean(axis=0) + [0.0, 0.0, 2.5]


def render(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    u, w = np.meshgrid(np.arange(CAMERA["width"], dtype=np.float32), np.arange(CAMERA["height"], dtype=np.float32))
    d = np.stack([(u - CAMERA["cx"]) / CAMERA["fx"], (w - CAMERA["cy"]) / CAMERA["fy"], np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(d.shape[:2])
    return np.round(np.where(np.isfinite(t), t, 0.0) * 1000).astype(np.uint16)


def surface_distance(pts: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()


def timed(fn, repeats: int):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return out, float(np.median(walls)), float(np.median(cpus))


def report(name, out, wall, cpu, tv, tf, gt=None):
    d = surface_distance(out, tv, tf)
    line = f"  {name:34s} wall {wall:7.2f} s  cpu {cpu:7.2f} s  residual mean {d.mean() * 1e3:6.2f} mm  median {np.median(d) * 1e3:6.2f} mm"
    if gt is not None:
        line += f"  vertex error {np.linalg.norm(out - gt, axis=1).mean() * 1e3:6.2f} mm"
    print(line, flush=True)
    return wall, cpu, d.mean()


def run_pair(label, sv, sf, tv, tf, repeats, params, gt=None):
    print(f"{label}: source {len(sv)} vertices, target {len(tv)} vertices")
    src = Mesh(sv, sf, vertex_normals(sv, sf))
    dst = Mesh(tv, tf, vertex_normals(tv, tf))
    d0 = surface_distance(sv, tv, tf)
    print(f"  {'before':34s} residual mean {d0.mean() * 1e3:6.2f} mm  median {np.median(d0) * 1e3:6.2f} mm"
          + (f"  vertex error {np.linalg.norm(sv - gt, axis=1).mean() * 1e3:6.2f} mm" if gt is not None else ""))
    (ours, diag), w, c = timed(lambda: nricp(src, dst, None, params), repeats)
    ow, oc, ores = report(f"ours ({len(diag['n_valid'])} solves)", ours, w, c, tv, tf, gt)
    ours2, w2, c2 = timed(lambda: nricp(src, dst, None, replace(params, n_steps=4, iters_per_step=2))[0], repeats)
    report("ours, 4 steps x 2 (chain's setting)", ours2, w2, c2, tv, tf, gt)
    c2f = None
    if len(sv) > 3000:
        ours3, w3, c3 = timed(lambda: nricp(src, dst, None, replace(params, coarse_vertices=2000, fine_steps=1,
                                                                    fine_iters=2))[0], repeats)
        c2f = report("ours, coarse to fine (2000 + 2 full)", ours3, w3, c3, tv, tf, gt)
    s_mesh = trimesh.Trimesh(sv, sf, process=False)
    t_mesh = trimesh.Trimesh(tv, tf, process=False)
    # use_faces=False: closest points on faces need the rtree package, which is not installed;
    # the k-d tree over target vertices is what ours uses too
    ref, w, c = timed(lambda: trimesh.registration.nricp_amberg(s_mesh, t_mesh, use_faces=False), max(1, repeats // 2))
    tw, tc, tres = report("trimesh nricp_amberg", ref, w, c, tv, tf, gt)
    print(f"  speed-up wall {tw / ow:5.1f}x, cpu {tc / oc:5.1f}x; residual ours/trimesh {ores / tres:4.2f}")
    if c2f is not None:
        print(f"  coarse to fine: speed-up wall {tw / c2f[0]:5.1f}x, cpu {tc / c2f[1]:5.1f}x; residual ours/trimesh "
              f"{c2f[2] / tres:4.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--pairs", nargs="+", default=["mesh", "depth"], choices=["mesh", "depth"])
    ap.add_argument("--frames", type=int, nargs=2, default=[0, 2])
    args = ap.parse_args()
    if not PDANCE.exists():  # skipped, as the other benchmarks skip what needs ../shared (make bench goes on)
        print(f"nricp: {PDANCE} absent, skipped")
        return
    data = np.load(PDANCE, allow_pickle=False)
    f = data["faces"].astype(np.int64)
    ref = data["vertices"][args.frames[0]]
    a, b = (to_camera(data["vertices"][i], ref) for i in args.frames)
    print("machine shared with other engineers' jobs: wall times are inflated, CPU times steadier")
    if "mesh" in args.pairs:
        run_pair("mesh pair (pdance, whole meshes)", a, f, b, f, args.repeats, NricpParams(use_visibility=False), gt=b)
        sub_v, sub_f, _ = subsample_mesh(a, f, 2000)
        print("  (ours on a 2000-vertex decimation of the same source:)")
        (ours, diag), w, c = timed(
            lambda: nricp(Mesh(sub_v, sub_f), Mesh(b, f, vertex_normals(b, f)), None, NricpParams(use_visibility=False)),
            args.repeats)
        report(f"ours, {len(sub_v)}-vertex source", ours, w, c, b, f)
    if "depth" in args.pairs:
        va, fa, _, _ = triangulate_depth(render(a, f), CAMERA)
        vb, fb, _, _ = triangulate_depth(render(b, f), CAMERA)
        sv, sf, _ = subsample_mesh(va, fa, 2000)
        run_pair("depth pair (pdance rendered, mesh_sub -> mesh)", sv.astype(np.float64), sf, vb.astype(np.float64), fb,
                 args.repeats, NricpParams())


if __name__ == "__main__":
    main()
