"""Runner behaviour that is about processes: SIGKILL and resume, concurrent runs on one
cache, a killed lock holder, code edits seen by a fresh process, and the Dask executor."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.toy_stages import PIPELINE, write_toy_package

REPO = Path(__file__).resolve().parents[1]
REG = "tests.toy_stages:REGISTRY"


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _argv(tmp_path, pipeline, out, cache, reg=REG, *extra):
    return [sys.executable, "-m", "runner", "run", str(pipeline), "--registry", reg, "--out", str(tmp_path / out),
            "--cache", str(tmp_path / cache), "--jobs", "2", *extra]


def _pipeline(tmp_path, name="pipeline.yaml", **double):
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["double"]["params"].update(double)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc))
    return path


def cli(tmp_path, pipeline, out, cache, reg=REG, *extra, cwd=REPO, timeout=120):
    return subprocess.run(_argv(tmp_path, pipeline, out, cache, reg, *extra), cwd=cwd, env=_env(),
                          capture_output=True, text=True, timeout=timeout)


def tree_bytes(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".runner" not in p.parts and p.name != "run.json"}


def statuses(tmp_path, out, stage=None):
    summary = json.loads((tmp_path / out / "run.json").read_text())
    res = {}
    for s in summary["steps"]:
        if stage is None or s["stage"] == stage:
            res[s["status"]] = res.get(s["status"], 0) + 1
    return res


def _log_lines(path: Path) -> list[tuple]:
    if not path.exists():
        return []
    return [tuple(line.split()) for line in path.read_text().splitlines()]


def _descendants(pid: int) -> set[int]:
    """The pids of a process's children, their children and so on (Linux /proc)."""
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(c) for t in Path(f"/proc/{p}/task").iterdir()
                    for c in (t / "children").read_text().split()]
        except (FileNotFoundError, ProcessLookupError):
            continue
        out.update(kids)
        todo.extend(kids)
    return out


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie left for its parent to reap)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _mid_run(tmp_path, pipe, stdout) -> tuple[subprocess.Popen, set[int]]:
    """A run started in a session of its own, once it is mid-way (a step recorded), and its
    worker processes."""
    proc = subprocess.Popen(_argv(tmp_path, pipe, "out", "cache"), cwd=REPO, env=_env(),
                            stdout=stdout, stderr=stdout, text=True, start_new_session=True)
    steps = tmp_path / "cache" / "steps"
    deadline = time.monotonic() + 60
    while not any(steps.rglob("*.json")) and time.monotonic() < deadline:  # mid-run, not before or after
        time.sleep(0.05)
    time.sleep(0.3)
    assert proc.poll() is None, "the run ended before it could be stopped"
    workers = _descendants(proc.pid)
    assert workers, "the run has no worker processes to check"
    return proc, workers


