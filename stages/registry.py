"""Every stage the project offers. pipeline.yaml can name only stages registered here.

Stage modules are imported lazily by nothing else: this list is the whole surface that a
pipeline.yaml (someone else's file) can reach.
"""

from runner.types import Registry
from stages.body import build_default
from stages.cmesh import arap, fusion, poisson, retrieve, surface
from stages.evaluate import evaluate, foxglove, params, render, report
from stages.seq import ingest, synth
from stages.track import chain, nricp, passes, rig, sihks, smooth, triangulate

REGISTRY = Registry.of(
    build_default.STAGE,
    ingest.STAGE,
    synth.STAGE,
    triangulate.STAGE,
    sihks.STAGE,
    nricp.STAGE,
    rig.STAGE,
    chain.STAGE,
    passes.STAGE,
    passes.AGAIN_STAGE,
    smooth.STAGE,
    retrieve.STAGE,
    fusion.STAGE,
    poisson.STAGE,
    arap.STAGE,
    surface.STAGE,
    evaluate.STAGE,
    params.STAGE,
    foxglove.STAGE,
    render.STAGE,
    finalizers=(report.write_report,),
    finalizer_outputs=(report.REPORT_NAME,),
)
