"""Garbage collection of a cache folder: unreferenced objects, stale temp and lock files.

An object is kept when any step record lists it. Files younger than ``grace_s`` are
never removed, so a step that a concurrent run is writing (its outputs exist, its
record not yet) keeps its objects. With ``prune_records``, step records no run is likely
to want again go first (:func:`in_use`), and with them the objects only they listed: the
results of parameter variants and code versions left behind.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from runner.store import Store


@dataclass
class GcResult:
    objects_removed: int = 0
    bytes_removed: int = 0
    temps_removed: int = 0
    locks_removed: int = 0
    objects_kept: int = 0
    records_removed: int = 0


def in_use(store: Store) -> set[str]:
    """Step keys a later run may want: each (node, partition)'s last computed one
    (``last/``: every sequence's and frame's latest result, whatever run made it), and
    every step the last run of each pipeline resolved (``index/``: also a variant that run
    took from the cache after another was computed)."""
    keys: set[str] = set()
    last = store.root / "last"
    if last.exists():
        for p in last.rglob("*.json"):
            with contextlib.suppress(OSError, ValueError, KeyError, TypeError):
                keys.add(str(json.loads(p.read_text())["key"]))
    index = store.root / "index"
    if index.exists():
        for p in index.glob("*.json"):
            with contextlib.suppress(OSError, ValueError):
                data = json.loads(p.read_bytes())
                if isinstance(data, dict):
                    keys.update(str(k) for k in data)
    return keys


def referenced(store: Store, leaving: set[Path] = frozenset()) -> set[str]:
    """Object file names (``<digest><ext>``) that some step record lists (those in
    ``leaving`` not counted: records about to be removed)."""
    names: set[str] = set()
    steps = store.root / "steps"
    if not steps.exists():
        return names
    for path in steps.rglob("*.json"):
        if path in leaving:
            continue
        try:
            rec = json.loads(path.read_bytes())
        except (OSError, ValueError):
            continue
        for value in (rec.get("outputs") or {}).values():
            for art in value if isinstance(value, list) else [value]:
                if isinstance(art, dict):
                    names.add(f"{art['d']}{art['x']}")
    return names


def collect(store: Store, grace_s: float = 3600.0, dry_run: bool = False, prune_records: bool = False) -> GcResult:
    """Remove what no record refers to (older than ``grace_s``); with ``prune_records``,
    first the step records not :func:`in_use` (older than ``grace_s``); returns counts."""
    res = GcResult()
    now = time.time()

    def old(p: Path) -> tuple[bool, int]:
        try:
            st = p.stat()
        except OSError:
            return False, 0
        return now - st.st_mtime > grace_s, st.st_size

    leaving: set[Path] = set()
    if prune_records and (store.root / "steps").exists():
        wanted = in_use(store)
        leaving = {p for p in (store.root / "steps").rglob("*.json")
                   if not p.name.startswith(".") and p.stem not in wanted and old(p)[0]}
        res.records_removed = len(leaving)
        if not dry_run:
            for p in leaving:
                p.unlink(missing_ok=True)
    keep = referenced(store, leaving)

    if store.objects.exists():
        for entry in os.scandir(store.objects):
            p = Path(entry.path)
            is_old, size = old(p)
            if entry.name.startswith(".tmp-"):
                if is_old:
                    res.temps_removed += 1
                    if not dry_run:
                        p.unlink(missing_ok=True)
            elif entry.name in keep or not is_old:
                res.objects_kept += 1
            else:
                res.objects_removed += 1
                res.bytes_removed += size
                if not dry_run:
                    p.unlink(missing_ok=True)
    for sub in ("steps", "last"):
        base = store.root / sub
        if base.exists():
            for p in base.rglob(".tmp-*"):
                if old(p)[0]:
                    res.temps_removed += 1
                    if not dry_run:
                        p.unlink(missing_ok=True)
    locks = store.root / "locks"
    if locks.exists():
        for p in locks.rglob("*.lock"):
            if old(p)[0] and (dry_run or store.try_remove_lock(p)):
                res.locks_removed += 1
        if not dry_run:  # the two-character folders emptied of their locks
            for d in sorted((d for d in locks.iterdir() if d.is_dir()), reverse=True):
                with contextlib.suppress(OSError):
                    d.rmdir()
    return res
