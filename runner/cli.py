"""``python -m runner run|status|dag|show|gc|init`` (see docs/runner.md).

Exit codes: 0 every sequence succeeded, 1 a step, export or finalizer failed (the rest
still finished and was exported), 2 a usage or pipeline.yaml error, 130 interrupted
(SIGINT, Ctrl-C), 143 terminated (SIGTERM: a batch scheduler's or a container's stop, a
plain ``kill``). Both stop the running steps and their worker processes; nothing partial
is in the cache, and the next run resumes.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import logging
import os
import signal
import sys
import tomllib
from datetime import datetime, timezone
from pathlib import Path

from runner.codec import atomic_write_bytes, file_digest
from runner.plan import FrameSlice, Plan
from runner.spec import SpecError, load_pipeline
from runner.store import Store
from runner.types import Registry

log = logging.getLogger("runner")


class UsageError(Exception):
    """A command-line problem (exit code 2)."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a run stops as an interrupted one does: the
    scheduler cancels what is in flight and the executor stops its workers (left to the
    default action, the runner would die at once and its workers run on)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


def project_root(pipeline: Path) -> Path:
    """The folder holding pipeline.yaml if it has a pyproject.toml, else the cwd."""
    here = pipeline.resolve().parent
    return here if (here / "pyproject.toml").exists() else Path.cwd().resolve()


REGISTRY_ENTRY_POINTS = "runner.registries"


def installed_registries() -> dict[str, str]:
    """Installed packages' registries: entry point name -> ``module:attr``, from the entry
    point group ``runner.registries`` (a package declares its registry there in its
    pyproject.toml, ``[project.entry-points."runner.registries"]``)."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=REGISTRY_ENTRY_POINTS)}


PIPELINE_ENTRY_POINTS = "runner.pipelines"


def installed_pipelines() -> list[tuple[str, str]]:
    """Installed packages' pipelines: (entry point name, ``package:resource``) pairs (a
    pipeline.yaml shipped as package data) of the entry point group ``runner.pipelines``,
    sorted; two packages may give the same name."""
    return sorted({(ep.name, ep.value) for ep in importlib.metadata.entry_points(group=PIPELINE_ENTRY_POINTS)})


def pipeline_source(root: Path, option: str | None) -> str:
    """The ``package:resource`` that ``init`` copies: ``--from``, else ``[tool.runner] pipeline``
    of the project's pyproject.toml, else the one installed package's pipeline entry point."""
    if option is not None:
        spec = option
    else:
        py = root / "pyproject.toml"
        try:
            spec = tomllib.loads(py.read_text())["tool"]["runner"]["pipeline"]
        except (OSError, KeyError, tomllib.TOMLDecodeError):
            installed = installed_pipelines()
            if len({value for _, value in installed}) != 1:
                which = (f"installed packages ship several ({', '.join(name for name, _ in installed)}): pick one with "
                         f"--from {' or '.join(value for _, value in installed)}" if installed
                         else "no installed package ships one (entry point group runner.pipelines)")
                raise UsageError(f"no pipeline to copy: {which}") from None
            spec = installed[0][1]
    if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
        raise UsageError(f"a pipeline source must be 'package:resource', got {spec!r}")
    return spec


def read_packaged(spec: str) -> bytes:
    """The bytes of ``package:resource`` (a file shipped inside an installed package)."""
    import importlib.resources

    package, resource = spec.split(":")
    try:
        return importlib.resources.files(package).joinpath(resource).read_bytes()
    except (ImportError, OSError, TypeError, ValueError) as exc:  # no such package or file, not a package
        raise UsageError(f"cannot read pipeline {spec!r}: {type(exc).__name__}: {exc}") from None


def cmd_init(args: argparse.Namespace) -> int:
    dest = Path(args.dest)
    spec = pipeline_source(Path.cwd().resolve(), args.source)
    data = read_packaged(spec)
    if dest.is_symlink():  # replacing the link or the file behind it would both surprise someone
        raise UsageError(f"{args.dest}: is a symbolic link; give the path of a plain file")
    if dest.is_dir():
        raise UsageError(f"{args.dest}: is a folder; give the file to write (e.g. {dest / 'pipeline.yaml'})")
    if dest.exists() and not args.force:
        raise UsageError(f"{args.dest} exists; --force replaces it")
    _writable_folder(dest.parent, "init", args.dest)
    atomic_write_bytes(dest, data)
    print(f"wrote {args.dest} ({len(data)} bytes, from {spec}); next: python -m runner run {args.dest} "
          f"--input SEQ_DIR --out OUT_DIR")
    return 0


def registry_spec(root: Path, option: str | None) -> str:
    """The registry's ``module:attr``: ``--registry``, else ``[tool.runner] registry`` of the
    project's pyproject.toml, else the one installed package's registry entry point."""
    if option:
        return option
    py = root / "pyproject.toml"
    try:
        spec = tomllib.loads(py.read_text())["tool"]["runner"]["registry"]
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        installed = installed_registries()
        if len(installed) == 1:
            return next(iter(installed.values()))
        which = (f"; installed packages declare several ({', '.join(sorted(installed))}), so name one"
                 if installed else "")
        raise UsageError(f"no registry: give --registry module:attr or set [tool.runner] registry in {py}{which}") from None
    if not isinstance(spec, str) or ":" not in spec:
        raise UsageError(f"{py}: [tool.runner] registry must be 'module:attr', got {spec!r}")
    return spec


def load_registry(spec: str, root: Path) -> Registry:
    from runner.worker import load_registry as _load

    try:
        return _load(spec, [str(root)])
    except Exception as exc:  # an import error in the project's registry is a usage error here
        raise UsageError(f"cannot load registry {spec!r}: {type(exc).__name__}: {exc}") from None


def parse_frames(text: str | None) -> FrameSlice:
    if not text:
        return FrameSlice()
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        fs = FrameSlice(int(a) if a.strip() else None, int(b) if b.strip() else None)
    except ValueError:
        raise UsageError(f"--frames must be START:STOP (either may be empty), got {text!r}") from None
    if (fs.start is not None and fs.start < 0) or (fs.stop is not None and fs.stop < 0):
        raise UsageError(f"--frames must not be negative, got {text!r}")
    if fs.start is not None and fs.stop is not None and fs.stop <= fs.start:
        raise UsageError(f"--frames {text!r} is empty: STOP must be greater than START (frames START..STOP-1)")
    return fs


def _context(args: argparse.Namespace):
    pipeline_path = Path(args.pipeline)
    root = project_root(pipeline_path)
    spec = registry_spec(root, args.registry)
    registry = load_registry(spec, root)
    pipeline = load_pipeline(pipeline_path, registry, [Path(p) for p in (getattr(args, "input", None) or [])],
                             getattr(args, "set", None) or [])
    return root, spec, registry, pipeline


def _run_config(args, root, spec, dry):
    from runner.schedule import RunConfig

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    jobs = args.jobs or os.cpu_count() or 1
    cache = Path(args.cache).resolve()
    return RunConfig(cache=cache, registry_spec=spec, sys_path=(str(root),), project_root=root,
                     jobs=jobs, dry_run=dry)


def _code_version(root: Path) -> str | None:
    """The project's git commit (with ``+modified`` when its tracked files differ from it), or
    None outside a git checkout: which code made a run's results (the steps' keys say it
    exactly; this says it to a person)."""
    import subprocess

    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return sha.stdout.strip() + ("+modified" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _writable_folder(path: Path, option: str, given: str) -> None:
    """Make ``path`` (with its parents) and check that files can be made in it, or say why
    not as a usage error: before any work, not as a traceback at the first write."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise UsageError(f"{option} {given}: not a folder this run can write to ({exc.strerror or exc})") from None


