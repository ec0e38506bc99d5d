"""Benchmark: triangulate and SIHKS per frame on a generated 512x424 segmented body frame.

The frame: a standing figure of ellipsoids (torso, head) and capsules (arms, legs) about
2.5 m in front of a Kinect v2 style pinhole camera (fx = fy = 365, cx = 256, cy = 205),
ray-cast with open3d, with 1.5 mm Gaussian depth noise. Figures are medians over
--repeats runs, wall and CPU seconds (the machine is shared with other engineers' jobs).
The segmentation-leftover removal (``stages.track.leftovers``) is timed on that frame and
on the same frame with a second figure 0.8 m behind the first and 0.35 m to its side, as
a segmentation by depth alone would leave it.

    OMP_NUM_THREADS=1 .venv/bin/python bench/triangulate_sihks.py [--repeats 5] [--sub 3000]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from stages.o3d import o3d  # noqa: E402
from stages.track.leftovers import LeftoverParams, drop_behind, main_piece  # noqa: E402
from stages.track.sihks import SihksParams, sihks_descriptors  # noqa: E402
from stages.track.triangulate import backproject, subsample_mesh, triangulate_depth  # noqa: E402

CAMERA = {"width": 512, "height": 424, "fx": 365.0, "fy": 365.0, "cx": 256.0, "cy": 205.0}


def _capsule(p0, p1, radius):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    length = float(np.linalg.norm(p1 - p0))
    m = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=length, resolution=24, split=8)
    m += o3d.geometry.TriangleMesh.create_sphere(radius=radius).translate((0, 0, length / 2))
    m += o3d.geometry.TriangleMesh.create_sphere(radius=radius).translate((0, 0, -length / 2))
    axis = (p1 - p0) / length
    v = np.cross([0.0, 0.0, 1.0], axis)
    s, c = np.linalg.norm(v), float(axis[2])
    if s < 1e-9:
        R = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = v / s
        K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + s * K + (1 - c) * K @ K
    m.rotate(R, center=(0, 0, 0))
    return m.translate((p0 + p1) / 2)


def _ellipsoid(centre, radii):
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    m.vertices = o3d.utility.Vector3dVector(np.asarray(m.vertices) * np.asarray(radii) + np.asarray(centre))
    return m


def figure_mesh(distance_m: float = 2.5, arm_angle_deg: float = 30.0, side_m: float = 0.0):
    """Legacy open3d mesh of the figure, camera frame (y down), metres, 1.7 m tall, its
    centre ``side_m`` to the right of the optical axis."""
    z0, a = distance_m, np.deg2rad(arm_angle_deg)
    parts = [
        _ellipsoid((0, -0.25, z0), (0.17, 0.30, 0.11)),
        _ellipsoid((0, -0.72, z0), (0.09, 0.11, 0.10)),
        _capsule((-0.09, 0.05, z0), (-0.11, 0.85, z0), 0.065),
        _capsule((0.09, 0.05, z0), (0.11, 0.85, z0), 0.065),
    ]
    for side in (-1, 1):
        shoulder = np.array([side * 0.2, -0.48, z0])
        parts.append(_capsule(shoulder, shoulder + 0.6 * np.array([side * np.sin(a), np.cos(a), 0.0]), 0.045))
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    return mesh.translate((side_m, 0.0, 0.0))


def render_figure(distance_m: float = 2.5, noise_mm: float = 1.5, seed: int = 0,
                  behind: tuple[float, float] | None = None) -> np.ndarray:
    """(424, 512) uint16 depth, millimetres, 0 = background; ``behind``: (metres farther,
    metres to the side) of a second figure, also in the frame."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(figure_mesh(distance_m)))
    if behind is not None:
        other = figure_mesh(distance_m + behind[0], side_m=behind[1])
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(other))
    u, v = np.meshgrid(np.arange(CAMERA["width"], dtype=np.float32), np.arange(CAMERA["height"], dtype=np.float32))
    d = np.stack([(u - CAMERA["cx"]) / CAMERA["fx"], (v - CAMERA["cy"]) / CAMERA["fy"], np.ones_like(u)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).reshape(-1, 6)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(d.shape[:2])
    z = np.where(np.isfinite(t), t, 0.0)  # the ray direction has unit z: t is the depth
    z = z + np.random.default_rng(seed).normal(0.0, noise_mm * 1e-3, z.shape) * (z > 0)
    return np.round(z * 1000).astype(np.uint16)


def timed(fn, repeats):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return out, 1e3 * float(np.median(walls)), 1e3 * float(np.median(cpus))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sub", type=int, nargs="+", default=[1500, 2000, 3000])
    ap.add_argument("--eigen", type=int, nargs="+", default=[50, 100])
    args = ap.parse_args()
    depth = render_figure()
    print(f"frame 512x424, {(depth > 0).sum()} valid pixels; machine shared with other jobs (wall inflated)")
    (v, f, _, _), w, c = timed(lambda: triangulate_depth(depth, CAMERA), args.repeats)
    print(f"triangulate full mesh     {len(v):6d} vertices {len(f):6d} faces   wall {w:7.1f} ms  cpu {c:7.1f} ms")
    lp = LeftoverParams()
    for label, frame in (("the figure alone", depth), ("a second figure 0.8 m behind", render_figure(behind=(0.8, 0.35)))):
        points = backproject(frame, CAMERA["fx"], CAMERA["fy"], CAMERA["cx"], CAMERA["cy"])
        pieces, w, c = timed(lambda: main_piece(frame > 0, lp.gap_px, points, lp.link_m, lp.large_share), args.repeats)
        kept, w2, c2 = timed(lambda: drop_behind(pieces, points, lp.behind_m, lp.behind_jump_m, lp.large_share),
                             args.repeats)
        print(f"leftovers, {label:28s}: pieces apart  wall {w:6.1f} ms  cpu {c:6.1f} ms; surfaces behind  wall "
              f"{w2:6.1f} ms  cpu {c2:6.1f} ms, {int(pieces.sum() - kept.sum())} of {int(pieces.sum())} px dropped")
    for target in args.sub:
        (vs, fs, _), w, c = timed(lambda: subsample_mesh(v, f, target), args.repeats)
        print(f"subsample to {target:5d}        {len(vs):6d} vertices {len(fs):6d} faces   wall {w:7.1f} ms  cpu {c:7.1f} ms")
        for k in args.eigen:
            (desc, ok), w, c = timed(lambda: sihks_descriptors(vs, fs, SihksParams(n_eigen=k)), args.repeats)
            print(f"  sihks k={k:3d} on {len(vs):5d} vertices: {ok.mean() * 100:5.1f}% valid, finite {np.isfinite(desc).all()}"
                  f"   wall {w:7.1f} ms  cpu {c:7.1f} ms")


if __name__ == "__main__":
    main()
