"""The evaluate/export/report stages under the real runner (issue 7), on a toy-model sequence.

A generator stage poses the toy body model; the runner (python -m runner run, process
pool) runs evaluate, export_params, track_mcap and render, exports them with body/*.ply,
and calls the report finalizer. Checks: the export layout, params.npz reposing the model
reproduces the exported body/ within 1e-6 m, metrics.json in both layouts, track.mcap
decodes, report.html shows the failed sequence with its error.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from runner import codec
from runner.types import Mesh, NoParams, Output, Registry, StageDef
from stages.body.model import BodyModel
from stages.body.names import BODY_PARTS
from stages.body.toy import make_toy_model
from stages.evaluate import evaluate, foxglove, params, render, report

ROOT = Path(__file__).resolve().parents[1]
CAMERA = {"width": 160, "height": 132, "fx": 114.0, "fy": 114.0, "cx": 80.0, "cy": 66.0}


def toy_model(p: NoParams) -> dict:
    return {"model": make_toy_model(with_posedirs=True)}


@dataclass(frozen=True)
class GenParams:
    n_frames: int = 5
    with_gt: bool = True
    fail: bool = False
    seed: int = 0


def gen(p: GenParams, *, model: dict) -> dict:
    if p.fail:
        raise ValueError("toy generator asked to fail <on purpose>")
    bm = BodyModel.from_arrays(model)
    rng = np.random.default_rng(p.seed)
    betas = rng.normal(scale=0.3, size=10)
    out = {k: [] for k in ("body", "gt", "cmesh", "cloud", "state", "depth")}
    for t in range(p.n_frames):
        pose = rng.normal(scale=0.15, size=72)
        trans = np.array([0.0, 0.1, 2.5]) + 0.01 * t
        fw = bm.forward(pose, betas, trans)
        v = fw.vertices[0]
        out["body"].append(Mesh(v, bm.faces))
        out["gt"].append(Mesh(v + [0.01, 0.0, 0.0], bm.faces))
        out["cmesh"].append(Mesh(v + [0.004, 0.0, 0.0], bm.faces))
        out["cloud"].append(Mesh(v[v[:, 2] < trans[2]], np.zeros((0, 3))))
        # with gt/, a depth frame the body agrees with (a surface nearer than all of it, which hides it);
        # without, one that contradicts it (the subject in the image's corner alone: the body in free space)
        d = np.zeros((CAMERA["height"], CAMERA["width"]), np.uint16)
        if p.with_gt:
            d[:] = int(1000 * (v[:, 2].min() - 0.05))
        else:
            d[:4, :4] = 2500
        out["depth"].append({"depth_mm": d})
        out["state"].append({"pose": pose, "betas": betas, "trans": trans, "joints": fw.joints[0],
                             "flagged": np.array(t == 3), "residual_m": np.array(0.002)})
    if not p.with_gt:
        out["gt"] = None
    out["meta"] = {"name": "toy", "fps": 30.0, "n_frames": p.n_frames, "camera": CAMERA}
    return out


def ingest(p: NoParams, *, source: Path, model: dict) -> dict:
    return gen(GenParams(), model=model)


_OUTS = {"body": Output("mesh", fanout=True), "gt": Output("mesh", fanout=True, optional=True),
         "cmesh": Output("mesh", fanout=True), "cloud": Output("mesh", fanout=True),
         "state": Output("arrays", fanout=True), "depth": Output("arrays", fanout=True), "meta": Output("json")}
REGISTRY = Registry.of(
    StageDef(name="toy_model", fn=toy_model, scope="global", inputs=(), outputs={"model": Output("npz")}),
    StageDef(name="gen", fn=gen, scope="sequence", inputs=("model",), outputs=_OUTS, params=GenParams),
    StageDef(name="ingest", fn=ingest, scope="sequence", inputs=("source", "model"), outputs=_OUTS),
    evaluate.STAGE, params.STAGE, foxglove.STAGE, render.STAGE,
    finalizers=(report.write_report,))

PIPELINE = """
source: {stage: ingest, input: source, frames: body, inputs: {model: toy_model.model}}
stages:
  toy_model: {}
  evaluate: {inputs: {body: source.body, cmesh_posed: source.cmesh, gt: source.gt, state: source.state,
                      cloud: source.cloud, model: toy_model.model, depth: source.depth, meta: source.meta}}
  export_params: {inputs: {state: source.state, meta: source.meta, model: toy_model.model},
                  params: {model_name: toy}}
  track_mcap: {inputs: {cloud: source.cloud, body: source.body, cmesh_posed: source.cmesh, state: source.state,
                        meta: source.meta, model: toy_model.model}}
  render: {inputs: {cloud: source.cloud, body: source.body, cmesh_posed: source.cmesh, meta: source.meta,
                    depth: source.depth}}