def _left_alive(workers: set[int], within_s: float = 20.0) -> list[int]:
    """The processes of ``workers`` still running after up to ``within_s`` seconds."""
    deadline = time.monotonic() + within_s
    while any(_alive(p) for p in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    return [p for p in workers if _alive(p)]


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_sigterm_to_the_runner_alone_stops_its_workers(tmp_path):
    """SIGTERM (a batch scheduler's stop, ``kill PID``) sent to the runner process only, not
    its process group: the run stops as an interrupted one does (exit 143, a message), its
    worker processes do not run on, and the next run finishes from the cache."""
    pipe = _pipeline(tmp_path, sleep_s=0.5)
    proc, workers = _mid_run(tmp_path, pipe, subprocess.PIPE)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated (SIGTERM)" in err
    assert not _left_alive(workers), "worker processes ran on after the runner stopped"
    done = cli(tmp_path, pipe, "out", "cache")
    assert done.returncode == 0, done.stderr


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_sigkill_to_the_runner_alone_ends_its_workers(tmp_path):
    """SIGKILL to the runner process only (the OOM killer's way: no clean-up runs): its
    workers, children of the fork server, see it gone and end within seconds instead of
    waiting on their queue for ever; the next run finishes from the cache."""
    pipe = _pipeline(tmp_path, sleep_s=0.5)
    proc, workers = _mid_run(tmp_path, pipe, subprocess.DEVNULL)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = _left_alive(workers)
    for p in left:  # do not leave them to the machine
        os.kill(p, signal.SIGKILL)
    assert not left, "worker processes ran on after the runner was killed"
    done = cli(tmp_path, pipe, "out", "cache")
    assert done.returncode == 0, done.stderr


def test_sigkill_at_random_points_then_rerun_is_byte_identical(tmp_path):
    pipe = _pipeline(tmp_path, sleep_s=0.02, pad_bytes=1_000_000)
    ref = cli(tmp_path, pipe, "ref_out", "ref_cache")
    assert ref.returncode == 0, ref.stderr
    reference = tree_bytes(tmp_path / "ref_out")
    rng = np.random.default_rng(7)
    for delay in sorted(rng.uniform(0.8, 3.0, size=3)):
        proc = subprocess.Popen(_argv(tmp_path, pipe, "out", "cache"), cwd=REPO, env=_env(),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGKILL)  # the runner, its fork server and its workers, mid-whatever
        proc.wait()
    done = cli(tmp_path, pipe, "out", "cache")
    assert done.returncode == 0, done.stderr
    assert tree_bytes(tmp_path / "out") == reference
    again = cli(tmp_path, pipe, "out", "cache")
    assert again.returncode == 0 and statuses(tmp_path, "out") == {"cached": 46}


def test_two_concurrent_runs_compute_each_step_once(tmp_path):
    log = tmp_path / "executions.log"
    pipe = _pipeline(tmp_path, sleep_s=0.05, log=str(log))
    procs = [subprocess.Popen(_argv(tmp_path, pipe, f"out{i}", "cache"), cwd=REPO, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (1, 2)]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    lines = _log_lines(log)
    computed = [(stage, seq, frame) for stage, seq, frame, *_ in lines]
    assert len(computed) == 12 and len(set(computed)) == 12  # 12 frames, each computed by one of the runs
    assert tree_bytes(tmp_path / "out1") == tree_bytes(tmp_path / "out2")
    both = [statuses(tmp_path, f"out{i}", "double") for i in (1, 2)]
    assert sum(b.get("done", 0) for b in both) == 12


def test_a_killed_lock_holder_does_not_block(tmp_path):
    log = tmp_path / "executions.log"
    pipe = _pipeline(tmp_path, log=str(log))
    assert cli(tmp_path, pipe, "out", "cache").returncode == 0
    summary = json.loads((tmp_path / "out" / "run.json").read_text())
    step = next(s for s in summary["steps"] if s["stage"] == "double" and s["frame"] == 0)
    (tmp_path / "cache" / "steps" / step["key"][:2] / f"{step['key']}.json").unlink()
    holder_code = ("import sys, time; from pathlib import Path; from runner.store import Store\n"
                   f"with Store(Path({str(tmp_path / 'cache')!r})).lock({step['key']!r}):\n"
                   "    print('locked', flush=True); time.sleep(120)\n")
    holder = subprocess.Popen([sys.executable, "-c", holder_code], cwd=REPO, env=_env(), stdout=subprocess.PIPE,
                              text=True, start_new_session=True)
    assert holder.stdout.readline().strip() == "locked"
    run = subprocess.Popen(_argv(tmp_path, pipe, "out", "cache"), cwd=REPO, env=_env(),
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)
    assert run.poll() is None  # waiting on the held lock
    killed_at = time.time()
    os.killpg(holder.pid, signal.SIGKILL)
    holder.wait()
    _, err = run.communicate(timeout=60)
    assert run.returncode == 0, err
    redone = [line for line in _log_lines(log) if line[1] == step["sequence"] and line[2] == "0"]
    assert len(redone) == 2 and float(redone[-1][4]) >= killed_at - 0.05
    assert statuses(tmp_path, "out", "double") == {"done": 1, "cached": 11}


def test_code_edits_rerun_importers_only(tmp_path):
    write_toy_package(tmp_path)
    pipe = tmp_path / "pipeline.yaml"
    pipe.write_text(PIPELINE)
    reg = "toypkg.stages:REGISTRY"
    r = cli(tmp_path, pipe, "out", "cache", reg, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    (tmp_path / "toypkg" / "unrelated.py").write_text("VALUE = 2\n")
    r = cli(tmp_path, pipe, "out", "cache", reg, cwd=tmp_path)
    assert r.returncode == 0 and statuses(tmp_path, "out") == {"cached": 46}
    (tmp_path / "toypkg" / "helper.py").write_text("def scale(x, s):\n    return x * s * 1.5\n")
    status = subprocess.run([sys.executable, "-m", "runner", "status", str(pipe), "--registry", reg,
                             "--cache", str(tmp_path / "cache")], cwd=tmp_path, env=_env(), capture_output=True,
                            text=True, timeout=120)
    assert "code changed (toypkg.helper)" in status.stdout, status.stdout + status.stderr
    r = cli(tmp_path, pipe, "out", "cache", reg, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    # every stage of toypkg.stages imports the helper, but only changed inputs propagate:
    for stage in ("source", "const", "double", "accum"):
        assert statuses(tmp_path, "out", stage) == {"done": statuses(tmp_path, "out", stage).get("done", -1)}, stage


def test_dask_executor_matches_local_pool(tmp_path):
    pipe = _pipeline(tmp_path)
    local = cli(tmp_path, pipe, "local_out", "local_cache")
    assert local.returncode == 0, local.stderr
    dask = cli(tmp_path, pipe, "dask_out", "dask_cache", REG, "--executor", "dask", timeout=240)
    assert dask.returncode == 0, dask.stderr
    assert tree_bytes(tmp_path / "dask_out") == tree_bytes(tmp_path / "local_out")
    assert statuses(tmp_path, "dask_out") == {"done": 46}
    local_keys = {(s["stage"], s["sequence"], s["frame"], s["group"]): s["key"]
                  for s in json.loads((tmp_path / "local_out" / "run.json").read_text())["steps"]}
    dask_keys = {(s["stage"], s["sequence"], s["frame"], s["group"]): s["key"]
                 for s in json.loads((tmp_path / "dask_out" / "run.json").read_text())["steps"]}
    assert local_keys == dask_keys


DASK_CLOSE = """
import sys
from runner.executors import DaskExecutor
from runner.worker import init_worker
spec, root, preload = sys.argv[1], sys.argv[2], sys.argv[3] == "1"
ex = DaskExecutor(1, None, spec if preload else None, [root])
# a task loading the project's registry in Dask's task thread, as run_batch does for its payload
print(ex.result(ex._client.submit(lambda: init_worker(spec, [root]) or "loaded", pure=False)))
ex.close()
"""


def test_dask_workers_close_cleanly_with_the_projects_native_libraries(tmp_path):
    """The project's registry (pymeshlab beside open3d and scipy) first imported in Dask's
    task thread makes glibc abort the worker as it closes (on this machine, every time:
    "malloc_consolidate(): unaligned fastbin chunk detected"); the executor has each worker
    import it in its main thread at start, and then it closes cleanly. The script's last
    argument 0 runs it without that (the abort then shows in its stderr)."""
    res = subprocess.run([sys.executable, "-c", DASK_CLOSE, "stages.registry:REGISTRY", str(REPO), "1"], cwd=REPO,
                         env=_env(), capture_output=True, text=True, timeout=240)
    assert res.returncode == 0 and "loaded" in res.stdout, res.stderr[-2000:]
    assert "malloc" not in res.stderr and "signal 6" not in res.stderr, res.stderr[-2000:]


DASK_PORT = """
import socket
from runner.executors import DaskExecutor
held = socket.socket()
try:  # another cluster on the machine holds distributed's default HTTP port
    held.bind(("127.0.0.1", 8787))
    held.listen()
except OSError:
    pass  # already held by someone else: the same situation
ex = DaskExecutor(1, None)
print("link", ex._cluster.dashboard_link)
ex.close()
"""


def test_a_local_dask_cluster_does_not_fight_over_the_default_http_port():
    res = subprocess.run([sys.executable, "-c", DASK_PORT], cwd=REPO, env=_env(), capture_output=True, text=True,
                         timeout=240)
    assert res.returncode == 0 and "link http://127.0.0.1:" in res.stdout, res.stderr[-2000:]
    assert ":8787/" not in res.stdout and "already in use" not in res.stderr, res.stderr[-2000:]


def _sigint_default() -> None:
    """In the child before exec: SIGINT as a terminal user's Ctrl-C finds it. A test suite run
    as a background job (``make test &``) has SIGINT ignored, the child would inherit that,
    and Python then installs no KeyboardInterrupt handler (the run would finish as if never
    interrupted)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT])
def test_interrupt_cancels_cleanly(tmp_path, sig):
    pipe = _pipeline(tmp_path, sleep_s=0.5)
    proc = subprocess.Popen(_argv(tmp_path, pipe, "out", "cache"), cwd=REPO, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=_sigint_default)
    steps = tmp_path / "cache" / "steps"
    deadline = time.monotonic() + 60
    while not any(steps.rglob("*.json")) and time.monotonic() < deadline:  # interrupt mid-run, not before or after
        time.sleep(0.05)
    time.sleep(0.3)
    assert proc.poll() is None, "the run ended before it could be interrupted"
    os.killpg(proc.pid, sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    done = cli(tmp_path, pipe, "out", "cache")
    assert done.returncode == 0, done.stderr


def test_a_run_waits_for_another_runs_export_into_the_same_folder(tmp_path):
    """While another run holds the --out folder's lock (exporting), a run computes its steps,
    then waits, says so, and exports only once the lock is free: never interleaved."""
    from runner.export import out_lock

    pipe = _pipeline(tmp_path)
    out = tmp_path / "out"
    with out_lock(out):
        proc = subprocess.Popen(_argv(tmp_path, pipe, "out", "cache"), cwd=REPO, env=_env(), stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
        seen = []
        for line in proc.stderr:  # its log, until it says it waits
            seen.append(line)
            if "another run is exporting into it; waiting" in line:
                break
        assert any("waiting" in ln for ln in seen), "".join(seen[-20:])
        assert proc.poll() is None and not (out / "run.json").exists() and not (out / "alpha").exists()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert (out / "run.json").exists() and (out / "alpha" / "mesh").is_dir()
