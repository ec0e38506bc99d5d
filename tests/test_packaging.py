"""The package's metadata: what pyproject.toml declares matches what the code imports and
what requirements.lock pins, and the wheel's data file is the repository's."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OWN = {"runner", "stages", "tests"}


def _norm(name: str) -> str:
    """A distribution name in PEP 503's normal form (``Fast_Simplification`` -> ``fast-simplification``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def _declared() -> dict[str, set[str]]:
    """Extra group ("" for the run-time dependencies) -> the distributions it installs by
    name: each requirement's own and, for ``name[extra]``, those of the extra."""
    from packaging.requirements import Requirement

    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    groups = {"": meta["dependencies"], **meta.get("optional-dependencies", {})}
    out = {}
    for group, reqs in groups.items():
        names = set()
        for r in map(Requirement, reqs):
            names |= _installs(r)
        out[group] = names
    return out


def _installs(req) -> set[str]:
    """The distributions a requirement installs by name: its own and, for ``name[extra]``,
    those the extra adds (a requirement whose marker holds with the extra and not without
    it; dask's own dependencies, markers on the Python version or none, are not named)."""
    from packaging.requirements import Requirement

    names = {_norm(req.name)}
    for extra in req.extras:
        for sub in map(Requirement, importlib.metadata.requires(req.name) or []):
            if (sub.marker is not None and sub.marker.evaluate({"extra": extra})
                    and not sub.marker.evaluate({"extra": ""})):
                names.add(_norm(sub.name))
    return names


def _imported_tops(folder: Path) -> dict[str, str]:
    """Top-level module name -> first file importing it, over the folder's .py files
    (absolute imports only; the project's own and the standard library's left out)."""
    out: dict[str, str] = {}
    for py in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(py.read_text(), str(py))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module
                     else [])
            for n in names:
                top = n.partition(".")[0]
                if top not in OWN and top not in sys.stdlib_module_names and top != "__future__":
                    out.setdefault(top, str(py.relative_to(REPO)))
    return out


def test_every_third_party_import_is_a_declared_dependency():
    """A module the package imports must come from a distribution pyproject.toml declares
    (at run time: ``dependencies``; the tests: the ``test`` extra too), or a wheel installed
    from it fails with an ImportError on a user's machine."""
    by_top = importlib.metadata.packages_distributions()
    declared = _declared()
    runtime = declared[""]
    missing = []
    for folder, allowed in (("stages", runtime), ("runner", runtime), ("tests", runtime | declared["test"])):
        for top, where in _imported_tops(REPO / folder).items():
            dists = {_norm(d) for d in by_top.get(top, [])}
            if not dists:
                missing.append(f"{where}: imports {top!r}, which no installed distribution provides")
            elif not dists & allowed:
                missing.append(f"{where}: imports {top!r} from {sorted(dists)}, not declared in pyproject.toml")
    assert not missing, "\n".join(missing)


def test_every_declared_run_time_dependency_is_imported():
    """The run-time list holds what stages/ and runner/ import, and no more (a tool only the
    benchmarks use goes in the ``bench`` extra)."""
    from packaging.requirements import Requirement

    by_top = importlib.metadata.packages_distributions()
    used = {_norm(d) for folder in ("stages", "runner") for top in _imported_tops(REPO / folder)
            for d in by_top.get(top, [])}
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    unused = [r for r in meta["dependencies"] if not _installs(Requirement(r)) & used]
    assert not unused, f"declared but not imported by stages/ or runner/: {unused}"


def test_declared_dependencies_are_pinned_in_the_lock():
    """`make setup` installs requirements.lock: every declared dependency is pinned there,
    at a version the declaration allows."""
    from packaging.requirements import Requirement

    pins = {}
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if "==" in line and not line.lstrip().startswith("#"):
            name, _, version = line.partition("==")
            pins[_norm(name.strip())] = version.strip()
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in meta["dependencies"] + [r for g in meta["optional-dependencies"].values() for r in g]]
    bad = [f"{r}: locked at {pins.get(_norm(r.name), 'nothing')}" for r in reqs
           if _norm(r.name) not in pins or not r.specifier.contains(pins[_norm(r.name)], prereleases=True)]
    assert not bad, "\n".join(bad)


def test_the_packaged_joint_limits_are_the_repository_table():
    """stages/body/joint_limits.csv (the wheel's package data) is data/joint_limits.csv
    itself, and pyproject.toml ships it."""
    from stages.body.limits import DEFAULT_LIMITS_CSV

    packaged = REPO / "stages" / "body" / "joint_limits.csv"
    assert packaged.resolve() == (REPO / "data" / "joint_limits.csv").resolve()
    assert DEFAULT_LIMITS_CSV.read_bytes() == (REPO / "data" / "joint_limits.csv").read_bytes()
    data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert "joint_limits.csv" in data["stages.body"]


def test_the_packaged_pipeline_is_the_repositorys_and_init_writes_it(tmp_path, monkeypatch, capsys):
    """stages/pipeline.yaml (the wheel's package data, what ``clothcap init`` writes for a
    user of the installed wheel) is the top-level pipeline.yaml itself; pyproject.toml ships
    it and names it for ``init``, and ``init`` in this checkout writes it out unchanged."""
    from runner.cli import main

    assert (REPO / "stages" / "pipeline.yaml").resolve() == (REPO / "pipeline.yaml").resolve()
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "pipeline.yaml" in meta["tool"]["setuptools"]["package-data"]["stages"]
    assert meta["project"]["entry-points"]["runner.pipelines"]["clothcap"] == "stages:pipeline.yaml"
    assert meta["tool"]["runner"]["pipeline"] == "stages:pipeline.yaml"
    monkeypatch.chdir(REPO)
    dest = tmp_path / "mine.yaml"
    assert main(["init", str(dest)]) == 0
    assert dest.read_bytes() == (REPO / "pipeline.yaml").read_bytes()
