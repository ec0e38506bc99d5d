"""Ready-step scheduling in the main process: keys, cache checks, batching, failures.

The main process holds only step descriptions and their records' output digests; it
never decodes an artifact except a ``group_by`` field. A ready step's key is computed
from its inputs' digests; a complete cached step is taken as it is; the rest is batched
into picklable payloads for the executor (cheap steps share a round trip). A failure
skips only the steps that depend on it.
"""

from __future__ import annotations

import contextlib

import logging
import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from runner.codec import ArtifactError, decode
from runner.executors import Executor, PoolBroken
from runner.keys import StepKeys
from runner.plan import (CACHED, DONE, FAILED, READY, RESOLVED_BAD, RESOLVED_OK, RUNNING, SKIPPED, WAITING,
                         WOULD_RUN, Plan, Step)
from runner.spec import SOURCE
from runner.store import Store
from runner.types import Output

log = logging.getLogger("runner")

BATCH_SECONDS = 0.05  # target estimated work per round trip for cheap steps
MAX_BATCH = 64
UNKNOWN_SECONDS = 0.02  # a stage not yet timed in this run: at most a couple per round trip


@dataclass(frozen=True)
class RunConfig:
    """What the payloads need besides the step itself (all picklable)."""

    cache: Path
    registry_spec: str
    sys_path: tuple[str, ...]
    project_root: Path
    jobs: int
    dry_run: bool = False


@dataclass
class _StageTiming:
    n: int = 0
    total: float = 0.0

    def mean(self) -> float:
        return self.total / self.n if self.n else UNKNOWN_SECONDS


