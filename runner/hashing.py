"""Canonical parameters, file-tree and code digests, and the step key.

Everything that decides whether a cached result may be reused goes through here, and
the golden-hash tests (tests/test_runner_hashing.py) pin it: a change to any function
in this module that changes a key must be deliberate.

Canonical values are type-tagged (STYLE.md B2): ``1``, ``1.0``, ``"1"`` and ``True``
all differ; arrays are tagged by dtype, shape and bytes; a ``Path`` is tagged by the
digest of its content (a file or a folder tree, :func:`tree_digest`), not by its name (an
``--input``'s source step adds its base name: runner.keys).
"""

from __future__ import annotations

import ast
import hashlib
import importlib.metadata
import importlib.util
import json
import math
import os
import sys
from dataclasses import fields, is_dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Mapping

import numpy as np

from runner.codec import file_digest

KEY_SCHEME = "runner-key-2"  # bump when the key's layout changes


def blake(data: bytes) -> str:
    """blake2b-128 hex digest of bytes (the digest used for keys)."""
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def tree_digest(path: Path) -> str:
    """Digest of a file or of a folder tree: every folder's and file's relative name, and
    the files' contents.

    What a reader of the tree can see enters the digest: folders (an empty one too: a
    reader that finds ``depth/`` empty and one that finds no ``depth/`` behave differently),
    and symbolic links followed, to files and to folders (a link's target is read through
    it; a link that loops back to a folder above it is listed, not followed). Hidden
    entries (names starting with ".": ``.DS_Store``, ``._*`` resource forks, editors'
    swap files) are left out, so readers must skip them too. A link to nothing is listed
    as such.

    Parameters
    ----------
    path : Path to a file or folder.

    Returns
    -------
    str, 32 hex characters; a file's tree digest differs from its plain file digest.
    """
    path = Path(path)
    if path.is_file():
        return blake(b"file|" + file_digest(path).encode())
    if not path.is_dir():
        raise FileNotFoundError(f"no such file or folder: {path}")
    lines = []
    for root, dirs, files in os.walk(path, followlinks=True):
        here = Path(root)
        rel = here.relative_to(path)
        above = {os.path.realpath(path / Path(*rel.parts[:i])) for i in range(len(rel.parts))}
        if os.path.realpath(here) in above:  # a link back up the tree: named, not walked again
            lines.append(f"{rel.as_posix()}/\tloop")
            dirs[:] = []
            continue
        lines.append(f"{rel.as_posix()}/\tdir")
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for name in sorted(f for f in files if not f.startswith(".")):
            full = here / name
            what = file_digest(full) if full.is_file() else ("dangling link" if full.is_symlink() else "special")
            lines.append(f"{full.relative_to(path).as_posix()}\t{what}")
    return blake(("tree|" + "\n".join(lines)).encode())


def canonical(value: Any) -> Any:
    """Type-tagged JSON-able form of a parameter value (see the module docstring).

    Raises
    ------
    TypeError naming the type when the value has no canonical form.
    """
    if value is None:
        return ["none"]
    if isinstance(value, bool):
        return ["bool", value]
    if isinstance(value, int):
        return ["int", str(value)]
    if isinstance(value, float):
        return ["float", value.hex() if math.isfinite(value) else repr(value)]
    if isinstance(value, str):
        return ["str", value]
    if isinstance(value, Path):
        return ["path", tree_digest(value)]
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise TypeError(f"cannot hash an object-dtype array (shape {value.shape})")
        return ["array", value.dtype.str, list(value.shape), blake(np.ascontiguousarray(value).tobytes())]
    if isinstance(value, np.generic):
        return canonical(np.asarray(value))
    if isinstance(value, tuple):
        return ["tuple", [canonical(v) for v in value]]
    if isinstance(value, list):
        return ["list", [canonical(v) for v in value]]
    if isinstance(value, Mapping):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"mapping keys must be str, got {sorted(type(k).__name__ for k in value)}")
        return ["dict", [[k, canonical(value[k])] for k in sorted(value)]]
    if is_dataclass(value) and not isinstance(value, type):
        return ["dataclass", type(value).__qualname__, [[f.name, canonical(getattr(value, f.name))] for f in fields(value)]]
    raise TypeError(f"no canonical form for a value of type {type(value).__name__}: {value!r}")


def canonical_params(params: Any) -> list:
    """Canonical form of a params dataclass instance: its fields in declaration order."""
    return [[f.name, canonical(getattr(params, f.name))] for f in fields(params)]


_ENCODER = json.JSONEncoder(sort_keys=True, separators=(",", ":"), ensure_ascii=True)  # stateless, reused


def dumps(obj: Any) -> bytes:
    """Compact, sorted, ASCII JSON bytes (the form that keys hash)."""
    return _ENCODER.encode(obj).encode()


STATIC_FIELDS = ("stage", "version", "code", "params", "libraries")
DYNAMIC_FIELDS = ("inputs", "context")


def static_prefix(components: Mapping[str, Any]) -> bytes:
    """The part of a key shared by every step of one stage entry (hashed once per run)."""
    return KEY_SCHEME.encode() + b"|" + dumps({k: components[k] for k in STATIC_FIELDS}) + b"|"


def _plain_repr(obj: Any) -> str:
    """Canonical text of a digest structure (dicts with sorted str keys, lists, str,
    int, None): unambiguous, and several times cheaper than JSON for tiny values."""
    t = type(obj)
    if t is dict:
        return "{" + ",".join(f"{k!r}:{_plain_repr(obj[k])}" for k in sorted(obj)) + "}"
    if t is list or t is tuple:
        return "[" + ",".join([_plain_repr(v) for v in obj]) + "]"
    if t is str or t is int or obj is None:
        return repr(obj)
    raise TypeError(f"not a digest structure: {type(obj).__name__} {obj!r}")