def _executor(args, cfg, spec):
    """The run's executor; a Dask set-up that cannot start is a usage error (exit 2)."""
    from runner.executors import DaskExecutor, LocalExecutor

    if args.executor != "dask":
        return LocalExecutor(cfg.jobs, spec, list(cfg.sys_path))
    try:
        return DaskExecutor(cfg.jobs, args.scheduler, spec, list(cfg.sys_path))
    except ImportError as exc:
        raise UsageError(f"--executor dask needs dask[distributed] installed ({exc})") from None
    except (OSError, ValueError, TimeoutError) as exc:
        where = f"--scheduler {args.scheduler}" if args.scheduler else "a local Dask cluster"
        raise UsageError(f"{where}: cannot connect ({type(exc).__name__}: {exc})") from None


def cmd_run(args: argparse.Namespace) -> int:
    from runner.export import export_all, out_lock
    from runner.progress import Progress
    from runner.report import failed_sequences, summary_text
    from runner.schedule import Scheduler, counts, reset_for_recompute, summary_steps

    root, spec, registry, pipeline = _context(args)
    frames = parse_frames(args.frames)
    if args.scheduler and args.executor != "dask":
        raise UsageError("--scheduler needs --executor dask")
    cfg = _run_config(args, root, spec, args.dry_run)
    if args.dry_run:
        return _status(args, root, spec, registry, pipeline, frames)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {args.out}: is a file, not a folder")
    store = Store(cfg.cache)
    _writable_folder(store.root, "--cache", args.cache)
    plan = Plan(pipeline, registry, pipeline.sequences, frames)
    started = datetime.now(timezone.utc)
    executor = _executor(args, cfg, spec)
    extra: list[str] = []
    with contextlib.ExitStack() as held:  # the --out folder's lock, from the export to the end
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
        try:
            with Progress() as progress:
                sched = Scheduler(plan, store, cfg, executor, on_change=progress.change, on_new=progress.new)
                try:
                    sched.run()
                    sched.save_index()
                    # one run at a time exports into a folder (a second waits), and from here
                    # files of it are replaced: no summary or report of an earlier run may stand
                    # beside a half-replaced folder (they come back at the end)
                    held.enter_context(out_lock(out))
                    for name in ("run.json", *registry.finalizer_outputs):
                        (out / name).unlink(missing_ok=True)
                    for _ in range(3):  # an artifact that fails its check at export is recomputed
                        res = export_all(plan, store, out)
                        if not res.corrupt:
                            break
                        reset_for_recompute(sched, res.corrupt)
                        sched.run_more()
                        sched.save_index()
                except KeyboardInterrupt as exc:
                    what, code = ("terminated (SIGTERM)", 143) if isinstance(exc, Terminated) else ("interrupted", 130)
                    print(f"{what}: running steps were stopped; nothing partial is in the cache", file=sys.stderr)
                    return code
            extra.extend(res.errors)
            extra.extend(f"export: {s.label()} failed its digest check again" for s in res.corrupt)
            extra.extend(sched.group_errors)
        finally:
            signal.signal(signal.SIGTERM, previous)
            executor.close()
        summary = {"pipeline": str(pipeline.path), "started": started.isoformat(),
                   "finished": datetime.now(timezone.utc).isoformat(),
                   "sequences": [s.name for s in plan.sequences], "failed_sequences": failed_sequences(plan),
                   "command": ["python", "-m", "runner", *getattr(args, "argv", [])], "code": _code_version(root),
                   "inputs": {s.name: None if s.path is None else str(s.path) for s in plan.sequences},
                   "groups": {gb: dict(sorted(m.items())) for gb, m in sorted(plan.groups.items())},
                   "steps": summary_steps(plan)}
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "run.json", json.dumps(summary, separators=(",", ":")).encode())
        for fin in registry.finalizers:
            try:
                fin(summary, out)
            except Exception as exc:  # a finalizer's failure is reported, the run exits 1
                extra.append(f"finalizer {getattr(fin, '__qualname__', fin)}: {type(exc).__name__}: {exc}")
        c = counts(plan)
        print(summary_text(c, plan, extra), file=sys.stderr)
        took = (datetime.now(timezone.utc) - started).total_seconds()
        made = ", ".join(("run.json", *registry.finalizer_outputs))
        print(f"results in {out}{os.sep} ({made}), {took:.0f} s", file=sys.stderr)
        bad = c.get("failed", 0) or c.get("skipped", 0) or summary["failed_sequences"] or extra
        return 1 if bad else 0


