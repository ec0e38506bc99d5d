"""runner.hashing: golden keys, type-tagged canonical params, tree and code digests."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from runner.hashing import (blake, canonical, canonical_params, code_closure, code_digest, dumps, library_versions,
                            step_key, tree_digest)
from runner.paramtypes import ParamError, build_params, convert

COMPONENTS = {"stage": "s", "version": "1", "code": "c", "params": [["x", ["int", "1"]]],
              "inputs": {"a": "d", "b": [None, "e"]}, "context": {"frame": 3}, "libraries": {"numpy": "1"}}


def test_golden_step_key():
    # pinned: a change to the key function must be deliberate (bump KEY_SCHEME and this value)
    assert step_key(COMPONENTS) == "8e5a7829aa20e60156ca24f70ad59a73"
    assert step_key(dict(reversed(list(COMPONENTS.items())))) == step_key(COMPONENTS)


def test_golden_canonical_params():
    value = {"a": 1, "b": 1.0, "c": "1", "d": True, "e": None, "f": (1, 2), "g": [1], "h": np.zeros((2, 3))}
    assert blake(dumps(canonical(value))) == "0cdcf6356da168cc91ea7b0ab66a768d"


def test_canonical_is_type_tagged():
    forms = [canonical(v) for v in (1, 1.0, "1", True, [1], (1,), np.int64(1))]
    assert len({dumps(f) for f in forms}) == len(forms)
    a, b, c = np.zeros((2, 3)), np.zeros((3, 2)), np.zeros(12, np.int32)
    assert a.tobytes() == b.tobytes() and len({dumps(canonical(x)) for x in (a, b, c)}) == 3
    assert canonical(np.float32(2.5)) != canonical(np.float64(2.5))
    with pytest.raises(TypeError, match="object"):
        canonical(np.array([None, 1], dtype=object))
    with pytest.raises(TypeError, match="set"):
        canonical({1, 2})


def test_canonical_params_follow_field_order_and_values():
    @dataclass(frozen=True)
    class P:
        a: int = 1
        b: float = 2.0

    assert canonical_params(P()) == [["a", ["int", "1"]], ["b", ["float", (2.0).hex()]]]
    assert canonical_params(P(b=2.5)) != canonical_params(P())


def test_tree_digest_sees_content_and_names(tmp_path):
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "a.txt").write_text("x")
    (tmp_path / "d" / ".hidden").write_text("ignored")
    first = tree_digest(tmp_path / "d")
    (tmp_path / "d" / ".hidden").write_text("still ignored")
    assert tree_digest(tmp_path / "d") == first
    (tmp_path / "d" / "a.txt").write_text("y")
    assert tree_digest(tmp_path / "d") != first
    (tmp_path / "d" / "a.txt").rename(tmp_path / "d" / "b.txt")
    assert tree_digest(tmp_path / "d") not in (first,)
    with pytest.raises(FileNotFoundError):
        tree_digest(tmp_path / "nope")


def test_tree_digest_sees_what_a_reader_sees_folders_and_links(tmp_path):
    """An empty folder differs from none; a folder or file reached through a symbolic link is
    read through it (a change behind the link changes the digest); a link back up the tree
    ends the walk; a dangling link is named."""
    d = tmp_path / "seq"
    d.mkdir()
    (d / "sequence.json").write_text("{}")
    none = tree_digest(d)
    (d / "depth").mkdir()
    empty = tree_digest(d)
    assert empty != none
    (d / "depth").rmdir()
    elsewhere = tmp_path / "frames"
    elsewhere.mkdir()
    (elsewhere / "000000.png").write_bytes(b"a")
    (d / "depth").symlink_to(elsewhere, target_is_directory=True)
    linked = tree_digest(d)
    assert linked not in (none, empty)
    (elsewhere / "000000.png").write_bytes(b"b")
    assert tree_digest(d) != linked
    (d / "gt.ply").symlink_to(tmp_path / "gone.ply")  # dangling
    dangling = tree_digest(d)
    (d / "loop").symlink_to(d, target_is_directory=True)
    assert tree_digest(d) not in (dangling,)  # and it ends


def test_code_closure_follows_project_imports_only(tmp_path, monkeypatch):
    pkg = tmp_path / "cpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "helper.py").write_text("import numpy\ndef f():\n    return 1\n")
    (pkg / "deep.py").write_text("X = 1\n")
    (pkg / "mid.py").write_text("from . import deep\n")
    (pkg / "unrelated.py").write_text("Y = 2\n")
    (pkg / "stage.py").write_text("from cpkg.helper import f\nfrom .mid import deep\nimport json\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    closure = code_closure("cpkg.stage", tmp_path)
    assert set(closure) == {"cpkg", "cpkg.stage", "cpkg.helper", "cpkg.mid", "cpkg.deep"}
    before = code_digest(closure)
    (pkg / "unrelated.py").write_text("Y = 3\n")
    assert code_digest(code_closure("cpkg.stage", tmp_path)) == before
    (pkg / "deep.py").write_text("X = 2\n")
    assert code_digest(code_closure("cpkg.stage", tmp_path)) != before


def _installed(site: Path, name: str, tops: list[str], entry_points: str = "") -> None:
    """A minimal installed distribution's metadata in ``site`` (a folder on sys.path)."""
    info = site / f"{name}-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n")
    (info / "top_level.txt").write_text("".join(f"{t}\n" for t in tops))
    if entry_points:
        (info / "entry_points.txt").write_text(entry_points)


