"""Toy stages and a toy registry for the runner's tests (numpy only, deterministic).

A toy sequence folder holds ``meta.json`` ({"subject": str}) and ``frames.npy``
((T, H, W) uint16). ``gen`` makes the same ports from parameters. The frame stage
``double`` can be made slow (``sleep_s``), to fail (``fail_frame``), to crash its worker
process (``crash_frame``), to log a warning (``warn_frame``) and to append one line per execution to
a side log (``log``).
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.types import Mesh, Output, Registry, StageDef


def _scale(x, s):
    return x * s


def _side_log(path: str, stage: str, sequence: str | None, frame: int | None, t0: float) -> None:
    if path:
        line = f"{stage} {sequence} {frame} {os.getpid()} {t0:.6f} {time.time():.6f}\n"
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, line.encode())
        finally:
            os.close(fd)


@dataclass(frozen=True)
class GenParams:
    n_frames: int = 4
    size: int = 8
    seed: int = 0
    subject: str = "ann"


def gen(params: GenParams) -> dict:
    rng = np.random.default_rng(params.seed)
    frames = rng.integers(0, 1000, (params.n_frames, params.size, params.size), dtype=np.uint16)
    return {"depth": [{"depth_mm": f} for f in frames],
            "meta": {"subject": params.subject, "n_frames": params.n_frames}}


@dataclass(frozen=True)
class IngestParams:
    calibration: Path | None = None  # unused; a Path-typed parameter for the validation tests


def ingest(params: IngestParams, *, source: Path) -> dict:
    meta = json.loads((source / "meta.json").read_text())
    frames = np.load(source / "frames.npy", allow_pickle=False)
    return {"depth": [{"depth_mm": f} for f in frames], "meta": {"subject": meta["subject"], "n_frames": len(frames)}}


def write_toy_sequence(folder: Path, n_frames: int, subject: str, seed: int, size: int = 8) -> Path:
    """Write a toy sequence folder (for --input) and return it."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    np.save(folder / "frames.npy", rng.integers(0, 1000, (n_frames, size, size), dtype=np.uint16))
    (folder / "meta.json").write_text(json.dumps({"subject": subject}))
    return folder


@dataclass(frozen=True)
class DoubleParams:
    scale: float = 2.0
    sleep_s: float = 0.0
    spin_s: float = 0.0
    fail_frame: int = -1
    crash_frame: int = -1
    warn_frame: int = -1  # log a warning at this frame
    only_sequence: str = ""  # fail_frame / crash_frame apply to this sequence only ("" = all)
    pad_bytes: int = 0  # add this many seeded random bytes to the output (slow writes, for kill tests)
    log: str = ""


def double(params: DoubleParams, *, depth: dict, sequence: str, frame: int) -> dict:
    t0 = time.time()
    chosen = params.only_sequence in ("", sequence)
    if chosen and frame == params.crash_frame:
        os._exit(3)
    if chosen and frame == params.fail_frame:
        raise RuntimeError(f"toy failure at frame {frame}")
    if chosen and frame == params.warn_frame:
        logging.getLogger("toy").warning("toy warning at frame %d", frame)
    if params.sleep_s:
        time.sleep(params.sleep_s)
    end = time.perf_counter() + params.spin_s
    acc = 0.0
    while time.perf_counter() < end:  # CPU-bound work for the speed-up benchmark
        acc += float(np.sum(np.sqrt(np.arange(2000.0))))
    x = _scale(depth["depth_mm"].astype(np.float64), params.scale)
    out = {"x": x}
    if params.pad_bytes:
        out["pad"] = np.frombuffer(np.random.default_rng(frame).bytes(params.pad_bytes), np.uint8)
    _side_log(params.log, "double", sequence, frame, t0)
    return {"x": out}


def accum(params: DoubleParams, *, x: dict, prev: dict | None) -> dict:
    total = x["x"].sum() + (0.0 if prev is None else float(prev["total"]))
    return {"state": {"total": np.asarray(total), "count": np.asarray(0 if prev is None else int(prev["count"]) + 1)}}


