"""The project's own pipeline.yaml: valid against the registry, and wired as docs/tracking.md says."""

from pathlib import Path

import pytest

from runner.spec import SpecError, load_pipeline
from stages.registry import REGISTRY

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline.yaml"


def test_the_project_pipeline_is_valid_and_its_backward_pass_is_on_by_default():
    pipe = load_pipeline(PIPELINE, REGISTRY)
    back = pipe.nodes["track_back"]
    assert back.scope == "chain" and back.params.enabled
    wire = back.inputs["state_next"]
    assert (wire.node, wire.port, wire.next) == ("track_back", "state", True)  # it runs last frame to first
    assert str(back.inputs["forward"]) == "track.state"
    assert str(pipe.nodes["smooth"].inputs["backward"]) == "track_back.state"
    assert pipe.order.index("track") < pipe.order.index("track_back") < pipe.order.index("smooth")


def test_the_backward_pass_is_switched_off_from_the_command_line():
    pipe = load_pipeline(PIPELINE, REGISTRY, overrides=["track_back.enabled=false", "smooth.backward_weight=0.3"])
    assert not pipe.nodes["track_back"].params.enabled
    assert pipe.nodes["smooth"].params.backward_weight == 0.3
    with pytest.raises(SpecError, match="backward_weight"):
        load_pipeline(PIPELINE, REGISTRY, overrides=["smooth.backward_weight=2"])