sequences:
  - {name: withgt, generator: gen, inputs: {model: toy_model.model}}
  - {name: nogt, generator: gen, params: {with_gt: false, seed: 1}, inputs: {model: toy_model.model}}
  - {name: broken, generator: gen, params: {fail: true}, inputs: {model: toy_model.model}}
exports:
  "{sequence}/body/{frame:06d}.ply": source.body
  "{sequence}/metrics.json": evaluate.metrics
  "{sequence}/parts.json": evaluate.parts
  "{sequence}/fit.json": evaluate.fit
  "{sequence}/params.npz": export_params.params
  "{sequence}/track.mcap": track_mcap.mcap
  "{sequence}/render.png": render.sheet
"""


@pytest.mark.slow
def test_stages_under_the_runner_export_and_report(tmp_path):
    (tmp_path / "pipeline.yaml").write_text(PIPELINE)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    res = subprocess.run([sys.executable, "-m", "runner", "run", "pipeline.yaml", "--registry",
                          "tests.test_eval_pipeline:REGISTRY", "--out", "out", "--cache", "cache", "--jobs", "2"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 1, res.stderr[-3000:]  # the broken sequence fails, the others finish
    out = tmp_path / "out"
    model = make_toy_model(with_posedirs=True)
    bm = BodyModel.from_arrays(model)
    for seq in ("withgt", "nogt"):
        d = out / seq
        assert sorted(p.name for p in d.iterdir()) == sorted(
            ["body", "fit.json", "params.npz", "render.png", "track.mcap"]
            + (["metrics.json", "parts.json"] if seq == "withgt" else []))  # metrics.json: with gt/ only
        with np.load(d / "params.npz", allow_pickle=False) as z:
            p = {k: z[k] for k in z.files}
        assert str(p["model"]) == params.model_tag(model, "toy")
        fw = bm.forward(p["poses"], p["betas"], p["trans"])
        for t in range(5):
            ply = codec.from_bytes(Output("mesh"), (d / "body" / f"{t:06d}.ply").read_bytes())
            assert np.abs(fw.vertices[t] - ply.vertices).max() < 1e-6
        reader = make_reader(io.BytesIO((d / "track.mcap").read_bytes()), decoder_factories=[DecoderFactory()])
        assert sum(1 for _ in reader.iter_decoded_messages()) == 1 + 4 * 5
    m = json.loads((out / "withgt" / "metrics.json").read_text())
    assert set(m) == {"frames", "body", "cmesh", "reduction_pct", "per_frame"}  # the export sorts keys
    assert m["cmesh"]["hausdorff_m"]["95"] < m["body"]["hausdorff_m"]["95"]
    assert "fit_residual_m" in json.loads((out / "nogt" / "fit.json").read_text())["body"]
    page = (out / "report.html").read_text(encoding="utf-8")
    assert "toy generator asked to fail &lt;on purpose&gt;" in page
    parts = json.loads((out / "withgt" / "parts.json").read_text())
    assert [r["name"] for r in parts["parts"]] == list(BODY_PARTS) and parts["frames"] == 5
    assert sum(r["vertices"] for r in parts["parts"]) == len(model["v_template"])
    assert "Where the tracked body is off" in page
    # Figure 6's two plots and the worst parts' for withgt, the residuals' for nogt
    # and the free-space shares' of both
    assert page.count("data:image/png;base64,") == 2 and page.count('<svg class="plot"') == 6
    fit = {s: json.loads((out / s / "fit.json").read_text()) for s in ("withgt", "nogt")}
    assert fit["withgt"]["body"]["free_space_share_max"] == 0.0
    assert fit["nogt"]["body"]["free_space_share"] > 0.9
    assert "the tracked body agrees with the depth" in page
    assert "the depth contradicts the tracked body at 5 of 5 frames (0-4;" in page
    assert "the depth contradicts the tracked body at 5 frames" in page  # the status table's note
    worst = 100 * fit["nogt"]["body"]["free_space_share_max"]
    assert f"<td>surface in seen free space, worst frame</td><td>{worst:.1f} %</td>" in page  # nogt's figures table
    assert "flagged frames (1 of 5): 3" in page