def total(params: DoubleParams, *, states: list, meta: dict, sequence: str) -> dict:
    return {"summary": {"sequence": sequence, "subject": meta["subject"], "frames": len(states),
                        "last": float(states[-1]["total"]) if states else 0.0}}


def first_last(params: DoubleParams, *, states: list) -> dict:
    """The first and last frame's totals of a chain, and every frame's count (a chain's order)."""
    return {"summary": {"first": float(states[0]["total"]), "last": float(states[-1]["total"]),
                        "counts": [int(s["count"]) for s in states]}}


@dataclass(frozen=True)
class ShapeParams:
    offset: float = 0.0


def subject_shape(params: ShapeParams, *, summaries: dict, group: str) -> dict:
    n = len(summaries)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64) * (1 + n) + params.offset
    v[0, 2] = sum(s["last"] for s in summaries.values()) * 1e-6
    return {"mesh": Mesh(v, np.array([[0, 1, 2]], np.int32))}


def overall(params: ShapeParams, *, summaries: dict, shapes: dict) -> dict:
    return {"report": {"sequences": sorted(summaries), "groups": sorted(shapes)}}


def frame_mesh(params: ShapeParams, *, x: dict | None, shape: Mesh) -> dict:
    v = shape.vertices + (0.0 if x is None else float(x["x"].mean()) * 1e-3)  # x is None when wired @prev at frame 0
    return {"mesh": Mesh(v, shape.faces)}


def head_sum(params: ShapeParams, *, xs: list | None, depths: list | None) -> dict:
    """Wired ``@head:K``: lists at the slice's first frame, None at the others."""
    if xs is None:
        return {"sums": {"n_x": -1, "n_depth": -1 if depths is None else len(depths), "x": []}}
    return {"sums": {"n_x": len(xs), "n_depth": -1 if depths is None else len(depths),
                     "x": [float(x["x"].sum()) for x in xs]}}


@dataclass(frozen=True)
class SegmentParams:
    segment: int = 0


def accum_seg(params: SegmentParams, *, x: dict, prev: dict | None) -> dict:
    """``accum`` in segments of ``params.segment`` frames (``segment_of``): ``prev`` is None
    at each segment's start, where its count restarts."""
    return accum(DoubleParams(), x=x, prev=prev)


def segment_of(params: SegmentParams) -> int:
    return params.segment


def centred(params: ShapeParams, *, xs: list) -> dict:
    """A sequence stage with a fanout output made from its slice (as a smoother makes one):
    each frame's x minus the slice's mean, one element per frame of the slice; carries its
    input's sum so that a consumer can tell which frame it got."""
    mean = float(np.mean([x["x"].mean() for x in xs]))
    return {"y": [{"y": x["x"] - mean, "sum": np.asarray(float(x["x"].sum()))} for x in xs]}


def y_sum(params: ShapeParams, *, y: dict, x: dict) -> dict:
    """A frame stage reading a sequence fanout's element: its frame's sum and this frame's."""
    return {"check": {"y_sum": float(y["sum"]), "x_sum": float(x["x"].sum())}}


def const(params: ShapeParams) -> dict:
    return {"table": {"a": np.arange(5, dtype=np.int32)}}


