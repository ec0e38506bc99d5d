"""The cache folder: content-addressed objects, step records, per-step locks.

Layout under the cache root::

    objects/<digest><ext>          artifacts, named by content (written by runner.codec)
    steps/<kk>/<key>.json          step records, written atomically (temp + rename) and LAST
    locks/<kk>/<key>.lock          fcntl.flock per step while it runs (the kernel drops a dead holder's lock)
    last/<node>/<partition>.json   the key last computed for (node, partition): status explains reruns
    index/<pipeline>.json          key -> outputs of the last run's steps (a stat-only fast path)
    failures/<key>.log             message and traceback of a failed step (never a result)

A step is complete when its record exists and every output it lists verifies: the
file's (size, mtime_ns) equal the record's, or else its content digest does. An output
that fails verification is deleted, so the step is recomputed and rewritten.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from runner.codec import ArtifactError, file_digest


@dataclass(frozen=True)
class Store:
    """A cache folder (picklable: only its path)."""

    root: Path

    def object_path(self, digest: str, ext: str) -> Path:
        """Path of the artifact with content ``digest`` and extension ``ext``."""
        return Path(f"{self.root}/objects/{digest}{ext}")

    @property
    def objects(self) -> Path:
        return self.root / "objects"

    def record_path(self, key: str) -> Path:
        return Path(f"{self.root}/steps/{key[:2]}/{key}.json")

    def lock_path(self, key: str) -> Path:
        return self.root / "locks" / key[:2] / f"{key}.lock"

    def failure_path(self, key: str) -> Path:
        return self.root / "failures" / f"{key}.log"

    def last_path(self, node: str, partition: str) -> Path:
        return self.root / "last" / node / f"{partition}.json"

    # ------------------------------------------------------------ records

    def read_record(self, key: str) -> dict | None:
        """The step record for ``key``, or None when absent or unreadable."""
        try:
            with open(self.record_path(key), "rb") as fh:
                rec = json.loads(fh.read())
        except (OSError, ValueError):
            return None
        return rec if isinstance(rec, dict) and rec.get("key") == key else None

    def write_record(self, record: dict) -> None:
        """Write a step record atomically (temp, rename): the step's commit point.

        The outputs it lists were fsynced by the codec before; the record itself is not
        fsynced (on this shared disk an fsync costs 2-20 ms, more than a trivial step):
        a rename never exposes a torn record, and after a power loss a record that did
        not reach the disk, or reads as empty, only means the step is computed again.
        """
        data = json.dumps(record, sort_keys=True, separators=(",", ":")).encode()
        path = self.record_path(record["key"])
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{os.getpid()}-{secrets.token_hex(4)}-{path.name}")
        try:
            with open(tmp, "wb") as fh:
                fh.write(data)
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def write_last(self, node: str, partition: str, key: str) -> None:
        """Remember the key last computed for (node, partition); advisory, so no fsync."""
        path = self.last_path(node, partition)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
        tmp.write_text(json.dumps({"key": key}))
        os.replace(tmp, path)

    def read_last(self, node: str, partition: str) -> str | None:
        try:
            return json.loads(self.last_path(node, partition).read_text())["key"]
        except (OSError, ValueError, KeyError, TypeError):
            return None

    # ------------------------------------------------------------ verification

    def complete_fast(self, key: str, outputs: dict) -> bool:
        """True when the record of ``key`` exists and the artifacts of ``outputs`` (from
        the index of the last run) have their recorded (size, mtime_ns): stats only."""
        root = str(self.root)
        try:
            os.stat(f"{root}/steps/{key[:2]}/{key}.json")
            for value in outputs.values():
                for art in (value if isinstance(value, list) else (value,)):
                    if art is not None:
                        st = os.stat(f"{root}/objects/{art['d']}{art['x']}")
                        if st.st_size != art["s"] or st.st_mtime_ns != art["m"]:
                            return False
        except OSError:
            return False
        return True

    def index_path(self, pipeline: Path) -> Path:
        from runner.hashing import blake
        return self.root / "index" / f"{blake(str(pipeline).encode())[:16]}.json"

    def read_index(self, pipeline: Path) -> dict[str, dict]:
        """key -> outputs of the steps the last run of ``pipeline`` resolved (a cache of
        records, never the truth: :meth:`complete_fast` still checks every file)."""
        try:
            data = json.loads(self.index_path(pipeline).read_bytes())
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def write_index(self, pipeline: Path, entries: dict[str, dict]) -> None:
        data = json.dumps(entries, separators=(",", ":")).encode()
        path = self.index_path(pipeline)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
        tmp.write_bytes(data)
        os.replace(tmp, path)

    def verify_artifact(self, art: dict, *, full: bool = False) -> bool:
        """Check one recorded artifact ``{"d", "x", "s", "m"}``; delete it when corrupt.

        With ``full=False`` a (size, mtime_ns) equal to the record's is trusted (a stat);
        otherwise, or when they differ, the content digest is recomputed.
        """
        path = self.object_path(art["d"], art["x"])
        try:
            st = os.stat(path)
        except OSError:
            return False
        if not full and st.st_size == art["s"] and st.st_mtime_ns == art["m"]:
            return True
        try:
            ok = st.st_size == art["s"] and file_digest(path) == art["d"]
        except ArtifactError:
            ok = False
        if not ok:
            with contextlib.suppress(OSError):
                path.unlink()
        return ok

    def verify_outputs(self, outputs: dict, *, full: bool = False) -> bool:
        """True when every artifact a record lists verifies (see :meth:`verify_artifact`)."""
        ok = True
        for value in outputs.values():
            arts = value if isinstance(value, list) else [value]
            for art in arts:
                if art is not None and not self.verify_artifact(art, full=full):
                    ok = False
        return ok

    def complete(self, key: str, *, full: bool = False) -> dict | None:
        """The record of ``key`` when the step is complete (record present, outputs verify)."""
        rec = self.read_record(key)
        if rec is None or not self.verify_outputs(rec.get("outputs", {}), full=full):
            return None
        return rec

    # ------------------------------------------------------------ locks

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Hold the step's exclusive lock (fcntl.flock; released by the kernel if we die).

        After locking, the file is checked to still be the one at the lock path (its
        previous holder or gc may have removed it meanwhile); if not, locking is retried.
        The holder removes the lock file when it is done, so locks do not accumulate.
        """
        path = self.lock_path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX)
                try:
                    same = os.fstat(fd).st_ino == os.stat(path).st_ino
                except FileNotFoundError:
                    same = False
            except BaseException:
                os.close(fd)
                raise
            if same:
                break
            os.close(fd)
        try:
            yield
        finally:
            # remove the file while still holding it: a waiter on this inode then finds the
            # path gone (or new) and locks again, by which time the record is written
            with contextlib.suppress(OSError):
                path.unlink()
            os.close(fd)

    def try_remove_lock(self, path: Path) -> bool:
        """Remove a lock file nobody holds (used by gc); False when it is held."""
        try:
            fd = os.open(path, os.O_RDWR)
        except OSError:
            return False
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                return False
            raise
        try:
            path.unlink()
        finally:
            os.close(fd)
        return True


def artifact_entry(path: Path, digest: str, ext: str) -> dict[str, Any]:
    """The record entry of a written artifact: digest, extension, size, mtime_ns."""
    st = os.stat(path)
    return {"d": digest, "x": ext, "s": st.st_size, "m": st.st_mtime_ns}
