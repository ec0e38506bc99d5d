"""Benchmark: report generation for one 300-frame sequence (target, issue 7: at most 20 s).

Times the two steps that make the report's content: the ``render`` stage (key-frame
contact sheet: 4 frames x input / body / CMesh, 512x424 raycasts) and ``write_report``
(reads metrics.json, params.npz, render.png; writes report.html with inline SVG plots).
Inputs are synthetic: a 7k-vertex body-sized ellipsoid mesh, a 10k-vertex consensus
mesh, a 25k-point triangulated input per frame, metrics of 300 frames. Prints medians
over repeats; the machine is shared with other engineers, so figures are upper bounds.

    .venv/bin/python bench/report.py [--frames 300] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runner.types import Mesh  # noqa: E402
from stages.evaluate import params, render, report  # noqa: E402
from stages.o3d import o3d  # noqa: E402

META = {"fps": 30.0, "camera": {"width": 512, "height": 424, "fx": 365.0, "fy": 365.0, "cx": 256.0, "cy": 205.0}}


def ellipsoid(n_target: int, centre) -> Mesh:
    """A body-sized ellipsoid triangle mesh with about n_target vertices, metres, camera frame."""
    s = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=max(int(np.sqrt(n_target / 2)), 4))
    return Mesh(np.asarray(s.vertices) * [0.25, 0.85, 0.15] + centre, np.asarray(s.triangles))


def front_grid(n_side: int, centre) -> Mesh:
    """A triangulated depth-like surface patch (n_side^2 points), metres, camera frame."""
    u, v = np.meshgrid(np.linspace(-0.25, 0.25, n_side), np.linspace(-0.85, 0.85, n_side))
    z = centre[2] - 0.15 * np.sqrt(np.clip(1 - (u / 0.25) ** 2, 0, 1))
    pts = np.stack([u + centre[0], v + centre[1], z], -1).reshape(-1, 3)
    i = np.arange(n_side * n_side).reshape(n_side, n_side)[:-1, :-1].ravel()
    f = np.concatenate([np.stack([i, i + 1, i + n_side], 1), np.stack([i + 1, i + n_side + 1, i + n_side], 1)])
    return Mesh(pts, f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    T = args.frames
    rng = np.random.default_rng(0)
    path = np.cumsum(rng.normal(scale=0.004, size=(T, 3)), axis=0) + [0.0, 0.0, 2.5]
    body = [ellipsoid(7000, p) for p in path]
    cmesh = [ellipsoid(10000, p + [0.0, 0.0, -0.01]) for p in path]
    cloud = [front_grid(158, p) for p in path]
    per = {k: list(rng.uniform(0.005, 0.02, T)) for k in ("50", "75", "95")}
    fig = {"drift_mean_abs_m": 0.002, "hausdorff_m": {k: float(np.mean(v)) for k, v in per.items()}}
    metrics = {"frames": T, "body": fig, "cmesh": fig, "reduction_pct": {"drift": 10.0, "50": 1.0, "75": 2.0, "95": 3.0},
               "per_frame": {n: {"drift_m": list(rng.uniform(0, 0.004, T - 1)), "hausdorff_m": per}
                             for n in ("body", "cmesh")}}
    state = [{"pose": np.zeros(72), "betas": np.zeros(10), "trans": p, "joints": np.zeros((24, 3)),
              "flagged": np.array(t % 50 == 7), "residual_m": np.array(0.004)} for t, p in enumerate(path)]
    steps = [{"stage": s, "sequence": "seq", "frame": t, "status": "cached", "seconds": 0.01, "error": None,
              "key": "k"} for s in ("triangulate", "track", "arap") for t in range(T)]
    summary = {"pipeline": "pipeline.yaml", "started": "2026-01-01T00:00:00+00:00",
               "finished": "2026-01-01T00:10:00+00:00", "sequences": ["seq"], "failed_sequences": [], "steps": steps}
    t_render, t_report = [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        (out / "seq").mkdir()
        (out / "seq" / "metrics.json").write_text(json.dumps(metrics))
        np.savez(out / "seq" / "params.npz", **params.params_arrays(state, 30.0, "bench:0"))
        for _ in range(args.repeats):
            t = time.perf_counter()
            png = render.run(render.RenderParams(), cloud=cloud, body=body, cmesh_posed=cmesh, meta=META)["sheet"]
            t_render.append(time.perf_counter() - t)
            (out / "seq" / "render.png").write_bytes(png)
            t = time.perf_counter()
            page = report.write_report(summary, out)
            t_report.append(time.perf_counter() - t)
        size = page.stat().st_size
    total = np.median(np.add(t_render, t_report))
    print(f"report for one {T}-frame sequence: render stage median {np.median(t_render):.2f} s, write_report "
          f"median {np.median(t_report):.2f} s, together {total:.2f} s over {args.repeats} (target <= 20 s; "
          f"report.html {size / 1e6:.2f} MB; load average {os.getloadavg()[0]:.2f} on 2 shared cores)")


if __name__ == "__main__":
    main()