def _status(args, root, spec, registry, pipeline, frames) -> int:
    from runner.report import explain, params_change, status_lines
    from runner.schedule import Scheduler

    cfg = _run_config(args, root, spec, True)
    store = Store(cfg.cache)
    plan = Plan(pipeline, registry, pipeline.sequences, frames)
    sched = Scheduler(plan, store, cfg, None, explainer=lambda step, p: explain(store, plan, step, p),
                      params_explainer=lambda node, part, plain: params_change(store, node, part, plain))
    sched.run()
    unexpanded = [s.name for s in plan.sequences if s.name not in plan.frames]
    for line in status_lines(plan, unexpanded):
        print(line)
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    root, spec, registry, pipeline = _context(args)
    return _status(args, root, spec, registry, pipeline, parse_frames(args.frames))


def cmd_dag(args: argparse.Namespace) -> int:
    from runner.report import dag_text

    _, _, _, pipeline = _context(args)
    sys.stdout.write(dag_text(pipeline, args.format))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from runner.export import INDEX, read_index

    path = Path(args.path).resolve()
    for out in path.parents:
        if (out / INDEX).exists():
            break
    else:
        raise UsageError(f"{args.path}: not inside a run's output folder (no {INDEX} above it)")
    index = read_index(out)
    rel = path.relative_to(out).as_posix()
    entry = index["files"].get(rel)
    if entry is None:
        raise UsageError(f"{args.path}: not an exported file of {out}")
    store = Store(Path(index["cache"]))
    rec = store.read_record(entry["key"]) if entry.get("key") else None
    current = file_digest(path) if path.exists() else None
    info = {"file": rel, "artifact": entry["digest"] + entry.get("ext", ""), "step": entry.get("key"),
            "node": entry["node"], "port": entry["port"], "sequence": entry.get("sequence"),
            "frame": entry.get("frame"), "group": entry.get("group"),
            "file_matches_artifact": current == entry["digest"] if path.suffix != ".json" else None,
            "record": rec}
    print(json.dumps(info, indent=1, sort_keys=False))
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    from runner.gc import collect

    store = Store(Path(args.cache).resolve())
    if not store.root.exists():
        raise UsageError(f"--cache {args.cache}: no such folder")
    r = collect(store, grace_s=args.grace, dry_run=args.dry_run, prune_records=args.prune_records)
    verb = "would remove" if args.dry_run else "removed"
    records = f"{r.records_removed} step records, " if args.prune_records else ""
    print(f"gc: {verb} {records}{r.objects_removed} objects ({r.bytes_removed} bytes), {r.temps_removed} temp files, "
          f"{r.locks_removed} lock files; kept {r.objects_kept} objects")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m runner", description=__doc__.splitlines()[0],
                                epilog="exit status: 0 every sequence succeeded; 1 a step, export or finalizer "
                                       "failed (the rest finished); 2 a usage or pipeline.yaml error; 130 "
                                       "interrupted; 143 terminated")
    sub = p.add_subparsers(dest="command", required=True)

    def common(sp, inputs=True):
        sp.add_argument("pipeline", help="pipeline.yaml")
        sp.add_argument("--registry", help="module:attr of the stage registry (default: pyproject [tool.runner])")
        if inputs:
            sp.add_argument("--input", action="append", default=[], metavar="SEQ_DIR", help="a sequence (repeatable)")
            sp.add_argument("--frames", metavar="START:STOP", help="a slice of every sequence's frames")
            sp.add_argument("--cache", default=".cache", help="cache folder (default .cache)")
            sp.add_argument("--jobs", type=int, default=None, help="workers (default: the number of cores)")
            sp.add_argument("--set", action="append", default=[], metavar="NODE.PARAM=VALUE",
                            help="override a stage parameter of pipeline.yaml (repeatable; VALUE read as YAML, "
                                 "a text parameter as typed), e.g. --set track.refine_iters=20, or "
                                 "--set source.subject=alice for an MCAP recording")

    r = sub.add_parser("run", help="run the pipeline and export its results")
    common(r)
    r.add_argument("--out", default="out", help="output folder (default out)")
    r.add_argument("--executor", choices=("local", "dask"), default="local",
                   help="local process pool (default) or Dask distributed")
    r.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address (default: a LocalCluster)")
    r.add_argument("--dry-run", action="store_true", help="show what would run, run nothing")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("status", help="what is cached, what would run and why")
    common(s)
    s.set_defaults(func=cmd_status)
    d = sub.add_parser("dag", help="the stage graph")
    common(d, inputs=False)
    d.add_argument("--format", choices=("dot", "mermaid"), default="dot", help="graph language (default dot)")
    d.set_defaults(func=cmd_dag)
    sh = sub.add_parser("show", help="provenance of an exported file")
    sh.add_argument("path", help="a file under a run's --out folder (listed in its .runner/exports.json)")
    sh.set_defaults(func=cmd_show)
    g = sub.add_parser("gc", help="remove cache objects nothing refers to")
    g.add_argument("--cache", default=".cache", help="cache folder (default .cache)")
    g.add_argument("--grace", type=float, default=3600.0,
                   help="keep files younger than this, seconds (default 3600: a run in progress may still need them)")
    g.add_argument("--dry-run", action="store_true", help="say what would be removed, remove nothing")
    g.add_argument("--prune-records", action="store_true",
                   help="also remove step records that are neither the last computed for their stage and "
                        "sequence/frame nor used by the last run of any pipeline (older than --grace), and so the "
                        "results only they kept: old parameter variants and code versions")
    g.set_defaults(func=cmd_gc)
    i = sub.add_parser("init", help="write an installed package's pipeline.yaml here, to run and edit")
    i.add_argument("dest", nargs="?", default="pipeline.yaml", help="the file to write (default pipeline.yaml)")
    i.add_argument("--from", dest="source", metavar="PACKAGE:RESOURCE",
                   help="the pipeline to copy (default: pyproject [tool.runner] pipeline, else the one "
                        "installed package's runner.pipelines entry point)")
    i.add_argument("--force", action="store_true", help="replace the file if it exists")
    i.set_defaults(func=cmd_init)
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    args = _parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return args.func(args)
    except SpecError as exc:
        print(f"cannot run: {len(exc.problems)} problem(s) with pipeline.yaml or the command line:", file=sys.stderr)
        for prob in exc.problems:
            print(f"  - {prob}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
