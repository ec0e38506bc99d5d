"""Two equal CPU-bound sequences on 2 workers vs 1 worker (target speed-up >= 1.8).

Each sequence has ``--frames`` frames of one frame stage that spins ``--spin`` s of CPU.
Prints the CLI wall time (including interpreter and worker start) and the work span
(first step start to last step end, from the step records), medians over repeats, and
what else was running (the machine is shared).

Run: .venv/bin/python bench/runner_speedup.py [--frames 10 --spin 0.2 --repeats 2]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.runner_stages import machine_load, write_pipeline  # noqa: E402


def one(folder: Path, jobs: int) -> tuple[float, float]:
    shutil.rmtree(folder / "cache", ignore_errors=True)
    argv = [sys.executable, "-m", "runner", "run", str(folder / "pipeline.yaml"), "--registry",
            "bench.runner_stages:REGISTRY", "--cache", str(folder / "cache"), "--out", str(folder / "out"),
            "--jobs", str(jobs)]
    t = time.perf_counter()
    r = subprocess.run(argv, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    spans = []
    for p in (folder / "cache" / "steps").rglob("*.json"):
        rec = json.loads(p.read_text())
        if rec["stage"] == "inc":
            t0 = datetime.fromisoformat(rec["start"]).timestamp()
            spans.append((t0, t0 + rec["duration"]))
    return wall, max(e for _, e in spans) - min(s for s, _ in spans)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--spin", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=2)
    a = ap.parse_args()
    folder = REPO / "bench" / "out" / "runner_speedup"
    shutil.rmtree(folder, ignore_errors=True)
    write_pipeline(folder, 2, a.frames, n_stages=1, spin_s=a.spin)
    print(f"runner_speedup: 2 sequences x {a.frames} frames x {a.spin} s CPU = {2 * a.frames * a.spin:.1f} s of work")
    print(" ", machine_load())
    res = {}
    for jobs in (1, 2):
        runs = [one(folder, jobs) for _ in range(a.repeats)]
        res[jobs] = (statistics.median(r[0] for r in runs), statistics.median(r[1] for r in runs))
        print(f"  jobs={jobs}: wall {res[jobs][0]:.2f} s, work span {res[jobs][1]:.2f} s (medians of {a.repeats})")
    print(f"  speed-up 2 vs 1 workers: wall {res[1][0] / res[2][0]:.2f}x, work span {res[1][1] / res[2][1]:.2f}x "
          f"(target >= 1.8)")
    print(" ", machine_load())


if __name__ == "__main__":
    main()
