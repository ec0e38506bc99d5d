"""Scheduling overhead with trivial stages on the local pool (target < 2 ms per step).

Runs a cold pipeline of trivial frame steps and prints: wall time per step; the runner
main process's own CPU time per step (the scheduler: keys, cache checks, batching,
bookkeeping); the median in-worker step time from the step records (decode, call,
encode with the codec's fsync, record); and a direct measurement of one fsync'd
artifact write on this disk, since the machine is shared and its disk is busy.

Run: .venv/bin/python bench/runner_overhead.py [--seqs 4 --frames 100 --stages 3]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.runner_stages import machine_load, write_pipeline  # noqa: E402

WRAPPER = """
import resource, sys, time
from runner.cli import main
if __name__ == "__main__":
    t = time.perf_counter()
    code = main(sys.argv[1:])
    ru = resource.getrusage(resource.RUSAGE_SELF)
    print("SELF_CPU_S", ru.ru_utime + ru.ru_stime, "WALL_S", time.perf_counter() - t, file=sys.stderr)
    sys.exit(code)
"""


def fsync_write_ms(n: int = 50) -> float:
    import numpy as np

    from runner.codec import encode
    from runner.types import Output

    d = Path(tempfile.mkdtemp())
    t = time.perf_counter()
    for i in range(n):
        encode(Output("arrays"), {"v": np.arange(4) + i}, d)
    ms = 1e3 * (time.perf_counter() - t) / n
    shutil.rmtree(d)
    return ms


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seqs", type=int, default=4)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--stages", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=os.cpu_count())
    a = ap.parse_args()
    folder = REPO / "bench" / "out" / "runner_overhead"
    shutil.rmtree(folder, ignore_errors=True)
    write_pipeline(folder, a.seqs, a.frames, a.stages)
    (folder / "measure.py").write_text(WRAPPER)
    n = a.seqs * (1 + a.frames * a.stages)
    print(f"runner_overhead: {a.seqs} sequences x {a.frames} frames x {a.stages} trivial frame stages = {n} steps, "
          f"jobs={a.jobs}", flush=True)
    print(" ", machine_load(), flush=True)
    print(f"  one fsync'd artifact write (runner.codec.encode) on this disk now: {fsync_write_ms():.2f} ms", flush=True)
    argv = [sys.executable, str(folder / "measure.py"), "run", str(folder / "pipeline.yaml"), "--registry",
            "bench.runner_stages:REGISTRY", "--cache", str(folder / "cache"), "--out", str(folder / "out"),
            "--jobs", str(a.jobs)]
    t = time.perf_counter()
    r = subprocess.run(argv, cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(r.stderr[-3000:])
    line = next(x for x in r.stderr.splitlines() if x.startswith("SELF_CPU_S")).split()
    cpu, inner = float(line[1]), float(line[3])
    durs = [json.loads(p.read_text())["duration"] for p in (folder / "cache" / "steps").rglob("*.json")]
    print(f"  wall: {wall:.1f} s = {1e3 * wall / n:.2f} ms/step ({1e3 * inner / n:.2f} ms/step inside main())")
    print(f"  runner main process CPU: {cpu:.2f} s = {1e3 * cpu / n:.3f} ms/step (the scheduling overhead)")
    print(f"  in-worker step time (records, median): {1e3 * statistics.median(durs):.2f} ms "
          f"-> {1e3 * statistics.median(durs) / a.jobs:.2f} ms/step of wall on {a.jobs} workers")
    print(" ", machine_load())


if __name__ == "__main__":
    main()