class Scheduler:
    """Runs a :class:`Plan` to completion on an executor (or, dry, only classifies steps)."""

    def __init__(self, plan: Plan, store: Store, cfg: RunConfig, executor: Executor | None,
                 on_change: Callable[[Step], None] = lambda s: None,
                 on_new: Callable[[list[Step]], None] = lambda s: None,
                 explainer: Callable[[Step, dict], str] | None = None,
                 params_explainer: Callable[[str, str, dict], str] | None = None):
        self.explainer = explainer
        self.params_explainer = params_explainer  # (node, partition, plain params) -> "params changed (...)" or ""
        self.plan, self.store, self.cfg, self.executor = plan, store, cfg, executor
        self.on_change, self.on_new = on_change, on_new
        self.ready: deque[int] = deque()
        self.queue: deque[tuple[int, dict]] = deque()
        self.inflight: dict[Any, list[int]] = {}
        self.suspects: deque[int] = deque()
        self.timing: dict[str, _StageTiming] = {}
        self.keys = StepKeys(plan, cfg)
        self.known: dict[str, dict] = store.read_index(plan.pipeline.path)
        self.index_dirty = False
        self.group_errors: list[str] = []
        self.rewait: dict[int, list[int]] = {}
        self.expanded: set[str] = set()
        self.group_nodes = {v[0] for v in plan.group_by_sources().values()}

    # ------------------------------------------------------------ state changes

    def _finish(self, step: Step, status: str, outputs: dict | None = None, error: str | None = None,
                seconds: float = 0.0) -> None:
        if step.node == SOURCE and status in RESOLVED_OK:
            n = len((outputs or {}).get(self.plan.pipeline.frames_port) or [])
            r = self.plan.frame_slice.frames(n)
            fs = self.plan.frame_slice
            if not len(r):  # a sequence shorter than the slice's start: nothing of it to run
                status, error = FAILED, (f"--frames {'' if fs.start is None else fs.start}:"
                                         f"{'' if fs.stop is None else fs.stop} selects none of its {n} frames")
            elif fs.stop is not None and fs.stop > n:
                log.info("%s: --frames ends at %d, the sequence at %d: frames %d..%d", step.seq, fs.stop, n,
                         r.start, r.stop - 1)
        step.status, step.outputs, step.error, step.seconds = status, outputs, error, seconds
        self.on_change(step)
        if status in RESOLVED_OK:
            targets = self.rewait.pop(step.id) if step.id in self.rewait else step.dependents
            for d in targets:
                ds = self.plan.steps[d]
                if ds.status == WAITING:
                    ds.waiting -= 1
                    if ds.waiting == 0:
                        ds.status = READY
                        self.ready.append(d)
        else:
            self._propagate_bad(step)
        if step.node == SOURCE and step.seq not in self.expanded:
            self.expanded.add(step.seq)
            n = len(outputs.get(self.plan.pipeline.frames_port) or []) if status in RESOLVED_OK else None
            self._add_steps(self.plan.expand_sequence(step.seq, n))
        if step.node == SOURCE or step.node in self.group_nodes:
            self._maybe_late()

    def _propagate_bad(self, step: Step) -> None:
        stack = [(d, step) for d in step.dependents]
        mark = WOULD_RUN if step.status == WOULD_RUN else SKIPPED
        sources = []
        while stack:
            sid, parent = stack.pop()
            ds = self.plan.steps[sid]
            if ds.status in (WAITING, READY) and mark == SKIPPED and self.plan.drop_member(ds, parent):
                # a gathering step that takes the members that succeeded goes on without this one
                ds.waiting = sum(1 for d in ds.deps if self.plan.steps[d].status not in RESOLVED_OK)
                if ds.status == WAITING and ds.waiting == 0:
                    ds.status = READY
                    self.ready.append(ds.id)
                self.on_change(ds)
                continue
            if ds.status in (WAITING, READY):
                ds.status = mark
                ds.reason = (f"upstream {step.node} will run" if mark == WOULD_RUN
                             else f"needs {step.label()} ({step.status})")
                if mark == WOULD_RUN and self.params_explainer is not None:
                    with contextlib.suppress(Exception):  # a reason's detail never fails a status
                        own = self.params_explainer(ds.node, ds.partition_name(), self.keys.plain_params(ds))
                        ds.reason += f"; {own}" if own else ""
                self.on_change(ds)
                stack.extend((d, ds) for d in ds.dependents)
                if ds.node == SOURCE:
                    sources.append(ds.seq)
        for seq in sources:
            if seq not in self.expanded:
                self.expanded.add(seq)
                self._add_steps(self.plan.expand_sequence(seq, None))

    def _add_steps(self, steps: list[Step]) -> None:
        self.on_new(steps)
        for s in steps:
            if s.status == READY:
                self.ready.append(s.id)
            elif s.status in RESOLVED_BAD:
                self.on_change(s)
                self._propagate_bad(s)
                if s.node == SOURCE and s.seq not in self.expanded:
                    self.expanded.add(s.seq)
                    self._add_steps(self.plan.expand_sequence(s.seq, None))
                    self._maybe_late()

    def _maybe_late(self) -> None:
        if self.plan.late_done or not self.plan.late_ready():
            return
        keys: dict[str, dict[str, str]] = {}
        for gb, (node, port, fieldname) in self.plan.group_by_sources().items():
            keys[gb] = {}
            for seq in self.plan.frames:
                sid = self.plan.index.get((node, seq, None, None))
                step = self.plan.steps[sid] if sid is not None else None
                if step is None or step.status not in RESOLVED_OK or step.outputs.get(port) is None:
                    continue
                art = step.outputs[port]
                try:
                    value = decode(Output("json"), self.store.object_path(art["d"], art["x"]), art["d"])
                except ArtifactError as exc:
                    self.group_errors.append(f"group_by {gb} of {seq}: {exc}")
                    continue
                keys[gb][seq] = str(value.get(fieldname)) if isinstance(value, dict) else "None"
        self._add_steps(self.plan.expand_late(keys))

    def _drain_ready(self) -> None:
        while self.ready:
            step = self.plan.steps[self.ready.popleft()]
            if step.status != READY:
                continue
            try:
                digests, context = self.keys.key(step)
                known = self.known.get(step.key)
                if known is not None and self.store.complete_fast(step.key, known):
                    self._finish(step, CACHED, known)
                    continue
                self.index_dirty = True
                rec = self.store.complete(step.key)
                if rec is not None:
                    self._finish(step, CACHED, rec["outputs"])
                    continue
                payload = self.keys.payload(step, digests, context)
            except (ValueError, TypeError, OSError) as exc:
                self._finish(step, FAILED, error=f"cannot prepare step: {exc}")
                continue
            if self.cfg.dry_run:
                step.reason = self.explainer(step, payload) if self.explainer else "not cached"
                self._finish(step, WOULD_RUN)
            else:
                step.status = RUNNING
                self.on_change(step)
                self.queue.append((step.id, payload))

    # ------------------------------------------------------------ executor

    def _estimate(self, payload: dict) -> float:
        t = self.timing.get(payload["stage"])
        return t.mean() if t else UNKNOWN_SECONDS

    def _submit(self) -> None:
        limit = 2 * max(1, self.cfg.jobs)
        if self.suspects:  # after a worker crash: run suspects alone, one at a time
            if not self.inflight:
                sid = self.suspects.popleft()
                step = self.plan.steps[sid]
                self.inflight[self.executor.submit([self.keys.payload(step, *self.keys.key(step))])] = [sid]
            return
        while self.queue and len(self.inflight) < limit:
            per_worker = max(1, math.ceil(len(self.queue) / max(1, self.cfg.jobs)))
            batch, ids, est = [], [], 0.0
            while self.queue and len(batch) < min(MAX_BATCH, per_worker):
                e = self._estimate(self.queue[0][1])
                if batch and est + e > BATCH_SECONDS:
                    break
                sid, p = self.queue.popleft()
                batch.append(p)
                ids.append(sid)
                est += e
            self.inflight[self.executor.submit(batch)] = ids

    def _handle(self, fut: Any) -> None:
        ids = self.inflight.pop(fut)
        try:
            results = self.executor.result(fut)
        except PoolBroken as exc:
            if len(ids) == 1 and not self.inflight and self.plan.steps[ids[0]].attempts >= 1:
                self._finish(self.plan.steps[ids[0]], FAILED, error=f"worker process died: {exc}")
                return
            for sid in ids:
                self.plan.steps[sid].attempts += 1
                self.suspects.append(sid)
            return
        except Exception as exc:  # the executor could not run the batch at all
            for sid in ids:
                self._finish(self.plan.steps[sid], FAILED, error=f"{type(exc).__name__}: {exc}")
            return
        for sid, res in zip(ids, results):
            step = self.plan.steps[sid]
            status = res["status"]
            if status == "done":
                step.warnings = list(res.get("warnings", ()))
                for message in step.warnings:
                    log.warning("%s: %s", step.label(), message)
                t = self.timing.setdefault(step_stage(self.plan, step), _StageTiming())
                t.n, t.total = t.n + 1, t.total + res["seconds"]
                self._finish(step, DONE, res["outputs"], seconds=res["seconds"])
            elif status == "cached":
                self._finish(step, CACHED, res["outputs"])
            elif status == "corrupt-input":
                self._recompute_inputs(step, res["error"])
            else:
                self._finish(step, FAILED, error=res["error"], seconds=res.get("seconds", 0.0))

    def _recompute_inputs(self, step: Step, error: str) -> None:
        """An input failed its digest check in a worker: recompute its producers, then the step."""
        step.attempts += 1
        if step.attempts > 2:
            self._finish(step, FAILED, error=error)
            return
        bad = [self.plan.steps[d] for d in sorted(step.deps)
               if self.plan.steps[d].status in RESOLVED_OK
               and not self.store.verify_outputs(self.plan.steps[d].outputs or {}, full=True)]
        bad += [self.plan.steps[d] for d in step.deps if self.plan.steps[d].status in (READY, RUNNING)]
        if not bad:
            self._finish(step, FAILED, error=error)
            return
        step.status, step.waiting = WAITING, len(bad)
        for prod in bad:
            self.rewait.setdefault(prod.id, []).append(step.id)
            if prod.status in RESOLVED_OK:
                prod.status = READY
                self.ready.append(prod.id)

    def save_index(self) -> None:
        """Remember key -> outputs of every resolved step (a fast path for the next run)."""
        if not self.cfg.dry_run and self.index_dirty:
            self.index_dirty = False
            self.store.write_index(self.plan.pipeline.path, {s.key: s.outputs for s in self.plan.steps
                                                             if s.status in RESOLVED_OK and s.key})

    def run(self) -> None:
        """Run until every step is resolved; on KeyboardInterrupt cancel and re-raise."""
        self._add_steps(self.plan.initial())
        self._maybe_late()
        self.run_more()

    def run_more(self) -> None:
        """Continue until nothing is ready or in flight (after :func:`reset_for_recompute`)."""
        try:
            while True:
                self._drain_ready()
                if self.executor is not None:
                    self._submit()
                if not self.inflight:
                    self._maybe_late()
                    if self.ready or self.queue or self.suspects:
                        continue
                    break
                for fut in self.executor.wait_any(list(self.inflight), timeout=1.0):
                    self._handle(fut)
        except KeyboardInterrupt:
            if self.executor is not None:
                self.executor.cancel(list(self.inflight))
            raise


