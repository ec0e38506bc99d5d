"""Trivial stages for the runner benchmarks (bench/runner_*.py), numpy only."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.types import Output, Registry, StageDef


@dataclass(frozen=True)
class GenParams:
    n_frames: int = 300
    seed: int = 0


def gen(params: GenParams) -> dict:
    rng = np.random.default_rng(params.seed)
    return {"x": [{"v": v} for v in rng.integers(0, 100, (params.n_frames, 4), dtype=np.int32)],
            "meta": {"n_frames": params.n_frames}}


@dataclass(frozen=True)
class LoadParams:
    pass


def load(params: LoadParams, *, source: Path) -> dict:
    frames = np.load(source / "x.npy", allow_pickle=False)
    return {"x": [{"v": v} for v in frames], "meta": {"n_frames": len(frames)}}


@dataclass(frozen=True)
class IncParams:
    spin_s: float = 0.0  # CPU-bound busy work per step (the speed-up benchmark)


def inc(params: IncParams, *, x: dict) -> dict:
    end = time.perf_counter() + params.spin_s
    acc = 0.0
    while time.perf_counter() < end:
        acc += float(np.sqrt(np.arange(1000.0)).sum())
    return {"y": {"v": x["v"] + 1}}


REGISTRY = Registry.of(
    StageDef(name="gen", fn=gen, scope="sequence", inputs=(), params=GenParams,
             outputs={"x": Output("arrays", fanout=True), "meta": Output("json")}),
    StageDef(name="load", fn=load, scope="sequence", inputs=("source",), params=LoadParams,
             outputs={"x": Output("arrays", fanout=True), "meta": Output("json")}),
    StageDef(name="inc", fn=inc, scope="frame", inputs=("x",), params=IncParams, outputs={"y": Output("arrays")}),
)


def pipeline_yaml(n_seq: int, n_frames: int, n_stages: int = 6, spin_s: float = 0.0) -> str:
    """A pipeline of ``n_seq`` generated sequences and a chain of ``n_stages`` frame stages."""
    lines = ["source: {stage: load, input: source, frames: x}", "stages:"]
    prev = "source.x"
    for i in range(1, n_stages + 1):
        lines += [f"  s{i}:", "    stage: inc", f"    inputs: {{x: {prev}}}", f"    params: {{spin_s: {spin_s}}}"]
        prev = f"s{i}.y"
    lines.append("sequences:")
    lines += [f"  - {{name: seq{k:02d}, generator: gen, params: {{n_frames: {n_frames}, seed: {k}}}}}"
              for k in range(n_seq)]
    return "\n".join(lines) + "\n"


def write_pipeline(folder: Path, n_seq: int, n_frames: int, n_stages: int = 6, spin_s: float = 0.0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "pipeline.yaml"
    path.write_text(pipeline_yaml(n_seq, n_frames, n_stages, spin_s))
    return path


def machine_load() -> str:
    """Load average and the busiest other processes (the machine is shared)."""
    import os

    import psutil

    la = os.getloadavg()
    procs = []
    for p in psutil.process_iter(["pid", "name", "cpu_percent", "cmdline"]):
        procs.append(p)
    time.sleep(0.5)
    busy = []
    for p in procs:
        try:
            busy.append((p.cpu_percent(), p.info["name"], " ".join((p.info["cmdline"] or [])[:3])[:60]))
        except psutil.Error:
            pass
    busy.sort(reverse=True)
    top = "; ".join(f"{c:.0f}% {cmd or n}" for c, n, cmd in busy[:4])
    return f"load average {la[0]:.1f} {la[1]:.1f} {la[2]:.1f} on {os.cpu_count()} cores; busiest: {top}"