def step_key_from(prefix: bytes, inputs: Any, context: Any) -> str:
    """The step key from a :func:`static_prefix` and the step's input digests and context."""
    return blake(prefix + f"inputs={_plain_repr(inputs)};context={_plain_repr(context)}".encode())


def step_key(components: Mapping[str, Any]) -> str:
    """The step key: blake2b-128 of the canonical JSON of a step's key components.

    Parameters
    ----------
    components : dict with ``stage``, ``version``, ``code`` (digest), ``params``
        (canonical), ``libraries`` (the static part) and ``inputs`` (port -> digest
        structure), ``context`` (the per-step part).
    """
    return step_key_from(static_prefix(components), components["inputs"], components["context"])


# ---------------------------------------------------------------- code digests


def _under(path: Path, root: Path) -> bool:
    try:
        path.relative_to(root)
    except ValueError:
        return False
    return True


def _excluded_roots() -> list[Path]:
    roots = {Path(p).resolve() for p in (sys.prefix, sys.base_prefix, sys.exec_prefix)}
    return sorted(roots)


def _imported_names(module_name: str, tree: ast.AST, is_package: bool) -> set[str]:
    """Absolute module names a module's source imports (including submodule candidates)."""
    names: set[str] = set()
    package = module_name if is_package else module_name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base_parts = package.split(".") if package else []
                cut = len(base_parts) - (node.level - 1)
                if cut < 0:
                    continue
                base = ".".join(base_parts[:cut] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if base:
                names.add(base)
            names.update(f"{base}.{alias.name}" if base else alias.name for alias in node.names if alias.name != "*")
    return names


def _module_file(name: str) -> tuple[Path, bool] | None:
    mod = sys.modules.get(name)
    origin = getattr(mod, "__file__", None) if isinstance(mod, ModuleType) else None
    if origin is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError, AttributeError):
            return None
        if spec is None or not spec.has_location or spec.origin is None:
            return None
        origin = spec.origin
        is_pkg = spec.submodule_search_locations is not None
    else:
        is_pkg = hasattr(mod, "__path__")
    path = Path(origin).resolve()
    if path.suffix != ".py":
        return None
    return path, is_pkg


def _distribution_packages(top: str, memo: dict) -> frozenset[str]:
    """The top-level packages of the installed distribution that provides package ``top``
    (empty when none does, as for a project run from its source tree): an installed
    project's modules lie inside the interpreter's prefix, and still count as its code."""
    key = ("distribution packages", top)  # not a module name: memo's module keys are str
    if key not in memo:
        by_top = importlib.metadata.packages_distributions()
        dists = by_top.get(top, [])
        memo[key] = frozenset(t for t, ds in by_top.items() if set(ds) & set(dists))
    return memo[key]


def code_closure(module_name: str, root: Path, memo: dict | None = None) -> dict[str, str]:
    """Source digests of a module and, transitively, the project modules it imports.

    Parameters
    ----------
    module_name : the stage function's ``__module__``.
    root : the project root; an imported module counts when its file lies under it and
        not inside the interpreter's prefix (a ``.venv`` under the root is excluded), or
        when it belongs to the installed distribution that provides the stage's module (a
        project installed as a package: its modules lie inside the prefix).
    memo : optional dict reused across calls of one run (module name -> parsed facts).

    Returns
    -------
    dict module name -> blake2b-128 of its source file (the stage's own module always).
    """
    root = Path(root).resolve()
    excluded = _excluded_roots()
    memo = {} if memo is None else memo
    stage_file = _module_file(module_name)
    in_tree = stage_file is not None and _under(stage_file[0], root) and not any(_under(stage_file[0], ex) for ex in excluded)
    # a stage in the project's tree: its code is the tree's (skip the ~0.1 s metadata scan)
    own = frozenset() if in_tree else _distribution_packages(module_name.partition(".")[0], memo)
    out: dict[str, str] = {}
    todo = [module_name]
    while todo:
        name = todo.pop()
        if name in out:
            continue
        if name not in memo:
            found = _module_file(name)
            in_root = found is not None and _under(found[0], root) and not any(_under(found[0], ex) for ex in excluded)
            memo[name] = (found, in_root, None)
        found, in_root, facts = memo[name]
        if found is None or not (in_root or name == module_name or name.partition(".")[0] in own):
            continue
        if facts is None:
            facts = _module_facts(name, *found)
            memo[name] = (found, in_root, facts)
        digest, imports = facts
        out[name] = digest
        todo.extend(sorted(imports - out.keys()))
    return dict(sorted(out.items()))


def _module_facts(name: str, path: Path, is_pkg: bool) -> tuple[str, frozenset[str]]:
    """(source digest, imported names) of a module's .py file."""
    source = path.read_bytes()
    try:
        imports = frozenset(_imported_names(name, ast.parse(source), is_pkg))
    except SyntaxError:
        imports = frozenset()
    return blake(source), imports


def code_digest(closure: Mapping[str, str]) -> str:
    """One digest over a code closure (module name -> source digest)."""
    return blake(dumps(dict(closure)))


def library_versions(names: tuple[str, ...]) -> dict[str, str]:
    """Installed distribution versions (``"absent"`` when not installed)."""
    out = {}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out
