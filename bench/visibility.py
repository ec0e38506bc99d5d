"""Visibility benchmark (issue 5): the posed body's ray-cast visibility test, every face
cast against the camera-facing faces only (``closed``, docs/tracking.md "Winning back the
third pass's cost").

Usage: nice -n 5 .venv/bin/python bench/visibility.py [--poses 40] [--sd 0.35]

The default body model in ``--poses`` seeded random poses (each joint's axis-angle drawn
with ``--sd`` radians, the root turned about the vertical at random, 2.4 m in front of the
camera). Per pose, ``bodyfit.visible_ids`` with ``closed`` off and on. Prints the median
wall and CPU time of each, the scene's build and cast apart (open3d builds the BVH at
the first cast), how many faces each casts, and how many vertices the two tests tell apart
over all poses (a ray grazing a face, or a skinning fold turned inside out).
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
from stages.body.build_default import load_or_build_default  # noqa: E402
from stages.body.model import BodyModel  # noqa: E402
from stages.o3d import o3d  # noqa: E402
from stages.track.bodyfit import posed_mesh, visible_ids  # noqa: E402
from stages.track.meshops import camera_facing_faces  # noqa: E402

MODEL_CACHE = Path(__file__).resolve().parent / "out" / "default_body.npz"


def timed(fn) -> tuple[object, float, float]:
    """(fn's result, wall s, CPU s)."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def build_and_cast(vertices: np.ndarray, faces: np.ndarray, n_rays: int) -> tuple[float, float]:
    """CPU seconds of one scene's first cast (the BVH build with it) and of a second cast,
    ``n_rays`` rays toward the first vertices."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    d = vertices[:n_rays] / np.linalg.norm(vertices[:n_rays], axis=1, keepdims=True)
    rays = o3d.core.Tensor(np.c_[np.zeros((len(d), 3)), d].astype(np.float32))
    _, _, first = timed(lambda: scene.cast_rays(rays)["t_hit"].numpy())
    _, _, again = timed(lambda: scene.cast_rays(rays)["t_hit"].numpy())
    return first, again


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=40)
    ap.add_argument("--sd", type=float, default=0.35, help="radians, each pose component's spread")
    args = ap.parse_args()
    MODEL_CACHE.parent.mkdir(parents=True, exist_ok=True)
    model = BodyModel.from_arrays(load_or_build_default(MODEL_CACHE))
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}; body model "
          f"{model.n_verts} vertices, {len(model.faces)} faces, closed_surface {model.closed_surface}")
    rng = np.random.default_rng(0)
    rows = {False: [], True: []}
    faces_cast, builds, casts, differ, seen = [], [], [], 0, []
    for _ in range(args.poses):
        pose = rng.normal(0.0, args.sd, 72)
        pose[:3] = [0.0, rng.uniform(-np.pi, np.pi), 0.0]
        body, _ = posed_mesh(model, pose, np.zeros(10), np.array([0.0, 0.2, 2.4]))
        masks = {}
        for closed in (False, True):
            masks[closed], w, c = timed(lambda: visible_ids(body, closed=closed))
            rows[closed].append((w, c))
        facing = camera_facing_faces(body.vertices, body.faces)
        faces_cast.append(facing.mean())
        builds.append(build_and_cast(body.vertices, body.faces, 3500))
        casts.append(build_and_cast(body.vertices, body.faces[facing], 3500))
        differ += len(np.setxor1d(masks[False], masks[True]))
        seen.append(len(masks[False]) / model.n_verts)
    for closed, label in ((False, "every face"), (True, "camera-facing faces (closed)")):
        w, c = np.median(np.array(rows[closed]), axis=0)
        print(f"  visible_ids, {label:30s} wall {1e3 * w:6.2f} ms  cpu {1e3 * c:6.2f} ms  (median of {args.poses})")
    b = np.median(np.array(builds), axis=0)
    k = np.median(np.array(casts), axis=0)
    print(f"  scene of every face:          first cast (BVH build) {1e3 * b[0]:6.2f} ms, a second cast {1e3 * b[1]:5.2f} ms")
    print(f"  scene of the facing faces:    first cast (BVH build) {1e3 * k[0]:6.2f} ms, a second cast {1e3 * k[1]:5.2f} ms")
    print(f"  faces cast when closed: {100 * np.median(faces_cast):.0f} % (median); vertices seen "
          f"{100 * np.median(seen):.0f} %; vertices the two tests tell apart over {args.poses} poses: {differ}")


if __name__ == "__main__":
    main()
