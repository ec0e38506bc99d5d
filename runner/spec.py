"""pipeline.yaml -> frozen dataclasses, validated against the project's registry.

Every problem is collected and reported at once (:class:`SpecError`, exit code 2).
pipeline.yaml names stages only by their registry name: it can never name Python to
import. The format is documented in docs/runner.md.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import string
from pathlib import Path
from typing import Any

import yaml

from runner.paramtypes import CommandLineValue, build_params
from runner.spec_model import (CONTEXT_KEYWORDS, SOURCE, ExportSpec, GroupBy, NodeSpec, Pipeline, SequenceSpec,
                               SpecError, Wire)
from runner.types import Registry, StageDef

_TOP_KEYS = {"stages", "source", "sequences", "exports"}
_STAGE_KEYS = {"stage", "inputs", "params", "params_from", "group_by", "members"}
MEMBERS = ("all", "succeeded")
_SOURCE_KEYS = {"stage", "input", "frames", "params", "inputs"}
_SEQ_KEYS = {"name", "generator", "params", "inputs"}
_WIRE = re.compile(r"^([A-Za-z_][\w-]*)\.([A-Za-z_]\w*)(?:(@prev)|(@next)|@head:([1-9]\d*))?$")
_NAME = re.compile(r"^[A-Za-z_][\w-]*$")
# a sequence name becomes a folder under --out: letters, digits, '.', '_', '-' and inner spaces;
# no path separator, not '.' or '..', no leading or trailing space
_SEQ_NAME = re.compile(r"^(?!\.{1,2}$)[\w.-](?:[\w. -]*[\w.-])?$")


def _mapping(value: Any, where: str, problems: list[str]) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        problems.append(f"{where}: expected a mapping, got {type(value).__name__} {value!r}")
        return {}
    return value


def _unknown_keys(d: dict, allowed: set[str], where: str, problems: list[str]) -> None:
    for k in sorted(set(d) - allowed, key=str):
        problems.append(f"{where}: unknown key {k!r} (allowed: {sorted(allowed)})")


def _parse_wire(text: Any, where: str, problems: list[str]) -> Wire | None:
    m = _WIRE.match(text) if isinstance(text, str) else None
    if m is None:
        problems.append(f"{where}: expected 'stage.port', 'stage.port@prev', 'stage.port@next' or "
                        f"'stage.port@head:K' (K >= 1), got {text!r}")
        return None
    return Wire(m.group(1), m.group(2), bool(m.group(3)), int(m.group(5) or 0), bool(m.group(4)))


def _check_signature(sd: StageDef, where: str, problems: list[str]) -> None:
    try:
        sig = inspect.signature(sd.fn)
    except (TypeError, ValueError) as exc:
        problems.append(f"{where}: cannot inspect stage function of {sd.name!r} ({exc})")
        return
    ps = list(sig.parameters.values())
    var_kw = any(p.kind is p.VAR_KEYWORD for p in ps)
    positional = [p for p in ps if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    if not positional:
        problems.append(f"{where}: stage function {sd.fn.__qualname__} must take params as its first argument")
    names = {p.name for p in ps[1:] if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)}
    for port in sd.inputs:
        if port not in names and not var_kw:
            problems.append(f"{where}: stage function {sd.fn.__qualname__} has no keyword for declared input {port!r}")
    for p in ps[1:]:
        if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty \
                and p.name not in sd.inputs and p.name not in CONTEXT_KEYWORDS:
            problems.append(f"{where}: stage function {sd.fn.__qualname__} requires keyword {p.name!r}, "
                            f"which is neither a declared input {list(sd.inputs)} nor a context keyword")


def _stage(registry: Registry, name: Any, where: str, problems: list[str]) -> StageDef | None:
    if not isinstance(name, str) or name not in registry.stages:
        problems.append(f"{where}: unknown stage {name!r}; the registry has {sorted(registry.stages)}")
        return None
    return registry.stages[name]


def _params(sd: StageDef, raw: Any, where: str, base: Path, problems: list[str]) -> Any:
    values = _mapping(raw, where, problems)
    inst, errs = build_params(sd.params, values, where, base)
    problems.extend(errs)
    return inst


def _wires(raw: Any, declared: tuple[str, ...], where: str, problems: list[str], skip: str | None = None) -> dict:
    raw = _mapping(raw, where, problems)
    out = {}
    for port in raw:
        if port not in declared or port == skip:
            problems.append(f"{where}: unknown input port {port!r}; the stage declares {[p for p in declared if p != skip]}")
            continue
        w = _parse_wire(raw[port], f"{where}.{port}", problems)
        if w is not None:
            out[port] = w
    for port in declared:
        if port != skip and port not in raw:
            problems.append(f"{where}: input port {port!r} is not wired")
    return out


def _mixed_time_loop(nodes: dict[str, NodeSpec]) -> tuple[str, str] | None:
    """An ``@prev`` and an ``@next`` wire (``"node.port (wire)"`` each) on one loop of the
    node graph (across-frame wires counted), or None. Such a loop can lead a step
    back to itself (frame t needs t+1, which needs t), so it is refused; a loop through
    ``@prev`` wires alone only reaches earlier frames, one through ``@next`` alone later
    ones. (Conservative: two such wires in one strongly connected part are refused.)"""
    succ: dict[str, set[str]] = {n: set() for n in nodes}
    for n in nodes.values():
        for w in n.inputs.values():
            if w.node in nodes:
                succ[w.node].add(n.name)
    reach = {}
    for start in nodes:  # every node reachable from start, start included
        seen, todo = {start}, [start]
        while todo:
            for m in succ[todo.pop()] - seen:
                seen.add(m)
                todo.append(m)
        reach[start] = seen
    looped = [(n.name, f"{n.name}.{port} ({w})", w.prev) for n in nodes.values() for port, w in n.inputs.items()
              if w.across_frames and w.node in nodes and w.node in reach[n.name]]
    for a, a_text, a_prev in looped:
        for b, b_text, b_prev in looped:
            if a_prev and not b_prev and b in reach[a] and a in reach[b]:
                return a_text, b_text
    return None


def _find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> list[str] | None:
        state[n] = 1
        stack.append(n)
        for m in sorted(edges.get(n, ())):
            if state.get(m) == 1:
                return stack[stack.index(m):] + [m]
            if m not in state:
                found = visit(m)
                if found:
                    return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(edges):
        if n not in state:
            found = visit(n)
            if found:
                return found
    return None


def _check_edge(nodes: dict[str, NodeSpec], registry: Registry, consumer: NodeSpec, port: str, w: Wire,
                problems: list[str]) -> None:
    where = f"stages.{consumer.name}.inputs.{port}"
    if w.node not in nodes:
        problems.append(f"{where}: no stage produces {w} (no stage named {w.node!r} in pipeline.yaml)")
        return
    prod = nodes[w.node]
    outputs = registry.stages[prod.stage].outputs
    if w.port not in outputs:
        problems.append(f"{where}: no stage produces {w} (stage {prod.stage!r} outputs {sorted(outputs)})")
        return
    ps, cs = prod.scope, consumer.scope
    tag = "@prev" if w.prev else "@next"
    if w.across_frames and (cs not in ("frame", "chain") or ps not in ("frame", "chain")):
        problems.append(f"{where}: '{tag}' needs a frame or chain consumer and a frame or chain producer, "
                        f"got {ps} -> {cs}")
    elif w.across_frames and w.node == consumer.name and cs != "chain":
        problems.append(f"{where}: a stage that reads its own {'previous' if w.prev else 'next'} result must have "
                        f"scope chain, {consumer.name!r} has scope {cs}")
    fanout = outputs[w.port].fanout
    if w.head and (cs not in ("frame", "chain") or not (ps in ("frame", "chain") or (ps == "sequence" and fanout))):
        problems.append(f"{where}: '@head:{w.head}' needs a frame or chain consumer and a frame, chain or "
                        f"sequence-fanout producer, got {ps}{' fanout' if fanout else ''} -> {cs}")
    if ps == "group" and cs == "group" and prod.group_by != consumer.group_by:
        problems.append(f"{where}: group stages {prod.name!r} and {consumer.name!r} group by different keys "
                        f"({prod.group_by} vs {consumer.group_by})")


def _exports(raw: Any, nodes: dict[str, NodeSpec], registry: Registry, problems: list[str]) -> list[ExportSpec]:
    out = []
    for pattern, target in _mapping(raw, "exports", problems).items():
        where = f"exports[{pattern!r}]"
        w = _parse_wire(target, where, problems)
        if w is None:
            continue
        if w.across_frames or w.head or w.node not in nodes or w.port not in registry.stages[nodes[w.node].stage].outputs:
            problems.append(f"{where}: no stage produces {target!r}")
            continue
        try:
            names = tuple(f for _, f, _, _ in string.Formatter().parse(str(pattern)) if f is not None)
        except ValueError as exc:
            problems.append(f"{where}: bad pattern ({exc})")
            continue
        node = nodes[w.node]
        fanout = registry.stages[node.stage].outputs[w.port].fanout
        need = {"global": set(), "sequence": {"sequence"}, "group": {"group"},
                "frame": {"sequence", "frame"}, "chain": {"sequence", "frame"}}[node.scope]
        if fanout:
            need = need | {"frame"}
        # a group's result may also be exported into each member sequence's directory
        allowed = [need, {"sequence"}, {"group", "sequence"}] if node.scope == "group" and not fanout else [need]
        alt = " (or ['sequence'], to export it into each member sequence's directory)" if len(allowed) > 1 else ""
        if set(names) not in allowed:
            problems.append(f"{where}: a {node.scope}{' fanout' if fanout else ''} output needs exactly the "
                            f"fields {sorted(need)}{alt} in its pattern, got {sorted(set(names))}")
            continue
        if Path(str(pattern)).is_absolute() or ".." in Path(str(pattern)).parts:
            problems.append(f"{where}: export paths must be relative and stay inside --out")
            continue
        out.append(ExportSpec(str(pattern), w.node, w.port, names))
    return out


def apply_overrides(raw: dict, overrides: list[str], problems: list[str]) -> dict:
    """A copy of the parsed pipeline.yaml with ``--set NODE.PARAM=VALUE`` applied.

    NODE is ``source`` or a name under ``stages:``; VALUE is read as a YAML scalar (so
    ``2``, ``0.5``, ``true`` get their natural types), except that a text parameter takes
    VALUE's text as it is (``007`` stays "007": ``paramtypes.CommandLineValue``), and is
    then checked like any parameter in the file.
    """
    out = dict(raw)
    for item in overrides:
        target, eq, text = str(item).partition("=")
        node, dot, param = target.strip().partition(".")
        if not eq or not dot or not node or not param or not _NAME.match(param):
            problems.append(f"--set {item!r}: expected NODE.PARAM=VALUE (e.g. source.subject=alice)")
            continue
        try:
            parsed = yaml.safe_load(text) if text.strip() else ""
        except yaml.YAMLError:
            parsed = text
        if isinstance(parsed, (dict, list)):
            problems.append(f"--set {item!r}: VALUE must be a single value, not a YAML {type(parsed).__name__}")
            continue
        value = CommandLineValue(parsed, text.strip())
        stages = out.get("stages") if isinstance(out.get("stages"), dict) else {}
        if node != SOURCE and node not in stages:
            problems.append(f"--set {item!r}: no stage named {node!r} in pipeline.yaml")
            continue
        entry = out.get("source") if node == SOURCE else stages[node]
        entry = dict(entry) if isinstance(entry, dict) else {}
        params = entry.get("params") if isinstance(entry.get("params"), dict) else {}
        entry["params"] = {**params, param: value}
        if node == SOURCE:
            out["source"] = entry
        else:
            out["stages"] = {**stages, node: entry}
    return out


def inherit_params(raw: dict, registry: Registry, problems: list[str]) -> dict:
    """A copy of the parsed pipeline.yaml (``--set`` already applied) in which each stage entry
    with ``params_from: OTHER`` starts its parameters from OTHER's.

    OTHER is another entry under ``stages:``, without a ``params_from`` of its own (one
    level, so what a node takes is read off the two entries). The entry takes OTHER's
    parameters, as pipeline.yaml and ``--set`` give them, that its own stage's params
    dataclass also has; its own ``params:`` (and ``--set`` on it) override them. So two
    nodes that must run with the same settings (one stage run twice, or a stage and its
    variant) are set in one place, and ``--set OTHER.x=...`` reaches both.
    """
    stages = raw.get("stages")
    if not isinstance(stages, dict):
        return raw
    out = dict(stages)
    for name, entry in stages.items():
        if not isinstance(entry, dict) or "params_from" not in entry:
            continue
        where = f"stages.{name}.params_from"
        src = entry["params_from"]
        other = stages.get(src) if isinstance(src, str) else None
        if not isinstance(src, str) or src not in stages or src == name:
            problems.append(f"{where}: must name another entry under stages:, got {src!r}")
            continue
        other = other if isinstance(other, dict) else {}
        if "params_from" in other:
            problems.append(f"{where}: {src!r} takes its own parameters from {other['params_from']!r}; "
                            f"name the entry that holds them")
            continue
        sd = registry.stages.get(entry.get("stage", name))
        if sd is None or not dataclasses.is_dataclass(sd.params):
            continue  # the unknown stage is reported where the entry is read
        fields = {f.name for f in dataclasses.fields(sd.params)}
        theirs = other.get("params") if isinstance(other.get("params"), dict) else {}
        own = entry.get("params") if isinstance(entry.get("params"), dict) else {}
        out[name] = {**entry, "params": {**{k: v for k, v in theirs.items() if k in fields}, **own}}
    return {**raw, "stages": out}


def load_pipeline(path: Path, registry: Registry, inputs: list[Path] | None = None,
                  overrides: list[str] | None = None) -> Pipeline:
    """Read and validate pipeline.yaml (and the --input paths) against ``registry``.

    ``overrides``: ``NODE.PARAM=VALUE`` strings (the CLI's ``--set``), applied before checking.

    Raises
    ------
    SpecError with one message per problem.
    """
    path = Path(path)
    problems: list[str] = []
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise SpecError([f"{path}: file not found"]) from None
    except yaml.YAMLError as exc:
        raise SpecError([f"{path}: not valid YAML ({exc})"]) from None
    base = path.resolve().parent
    raw = _mapping(raw, str(path), problems)
    if overrides:
        raw = apply_overrides(raw, list(overrides), problems)
    raw = inherit_params(raw, registry, problems)
    _unknown_keys(raw, _TOP_KEYS, "pipeline.yaml", problems)

    nodes: dict[str, NodeSpec] = {}
    src = _mapping(raw.get("source"), "source", problems)
    _unknown_keys(src, _SOURCE_KEYS, "source", problems)
    src_sd = _stage(registry, src.get("stage"), "source.stage", problems)
    source_input, frames_port = src.get("input", "source"), src.get("frames")
    if src_sd is not None:
        if src_sd.scope != "sequence":
            problems.append(f"source.stage: the source stage {src_sd.name!r} must have scope 'sequence', got {src_sd.scope!r}")
        if source_input not in src_sd.inputs:
            problems.append(f"source.input: stage {src_sd.name!r} has no input port {source_input!r} "
                            f"to receive the --input path (inputs: {list(src_sd.inputs)})")
        if frames_port not in src_sd.outputs or not src_sd.outputs[frames_port].fanout:
            problems.append(f"source.frames: {frames_port!r} must name a fanout output of {src_sd.name!r} "
                            f"(fanout outputs: {[p for p, o in src_sd.outputs.items() if o.fanout]})")
        _check_signature(src_sd, "source", problems)
        nodes[SOURCE] = NodeSpec(SOURCE, src_sd.name, "sequence",
                                 _wires(src.get("inputs"), src_sd.inputs, "source.inputs", problems, skip=source_input),
                                 _params(src_sd, src.get("params"), "source.params", base, problems))

    for name, entry in _mapping(raw.get("stages"), "stages", problems).items():
        where = f"stages.{name}"
        if not isinstance(name, str) or not _NAME.match(name) or name == SOURCE:
            problems.append(f"{where}: bad stage entry name {name!r} ('source' is reserved)")
            continue
        entry = _mapping(entry, where, problems)
        _unknown_keys(entry, _STAGE_KEYS, where, problems)
        sd = _stage(registry, entry.get("stage", name), where, problems)
        if sd is None:
            continue
        _check_signature(sd, where, problems)
        for port, out in sd.outputs.items():
            if out.fanout and sd.scope != "sequence":
                problems.append(f"{where}: output {port!r} is fanout but stage {sd.name!r} has scope {sd.scope!r}")
        group_by = None
        if "group_by" in entry:
            parts = str(entry["group_by"]).split(".")
            if len(parts) != 3:
                problems.append(f"{where}.group_by: expected 'stage.port.field', got {entry['group_by']!r}")
            else:
                group_by = GroupBy(*parts)
        if (sd.scope == "group") != (group_by is not None):
            problems.append(f"{where}: group_by is required for a group-scope stage and only allowed there "
                            f"(stage {sd.name!r} has scope {sd.scope!r})")
        members = entry.get("members", "all")
        if members not in MEMBERS:
            problems.append(f"{where}.members: expected one of {list(MEMBERS)}, got {members!r}")
        elif members != "all" and sd.scope not in ("group", "global"):
            problems.append(f"{where}.members: only a group or global stage gathers members "
                            f"(stage {sd.name!r} has scope {sd.scope!r})")
        nodes[name] = NodeSpec(name, sd.name, sd.scope, _wires(entry.get("inputs"), sd.inputs, f"{where}.inputs", problems),
                               _params(sd, entry.get("params"), f"{where}.params", base, problems), group_by,
                               members if members in MEMBERS else "all")

    for node in nodes.values():
        for port, w in node.inputs.items():
            _check_edge(nodes, registry, node, port, w, problems)
        gb = node.group_by
        if gb is not None:
            p = nodes.get(gb.node)
            out = registry.stages[p.stage].outputs.get(gb.port) if p else None
            if p is None or out is None or p.scope != "sequence" or out.kind != "json" or out.fanout:
                problems.append(f"stages.{node.name}.group_by: {gb.node}.{gb.port} must be a sequence-scope, "
                                f"non-fanout json output of a stage in pipeline.yaml")
    edges = {n.name: {w.node for w in n.inputs.values() if not w.across_frames and w.node in nodes}
             for n in nodes.values()}
    cycle = _find_cycle(edges)
    if cycle:
        problems.append("stages: a cycle: " + " -> ".join(reversed(cycle)))
    mixed = _mixed_time_loop(nodes)
    if mixed:
        problems.append(f"stages: {mixed[0]} and {mixed[1]} lie on one loop: through both an '@prev' and an "
                        f"'@next' wire a frame's step would wait on itself")
    for node in nodes.values():
        gb = node.group_by
        if gb is not None and gb.node in nodes and not cycle and _depends_on_group(gb.node, nodes):
            problems.append(f"stages.{node.name}.group_by: {gb.node} must not itself depend on a group stage")

    sequences = _sequences(raw, inputs, nodes, registry, src_sd, source_input, base, problems)
    exports = _exports(raw.get("exports"), nodes, registry, problems)
    if problems:
        raise SpecError(problems)
    return Pipeline(path=path.resolve(), root=base, nodes=nodes, order=tuple(_topo(edges)),
                    source_input=source_input, frames_port=frames_port, sequences=tuple(sequences),
                    exports=tuple(exports))


def _depends_on_group(name: str, nodes: dict[str, NodeSpec], seen: set[str] | None = None) -> bool:
    seen = set() if seen is None else seen
    if name in seen or name not in nodes:
        return False
    seen.add(name)
    node = nodes[name]
    return node.scope == "group" or any(_depends_on_group(w.node, nodes, seen) for w in node.inputs.values() if not w.across_frames)


def _topo(edges: dict[str, set[str]]) -> list[str]:
    order, done = [], set()

    def visit(n: str) -> None:
        if n in done:
            return
        done.add(n)
        for m in sorted(edges[n]):
            visit(m)
        order.append(n)

    visit(SOURCE) if SOURCE in edges else None
    for n in edges:
        visit(n)
    return order


def _sequences(raw: dict, inputs: list[Path] | None, nodes: dict[str, NodeSpec], registry: Registry,
               src_sd: StageDef | None, source_input: str, base: Path, problems: list[str]) -> list[SequenceSpec]:
    seqs: list[SequenceSpec] = []
    src = nodes.get(SOURCE)
    if inputs:
        for p in inputs:
            p = Path(p)
            if not p.exists():
                problems.append(f"--input {p}: file not found")
            elif src is not None:
                # a directory is named by its base name, a recording file by its stem (rec.mcap -> rec)
                name = p.resolve().name if p.is_dir() else p.resolve().stem
                seqs.append(SequenceSpec(name, src.stage, src.params, src.inputs, p.resolve()))
    else:
        entries = raw.get("sequences") or []
        if not isinstance(entries, list):
            problems.append(f"sequences: expected a list, got {type(entries).__name__}")
            entries = []
        for i, entry in enumerate(entries):
            where = f"sequences[{i}]"
            entry = _mapping(entry, where, problems)
            _unknown_keys(entry, _SEQ_KEYS, where, problems)
            sd = _stage(registry, entry.get("generator"), f"{where}.generator", problems)
            if sd is None or src_sd is None:
                continue
            mine = {p: (o.kind, o.fanout) for p, o in sd.outputs.items()}
            theirs = {p: (o.kind, o.fanout) for p, o in src_sd.outputs.items()}
            if mine != theirs or sd.scope != "sequence":
                problems.append(f"{where}.generator: {sd.name!r} must be a sequence stage offering the source's "
                                f"outputs {theirs}, got {mine} (scope {sd.scope!r})")
                continue
            _check_signature(sd, where, problems)
            wires = _wires(entry.get("inputs"), sd.inputs, f"{where}.inputs", problems)
            for port, w in wires.items():
                if w.node not in nodes or nodes[w.node].scope != "global" or _reaches_source(w.node, nodes):
                    problems.append(f"{where}.inputs.{port}: a generator can only take global outputs "
                                    f"that do not depend on sequences, got {w}")
            seqs.append(SequenceSpec(str(entry.get("name")), sd.name,
                                     _params(sd, entry.get("params"), f"{where}.params", base, problems), wires))
        if not entries:
            problems.append("no sequences: give --input SEQ_DIR or list 'sequences:' in pipeline.yaml")
    names = [s.name for s in seqs]
    for n in sorted({n for n in names if names.count(n) > 1}):
        problems.append(f"sequence name {n!r} appears more than once (names are the folders' base names)")
    for n in names:
        if not _SEQ_NAME.match(n):
            problems.append(f"sequence name {n!r}: use letters, digits, '.', '_', '-' and inner spaces")
    return seqs


def _reaches_source(name: str, nodes: dict[str, NodeSpec], seen: set[str] | None = None) -> bool:
    seen = set() if seen is None else seen
    if name == SOURCE:
        return True
    if name in seen or name not in nodes:
        return False
    seen.add(name)
    return any(_reaches_source(w.node, nodes, seen) for w in nodes[name].inputs.values())


__all__ = ["load_pipeline", "SpecError", "Pipeline", "NodeSpec", "SequenceSpec", "ExportSpec", "Wire", "GroupBy",
           "SOURCE", "CONTEXT_KEYWORDS"]
