"""Human-readable views: why a step would rerun, status tables, the DAG, the run summary."""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from runner.plan import CACHED, DONE, FAILED, SKIPPED, WOULD_RUN, Plan, Step
from runner.spec import Pipeline
from runner.store import Store

MAX_DIFFS = 4


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _producers(plan: Plan, sel: tuple, acc: set[str]) -> set[str]:
    if sel[0] in ("one", "elem", "slice"):
        acc.add(plan.steps[sel[1]].node)
    elif sel[0] == "list":
        for s in sel[1]:
            _producers(plan, s, acc)
    elif sel[0] == "dict":
        for s in sel[1].values():
            _producers(plan, s, acc)
    elif sel[0] == "path":
        acc.add("--input folder content")
    return acc


def _param_diffs(rec: dict, plain: dict) -> list[str]:
    old_p = rec.get("params_plain") or {}
    return [f"{k}: {_short(old_p.get(k))} -> {_short(plain.get(k))}"
            for k in sorted(set(old_p) | set(plain)) if old_p.get(k) != plain.get(k)]


def params_change(store: Store, node: str, partition: str, plain: dict) -> str:
    """"params changed (...)" when a step's parameters differ from those of the key last
    computed for its partition, else "": said also of a step that cannot be keyed yet
    because a step upstream will run first."""
    last = store.read_last(node, partition)
    rec = store.read_record(last) if last else None
    diffs = [] if rec is None else _param_diffs(rec, plain)
    return f"params changed ({'; '.join(diffs[:MAX_DIFFS])})" if diffs else ""


def explain(store: Store, plan: Plan, step: Step, payload: dict) -> str:
    """Why a not-cached step would run, from the key last computed for its partition."""
    last = store.read_last(payload["node"], payload["last"])
    if last is None:
        return "never run"
    if last == payload["key"]:
        return "its record or an output is missing or corrupt"
    rec = store.read_record(last)
    if rec is None:
        return "the previous record is gone"
    comps, reasons = payload["components"], []
    if rec.get("stage") != comps["stage"]:
        reasons.append(f"stage changed ({rec.get('stage')} -> {comps['stage']})")
    if rec.get("version") != comps["version"]:
        reasons.append(f"version changed ({rec.get('version')} -> {comps['version']})")
    if rec.get("code") != comps["code"]:
        old, new = rec.get("modules") or {}, payload["extra"]["modules"]
        changed = sorted(m for m in set(old) | set(new) if old.get(m) != new.get(m))
        reasons.append(f"code changed ({', '.join(changed) or 'modules'})")
    diffs = _param_diffs(rec, payload["params"])
    if diffs or rec.get("params") != comps["params"]:
        reasons.append(f"params changed ({'; '.join(diffs[:MAX_DIFFS]) or 'types'})")
    old_i, new_i = rec.get("inputs") or {}, comps["inputs"]
    ports = sorted(p for p in set(old_i) | set(new_i) if old_i.get(p) != new_i.get(p))
    if ports:
        named = [f"{p} from {'/'.join(sorted(_producers(plan, step.inputs[p], set())))}" if p in step.inputs else p
                 for p in ports]
        reasons.append(f"input changed ({', '.join(named)})")
    if rec.get("context") != comps["context"]:
        reasons.append("context changed")
    old_l, new_l = rec.get("libraries") or {}, comps["libraries"]
    libs = [f"{k} {old_l.get(k)} -> {new_l.get(k)}" for k in sorted(set(old_l) | set(new_l)) if old_l.get(k) != new_l.get(k)]
    if libs:
        reasons.append(f"library changed ({', '.join(libs)})")
    return "; ".join(reasons) or "key scheme changed"


