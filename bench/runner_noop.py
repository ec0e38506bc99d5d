"""No-op rerun of a fully cached DAG: 20 sequences x 300 frames x 6 frame stages (36,000
steps). Target: under 3 s wall. Also prints the cold run's wall time per step (the local
pool's scheduling overhead with trivial stages; target under 2 ms per step).

Run: .venv/bin/python bench/runner_noop.py [--seqs 20 --frames 300 --repeats 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.runner_stages import machine_load, write_pipeline  # noqa: E402


def run_cli(folder: Path, jobs: int) -> float:
    argv = [sys.executable, "-m", "runner", "run", str(folder / "pipeline.yaml"), "--registry",
            "bench.runner_stages:REGISTRY", "--cache", str(folder / "cache"), "--out", str(folder / "out"),
            "--jobs", str(jobs)]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t = time.perf_counter()
    r = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    print("   ", r.stderr.strip().splitlines()[-1])
    return wall


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seqs", type=int, default=20)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--stages", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=os.cpu_count())
    ap.add_argument("--dir", default=str(REPO / "bench" / "out" / "runner_noop"))
    ap.add_argument("--keep", action="store_true", help="reuse the cache of a previous cold run")
    a = ap.parse_args()
    folder = Path(a.dir)
    import shutil

    if not a.keep:
        shutil.rmtree(folder, ignore_errors=True)
    write_pipeline(folder, a.seqs, a.frames, a.stages)
    n_steps = a.seqs * (1 + a.frames * a.stages)
    print(f"runner_noop: {a.seqs} sequences x {a.frames} frames x {a.stages} frame stages "
          f"= {n_steps} steps (incl. {a.seqs} source steps), jobs={a.jobs}")
    print(" ", machine_load())
    cold = run_cli(folder, a.jobs)
    print(f"  {'first' if a.keep else 'cold'} run: {cold:.1f} s wall = {1e3 * cold / n_steps:.2f} ms/step "
          f"(incl. interpreter start)")
    walls = [run_cli(folder, a.jobs) for _ in range(a.repeats)]
    print(f"  no-op rerun: median {statistics.median(walls):.2f} s wall over {a.repeats} "
          f"(all: {', '.join(f'{w:.2f}' for w in walls)}); target < 3 s")
    print(" ", machine_load())


if __name__ == "__main__":
    main()
