"""Peak RSS of the runner's main process for one sequence of 300 vs 3,000 frames.

The main process holds step descriptions and their output digests only; this prints
its peak RSS (ru_maxrss of the runner process itself, not of the workers) for a cold
run and a no-op rerun at each size, and the growth per step.

Run: .venv/bin/python bench/runner_memory.py [--stages 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.runner_stages import machine_load, write_pipeline  # noqa: E402

WRAPPER = """
import resource, sys
from runner.cli import main
if __name__ == "__main__":
    code = main(sys.argv[1:])
    print("MAXRSS_KB", resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)
    sys.exit(code)
"""


def peak_kb(folder: Path) -> int:
    wrapper = folder / "measure.py"
    wrapper.write_text(WRAPPER)
    argv = [sys.executable, str(wrapper), "run", str(folder / "pipeline.yaml"), "--registry",
            "bench.runner_stages:REGISTRY", "--cache", str(folder / "cache"), "--out", str(folder / "out"), "--jobs", "2"]
    r = subprocess.run(argv, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    return int(next(line.split()[1] for line in r.stderr.splitlines() if line.startswith("MAXRSS_KB")))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--stages", type=int, default=2)
    a = ap.parse_args()
    print(f"runner_memory: 1 sequence x N frames x {a.stages} frame stages")
    print(" ", machine_load())
    rows = []
    for n in (300, 3000):
        folder = REPO / "bench" / "out" / f"runner_memory_{n}"
        shutil.rmtree(folder, ignore_errors=True)
        write_pipeline(folder, 1, n, n_stages=a.stages)
        cold, noop = peak_kb(folder), peak_kb(folder)
        steps = 1 + n * a.stages
        rows.append((n, steps, cold, noop))
        print(f"  {n} frames ({steps} steps): peak RSS cold run {cold / 1024:.1f} MiB, no-op rerun {noop / 1024:.1f} MiB")
    (n0, s0, c0, _), (n1, s1, c1, _) = rows
    print(f"  growth: {(c1 - c0) / 1024:.1f} MiB for {s1 - s0} more steps = {1024 * (c1 - c0) / (s1 - s0):.0f} bytes/step")


if __name__ == "__main__":
    main()