def status_lines(plan: Plan, unexpanded: list[str]) -> list[str]:
    """One line per (sequence, node): counts, and the reasons of the steps that would run."""
    groups: dict[tuple[str, str], list[Step]] = defaultdict(list)
    for s in plan.steps:
        row = s.seq or (f"group {s.group}" if s.group is not None else "(global)")
        groups[(row, s.node)].append(s)
    lines = []
    for (row, node), steps in groups.items():
        cached = sum(1 for s in steps if s.status == CACHED)
        run = [s for s in steps if s.status in (WOULD_RUN, FAILED)]
        skipped = sum(1 for s in steps if s.status == SKIPPED)
        head = f"{row:<20} {node:<16}"
        if not run and not skipped:
            lines.append(f"{head} UP-TO-DATE ({cached} cached)")
            continue
        reasons: dict[str, int] = defaultdict(int)
        for s in run:
            reasons[s.reason or s.error or "?"] += 1
        why = "; ".join(f"{n}x {r}" if n > 1 else r for r, n in list(reasons.items())[:MAX_DIFFS])
        lines.append(f"{head} RUN {len(run)} of {len(steps)} ({cached} cached"
                     f"{f', {skipped} blocked' if skipped else ''}): {why}")
    for seq in unexpanded:
        lines.append(f"{seq:<20} {'(frames)':<16} unknown until the source step has run")
    return lines


def dag_text(pipeline: Pipeline, fmt: str) -> str:
    """The node graph as Graphviz DOT or a Mermaid flowchart (dashed: ``@prev``, ``@next`` and ``@head:K``)."""
    nodes = pipeline.nodes
    if fmt == "dot":
        out = ["digraph pipeline {", "  rankdir=LR;", "  node [shape=box];"]
        for n in pipeline.order:
            spec = nodes[n]
            out.append(f'  "{n}" [label="{n}\\n{spec.stage} ({spec.scope})"];')
        for n in pipeline.order:
            for port, w in nodes[n].inputs.items():
                style = ", style=dashed" if w.across_frames or w.head else ""
                label = f"{w.port}@head:{w.head}" if w.head else w.port
                out.append(f'  "{w.node}" -> "{n}" [label="{label}->{port}"{style}];')
        out.append("}")
        return "\n".join(out) + "\n"
    if fmt == "mermaid":
        out = ["flowchart LR"]
        for n in pipeline.order:
            spec = nodes[n]
            out.append(f'  {n}["{n}<br/>{spec.stage} ({spec.scope})"]')
        for n in pipeline.order:
            for port, w in nodes[n].inputs.items():
                arrow = "-.->" if w.across_frames or w.head else "-->"
                label = f"{w.port}@head:{w.head}" if w.head else w.port
                out.append(f"  {w.node} {arrow}|{label}->{port}| {n}")
        return "\n".join(out) + "\n"
    raise ValueError(f"unknown dag format {fmt!r}; expected 'dot' or 'mermaid'")


def summary_text(counts: dict[str, int], plan: Plan, extra_errors: list[str]) -> str:
    lines = [f"summary: {counts.get(DONE, 0)} done, {counts.get(CACHED, 0)} cached, "
             f"{counts.get(FAILED, 0)} failed, {counts.get(SKIPPED, 0)} skipped"]
    for s in plan.steps:
        if s.status == FAILED:
            lines.append(f"  FAILED {s.label()}: {s.error}")
    for s in plan.steps:  # a gathering step that went on without a member (members: succeeded)
        lines.extend(f"  PARTIAL {why}" for why in s.dropped.values())
    lines.extend(f"  ERROR {e}" for e in extra_errors)
    return "\n".join(lines)


def failed_sequences(plan: Plan) -> list[str]:
    """Sequences with a failed or skipped step, or whose frames never became known."""
    bad = {s.seq for s in plan.steps if s.seq is not None and s.status in (FAILED, SKIPPED)}
    bad |= {s.name for s in plan.sequences if s.name not in plan.frames}
    for s in plan.steps:  # a failed group step fails its member sequences (a global one: see the exit code)
        if s.group is not None and s.status in (FAILED, SKIPPED):
            bad |= {q for gmap in plan.groups.values() for q, g in gmap.items() if g == s.group}
    return sorted(bad)


__all__ = ["explain", "status_lines", "dag_text", "summary_text", "failed_sequences"]
