"""Benchmark: the evaluate stage on a 300-frame sequence against 10k-vertex ground truth.

Target (issue 7): at most 5 s. Synthetic but surface-like data: the ground truth is a
10k-vertex ellipsoid surface moving over 300 frames, the tracked body a 7k-vertex
surface near it, the posed consensus mesh a 10k-vertex one, with per-frame noise.
Prints medians over repeats; the machine is shared with other engineers, so figures
are upper bounds of what an idle machine gives.

    .venv/bin/python bench/evaluate.py [--frames 300] [--repeats 3] [--meshseq ../shared/data/meshseq/pjump.npz]

With ``--meshseq`` (a fixed-topology mesh sequence, ../shared/data/README.md) the ground
truth is that real sequence instead (10k of its vertices, evenly chosen; frames played
forward and back to reach --frames), the body 7k of its vertices with 5 mm noise and a
slow drift, the consensus mesh all 10k with 2 mm noise.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runner.types import Mesh  # noqa: E402
from stages.evaluate import evaluate  # noqa: E402


def surface(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) float64 points on an ellipsoid roughly a body's size, metres."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * [0.25, 0.85, 0.15]


def sequence(T: int, rng: np.random.Generator) -> dict:
    gt0, body0, cm0 = surface(rng, 10_000), surface(rng, 7_000), surface(rng, 10_000)
    path = np.cumsum(rng.normal(scale=0.005, size=(T, 3)), axis=0) + [0.0, 0.0, 2.5]
    empty = np.zeros((0, 3), np.int32)
    gt = [Mesh(gt0 + p, empty) for p in path]
    body = [Mesh(body0 * 1.02 + p + rng.normal(scale=0.003, size=body0.shape), empty) for p in path]
    cmesh = [Mesh(cm0 * 1.01 + p + rng.normal(scale=0.002, size=cm0.shape), empty) for p in path]
    state = [{"residual_m": np.array(0.0)} for _ in range(T)]
    return dict(body=body, cmesh_posed=cmesh, gt=gt, state=state, cloud=body, model=model_like(len(body0), rng))


def model_like(n_vertices: int, rng: np.random.Generator) -> dict:
    """What ``evaluate`` reads of the body model, for a body of ``n_vertices``: skinning weights
    (n_vertices, 24), each vertex bound to one random joint (the per-part figures' cost does not
    depend on which)."""
    w = np.zeros((n_vertices, 24))
    w[np.arange(n_vertices), rng.integers(0, 24, n_vertices)] = 1.0
    return {"weights": w}


def real_sequence(path: Path, T: int, rng: np.random.Generator) -> dict:
    with np.load(path, allow_pickle=False) as z:
        v = np.asarray(z["vertices"], np.float64)
    idx = np.arange(T) % (2 * len(v) - 2)
    idx = np.where(idx < len(v), idx, 2 * len(v) - 2 - idx)  # forward, then back
    seq = v[idx][:, np.linspace(0, v.shape[1] - 1, min(10_000, v.shape[1])).astype(np.int64)]
    seq = seq * [1.0, -1.0, -1.0] + [0.0, 0.0, 3.0]  # Y up -> camera frame (y down, z forward), 3 m away
    empty = np.zeros((0, 3), np.int32)
    sub = np.linspace(0, seq.shape[1] - 1, 7_000).astype(np.int64)
    drift = np.linspace(0.0, 0.01, T)[:, None, None] * [1.0, 0.0, 0.0]
    body = seq[:, sub] + drift + rng.normal(scale=0.005, size=(T, len(sub), 3))
    cmesh = seq + rng.normal(scale=0.002, size=seq.shape)
    return dict(body=[Mesh(b, empty) for b in body], cmesh_posed=[Mesh(c, empty) for c in cmesh],
                gt=[Mesh(g, empty) for g in seq], state=[{"residual_m": np.array(0.0)} for _ in range(T)],
                cloud=[Mesh(b, empty) for b in body], model=model_like(len(sub), rng))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--meshseq", type=Path, default=None, help="a meshseq .npz to use as ground truth")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    inputs = sequence(args.frames, rng) if args.meshseq is None else real_sequence(args.meshseq, args.frames, rng)
    what = "synthetic" if args.meshseq is None else args.meshseq.name
    times, cpu = [], []
    for _ in range(args.repeats):
        t, c = time.perf_counter(), time.process_time()
        out = evaluate.run(evaluate.EvaluateParams(), **inputs)
        m = out["metrics"]
        assert out["parts"] is not None
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    n = [len(inputs[k][0].vertices) for k in ("gt", "body", "cmesh_posed")]
    print(f"evaluate ({what}): {args.frames} frames, gt {n[0]} / body {n[1]} / cmesh {n[2]} vertices, "
          f"body + cmesh vs gt, and the body's parts: median {np.median(times):.2f} s over {args.repeats} "
          f"(min {min(times):.2f} s; target <= 5 s); CPU time median {np.median(cpu):.2f} s "
          f"(2 cores; load average {os.getloadavg()[0]:.2f})")
    print(f"  body d95 {1000 * m['body']['hausdorff_m']['95']:.2f} mm, cmesh d95 "
          f"{1000 * m['cmesh']['hausdorff_m']['95']:.2f} mm, reduction d95 {m['reduction_pct']['95']:.1f}%")


if __name__ == "__main__":
    main()