def test_code_closure_of_an_installed_package(tmp_path, monkeypatch):
    """A project installed as a package lies outside the run's root (and inside the
    interpreter's prefix for a real install): its own modules still count, on every top-level
    package of its distribution, and another distribution's do not."""
    site = tmp_path / "site"
    for pkg, files in {"ipkg": {"stage.py": "from ipkg.helper import f\nimport ilib.core\nimport other.x\n",
                                "helper.py": "def f():\n    return 1\n"},
                       "ilib": {"core.py": "Z = 1\n"}, "other": {"x.py": "W = 1\n"}}.items():
        (site / pkg).mkdir(parents=True)
        (site / pkg / "__init__.py").write_text("")
        for fname, text in files.items():
            (site / pkg / fname).write_text(text)
    _installed(site, "ipkg_dist", ["ipkg", "ilib"])
    _installed(site, "other_dist", ["other"])
    monkeypatch.syspath_prepend(str(site))
    root = tmp_path / "run_here"  # the folder the user runs from: none of the code is under it
    root.mkdir()
    closure = code_closure("ipkg.stage", root)
    assert set(closure) == {"ipkg.stage", "ipkg.helper", "ilib.core"}
    before = code_digest(closure)
    (site / "ilib" / "core.py").write_text("Z = 2\n")
    assert code_digest(code_closure("ipkg.stage", root)) != before
    (site / "other" / "x.py").write_text("W = 2\n")  # another distribution: its version is a library's
    after = code_digest(code_closure("ipkg.stage", root))
    assert code_digest(code_closure("ipkg.stage", root)) == after


def test_library_versions():
    v = library_versions(("numpy", "surely-not-installed-xyz"))
    assert v["numpy"] == np.__version__ and v["surely-not-installed-xyz"] == "absent"


def test_param_conversion_and_errors(tmp_path):
    from typing import Literal

    @dataclass(frozen=True)
    class P:
        n: int = 1
        x: float = 0.5
        mode: Literal["a", "b"] = "a"
        pair: tuple[float, float] = (0.0, 1.0)
        model: Path | None = None

    (tmp_path / "m.npz").write_bytes(b"")
    p, errs = build_params(P, {"x": 2, "pair": [1, 2], "model": "m.npz"}, "s.params", tmp_path)
    assert errs == [] and p.x == 2.0 and isinstance(p.x, float) and p.pair == (1.0, 2.0)
    assert p.model == (tmp_path / "m.npz").resolve()
    _, errs = build_params(P, {"n": "1", "mode": "c", "bogus": 1, "model": "missing.npz", "pair": [1]},
                           "s.params", tmp_path)
    text = "\n".join(errs)
    assert "s.params.n: expected int, got '1'" in text
    assert "expected one of ['a', 'b'], got 'c'" in text
    assert "unknown parameter 'bogus'" in text
    assert "file not found" in text and "missing.npz" in text
    assert "expected 2 items" in text
    with pytest.raises(ParamError, match="got True"):
        convert(True, int, "w", tmp_path)
