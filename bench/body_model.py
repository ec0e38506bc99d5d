"""Body-model benchmark (issue 3): forward pass, Jacobian, normal equations, cold build.

Usage: nice -n 5 .venv/bin/python bench/body_model.py [--repeats 50]
Prints medians over repeats, wall-clock and process CPU time. BLAS runs single-threaded
(as runner workers should): tiny matrices gain nothing from threads and lose a lot on a
shared machine. On a loaded machine quote CPU time (it excludes waiting for a core).
The sizes beside the targets: 192 vertices (IK's markers on the default model) and 1000
(about what refinement pairs with its 1500 subsampled points).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from stages.body.build_default import BodyModelParams, build_default_model  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402


def median_ms(fn, repeats: int) -> str:
    """'wall X ms, cpu Y ms': medians of wall-clock and process CPU time (CPU excludes waiting
    for a core on a loaded machine)."""
    fn()  # warm up
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return f"wall {1000 * np.median(wall):.2f} ms, cpu {1000 * np.median(cpu):.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    t, c = time.perf_counter(), time.process_time()
    arrays = build_default_model(BodyModelParams())
    build_s, build_cpu = time.perf_counter() - t, time.process_time() - c
    bm = BodyModel.from_arrays(arrays)
    rng = np.random.default_rng(0)
    pose, betas, trans = rng.normal(size=72) * 0.3, rng.normal(size=10), rng.normal(size=3)
    ids = rng.choice(bm.n_verts, 2000, replace=False)
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} cores, load average {load:.1f} (shared: figures are upper bounds)")
    print(f"default model: {bm.n_verts} vertices, {len(bm.faces)} faces, "
          f"explained variance of 10 directions {arrays['explained_variance'].sum():.4f}")
    print(f"cold build of the default model: wall {build_s:.2f} s, cpu {build_cpu:.2f} s (one run)")
    print(f"forward, 1 frame, {bm.n_verts} vertices: {median_ms(lambda: bm.forward(pose, betas, trans), args.repeats)}"
          "  (target < 1 ms)")
    poses = rng.normal(size=(10, 72)) * 0.3
    print(f"forward, batch of 10 frames: {median_ms(lambda: bm.forward(poses, betas, trans), args.repeats)}")
    print(f"jacobian, 2000 vertices x 85 params: "
          f"{median_ms(lambda: bm.jacobian(pose, betas, trans, vertex_ids=ids), args.repeats)}  (target < 10 ms)")
    print(f"jacobian, all {bm.n_verts} vertices: {median_ms(lambda: bm.jacobian(pose, betas, trans), max(5, args.repeats // 5))}")
    for m in (192, 1000, 2000):
        sel = ids[:m]
        targets = rng.normal(scale=0.01, size=(m, 3)) + bm.forward(pose, betas, trans).vertices[0][sel]
        h = rng.uniform(0.5, 1.5, m)
        nu = rng.normal(size=(m, 3))
        nu /= np.linalg.norm(nu, axis=1, keepdims=True)

        def formed():  # what a caller does without normal_equations: form J, then J^T H J and J^T H r
            jac = bm.jacobian(pose, betas, trans, vertex_ids=sel)
            Jw = (jac.vertices * np.sqrt(h)[:, None, None]).reshape(-1, 85)
            return Jw.T @ Jw, Jw.T @ ((jac.vertex_positions - targets) * np.sqrt(h)[:, None]).ravel()

        print(f"  {m:4d} vertices: jacobian {median_ms(lambda: bm.jacobian(pose, betas, trans, vertex_ids=sel), args.repeats)}"
              f" | jacobian + J^T H J {median_ms(formed, args.repeats)}")
        print(f"  {m:4d} vertices: normal_equations {median_ms(lambda: bm.normal_equations(pose, betas, trans, sel, targets, h), args.repeats)}"
              f" | with point-to-plane {median_ms(lambda: bm.normal_equations(pose, betas, trans, sel, targets, h, normals=nu, normal_weights=h), args.repeats)}")

if __name__ == "__main__":
    main()
