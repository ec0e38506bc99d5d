"""The key and the payload of a ready step (main process, no artifact is read).

A step's inputs are selectors over its producers' recorded outputs (runner.plan); here
they become the digest structure that enters the key and the references a worker
decodes. Everything that is the same for all steps of a stage entry (code closure,
canonical params, library versions) is computed once per run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from runner.hashing import (canonical_params, code_closure, code_digest, library_versions, static_prefix,
                            step_key_from, tree_digest)
from runner.paramtypes import params_to_plain
from runner.plan import Plan, Step


class StepKeys:
    """Keys and payloads for the steps of one plan (memoises per-stage facts)."""

    def __init__(self, plan: Plan, cfg: Any):
        self.plan, self.cfg = plan, cfg
        self._code: dict[str, tuple[str, dict]] = {}
        self._statics: dict[tuple, tuple] = {}
        self._trees: dict[str, str] = {}
        self._modules: dict = {}

    def _code_of(self, stage: str) -> tuple[str, dict]:
        if stage not in self._code:
            sd = self.plan.registry.stages[stage]
            closure = code_closure(sd.fn.__module__, self.cfg.project_root, self._modules)
            self._code[stage] = (code_digest(closure), closure)
        return self._code[stage]

    def _static(self, step: Step) -> tuple[Any, bytes, dict]:
        """(stage def, key prefix, static components) of a step's stage entry (memoised)."""
        params = self.plan.params_of(step)
        sd = self.plan.stage_of(step.node, step.seq)
        memo_key = (sd.name, id(params))
        if memo_key not in self._statics:
            digest, closure = self._code_of(sd.name)
            comps = {"stage": sd.name, "version": sd.version, "code": digest, "params": canonical_params(params),
                     "libraries": library_versions(tuple(sd.libraries))}
            self._statics[memo_key] = (sd, static_prefix(comps), comps, params_to_plain(params), closure,
                                       self.plan.context[sd.name])
        return self._statics[memo_key]

    def _artifact(self, sel: tuple) -> Any:
        prod = self.plan.steps[sel[1]]
        value = prod.outputs[sel[2]]
        if sel[0] == "elem":
            if value is None or sel[3] >= len(value):
                raise ValueError(f"{prod.label()}.{sel[2]} has {0 if value is None else len(value)} frames, "
                                 f"frame {sel[3]} was asked for")
            return value[sel[3]]
        if sel[0] == "slice":
            return [] if value is None else value[sel[3]:sel[4]]
        return value

    def _digest(self, sel: tuple) -> Any:
        """A selector -> the digest structure that enters the key."""
        tag = sel[0]
        if tag in ("one", "elem"):
            art = self._artifact(sel)
            return None if art is None else art["d"]
        if tag == "none":
            return None
        if tag == "slice":
            return [None if a is None else a["d"] for a in self._artifact(sel)]
        if tag == "list":
            return [self._digest(s) for s in sel[1]]
        if tag == "dict":
            return {k: self._digest(s) for k, s in sel[1].items()}
        if sel[1] not in self._trees:  # "path": an --input folder, hashed by content
            self._trees[sel[1]] = tree_digest(Path(sel[1]))
        # and by its base name, which the reader makes the sequence's name (two copies of
        # one folder are two sequences)
        return ["path", Path(sel[1]).name, self._trees[sel[1]]]

    def _ref(self, sel: tuple) -> Any:
        """A selector -> the payload's reference (artifact kind, extension, digest)."""
        tag = sel[0]
        if tag == "none":
            return None
        if tag == "path":
            return ["path", sel[1]]
        if tag == "list":
            return ["list", [self._ref(s) for s in sel[1]]]
        if tag == "dict":
            return ["dict", {k: self._ref(s) for k, s in sel[1].items()}]
        prod = self.plan.steps[sel[1]]
        kind = self.plan.stage_of(prod.node, prod.seq).outputs[sel[2]].kind
        art = self._artifact(sel)
        if tag == "slice":
            return ["list", [None if a is None else ["a", kind, a["x"], a["d"]] for a in art]]
        return None if art is None else ["a", kind, art["x"], art["d"]]

    def plain_params(self, step: Step) -> dict:
        """The step's parameters as its record keeps them (``params_plain``)."""
        return self._static(step)[3]

    def key(self, step: Step) -> tuple[dict, dict]:
        """Set ``step.key``; returns (input digests, context)."""
        _, prefix, _, _, _, ctx_names = self._static(step)
        digests = {port: self._digest(sel) for port, sel in step.inputs.items()}
        context = {}
        for c in ctx_names:
            if c == "first_frame":
                r = self.plan.frames.get(step.seq) if step.seq is not None else None
                context[c] = None if r is None else r.start
            else:
                context[c] = step.seq if c == "sequence" else step.frame if c == "frame" else step.group
        step.key = step_key_from(prefix, digests, context)
        return digests, context

    def payload(self, step: Step, digests: dict, context: dict) -> dict:
        """The picklable payload of a keyed step (see runner.worker)."""
        sd, _, comps, plain, closure, _ = self._static(step)
        components = dict(comps, inputs=digests, context=context)
        partition = {"sequence": step.seq, "frame": step.frame, "group": step.group}
        return {"key": step.key, "node": step.node, "stage": sd.name, "registry": self.cfg.registry_spec,
                "sys_path": list(self.cfg.sys_path), "cache": str(self.cfg.cache), "params": plain,
                "inputs": {port: self._ref(sel) for port, sel in step.inputs.items()},
                "context": context, "components": components,
                "extra": {"modules": closure}, "partition": partition, "last": step.partition_name(),
                "pipeline_root": str(self.plan.pipeline.root)}

