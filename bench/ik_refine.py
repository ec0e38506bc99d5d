"""IK and refinement benchmark on the default body model (issue 5): time per call, accuracy.

Usage: .venv/bin/python bench/ik_refine.py [--trials 5]
A known pose is posed 2.5 m in front of the camera. IK gets the model's markers (8 per bone)
at that pose plus 5 mm noise, starting from the true pose perturbed by 0.15 rad per
component (a frame-to-frame change) and from the zero pose. Refinement gets the visible
vertices of the true body plus 3 mm noise (about 3,000 points), starting from the truth
perturbed by 0.02 or 0.05 rad per component and the mean shape (the truth has betas ~ 0.5 sd);
refinement uses ``n_points`` = 1500 of them and no previous pose. Prints medians over
trials; BLAS single-threaded.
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
from stages.body.limits import load_joint_limits  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402
from stages.track.ik import IKParams, select_markers, solve_ik  # noqa: E402
from stages.track.refine import RefineParams, make_pairs, refine  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=5)
    args = ap.parse_args()
    bm = BodyModel.from_arrays(build_default_model(BodyModelParams()))
    lim = load_joint_limits()
    ids = select_markers(bm)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} (shared: times are upper bounds)")
    print(f"default model {bm.n_verts} vertices; {len(ids)} IK markers; {args.trials} trials")
    rows = {}
    for trial in range(args.trials):
        rng = np.random.default_rng(trial)
        pose = lim.clamp(rng.normal(size=72) * 0.25)
        pose[:3] = [np.pi, 0.0, 0.0]  # model Y up -> camera y down
        betas = rng.normal(size=10) * 0.5
        trans = np.array([0.0, 0.1, 2.5])
        v_true = bm.forward(pose, betas, trans).vertices[0]
        markers = v_true[ids] + rng.normal(size=(len(ids), 3)) * 0.005
        for name, init in (("ik from 0.15 rad", lim.clamp(pose + rng.normal(size=72) * 0.15)),
                           ("ik from zero pose", np.r_[pose[:3], np.zeros(69)])):
            t = time.perf_counter()
            r = solve_ik(bm, markers, ids, init, betas, trans + 0.03, IKParams(), limits=lim)
            dt = time.perf_counter() - t
            err = np.linalg.norm(bm.forward(r.pose, betas, r.trans).vertices[0] - v_true, axis=1).mean()
            rows.setdefault(name, []).append((dt, err, r.n_iter))
        pairs = make_pairs(bm, np.r_[pose, betas, trans], v_true, np.arange(bm.n_verts), 1e-9)
        points = pairs.points + rng.normal(size=pairs.points.shape) * 0.003
        for scale in (0.02, 0.05):
            start = lim.clamp(pose + rng.normal(size=72) * scale)
            err0 = np.linalg.norm(bm.forward(start, np.zeros(10), trans + 0.02).vertices[0] - v_true, axis=1).mean()
            rows.setdefault(f"refine start, {scale} rad", []).append((0.0, err0, 1.0))
            for method, it in (("gauss_newton", 15), ("lbfgsb", 30), ("least_squares", 8)):
                params = RefineParams(method=method, max_iter=it, n_outer=3)
                t = time.perf_counter()
                r = refine(bm, points, start, np.zeros(10), trans + 0.02, params, limits=lim)
                dt = time.perf_counter() - t
                err = np.linalg.norm(bm.forward(r.pose, r.betas, r.trans).vertices[0] - v_true, axis=1).mean()
                rows.setdefault(f"refine {method}, {scale} rad", []).append(
                    (dt, err, r.energy_end / r.energy_start))
    for name, vals in rows.items():
        a = np.array(vals)
        print(f"{name:34s} time median {1000 * np.median(a[:, 0]):7.1f} ms   mean vertex error median "
              f"{1000 * np.median(a[:, 1]):6.2f} mm   {'iterations' if name.startswith('ik') else 'E_end/E_start'} "
              f"median {np.median(a[:, 2]):.3g}")


if __name__ == "__main__":
    main()
