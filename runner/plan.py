"""Pipeline + sequences -> steps, expanded as facts become known.

Steps are created in three waves:

1. at start: global stages that depend on no sequence, and each sequence's source step;
2. when a sequence's source step is resolved (its frame count is then known): that
   sequence's sequence/frame/chain steps ("per-sequence" nodes);
3. when every source and every ``group_by`` producer is resolved: group stages, global
   stages that gather over sequences, and everything downstream of those ("late" nodes).

A step's inputs are *selectors* over other steps' outputs (plain tuples of ints and
strings, so the main process stays small): ``("one", sid, port)``,
``("elem", sid, port, frame)`` (a fanout element), ``("slice", sid, port, lo, hi)``,
``("list", [sel])``, ``("dict", {name: sel})``, ``("none",)``, ``("path", str)``.
A step whose selector needs a step that cannot exist (its sequence failed) is created
already skipped.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from runner.spec import CONTEXT_KEYWORDS, SOURCE, NodeSpec, Pipeline, SequenceSpec
from runner.types import Registry, StageDef

log = logging.getLogger("runner")

PENDING, WAITING, READY, RUNNING, DONE, CACHED, FAILED, SKIPPED, WOULD_RUN = (
    "pending", "waiting", "ready", "running", "done", "cached", "failed", "skipped", "would-run")
RESOLVED_OK = (DONE, CACHED)
RESOLVED_BAD = (FAILED, SKIPPED, WOULD_RUN)


class Missing(Exception):
    """A selector needs a step that does not exist (its sequence or group failed)."""


class Step:
    """One unit of work as the scheduler holds it (no artifacts, only references)."""

    __slots__ = ("id", "node", "seq", "frame", "group", "inputs", "deps", "dependents", "waiting",
                 "status", "key", "outputs", "error", "seconds", "reason", "attempts", "warnings", "dropped")

    def __init__(self, sid: int, node: str, seq: str | None, frame: int | None, group: str | None):
        self.id, self.node, self.seq, self.frame, self.group = sid, node, seq, frame, group
        self.inputs: dict[str, tuple] = {}
        self.deps: set[int] = set()
        self.dependents: list[int] = []
        self.waiting = 0
        self.status = PENDING
        self.key: str | None = None
        self.outputs: dict | None = None
        self.error: str | None = None
        self.seconds = 0.0
        self.reason: str | None = None
        self.attempts = 0
        self.warnings: list[str] = []  # what the stage logged as warnings when it ran
        self.dropped: dict[str, str] = {}  # member -> why it was left out of this gathering step

    def partition_name(self) -> str:
        """File-safe partition id (for ``last/``)."""
        if self.frame is not None:
            return f"{self.seq}@{self.frame:06d}"
        if self.seq is not None:
            return self.seq
        if self.group is not None:
            from runner.hashing import blake
            return f"group-{blake(self.group.encode())[:16]}"
        return "_global"

    def label(self) -> str:
        part = self.seq or (f"group {self.group}" if self.group is not None else "global")
        return f"{self.node}[{part}{'' if self.frame is None else f' #{self.frame}'}]"


def _deps_of(sel: tuple, acc: set[int]) -> None:
    tag = sel[0]
    if tag in ("one", "elem", "slice"):
        acc.add(sel[1])
    elif tag == "list":
        for s in sel[1]:
            _deps_of(s, acc)
    elif tag == "dict":
        for s in sel[1].values():
            _deps_of(s, acc)


@dataclass(frozen=True)
class FrameSlice:
    """``--frames START:STOP`` (None = open end)."""

    start: int | None = None
    stop: int | None = None

    def frames(self, n: int) -> range:
        lo = 0 if self.start is None else max(0, min(self.start, n))
        hi = n if self.stop is None else max(lo, min(self.stop, n))
        return range(lo, hi)


class Plan:
    """The step table of one run, with its expansion waves (see the module docstring)."""

    def __init__(self, pipeline: Pipeline, registry: Registry, sequences: tuple[SequenceSpec, ...],
                 frame_slice: FrameSlice):
        self.pipeline, self.registry, self.sequences = pipeline, registry, sequences
        self.frame_slice = frame_slice
        self.seq_spec = {s.name: s for s in sequences}
        self.nodes: dict[str, NodeSpec] = dict(pipeline.nodes)
        self.steps: list[Step] = []
        self.index: dict[tuple, int] = {}
        self.frames: dict[str, range] = {}
        self.groups: dict[str, dict[str, str]] = {}  # str(group_by) -> {seq: group key}
        self.late_done = False
        self.late = self._late_nodes()
        self.context = {name: self._context_names(sd) for name, sd in registry.stages.items()}

    # ------------------------------------------------------------ static facts

    def stage_of(self, node: str, seq: str | None = None) -> StageDef:
        if node == SOURCE and seq is not None:
            return self.registry.stages[self.seq_spec[seq].stage]
        return self.registry.stages[self.nodes[node].stage]

    @staticmethod
    def _context_names(sd: StageDef) -> tuple[str, ...]:
        try:
            params = inspect.signature(sd.fn).parameters
        except (TypeError, ValueError):
            return ()
        return tuple(c for c in CONTEXT_KEYWORDS if c in params)

    def _closure(self, seeds: set[str]) -> set[str]:
        """Seeds plus every node that consumes (also through ``@prev``) one of them."""
        found = set(seeds)
        changed = True
        while changed:
            changed = False
            for name, node in self.nodes.items():
                if name not in found and any(w.node in found for w in node.inputs.values()):
                    found.add(name)
                    changed = True
        return found

    def _late_nodes(self) -> set[str]:
        per_seq = self._closure({SOURCE})
        seeds = {n for n, node in self.nodes.items()
                 if node.scope == "group" or (node.scope == "global" and n in per_seq)}
        return self._closure(seeds)

    # ------------------------------------------------------------ step creation

    def _add(self, node: str, seq: str | None = None, frame: int | None = None, group: str | None = None) -> Step:
        step = Step(len(self.steps), node, seq, frame, group)
        self.steps.append(step)
        self.index[(node, seq, frame, group)] = step.id
        return step

    def _wire(self, steps: list[Step]) -> list[Step]:
        """Resolve the selectors and dependencies of newly made steps (after all exist,
        so ``@prev`` and ``@next`` wires between chain nodes find each other in any order)."""
        for step in steps:
            missing = None
            try:
                step.inputs = self._selectors(step.node, step.seq, step.frame, step.group)
            except Missing as exc:
                missing = str(exc)
            for sel in step.inputs.values():
                _deps_of(sel, step.deps)
            bad, waiting = [], 0
            for d in step.deps:
                dep = self.steps[d]
                dep.dependents.append(step.id)
                if dep.status in RESOLVED_BAD:
                    bad.append(dep)
                elif dep.status not in RESOLVED_OK:
                    waiting += 1
            for b in [b for b in bad if b.status != WOULD_RUN]:
                if b.id in step.deps:  # (dropping a member drops all of its deps at once)
                    self.drop_member(step, b)
            bad = [b for b in bad if b.id in step.deps]
            if step.dropped:
                waiting = sum(1 for d in step.deps if self.steps[d].status not in RESOLVED_OK)
            if missing is not None or bad:
                step.status = SKIPPED if missing is not None or any(b.status != WOULD_RUN for b in bad) else WOULD_RUN
                step.reason = missing or f"needs {bad[0].label()} ({bad[0].status})"
            else:
                step.waiting = waiting
                step.status = WAITING if waiting else READY
        return steps

    def drop_member(self, step: Step, bad: Step) -> bool:
        """Leave ``bad``'s sequence out of a gathering step whose node takes the members that
        succeeded (``members: succeeded``): its element is taken out of every port that
        gathers from sequence, frame or chain producers, and the step no longer depends on
        what it read there. True when that was done and a member is left; False when the
        node takes all members, ``bad`` is not one of its members, or none would be left
        (the step is then skipped as any other). The caller updates ``waiting``."""
        spec, member = self.nodes[step.node], bad.seq
        if spec.members != "succeeded" or member is None or bad.id not in step.deps:
            return False
        gathered = [port for port, sel in step.inputs.items() if sel[0] == "dict"
                    and self.nodes[spec.inputs[port].node].scope in ("sequence", "frame", "chain")]
        if not any(member in step.inputs[p][1] for p in gathered):
            return False
        left = {m for p in gathered for m in step.inputs[p][1] if m != member}
        if not left:
            return False
        for p in gathered:
            step.inputs[p] = ("dict", {m: sel for m, sel in step.inputs[p][1].items() if m != member})
        deps: set[int] = set()
        for sel in step.inputs.values():
            _deps_of(sel, deps)
        for d in step.deps - deps:
            with contextlib.suppress(ValueError):
                self.steps[d].dependents.remove(step.id)
        step.deps = deps
        step.dropped[member] = f"{member} left out of {step.label()}: it needs {bad.label()} ({bad.status})"
        log.warning("%s", step.dropped[member])
        return True

    def _sid(self, node: str, seq: str | None, frame: int | None, group: str | None) -> int:
        sid = self.index.get((node, seq, frame, group))
        if sid is None:
            what = seq if seq is not None else (f"group {group}" if group is not None else "global")
            raise Missing(f"{node} has no result for {what}{'' if frame is None else f' frame {frame}'}")
        return sid

    def _seq_value(self, prod: str, port: str, seq: str, frame: int | None) -> tuple:
        """Selector of a sequence/frame/chain producer's value as seen from ``seq``."""
        pn = self.nodes[prod]
        if seq not in self.frames:
            raise Missing(f"sequence {seq} has no frames (its source failed)")
        if pn.scope == "sequence":
            sid = self._sid(prod, seq, None, None)
            if self.stage_of(prod, seq).outputs[port].fanout:
                r, at = self.frames[seq], self.fanout_start(prod, seq)
                if frame is not None:
                    return ("elem", sid, port, frame - at)
                return ("slice", sid, port, r.start - at, r.stop - at)
            return ("one", sid, port)
        if frame is not None:
            return ("one", self._sid(prod, seq, frame, None), port)
        return ("list", [("one", self._sid(prod, seq, f, None), port) for f in self.frames[seq]])

    def fanout_start(self, node: str, seq: str) -> int:
        """The frame number of element 0 of a sequence node's fanout outputs: 0 for the
        source (it reads the whole input), the slice's first frame for any other sequence
        stage (it sees the slice only, so what it makes per frame is the slice's)."""
        return 0 if node == SOURCE else self.frames[seq].start

    def segment_frames(self, node: str) -> int:
        """The length of a chain node's segments (``StageDef.segment`` of its params; 0: one
        chain over the slice)."""
        spec = self.nodes[node]
        sd = self.stage_of(node)
        if spec.scope != "chain" or sd.segment is None:
            return 0
        n = int(sd.segment(spec.params))
        if n < 0:
            raise ValueError(f"{node}: its segment length must be >= 0, got {n}")
        return n

    def _selectors(self, node: str, seq: str | None, frame: int | None, group: str | None) -> dict:
        spec = self.nodes[node]
        wires = self.seq_spec[seq].inputs if node == SOURCE else spec.inputs
        out = {}
        seg = 0 if node == SOURCE else self.segment_frames(node)
        # a chain in segments: this frame's place in its segment, from the slice's first frame
        at = None if not seg or frame is None else (frame - self.frames[seq].start) % seg
        if node == SOURCE and self.seq_spec[seq].path is not None:
            out[self.pipeline.source_input] = ("path", str(self.seq_spec[seq].path))
        for port, w in wires.items():
            prod = self.nodes[w.node]
            ps = prod.scope
            if ps == "global":
                out[port] = ("one", self._sid(w.node, None, None, None), w.port)
            elif ps == "group":
                gmap = self.groups.get(str(prod.group_by), {})
                if spec.scope == "global":
                    out[port] = ("dict", {g: ("one", self._sid(w.node, None, None, g), w.port)
                                          for g in sorted(set(gmap.values()))})
                elif spec.scope == "group":
                    out[port] = ("one", self._sid(w.node, None, None, group), w.port)
                else:
                    if seq not in gmap:
                        raise Missing(f"sequence {seq} has no group for {prod.group_by}")
                    out[port] = ("one", self._sid(w.node, None, None, gmap[seq]), w.port)
            elif spec.scope in ("group", "global"):
                members = self._members(spec, group)
                out[port] = ("dict", {m: self._seq_value(w.node, w.port, m, None) for m in members})
            elif w.prev:
                first = self.frames[seq].start
                out[port] = ("none",) if frame <= first or at == 0 else (
                    "one", self._sid(w.node, seq, frame - 1, None), w.port)
            elif w.next:
                last = self.frames[seq][-1]
                out[port] = ("none",) if frame >= last or at == seg - 1 else (
                    "one", self._sid(w.node, seq, frame + 1, None), w.port)
            elif w.head:
                r = self.frames[seq]
                out[port] = ("none",) if frame != r.start else (
                    "list", [self._seq_value(w.node, w.port, seq, f) for f in r[:w.head]])
            else:
                out[port] = self._seq_value(w.node, w.port, seq, frame)
        return out

    def members_of(self, node: str, group: str) -> list[str]:
        """The sequences of ``group`` for a group-scope node, sorted by name, less those any
        step of the group left out (:meth:`drop_member`): a group result made without a
        member is not that member's."""
        spec = self.nodes[node]
        dropped = {m for s in self.steps if s.group == group and s.dropped
                   and self.nodes[s.node].group_by == spec.group_by for m in s.dropped}
        return [m for m in self._members(spec, group) if m not in dropped]

    def _members(self, spec: NodeSpec, group: str | None) -> list[str]:
        if spec.scope == "global":
            failed = [s.name for s in self.sequences if s.name not in self.frames]
            if failed:
                raise Missing(f"sequence(s) {failed} failed before their frames were known")
            return [s.name for s in self.sequences]
        gmap = self.groups.get(str(spec.group_by), {})
        return sorted(s for s, g in gmap.items() if g == group)

    # ------------------------------------------------------------ waves

    def initial(self) -> list[Step]:
        """Wave 1: early global steps and every sequence's source step."""
        made = []
        for name in self.pipeline.order:
            if name == SOURCE or name in self.late:
                continue
            if self.nodes[name].scope == "global":
                made.append(self._add(name))
        for s in self.sequences:
            made.append(self._add(SOURCE, s.name))
        return self._wire(made)

    def expand_sequence(self, seq: str, n_frames: int | None) -> list[Step]:
        """Wave 2 for one sequence (``n_frames`` None: its source failed, nothing is made)."""
        if n_frames is None:
            return []
        self.frames[seq] = self.frame_slice.frames(n_frames)
        return self._wire(list(self._per_seq(seq, late=False)))

    def _per_seq(self, seq: str, late: bool) -> Iterator[Step]:
        for name in self.pipeline.order:
            spec = self.nodes[name]
            if name == SOURCE or (name in self.late) != late or spec.scope not in ("sequence", "frame", "chain"):
                continue
            if spec.scope == "sequence":
                yield self._add(name, seq)
            else:
                for f in self.frames[seq]:
                    yield self._add(name, seq, f)

    def late_ready(self) -> bool:
        """True when wave 3 can run: every source and group_by producer is resolved."""
        if self.late_done or len(self.frames) + self._failed_sources() < len(self.sequences):
            return False
        for spec in self.nodes.values():
            gb = spec.group_by
            if gb is not None:
                for s in self.frames:
                    sid = self.index.get((gb.node, s, None, None))
                    if sid is not None and self.steps[sid].status not in RESOLVED_OK + RESOLVED_BAD:
                        return False
        return True

    def _failed_sources(self) -> int:
        return sum(1 for s in self.sequences
                   if s.name not in self.frames and self.steps[self.index[(SOURCE, s.name, None, None)]].status
                   in RESOLVED_BAD)

    def expand_late(self, group_keys: dict[str, dict[str, str]]) -> list[Step]:
        """Wave 3, given each group_by's {sequence: group key} (from the resolved artifacts)."""
        self.late_done = True
        self.groups = dict(group_keys)
        made: list[Step] = []
        for name in self.pipeline.order:
            if name not in self.late:
                continue
            spec = self.nodes[name]
            if spec.scope == "global":
                made.append(self._add(name))
            elif spec.scope == "group":
                for g in sorted(set(self.groups.get(str(spec.group_by), {}).values())):
                    made.append(self._add(name, group=g))
            else:
                for s in self.sequences:
                    if s.name not in self.frames:
                        continue
                    if spec.scope == "sequence":
                        made.append(self._add(name, s.name))
                    else:
                        made.extend(self._add(name, s.name, f) for f in self.frames[s.name])
        return self._wire(made)

    def group_by_sources(self) -> dict[str, tuple[str, str, str]]:
        """str(group_by) -> (node, port, field) for every group_by in the pipeline."""
        return {str(n.group_by): (n.group_by.node, n.group_by.port, n.group_by.field)
                for n in self.nodes.values() if n.group_by is not None}

    def source_path(self, seq: str) -> Path | None:
        return self.seq_spec[seq].path

    def params_of(self, step: Step) -> Any:
        if step.node == SOURCE:
            return self.seq_spec[step.seq].params
        return self.nodes[step.node].params