def step_stage(plan: Plan, step: Step) -> str:
    return plan.stage_of(step.node, step.seq).name


def reset_for_recompute(sched: Scheduler, steps: list[Step]) -> None:
    """Mark resolved steps whose artifacts failed verification (at export) to run again."""
    for s in steps:
        if s.status in RESOLVED_OK:
            s.status = READY
            sched.ready.append(s.id)


def summary_steps(plan: Plan) -> list[dict]:
    """Per-step summary entries (JSON-able), ordered by sequence, node order, frame, group."""
    order = {n: i for i, n in enumerate(plan.pipeline.order)}
    steps = sorted(plan.steps, key=lambda s: (s.seq or "", order.get(s.node, -1), -1 if s.frame is None else s.frame,
                                              s.group or ""))
    return [{"stage": s.node, "sequence": s.seq, "frame": s.frame, "group": s.group, "status": s.status,
             "seconds": s.seconds, "error": s.error or (s.reason if s.status == SKIPPED else None),
             "key": s.key, **({"warnings": [*s.dropped.values(), *s.warnings]} if s.warnings or s.dropped else {}),
             **({"left_out": sorted(s.dropped)} if s.dropped else {})}
            for s in steps]


def counts(plan: Plan) -> dict[str, int]:
    out = {k: 0 for k in (DONE, CACHED, FAILED, SKIPPED, WOULD_RUN)}
    for s in plan.steps:
        out[s.status] = out.get(s.status, 0) + 1
    return out


__all__ = ["RunConfig", "Scheduler", "summary_steps", "counts", "reset_for_recompute"]
