"""What runs in a worker process: decode inputs, call the stage, encode outputs, record.

A payload is picklable plain data (no open files, no stage objects)::

    {"key", "node", "stage", "registry": "module:attr", "sys_path": [..], "cache": str,
     "params": {name: plain value}, "inputs": {port: ref}, "context": {...},
     "components": {...key components...}, "extra": {...more for the record...},
     "partition": {...}, "last": str,
     "pipeline_root": str}

A ref is ``None``, ``["a", kind, ext, digest]`` (an artifact), ``["path", str]``
(the --input path), ``["list", [ref, ...]]`` or ``["dict", {name: ref}]``.
"""

from __future__ import annotations

import importlib
import logging
import os
import socket
import sys
import threading
import time
import traceback
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from runner.codec import ArtifactError, decode, encode, file_digest
from runner.paramtypes import build_params
from runner.store import Store, artifact_entry
from runner.types import Output, Registry


class _Warnings(logging.Handler):
    """Collects what a stage logs at WARNING or above while it runs (messages only), from the
    thread that runs it (a Dask worker with several threads runs other steps beside it)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []
        self.thread = threading.get_ident()

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread != self.thread:
            return
        try:
            self.messages.append(record.getMessage())
        except Exception:  # a malformed log call must not fail the step
            self.messages.append(str(record.msg))


class InputCorrupt(Exception):
    """An input artifact failed its digest check (the scheduler recomputes its producer)."""


def load_registry(spec: str, sys_path: list[str]) -> Registry:
    """Import ``module:attr`` (the project's registry), after putting ``sys_path`` first."""
    for entry in reversed(sys_path):
        if entry not in sys.path:
            sys.path.insert(0, entry)
    module, _, attr = spec.partition(":")
    reg = getattr(importlib.import_module(module), attr or "REGISTRY")
    if not isinstance(reg, Registry):
        raise TypeError(f"{spec} is a {type(reg).__name__}, not a runner.types.Registry")
    return reg


def init_worker(spec: str, sys_path: list[str], runner_pid: int | None = None, poll_s: float = 1.0) -> None:
    """Process-pool initializer: import the registry once per worker.

    ``runner_pid``: the process that owns the pool. A watchdog thread ends this worker
    (``os._exit``) within ``poll_s`` seconds of that process's end: a runner killed with
    SIGKILL (or by the kernel's OOM killer) runs no clean-up, and its workers, children of
    the fork server rather than of the runner, would otherwise wait on their task queue for
    ever, holding their memory. Nothing is lost by ending them: a step that has not
    finished leaves no record in the cache.
    """
    load_registry(spec, sys_path)
    if runner_pid is not None:
        threading.Thread(target=_exit_when_gone, args=(runner_pid, poll_s), daemon=True,
                         name="runner-watchdog").start()


def _exit_when_gone(pid: int, poll_s: float) -> None:
    while True:
        time.sleep(poll_s)
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:  # alive (another user's process: cannot be ours, but not gone)
            pass


class DecodedCache:
    """Large decoded array artifacts kept in a worker process across batches, by digest.

    A chain's steps reach a worker one per batch (each waits for the step before it), so
    the batch's own memo never sees an input twice, and every frame's step would read,
    verify and decode the same large input again: the tracker's body model is a 40 MB
    ``npz``, 130 ms of CPU per step, about a third of a tracking step. An artifact is named
    by its content's digest, so its value never changes: the copy decoded (and verified)
    once serves every later step of this process.

    Kept: ``npz`` and ``arrays`` artifacts (dicts of arrays) of at least ``min_bytes`` on
    disk; the least recently used go first beyond ``max_bytes`` (decoded sizes). The arrays
    are made read-only, so a stage that writes into its input fails at once instead of
    changing what the next step reads, and each use gets a dict of its own. Thread-safe (a
    Dask worker runs steps on several threads).
    """

    KINDS = ("npz", "arrays")

    def __init__(self, max_bytes: int = 512 << 20, min_bytes: int = 4 << 20) -> None:
        self.max_bytes, self.min_bytes = max_bytes, min_bytes
        self._values: dict[str, tuple[dict, int]] = {}  # digest -> (value, bytes), oldest use first
        self._lock = threading.Lock()
        self.hits = 0

    def wants(self, kind: str, size_on_disk: int) -> bool:
        return kind in self.KINDS and size_on_disk >= self.min_bytes

    def get(self, digest: str) -> dict | None:
        with self._lock:
            hit = self._values.pop(digest, None)
            if hit is None:
                return None
            self._values[digest] = hit  # now the most recently used
            self.hits += 1
        return dict(hit[0])

    def put(self, digest: str, value: dict) -> dict:
        """Keep ``value`` (its arrays made read-only); returns a dict of its own for this use."""
        if not isinstance(value, dict):
            return value
        for a in value.values():
            if isinstance(a, np.ndarray):
                a.setflags(write=False)
        size = sum(a.nbytes for a in value.values() if isinstance(a, np.ndarray))
        if size <= self.max_bytes:
            with self._lock:
                self._values[digest] = (value, size)
                total = sum(n for _, n in self._values.values())
                while total > self.max_bytes:
                    old = next(iter(self._values))
                    total -= self._values.pop(old)[1]
        return dict(value)


_DECODED = DecodedCache()  # this worker process's; see DecodedCache


def _resolve(ref: Any, store: Store, memo: dict, cache: DecodedCache | None = None) -> Any:
    cache = _DECODED if cache is None else cache
    if ref is None:
        return None
    tag = ref[0]
    if tag == "a":
        _, kind, ext, digest = ref
        if digest not in memo:
            path = store.object_path(digest, ext)
            kept = cache.get(digest) if kind in cache.KINDS else None
            if kept is not None:
                memo[digest] = kept
                return kept
            try:
                value = decode(Output(kind, ext=ext if kind == "file" else ""), path, digest)
                memo[digest] = cache.put(digest, value) if cache.wants(kind, path.stat().st_size) else value
            except ArtifactError as exc:
                raise InputCorrupt(str(exc)) from None
        return memo[digest]
    if tag == "path":
        return Path(ref[1])
    if tag == "list":
        return [_resolve(r, store, memo, cache) for r in ref[1]]
    if tag == "dict":
        return {k: _resolve(r, store, memo, cache) for k, r in ref[1].items()}
    raise ValueError(f"unknown input ref tag {tag!r}")


def _encode_one(out: Output, value: Any, store: Store, t0: float) -> dict:
    path, digest = encode(out, value, store.objects)
    entry = artifact_entry(path, digest, path.name[len(digest):])
    if entry["m"] < int(t0 * 1e9) and file_digest(path) != digest:
        # the object pre-existed with the right size but wrong bytes: replace it
        path.unlink()
        path, digest = encode(out, value, store.objects)
        entry = artifact_entry(path, digest, path.name[len(digest):])
    return entry


def _encode_outputs(stage_name: str, outputs: dict, result: Any, store: Store, t0: float) -> dict:
    if not isinstance(result, dict) or set(result) != set(outputs):
        got = sorted(result) if isinstance(result, dict) else type(result).__name__
        raise ValueError(f"stage {stage_name!r} must return a dict with keys {sorted(outputs)}, got {got}")
    entries: dict[str, Any] = {}
    for port, out in outputs.items():
        value = result[port]
        if value is None:
            if not out.optional:
                raise ValueError(f"stage {stage_name!r}: output {port!r} is None but not declared optional")
            entries[port] = None
        elif out.fanout:
            if not isinstance(value, (list, tuple)):
                raise ValueError(f"stage {stage_name!r}: fanout output {port!r} must be a list, got {type(value).__name__}")
            entries[port] = [None if v is None else _encode_one(out, v, store, t0) for v in value]
        else:
            entries[port] = _encode_one(out, value, store, t0)
    return entries


def run_step(p: dict, memo: dict) -> dict:
    """Run one payload under its lock; returns a result dict (never raises for stage errors)."""
    store = Store(Path(p["cache"]))
    key = p["key"]
    t_wall, t0 = datetime.now(timezone.utc), time.perf_counter()
    t_epoch = time.time()
    with store.lock(key):
        rec = store.complete(key)
        if rec is not None:  # another run finished it while we waited for the lock
            return {"key": key, "status": "cached", "outputs": rec["outputs"], "seconds": 0.0}
        try:
            reg = load_registry(p["registry"], p["sys_path"])
            sd = reg.stages[p["stage"]]
            params, errs = build_params(sd.params, p["params"], f"{p['node']}.params", Path(p["pipeline_root"]))
            if errs:
                raise ValueError("; ".join(errs))
            kwargs = {port: _resolve(ref, store, memo) for port, ref in p["inputs"].items()}
            kwargs.update(p["context"])
            # what the stage logs as a warning goes back with the result (the scheduler logs it
            # under the step's name, run.json and the step record keep it), not to the
            # worker's stderr, where it would say neither the sequence nor the frame
            caught = _Warnings()
            root = logging.getLogger()
            root.addHandler(caught)
            try:
                result = sd.fn(params, **kwargs)
            finally:
                root.removeHandler(caught)
            outputs = _encode_outputs(sd.name, dict(sd.outputs), result, store, t_epoch)
        except InputCorrupt as exc:
            return {"key": key, "status": "corrupt-input", "error": str(exc), "seconds": time.perf_counter() - t0}
        except Exception as exc:
            tb = traceback.format_exc()
            path = store.failure_path(key)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(f"{p['node']} {p['partition']}\n{tb}")
            return {"key": key, "status": "failed", "error": f"{type(exc).__name__}: {exc}",
                    "log": str(path), "seconds": time.perf_counter() - t0}
        seconds = time.perf_counter() - t0
        record = dict(p["components"])
        record.update(p.get("extra", {}))
        record.update({"key": key, "node": p["node"], "partition": p["partition"], "outputs": outputs,
                       "params_plain": p["params"], "host": socket.gethostname(), "pid": os.getpid(),
                       "start": t_wall.isoformat(), "duration": seconds, "warnings": caught.messages})
        store.write_record(record)
        store.write_last(p["node"], p["last"], key)
        store.failure_path(key).unlink(missing_ok=True)
    return {"key": key, "status": "done", "outputs": outputs, "seconds": seconds, "warnings": caught.messages}


def run_batch(batch: list[dict]) -> list[dict]:
    """Run payloads in order in this process (one round trip for many cheap steps)."""
    memo: dict = {}
    return [run_step(p, memo) for p in batch]
