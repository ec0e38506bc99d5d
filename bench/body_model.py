"""Body-model benchmark (issue 3): forward pass, Jacobian, cold build of the default model.

Usage: .venv/bin/python bench/body_model.py [--repeats 50]
Prints medians over repeats. BLAS runs single-threaded (as runner workers should): tiny
matrices gain nothing from threads and lose a lot on a shared machine.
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


if __name__ == "__main__":
    main()