STAGES = (
    StageDef(name="gen", fn=gen, scope="sequence", inputs=(), params=GenParams,
             outputs={"depth": Output("arrays", fanout=True), "meta": Output("json")}),
    StageDef(name="ingest", fn=ingest, scope="sequence", inputs=("source",), params=IngestParams,
             outputs={"depth": Output("arrays", fanout=True), "meta": Output("json")}),
    StageDef(name="double", fn=double, scope="frame", inputs=("depth",), params=DoubleParams,
             outputs={"x": Output("arrays")}),
    StageDef(name="accum", fn=accum, scope="chain", inputs=("x", "prev"), params=DoubleParams,
             outputs={"state": Output("arrays")}),
    StageDef(name="total", fn=total, scope="sequence", inputs=("states", "meta"), params=DoubleParams,
             outputs={"summary": Output("json")}),
    StageDef(name="first_last", fn=first_last, scope="sequence", inputs=("states",), params=DoubleParams,
             outputs={"summary": Output("json")}),
    StageDef(name="subject_shape", fn=subject_shape, scope="group", inputs=("summaries",), params=ShapeParams,
             outputs={"mesh": Output("mesh")}),
    StageDef(name="overall", fn=overall, scope="global", inputs=("summaries", "shapes"), params=ShapeParams,
             outputs={"report": Output("json")}),
    StageDef(name="frame_mesh", fn=frame_mesh, scope="frame", inputs=("x", "shape"), params=ShapeParams,
             outputs={"mesh": Output("mesh")}),
    StageDef(name="head_sum", fn=head_sum, scope="frame", inputs=("xs", "depths"), params=ShapeParams,
             outputs={"sums": Output("json")}),
    StageDef(name="centred", fn=centred, scope="sequence", inputs=("xs",), params=ShapeParams,
             outputs={"y": Output("arrays", fanout=True)}),
    StageDef(name="y_sum", fn=y_sum, scope="frame", inputs=("y", "x"), params=ShapeParams,
             outputs={"check": Output("json")}),
    StageDef(name="const", fn=const, scope="global", inputs=(), params=ShapeParams,
             outputs={"table": Output("npz")}),
    StageDef(name="accum_seg", fn=accum_seg, scope="chain", inputs=("x", "prev"), params=SegmentParams,
             outputs={"state": Output("arrays")}, segment=segment_of),
)

REGISTRY = Registry.of(*STAGES)


def write_counts(summary: dict, out_dir: Path) -> None:
    """A finalizer: counts of the run's step statuses into ``finalized.json``."""
    statuses = [s["status"] for s in summary["steps"]]
    (out_dir / "finalized.json").write_text(json.dumps({k: statuses.count(k) for k in sorted(set(statuses))}))


def broken_finalizer(summary: dict, out_dir: Path) -> None:
    raise OSError("toy finalizer failure")


REGISTRY_FIN = Registry.of(*STAGES, finalizers=(write_counts,), finalizer_outputs=("finalized.json",))
REGISTRY_BADFIN = Registry.of(*STAGES, finalizers=(broken_finalizer, write_counts))

PIPELINE = """\
source: {stage: ingest, input: source, frames: depth}
stages:
  const: {}
  double:
    inputs: {depth: source.depth}
    params: {scale: 2.0}
  accum:
    inputs: {x: double.x, prev: accum.state@prev}
  total:
    inputs: {states: accum.state, meta: source.meta}
  subject_shape:
    inputs: {summaries: total.summary}
    group_by: source.meta.subject
  overall:
    inputs: {summaries: total.summary, shapes: subject_shape.mesh}
  frame_mesh:
    inputs: {x: double.x, shape: subject_shape.mesh}
sequences:
  - {name: alpha, generator: gen, params: {n_frames: 4, seed: 1, subject: ann}}
  - {name: beta, generator: gen, params: {n_frames: 3, seed: 2, subject: ann}}
  - {name: gamma, generator: gen, params: {n_frames: 5, seed: 3, subject: bob}}
exports:
  "{sequence}/total.json": total.summary
  "{sequence}/x/{frame:06d}.mcap": double.x
  "{sequence}/mesh/{frame:06d}.ply": frame_mesh.mesh
  "{sequence}/depth/{frame:06d}.mcap": source.depth
  "{group}/shape.ply": subject_shape.mesh
  "report.json": overall.report
  "table.npz": const.table
"""


def write_toy_package(dest: Path) -> Path:
    """Copy these stages into ``dest/toypkg`` as a package whose stage module imports
    ``toypkg.helper`` (for the code-change tests); registry ``toypkg.stages:REGISTRY``."""
    pkg = dest / "toypkg"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("def scale(x, s):\n    return x * s\n")
    (pkg / "unrelated.py").write_text("VALUE = 1\n")
    src = Path(__file__).read_text()
    old = "def _scale(x, s):\n    return x * s\n"
    if old not in src:
        raise ValueError("toy_stages.py no longer defines _scale as expected")
    (pkg / "stages.py").write_text(src.replace(old, "from toypkg.helper import scale as _scale\n"))
    return pkg
