"""pipeline.yaml ``exports:`` -> files under --out, plus the provenance index.

A json-kind artifact exported to a ``.json`` path is written as plain, indented JSON;
every other artifact is exported as the artifact file itself (a hard link when the
cache and --out share a filesystem, else a copy), atomically. Each source artifact's
digest is verified before it is exported. ``<out>/.runner/exports.json`` maps every
exported path to its artifact digest and step key (``python -m runner show PATH``).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import logging
import os
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

from runner.codec import ArtifactError, atomic_write_bytes, bytes_digest, canonical_json_bytes, decode, file_digest
from runner.plan import RESOLVED_OK, Plan, Step
from runner.spec import ExportSpec
from runner.store import Store
from runner.types import Output

log = logging.getLogger("runner")

INDEX = Path(".runner") / "exports.json"
LOCK = Path(".runner") / "lock"


@dataclass
class ExportResult:
    written: int = 0
    unchanged: int = 0
    corrupt: list[Step] | None = None
    errors: list[str] | None = None
    removed: int = 0  # stale files of this run's sequences taken out


def _place(src: Path, dest: Path) -> None:
    """Hard-link (else copy) ``src`` to ``dest`` atomically.

    The temp file is always removed afterwards: when ``dest`` already is a link to ``src``
    (a run killed after exporting it, before writing the index), ``rename(2)`` of one hard
    link onto another of the same file does nothing and leaves the temp link in place.
    """
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".tmp-{os.getpid()}-{secrets.token_hex(4)}-{dest.name}"
    try:
        try:
            os.link(src, tmp)
        except OSError:
            with open(src, "rb") as fi, open(tmp, "wb") as fo:
                shutil.copyfileobj(fi, fo)
                fo.flush()
                os.fsync(fo.fileno())
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)  # gone after a replace, unless tmp and dest were one file


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def sweep_temps(out_dir: Path) -> int:
    """Remove the temp files (``.tmp-<pid>-...``) under ``out_dir`` that a process of this
    host no longer alive left there (a run killed mid-export); returns how many.

    Temp files of a live process (a concurrent run exporting now) are kept. ``.runner``
    is included (the index is written the same way).
    """
    removed = 0
    for p in Path(out_dir).rglob(".tmp-*"):
        pid = p.name.split("-", 2)[1] if p.name.count("-") >= 2 else ""
        if pid.isdigit() and not _pid_alive(int(pid)) and p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
                removed += 1
    return removed


@contextlib.contextmanager
def out_lock(out_dir: Path):
    """Hold the output folder's lock (``.runner/lock``, an exclusive flock) while a run
    exports into it and writes its summary: two runs into one ``--out`` then export one after
    the other, never interleaved. A run that has to wait says so; the kernel drops a killed
    holder's lock."""
    path = Path(out_dir) / LOCK
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+b") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("%s: another run is exporting into it; waiting", out_dir)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def read_index(out_dir: Path) -> dict:
    try:
        data = json.loads((out_dir / INDEX).read_text())
    except (OSError, ValueError):
        return {"cache": None, "files": {}}
    return data if isinstance(data, dict) and isinstance(data.get("files"), dict) else {"cache": None, "files": {}}


def _targets(plan: Plan, spec: ExportSpec):
    """(relative path, step, artifact entry, owner, frame) for every resolved artifact of an
    export; ``owner``: the sequence the file belongs to (a group result's member; None for
    a run-wide one); ``frame``: the frame the file is of (a fanout's element too), or None."""
    for step in plan.steps:
        if step.node != spec.node or step.status not in RESOLVED_OK or not step.outputs:
            continue
        value = step.outputs.get(spec.port)
        if value is None:
            continue
        if isinstance(value, list):  # a fanout: one file per frame of the slice
            r = plan.frames.get(step.seq, range(len(value)))
            at = plan.fanout_start(step.node, step.seq) if step.seq in plan.frames else 0
            for f in r:
                if 0 <= f - at < len(value) and value[f - at] is not None:
                    yield spec.pattern.format(sequence=step.seq, frame=f), step, value[f - at], step.seq, f
        elif step.group is not None and "sequence" in spec.fields:  # a group result, once per member
            for member in plan.members_of(step.node, step.group):
                yield spec.pattern.format(sequence=member, group=step.group), step, value, member, None
        else:
            yield (spec.pattern.format(sequence=step.seq, frame=step.frame, group=step.group), step, value, step.seq,
                   step.frame)


