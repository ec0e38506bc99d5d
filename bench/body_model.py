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
    refine_like(bm, pose, betas, trans, rng, args.repeats)


def refine_like(bm: BodyModel, pose, betas, trans, rng, repeats: int) -> None:
    """The data term of one Gauss-Newton step of refinement: 1500 points paired with 1000 vertices,
    E1 weight W = w_t I + (1 - w_t) n n^T with w_t = 0.3. Formed as stages/track/refine.py forms it
    (Jacobian rows per pair, W^(1/2) applied, then J^T J) against normal_equations with the pairs
    grouped per vertex (counts, mean target, the vertex's normal). Both give the same A and g."""
    k, n_pts, wt = 1000, 1500, 0.3
    used = np.sort(rng.choice(bm.n_verts, k, replace=False))
    slot = np.r_[np.arange(k), rng.integers(0, k, n_pts - k)]
    v = bm.forward(pose, betas, trans).vertices[0][used]
    points = v[slot] + rng.normal(scale=0.01, size=(n_pts, 3))
    nrm_v = rng.normal(size=(k, 3))
    nrm_v /= np.linalg.norm(nrm_v, axis=1, keepdims=True)
    nrm = nrm_v[slot]
    s = 1e4 / n_pts

    def formed():
        jac = bm.jacobian(pose, betas, trans, vertex_ids=used)
        diff = jac.vertex_positions[slot] - points
        Jv = jac.vertices[slot]
        st = np.sqrt(wt)
        diff = st * diff + (1.0 - st) * nrm * np.einsum("pc,pc->p", nrm, diff)[:, None]
        Jv = st * Jv + (1.0 - st) * nrm[:, :, None] * np.einsum("pc,pcq->pq", nrm, Jv)[:, None, :]
        J = np.sqrt(s) * Jv.reshape(-1, 85)
        r = np.sqrt(s) * diff.ravel()
        return J.T @ J, J.T @ r

    def grouped():
        cnt = np.bincount(slot, minlength=k).astype(np.float64)
        mean = np.stack([np.bincount(slot, points[:, c], minlength=k) for c in range(3)], 1) / cnt[:, None]
        ne = bm.normal_equations(pose, betas, trans, used, mean, s * wt * cnt, normals=nrm_v,
                                 normal_weights=s * (1.0 - wt) * cnt)
        return ne.JtHJ, ne.JtHr

    (A0, g0), (A1, g1) = formed(), grouped()
    agree = max(np.abs(A0 - A1).max() / np.abs(A0).max(), np.abs(g0 - g1).max() / np.abs(g0).max())
    print(f"refinement data term, {n_pts} pairs on {k} vertices, tangential weight {wt} "
          f"(A and g agree to {agree:.1e} relative):")
    print(f"  formed as refine.py does: {median_ms(formed, repeats)} | normal_equations: {median_ms(grouped, repeats)}")


if __name__ == "__main__":
    main()
