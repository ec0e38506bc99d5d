"""The ingest and synth stages inside the runner: a generated demo and an --input directory."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from runner.cli import main
from runner.types import Output, Registry, StageDef
from stages.body.toy import make_toy_model
from stages.seq.camera import Camera
from stages.seq.ingest import STAGE as INGEST
from stages.seq.synth import STAGE as SYNTH
from stages.seq.writer import write_sequence


@dataclass(frozen=True)
class ToyBodyParams:
    n_around: int = 6


def toy_body(params: ToyBodyParams) -> dict:
    return {"model": make_toy_model(n_around=params.n_around, n_rings=3)}


TOY_BODY = StageDef(name="toy_body", fn=toy_body, scope="global", inputs=(), outputs={"model": Output("npz")},
                    params=ToyBodyParams)
REGISTRY = Registry.of(INGEST, SYNTH, TOY_BODY)

PIPELINE = """\
source: {stage: ingest, input: source, frames: depth}
stages:
  toy_body: {}
sequences:
  - {name: demo_small, generator: synth, inputs: {model: toy_body.model},
     params: {motion: kick, n_frames: 3, seed: 2, width: 128, height: 106, fx: 91.25, fy: 91.25, cx: 64.0, cy: 51.25}}
exports:
  "{sequence}/meta.json": source.meta
  "{sequence}/depth/{frame:06d}.mcap": source.depth
  "{sequence}/gt/{frame:06d}.ply": source.gt
"""


def _run(tmp_path, *extra):
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    return main(["run", str(tmp_path / "pipeline.yaml"), "--registry", "tests.test_seq_pipeline:REGISTRY",
                 "--cache", str(tmp_path / "cache"), "--out", str(tmp_path / "out"), "--jobs", "1", *extra])


@pytest.mark.slow
def test_generator_and_ingest_run_in_the_runner(tmp_path):
    assert _run(tmp_path) == 0
    meta = json.loads((tmp_path / "out" / "demo_small" / "meta.json").read_text())
    assert meta["name"] == "demo_small" and meta["n_frames"] == 3 and meta["camera"]["width"] == 128
    assert len(list((tmp_path / "out" / "demo_small" / "gt").glob("*.ply"))) == 3

    rng = np.random.default_rng(0)
    cam = Camera(width=32, height=24, fx=30.0, fy=30.0, cx=16.0, cy=12.0)
    frames = [rng.integers(0, 3000, (24, 32)).astype(np.uint16) for _ in range(2)]
    seq = write_sequence(tmp_path / "given", frames, cam, fps=15.0, subject="someone")
    assert _run(tmp_path, "--input", str(seq)) == 0
    meta = json.loads((tmp_path / "out" / "given" / "meta.json").read_text())
    assert meta == {"name": "given", "subject": "someone", "kind": "motion", "fps": 15.0, "depth_scale": 1000.0,
                    "n_frames": 2, "camera": cam.to_json()}
    assert not (tmp_path / "out" / "given" / "gt").exists()
