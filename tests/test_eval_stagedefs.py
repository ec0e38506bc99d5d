"""Stage declarations of stages/evaluate (issue 7): signatures match declared ports."""

import dataclasses
import inspect

import pytest

from runner.spec_model import CONTEXT_KEYWORDS
from stages.evaluate import evaluate, foxglove, params, render

MODULES = [evaluate, params, foxglove, render]


@pytest.mark.parametrize("module", MODULES, ids=lambda m: m.__name__)
def test_stage_signature_matches_declared_inputs(module):
    stage = module.STAGE
    sig = inspect.signature(stage.fn)
    kw = [n for n, p in sig.parameters.items() if p.kind is inspect.Parameter.KEYWORD_ONLY
          and n not in CONTEXT_KEYWORDS]  # the runner's context (first_frame) besides the ports
    assert tuple(kw) == stage.inputs
    assert list(sig.parameters)[0] == "params"
    assert dataclasses.is_dataclass(stage.params) and stage.params.__dataclass_params__.frozen
    stage.params()  # every field has a default
    assert stage.scope == "sequence"


def test_stage_names_and_outputs():
    got = {m.STAGE.name: {k: (o.kind, o.ext) for k, o in m.STAGE.outputs.items()} for m in MODULES}
    assert got == {"evaluate": {"metrics": ("json", ""), "parts": ("json", ""), "fit": ("json", "")},
                   "export_params": {"params": ("npz", "")},
                   "track_mcap": {"mcap": ("file", ".mcap")}, "render": {"sheet": ("file", ".png")}}