def _write_index(out_dir: Path, store: Store, files: dict, complete: bool) -> None:
    index = {"cache": str(store.root.resolve()), "complete": complete, "files": dict(sorted(files.items()))}
    atomic_write_bytes(out_dir / INDEX, json.dumps(index, indent=1, sort_keys=True).encode())


def export_all(plan: Plan, store: Store, out_dir: Path) -> ExportResult:
    """Export every resolved artifact named in ``exports:``; returns what happened.

    An artifact whose digest fails is deleted from the cache and its step returned in
    ``corrupt`` (the caller recomputes it and exports again).

    - A file already in place from an earlier export of the same artifact is kept when its
      own content digest (recorded in the index) still holds, else written again: a file
      changed on disk is never passed over because its size and time look right.
    - The index says ``"complete": false`` from before the first file is replaced until
      the last is in place, so a folder left by an interrupted export reads as one.
    - Files an earlier run exported for a sequence of this run that this run does not
      export (frames beyond a shorter ``--frames`` slice, the results of a step that
      failed this time) are removed, so a sequence's folder holds one run's results; a
      file changed since the runner wrote it is left in place, out of the index. Other
      sequences' files (earlier runs into the same folder) stay.
    """
    out_dir = Path(out_dir)
    if out_dir.exists():
        sweep_temps(out_dir)
    old = read_index(out_dir)["files"]
    if old:
        _write_index(out_dir, store, old, complete=False)
    files: dict[str, dict] = {}
    res = ExportResult(corrupt=[], errors=[])
    for spec in plan.pipeline.exports:
        for rel, step, art, owner, frame in _targets(plan, spec):
            dest = out_dir / rel
            kind = plan.stage_of(step.node, step.seq).outputs[spec.port].kind
            entry = {"digest": art["d"], "ext": art["x"], "key": step.key, "node": step.node, "port": spec.port,
                     "sequence": step.seq, "frame": frame, "group": step.group, "owner": owner}
            prev = old.get(rel)
            if prev and prev.get("digest") == art["d"] and prev.get("file") and dest.is_file():
                with contextlib.suppress(ArtifactError):
                    if file_digest(dest) == prev["file"]:
                        st = dest.stat()
                        entry.update(stat=[st.st_size, st.st_mtime_ns], file=prev["file"])
                        files[rel] = entry
                        res.unchanged += 1
                        continue
            src = store.object_path(art["d"], art["x"])
            try:
                if file_digest(src) != art["d"]:
                    raise ArtifactError(f"{src}: digest mismatch")
                if kind == "json" and dest.suffix == ".json":
                    value = decode(Output("json"), src, art["d"])
                    data = canonical_json_bytes(value, indent=2) + b"\n"
                    atomic_write_bytes(dest, data)
                    entry["file"] = bytes_digest(data)
                else:
                    _place(src, dest)
                    entry["file"] = art["d"]
            except ArtifactError:
                with contextlib.suppress(OSError):
                    src.unlink()
                res.corrupt.append(step)
                continue
            except OSError as exc:
                res.errors.append(f"export {rel}: {exc}")
                continue
            st = dest.stat()
            entry["stat"] = [st.st_size, st.st_mtime_ns]
            files[rel] = entry
            res.written += 1
    ours = {s.name for s in plan.sequences}
    merged = {}
    for rel, e in old.items():
        path = out_dir / rel
        if rel in files or not path.exists():
            continue
        if e.get("owner", e.get("sequence")) not in ours:
            merged[rel] = e  # another sequence's, from an earlier run into this folder
            continue
        with contextlib.suppress(OSError):
            st = path.stat()
            if [st.st_size, st.st_mtime_ns] == e.get("stat"):  # as the runner left it: a stale result
                path.unlink()
                res.removed += 1
                for parent in path.parents:  # and the folders that held only such files
                    if parent == out_dir or out_dir not in parent.parents:
                        break
                    try:
                        parent.rmdir()
                    except OSError:  # not empty
                        break
    merged.update(files)
    _write_index(out_dir, store, merged, complete=True)
    return res
