"""The runner's mesh artifacts: encode and decode time of a depth-frame-sized mesh, the
codec's numpy path against plyfile's (the same bytes), and the arrays (MCAP) codec beside.

Run: .venv/bin/python bench/codec.py [--vertices 12500 --repeats 50]
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from runner.codec import from_bytes, to_bytes  # noqa: E402
from runner.types import Mesh, Output  # noqa: E402


def grid_mesh(n_vertices: int, rng: np.random.Generator) -> Mesh:
    """A depth-frame-like mesh: a square grid of about ``n_vertices`` float32 vertices with
    float32 normals, two triangles per cell (camera frame, metres)."""
    side = int(np.ceil(np.sqrt(n_vertices)))
    u, v = np.meshgrid(np.arange(side), np.arange(side))
    verts = np.stack([u.ravel() * 0.005, v.ravel() * 0.005, 2.0 + 0.01 * rng.standard_normal(side * side)], 1)
    i = (v[:-1, :-1] * side + u[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + side], 1), np.stack([i + 1, i + side + 1, i + side], 1)])
    normals = np.tile([0.0, 0.0, -1.0], (len(verts), 1)).astype(np.float32)
    return Mesh(verts.astype(np.float32), faces.astype(np.int32), vertex_normals=normals)


def plyfile_bytes(m: Mesh) -> bytes:
    from plyfile import PlyData, PlyElement

    vert = np.empty(len(m.vertices), dtype=[(k, "f4") for k in ("x", "y", "z", "nx", "ny", "nz")])
    vert["x"], vert["y"], vert["z"] = m.vertices.T
    vert["nx"], vert["ny"], vert["nz"] = m.vertex_normals.T
    faces = np.empty(len(m.faces), dtype=[("vertex_indices", "i4", (3,))])
    faces["vertex_indices"] = m.faces
    buf = io.BytesIO()
    PlyData([PlyElement.describe(vert, "vertex"), PlyElement.describe(faces, "face", len_types={"vertex_indices": "u1"})],
            text=False, byte_order="<").write(buf)
    return buf.getvalue()


def plyfile_read(data: bytes) -> Mesh:
    from plyfile import PlyData

    ply = PlyData.read(io.BytesIO(data))
    v = ply["vertex"].data
    return Mesh(np.stack([v["x"], v["y"], v["z"]], 1), np.stack(ply["face"].data["vertex_indices"]).astype(np.int32))


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=12500)
    ap.add_argument("--repeats", type=int, default=50)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    m = grid_mesh(args.vertices, rng)
    data = to_bytes(Output("mesh"), m)
    same = data == plyfile_bytes(m)
    slow = max(3, args.repeats // 10)
    print(f"mesh: {len(m.vertices)} vertices, {len(m.faces)} triangles, {len(data) / 1e6:.2f} MB; "
          f"the codec's bytes {'are' if same else 'are NOT'} plyfile's")
    print(f"  write: codec {median_ms(lambda: to_bytes(Output('mesh'), m), args.repeats):7.2f} ms   "
          f"plyfile {median_ms(lambda: plyfile_bytes(m), slow):7.2f} ms")
    print(f"  read:  codec {median_ms(lambda: from_bytes(Output('mesh'), data), args.repeats):7.2f} ms   "
          f"plyfile {median_ms(lambda: plyfile_read(data), slow):7.2f} ms")
    arrays = {"sihks": rng.standard_normal((2100, 19)).astype(np.float32), "valid": np.ones(2100, bool)}
    blob = to_bytes(Output("arrays"), arrays)
    print(f"arrays (MCAP, {len(blob) / 1e3:.0f} kB): write {median_ms(lambda: to_bytes(Output('arrays'), arrays), args.repeats):.2f} ms"
          f"  read {median_ms(lambda: from_bytes(Output('arrays'), blob), args.repeats):.2f} ms")
    if not same:
        raise SystemExit("the codec's PLY bytes differ from plyfile's")


if __name__ == "__main__":
    main()
