"""End-to-end runs of toy pipelines in this process (workers are real processes)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from runner.cli import main
from runner.codec import decode
from runner.types import Output
from tests.toy_stages import PIPELINE, write_toy_sequence

REG = "tests.toy_stages:REGISTRY"


def run(tmp_path, text=PIPELINE, *extra, out="o", cache="c", reg=REG, command="run"):
    path = tmp_path / "pipeline.yaml"
    path.write_text(text)
    argv = [command, str(path), "--registry", reg, "--cache", str(tmp_path / cache), "--jobs", "2"]
    if command == "run":
        argv += ["--out", str(tmp_path / out)]
    code = main(argv + list(extra))
    summary = json.loads((tmp_path / out / "run.json").read_text()) if command == "run" and "--dry-run" not in extra else None
    return code, summary


def statuses(summary, stage=None):
    out = {}
    for s in summary["steps"]:
        if stage is None or s["stage"] == stage:
            out[s["status"]] = out.get(s["status"], 0) + 1
    return out


def edit(**stage_params):
    doc = yaml.safe_load(PIPELINE)
    for stage, params in stage_params.items():
        doc["stages"][stage].setdefault("params", {}).update(params)
    return yaml.safe_dump(doc)


def tree_bytes(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".runner" not in p.parts and p.name != "run.json"}


def objects_of(tmp_path, summary, stage, cache="c"):
    """Object files of a stage's records, one per step (output artifacts)."""
    paths = []
    for s in summary["steps"]:
        if s["stage"] == stage and s["key"]:
            rec = json.loads((tmp_path / cache / "steps" / s["key"][:2] / f"{s['key']}.json").read_text())
            for art in rec["outputs"].values():
                paths.append(tmp_path / cache / "objects" / f"{art['d']}{art['x']}")
    return paths


def test_second_run_executes_nothing_and_exports_are_identical(tmp_path):
    code, first = run(tmp_path)
    assert code == 0 and statuses(first) == {"done": 46}
    files = tree_bytes(tmp_path / "o")
    assert len([f for f in files if f.startswith("alpha/mesh/")]) == 4 and "ann/shape.ply" in files
    assert json.loads(files["report.json"]) == {"groups": ["ann", "bob"], "sequences": ["alpha", "beta", "gamma"]}
    assert json.loads(files["gamma/total.json"])["frames"] == 5
    code, second = run(tmp_path)
    assert code == 0 and statuses(second) == {"cached": 46}
    assert tree_bytes(tmp_path / "o") == files
    assert [s["key"] for s in second["steps"]] == [s["key"] for s in first["steps"]]


def test_rerun_after_a_kill_mid_export_leaves_no_temp_files(tmp_path):
    """A run killed after exporting, before writing the index: the next run finds the exports
    already linked to their objects (rename(2) of a link onto itself is a no-op), and the
    killed process's temp files; neither may stay in --out. A live process's temp is kept."""
    code, _ = run(tmp_path)
    assert code == 0
    out = tmp_path / "o"
    files = tree_bytes(out)
    (out / ".runner" / "exports.json").unlink()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out / "alpha" / "mesh" / f".tmp-{dead.pid}-0badf00d-000001.ply"
    stale.write_bytes(b"half")
    live = out / f".tmp-{os.getpid()}-0badf00d-report.json"
    live.write_bytes(b"writing")
    code, again = run(tmp_path)
    assert code == 0 and statuses(again) == {"cached": 46}
    left = sorted(p.relative_to(out).as_posix() for p in out.rglob(".tmp-*"))
    assert left == [live.name]
    live.unlink()
    assert tree_bytes(out) == files


def test_param_change_reruns_the_stage_and_its_dependents_only(tmp_path, capsys):
    run(tmp_path)
    capsys.readouterr()
    changed = edit(double={"scale": 3.0})
    assert run(tmp_path, changed, command="status")[0] == 0
    status = capsys.readouterr().out
    assert "params changed (scale: 2.0 -> 3.0)" in status
    # a stage whose own parameter changed too, downstream of one that will run: both said
    both = edit(double={"scale": 3.0}, frame_mesh={"offset": 1.0})
    assert run(tmp_path, both, command="status")[0] == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "frame_mesh" in ln and ln.startswith("alpha")]
    assert lines and "upstream double will run; params changed (offset: 0.0 -> 1.0)" in lines[0], lines
    assert "upstream double will run" in status  # accum's steps
    assert any(line.startswith("alpha") and "source" in line and "UP-TO-DATE" in line for line in status.splitlines())
    code, second = run(tmp_path, changed)
    assert code == 0
    for stage in ("source", "const"):
        assert statuses(second, stage) == {"cached": statuses(second, stage).get("cached", -1)}
    for stage in ("double", "accum", "total", "subject_shape", "overall", "frame_mesh"):
        assert set(statuses(second, stage)) == {"done"}, stage


def test_corrupted_artifacts_are_detected_and_recomputed(tmp_path):
    code, first = run(tmp_path)
    reference = tree_bytes(tmp_path / "o")
    xs = objects_of(tmp_path, first, "double")
    truncated, flipped = xs[0], xs[1]
    truncated.write_bytes(truncated.read_bytes()[:-7])
    data = bytearray(flipped.read_bytes())
    data[len(data) // 2] ^= 0xFF
    flipped.write_bytes(bytes(data))
    # a byte flip that keeps size and mtime: the stat shortcut trusts it, the reader does not
    hidden = objects_of(tmp_path, first, "accum")[0]
    st = hidden.stat()
    data = bytearray(hidden.read_bytes())
    data[-20] ^= 0x01
    hidden.write_bytes(bytes(data))
    os.utime(hidden, ns=(st.st_atime_ns, st.st_mtime_ns))
    code, second = run(tmp_path)
    assert code == 0
    assert statuses(second, "double") == {"done": 2, "cached": 10}
    assert tree_bytes(tmp_path / "o") == reference
    # the hidden corruption is found when the artifact is read: as an input or for export
    consumer = [s for s in first["steps"] if s["stage"] == "accum"][1]
    (tmp_path / "c" / "steps" / consumer["key"][:2] / f"{consumer['key']}.json").unlink()
    code, third = run(tmp_path)
    assert code == 0
    assert statuses(third, "accum") == {"done": 2, "cached": 10}
    assert tree_bytes(tmp_path / "o") == reference


def test_failure_skips_only_dependents_then_rerun_completes(tmp_path):
    code, summary = run(tmp_path, edit(double={"fail_frame": 1, "only_sequence": "alpha"}))
    assert code == 1
    failed = [s for s in summary["steps"] if s["status"] == "failed"]
    assert [(s["stage"], s["sequence"], s["frame"]) for s in failed] == [("double", "alpha", 1)]
    assert "RuntimeError: toy failure at frame 1" in failed[0]["error"]
    assert summary["failed_sequences"] == ["alpha", "beta"]  # beta shares alpha's group
    assert statuses(summary, "frame_mesh") == {"done": 5, "skipped": 7}  # gamma (group bob) finished
    out = tmp_path / "o"
    assert (out / "gamma" / "total.json").exists() and (out / "bob" / "shape.ply").exists()
    assert (out / "beta" / "total.json").exists() and not (out / "alpha" / "total.json").exists()
    assert not (out / "report.json").exists()
    log = (tmp_path / "c" / "failures" / f"{failed[0]['key']}.log").read_text()
    assert "Traceback" in log and "toy failure" in log
    assert not (tmp_path / "c" / "steps" / failed[0]["key"][:2] / f"{failed[0]['key']}.json").exists()
    code, again = run(tmp_path, edit(double={"fail_frame": 1, "only_sequence": "alpha"}))
    assert code == 1 and statuses(again, "double") == {"failed": 1, "cached": 11}


def test_stage_warnings_are_logged_under_the_step_and_kept_in_the_summary(tmp_path, caplog):
    caplog.set_level("WARNING", logger="runner")
    code, summary = run(tmp_path, edit(double={"warn_frame": 1, "only_sequence": "alpha"}))
    assert code == 0
    warned = [s for s in summary["steps"] if s.get("warnings")]
    assert [(s["stage"], s["sequence"], s["frame"], s["warnings"]) for s in warned] == [
        ("double", "alpha", 1, ["toy warning at frame 1"])]
    logged = [r.getMessage() for r in caplog.records if r.name == "runner" and r.levelname == "WARNING"]
    assert logged == ["double[alpha #1]: toy warning at frame 1"]
    rec = json.loads((tmp_path / "c" / "steps" / warned[0]["key"][:2] / f"{warned[0]['key']}.json").read_text())
    assert rec["warnings"] == ["toy warning at frame 1"]


def test_worker_crash_fails_only_its_step(tmp_path):
    code, summary = run(tmp_path, edit(double={"crash_frame": 2, "only_sequence": "gamma"}))
    assert code == 1
    failed = [s for s in summary["steps"] if s["status"] == "failed"]
    assert [(s["stage"], s["sequence"], s["frame"]) for s in failed] == [("double", "gamma", 2)]
    assert "worker process died" in failed[0]["error"]
    assert summary["failed_sequences"] == ["gamma"]
    st = statuses(summary, "double")  # a step finished by the dying pool's other worker is "cached"
    assert st.get("done", 0) + st.get("cached", 0) == 11 and st["failed"] == 1
    assert (tmp_path / "o" / "ann" / "shape.ply").exists()


def test_head_wire_gives_the_first_frames_at_the_first_frame_only(tmp_path):
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["head_sum"] = {"inputs": {"xs": "double.x@head:3", "depths": "source.depth@head:2"}}
    doc["exports"]["{sequence}/head/{frame:06d}.json"] = "head_sum.sums"
    text = yaml.safe_dump(doc)
    code, _ = run(tmp_path, text)
    assert code == 0
    out = tmp_path / "o"

    def sums(seq, frame):
        return json.loads((out / seq / "head" / f"{frame:06d}.json").read_text())

    def x_sum(seq, frame):  # double.x of that frame, as exported
        from runner.codec import decode
        from runner.types import Output
        return float(decode(Output("arrays"), out / seq / "x" / f"{frame:06d}.mcap")["x"].sum())

    first = sums("alpha", 0)
    assert first["n_x"] == 3 and first["n_depth"] == 2
    assert first["x"] == [x_sum("alpha", f) for f in range(3)]
    assert all(sums("alpha", f) == {"n_x": -1, "n_depth": -1, "x": []} for f in (1, 2, 3))
    # a slice: its own first frame looks ahead, as far as the slice reaches
    code, _ = run(tmp_path, text, "--frames", "1:3", out="o2")
    head = json.loads((tmp_path / "o2" / "alpha" / "head" / "000001.json").read_text())
    assert code == 0 and head["n_x"] == 2 and head["n_depth"] == 2
    assert head["x"] == [x_sum("alpha", f) for f in (1, 2)]
    assert json.loads((tmp_path / "o2" / "alpha" / "head" / "000002.json").read_text())["n_x"] == -1


def test_frames_slice_and_input_folders(tmp_path, capsys):
    seqs = [write_toy_sequence(tmp_path / "in" / n, 6, subj, seed)
            for n, subj, seed in (("s1", "ann", 1), ("s2", "bob", 2))]
    args = ["--input", str(seqs[0]), "--input", str(seqs[1]), "--frames", "2:4"]
    code, summary = run(tmp_path, PIPELINE, *args)
    assert code == 0
    out = tmp_path / "o"
    assert sorted(p.name for p in (out / "s1" / "mesh").iterdir()) == ["000002.ply", "000003.ply"]
    assert sorted(p.name for p in (out / "s2" / "depth").iterdir()) == ["000002.mcap", "000003.mcap"]
    assert json.loads((out / "s1" / "total.json").read_text())["frames"] == 2
    assert statuses(summary, "source") == {"done": 2}
    # editing an input folder reruns its source (content-hashed), not the other one
    np_path = seqs[1] / "frames.npy"
    write_toy_sequence(tmp_path / "in" / "s2", 6, "bob", 99)
    assert np_path.exists()
    assert run(tmp_path, PIPELINE, *args, command="status")[0] == 0
    assert "input changed (source from --input folder content)" in capsys.readouterr().out
    code, again = run(tmp_path, PIPELINE, *args)
    assert code == 0
    src = {s["sequence"]: s["status"] for s in again["steps"] if s["stage"] == "source"}
    assert src == {"s1": "cached", "s2": "done"}


def test_status_show_gc_and_dry_run(tmp_path, capsys):
    assert run(tmp_path, PIPELINE, "--dry-run")[0] == 0
    assert "never run" in capsys.readouterr().out and not (tmp_path / "o").exists()
    code, summary = run(tmp_path)
    capsys.readouterr()
    assert main(["show", str(tmp_path / "o" / "alpha" / "mesh" / "000001.ply")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["node"] == "frame_mesh" and shown["frame"] == 1 and shown["file_matches_artifact"] is True
    assert shown["record"]["stage"] == "frame_mesh" and shown["record"]["partition"]["sequence"] == "alpha"
    # a sequence step's fanout element (here the source's depth of frame 2): its own frame, too
    assert main(["show", str(tmp_path / "o" / "alpha" / "depth" / "000002.mcap")]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["node"] == "source" and shown["frame"] == 2
    assert "tests.toy_stages" in shown["record"]["modules"]
    orphan = tmp_path / "c" / "objects" / ("0" * 32 + ".mcap")
    orphan.write_bytes(b"orphan")
    stale_tmp = tmp_path / "c" / "objects" / ".tmp-1-abcd-x.mcap"
    stale_tmp.write_bytes(b"partial")
    assert main(["gc", "--cache", str(tmp_path / "c"), "--grace", "0"]) == 0
    assert "removed 1 objects" in capsys.readouterr().out
    assert not orphan.exists() and not stale_tmp.exists()
    locks = tmp_path / "c" / "locks"  # the lock files go, and the folders they were in
    assert not locks.exists() or not any(p.is_dir() for p in locks.iterdir())
    code, again = run(tmp_path)
    assert code == 0 and statuses(again) == {"cached": 46}


def test_finalizers_get_the_summary(tmp_path, capsys):
    code, summary = run(tmp_path, reg="tests.toy_stages:REGISTRY_FIN")
    assert code == 0
    assert json.loads((tmp_path / "o" / "finalized.json").read_text()) == {"done": 46}
    assert set(summary) == {"pipeline", "started", "finished", "sequences", "failed_sequences", "command", "code",
                            "inputs", "groups", "steps"}
    assert summary["command"][:4] == ["python", "-m", "runner", "run"] and "--registry" in summary["command"]
    assert summary["inputs"] == {"alpha": None, "beta": None, "gamma": None}  # generated, no --input
    assert summary["groups"] == {"source.meta.subject": {"alpha": "ann", "beta": "ann", "gamma": "bob"}}
    assert set(summary["steps"][0]) >= {"stage", "sequence", "frame", "status", "seconds", "error", "key"}
    capsys.readouterr()
    code, _ = run(tmp_path, reg="tests.toy_stages:REGISTRY_BADFIN")
    assert code == 1 and "toy finalizer failure" in capsys.readouterr().err
    assert json.loads((tmp_path / "o" / "finalized.json").read_text()) == {"cached": 46}


def test_frame_stage_reads_the_previous_frame_and_group_results_export_per_sequence(tmp_path):
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["frame_mesh"]["inputs"]["x"] = "double.x@prev"  # a frame (not chain) stage reading frame t-1
    doc["exports"]["{sequence}/shape.ply"] = "subject_shape.mesh"  # the group's mesh in each member's directory
    code, summary = run(tmp_path, yaml.safe_dump(doc))
    # alpha's and beta's frame-0 meshes have equal inputs (no previous frame, one group): one key, computed once
    assert code == 0 and statuses(summary) == {"done": 45, "cached": 1}
    files = tree_bytes(tmp_path / "o")
    for seq, group in (("alpha", "ann"), ("beta", "ann"), ("gamma", "bob")):
        assert files[f"{seq}/shape.ply"] == files[f"{group}/shape.ply"]
    assert files["alpha/shape.ply"] != files["gamma/shape.ply"]
    # frame 0 saw no previous frame (None); frame 1 saw frame 0's x, not its own
    base, _ = run(tmp_path, PIPELINE, out="o2", cache="c2")
    ref = tree_bytes(tmp_path / "o2")
    assert files["alpha/mesh/000000.ply"] != ref["alpha/mesh/000000.ply"]
    assert files["alpha/mesh/000001.ply"] == ref["alpha/mesh/000000.ply"]


def test_a_chain_in_segments_restarts_at_each_segment_both_ways(tmp_path):
    """``StageDef.segment``: a chain node whose stage has segments of 2 frames reads None
    through its ``@prev`` (``@next``) wire at each segment's first (last) frame, counted
    from the slice's first frame; segment 0 is one chain."""
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["seg_fwd"] = {"stage": "accum_seg", "params": {"segment": 2},
                                "inputs": {"x": "double.x", "prev": "seg_fwd.state@prev"}}
    doc["stages"]["seg_back"] = {"stage": "accum_seg", "params": {"segment": 2},
                                 "inputs": {"x": "double.x", "prev": "seg_back.state@next"}}
    doc["stages"]["seg_one"] = {"stage": "accum_seg", "inputs": {"x": "double.x", "prev": "seg_one.state@prev"}}
    for name in ("seg_fwd", "seg_back", "seg_one"):
        doc["stages"][f"{name}_ends"] = {"stage": "first_last", "inputs": {"states": f"{name}.state"}}
        doc["exports"][f"{{sequence}}/{name}.json"] = f"{name}_ends.summary"
    text = yaml.safe_dump(doc)
    code, _ = run(tmp_path, text)
    assert code == 0

    def counts(name, seq, out="o"):
        return json.loads((tmp_path / out / seq / f"{name}.json").read_text())["counts"]

    assert counts("seg_fwd", "gamma") == [0, 1, 0, 1, 0] and counts("seg_back", "gamma") == [1, 0, 1, 0, 0]
    assert counts("seg_fwd", "alpha") == [0, 1, 0, 1] and counts("seg_back", "alpha") == [1, 0, 1, 0]
    assert counts("seg_one", "gamma") == [0, 1, 2, 3, 4]
    code, _ = run(tmp_path, text, "--frames", "1:4", out="o2")
    assert code == 0 and counts("seg_fwd", "gamma", "o2") == [0, 1, 0] and counts("seg_back", "gamma", "o2") == [1, 0, 0]


def test_a_chain_reading_its_own_next_result_runs_backward_in_time(tmp_path):
    """``@next``: a second node of the ``accum`` stage wired to its own next frame's state
    starts at the slice's last frame (None there) and carries its sums back to frame 0;
    with ``--frames`` the last frame of the slice is the start. A rerun is cached."""
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["accum_back"] = {"stage": "accum", "inputs": {"x": "double.x", "prev": "accum_back.state@next"}}
    doc["stages"]["ends"] = {"stage": "first_last", "inputs": {"states": "accum_back.state"}}
    doc["stages"]["ends_fwd"] = {"stage": "first_last", "inputs": {"states": "accum.state"}}
    doc["exports"]["{sequence}/ends.json"] = "ends.summary"
    doc["exports"]["{sequence}/ends_fwd.json"] = "ends_fwd.summary"
    text = yaml.safe_dump(doc)
    code, first = run(tmp_path, text)
    assert code == 0 and set(statuses(first)) == {"done"}
    for seq, n in (("alpha", 4), ("beta", 3), ("gamma", 5)):
        back = json.loads((tmp_path / "o" / seq / "ends.json").read_text())
        fwd = json.loads((tmp_path / "o" / seq / "ends_fwd.json").read_text())
        assert back["counts"] == list(range(n))[::-1] and fwd["counts"] == list(range(n))
        assert back["first"] == pytest.approx(fwd["last"], rel=1e-12)  # both the sum over every frame
        assert back["last"] != pytest.approx(fwd["last"])  # the last frame's own value: the backward start
    code, again = run(tmp_path, text)
    assert code == 0 and set(statuses(again)) == {"cached"}
    code, sliced = run(tmp_path, text, "--frames", "0:2", out="o2")
    assert code == 0
    assert json.loads((tmp_path / "o2" / "alpha" / "ends.json").read_text())["counts"] == [1, 0]


def _index(out: Path) -> dict:
    return json.loads((out / ".runner" / "exports.json").read_text())


def test_a_shorter_slice_removes_the_longer_runs_frames_of_its_sequences_only(tmp_path):
    """--frames 0:2 into the folder of a full run: alpha's frames 2 and 3 (another
    trajectory's results) go, from the folder and the index; a file another run exported for
    a sequence not in this one stays, and so does a stale file someone changed since."""
    code, _ = run(tmp_path)
    assert code == 0
    out = tmp_path / "o"
    assert (out / "alpha" / "mesh" / "000003.ply").exists()
    # another run's sequence, exported into this folder before (as the runner indexes it)
    index = _index(out)
    other = out / "zeta" / "total.json"
    other.parent.mkdir()
    other.write_text("{}")
    st = other.stat()
    index["files"]["zeta/total.json"] = {**index["files"]["alpha/total.json"], "sequence": "zeta", "owner": "zeta",
                                         "stat": [st.st_size, st.st_mtime_ns]}
    (out / ".runner" / "exports.json").write_text(json.dumps(index))
    edited = out / "gamma" / "mesh" / "000004.ply"  # a user's change to a file the next run drops
    edited.write_bytes(edited.read_bytes() + b"\n")
    code, _ = run(tmp_path, PIPELINE, "--frames", "0:2")
    assert code == 0
    files = _index(out)["files"]
    for seq in ("alpha", "beta"):
        assert sorted(p.name for p in (out / seq / "mesh").iterdir()) == ["000000.ply", "000001.ply"]
        assert not [r for r in files if r.startswith(f"{seq}/mesh/") and r[-10:] not in ("000000.ply", "000001.ply")]
    assert sorted(p.name for p in (out / "gamma" / "mesh").iterdir()) == ["000000.ply", "000001.ply", "000004.ply"]
    assert edited.exists() and "gamma/mesh/000004.ply" not in files
    assert other.exists() and "zeta/total.json" in files
    assert _index(out)["complete"] is True
    # a sequence whose results all go (it failed this time): no empty folders are left
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["double"]["params"].update(fail_frame=0, only_sequence="alpha")
    code, _ = run(tmp_path, yaml.safe_dump(doc), "--frames", "0:2")
    assert code == 1 and not (out / "alpha" / "mesh").exists()  # every mesh needs the skipped group shape
    assert sorted(p.name for p in (out / "alpha" / "x").iterdir()) == ["000001.mcap"]  # frame 0 failed


def test_an_interrupted_export_leaves_no_summary_or_report_of_the_earlier_run(tmp_path, monkeypatch):
    """Interrupted after replacing some files of an earlier run's folder: no run.json and no
    finalizer output (they described the earlier run), and the index says incomplete; the
    next run completes the folder."""
    import runner.export as export

    fin = "tests.toy_stages:REGISTRY_FIN"
    code, _ = run(tmp_path, reg=fin)
    assert code == 0 and (tmp_path / "o" / "finalized.json").exists()
    placed = export._place
    calls = {"n": 0}

    def interrupted(src, dest):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        placed(src, dest)

    monkeypatch.setattr(export, "_place", interrupted)
    changed = edit(double={"scale": 3.0})
    path = tmp_path / "pipeline.yaml"
    path.write_text(changed)
    code = main(["run", str(path), "--registry", fin, "--cache", str(tmp_path / "c"), "--jobs", "2",
                 "--out", str(tmp_path / "o")])
    out = tmp_path / "o"
    assert code == 130 and calls["n"] == 3
    assert not (out / "run.json").exists() and not (out / "finalized.json").exists()
    assert _index(out)["complete"] is False
    monkeypatch.setattr(export, "_place", placed)
    code, summary = run(tmp_path, changed, reg=fin)
    assert code == 0 and _index(out)["complete"] is True and (out / "finalized.json").exists()
    assert statuses(summary) == {"cached": 46}


def test_an_export_changed_on_disk_is_written_again_even_with_its_size_and_time(tmp_path):
    """A byte flipped in exported files, their size and modification time kept (silent disk
    corruption): the next run into the folder does not pass them over as unchanged. The
    mesh is a hard link to its cache object, so that object is recomputed too."""
    code, _ = run(tmp_path)
    out = tmp_path / "o"
    reference = tree_bytes(out)
    for rel in ("alpha/mesh/000001.ply", "report.json"):
        p = out / rel
        st = p.stat()
        data = bytearray(p.read_bytes())
        data[len(data) // 2] ^= 0x01
        p.write_bytes(bytes(data))
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    code, again = run(tmp_path)
    assert code == 0
    assert tree_bytes(out) == reference


def test_copies_of_one_input_folder_are_two_sequences(tmp_path):
    """The same content under two folder names: two source steps computed, each keyed by its
    folder's name too (the reader names the sequence by it), not one taken from the other's
    cache entry."""
    seqs = [write_toy_sequence(tmp_path / "in" / n, 3, "ann", 1) for n in ("walk", "walk_copy")]
    code, summary = run(tmp_path, PIPELINE, "--input", str(seqs[0]), "--input", str(seqs[1]))
    assert code == 0
    src = {s["sequence"]: (s["status"], s["key"]) for s in summary["steps"] if s["stage"] == "source"}
    assert src["walk"][0] == src["walk_copy"][0] == "done" and src["walk"][1] != src["walk_copy"][1]


def test_a_sequence_stages_fanout_of_a_slice_is_the_slices_frames(tmp_path):
    """--frames 2:4: a sequence stage's fanout output made from the slice (two elements) is
    frames 2 and 3; a frame stage of frame 3 gets frame 3's element, and the export names
    each file by its own frame."""
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["centred"] = {"inputs": {"xs": "double.x"}}
    doc["stages"]["y_sum"] = {"inputs": {"y": "centred.y", "x": "double.x"}}
    doc["exports"]["{sequence}/y/{frame:06d}.mcap"] = "centred.y"
    doc["exports"]["{sequence}/check/{frame:06d}.json"] = "y_sum.check"
    code, _ = run(tmp_path, yaml.safe_dump(doc), "--frames", "2:4")
    assert code == 0
    out = tmp_path / "o" / "gamma"
    assert sorted(p.name for p in (out / "y").iterdir()) == ["000002.mcap", "000003.mcap"]
    for f in (2, 3):
        check = json.loads((out / "check" / f"{f:06d}.json").read_text())
        assert check["y_sum"] == check["x_sum"]
        x = decode(Output("arrays"), out / "x" / f"{f:06d}.mcap")
        y = decode(Output("arrays"), out / "y" / f"{f:06d}.mcap")
        assert float(y["sum"]) == float(x["x"].sum())


def test_a_gathering_step_can_go_on_without_a_member_that_failed(tmp_path, capsys):
    """beta fails at frame 1. With ``members: succeeded`` its group's step and the global step
    run over the members that succeeded, exactly as if beta were not in the run at all (same
    key, same result), a warning names what was left out, and alpha's results that need the
    group's are made; the run still exits 1. With the default (all members), they are
    skipped."""
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["double"]["params"].update(fail_frame=1, only_sequence="beta")
    code, summary = run(tmp_path, yaml.safe_dump(doc), out="all", cache="c_all")
    assert code == 1 and not (tmp_path / "all" / "alpha" / "mesh").exists()
    assert {s["status"] for s in summary["steps"] if s["stage"] == "subject_shape" and s["group"] == "ann"} == {"skipped"}
    for node in ("subject_shape", "overall"):
        doc["stages"][node]["members"] = "succeeded"
    capsys.readouterr()
    code, summary = run(tmp_path, yaml.safe_dump(doc))
    assert code == 1 and summary["failed_sequences"] == ["beta"]
    assert "beta left out of subject_shape[group ann]" in capsys.readouterr().err
    out = tmp_path / "o"
    assert sorted(p.name for p in (out / "alpha" / "mesh").iterdir()) == [f"{f:06d}.ply" for f in range(4)]
    assert json.loads((out / "report.json").read_text())["sequences"] == ["alpha", "gamma"]
    shape = [s for s in summary["steps"] if s["stage"] == "subject_shape" and s["group"] == "ann"][0]
    assert shape["status"] == "done" and any("beta left out" in w for w in shape["warnings"])
    assert shape["left_out"] == ["beta"]
    # the same as a run without beta
    alone = dict(doc, sequences=[s for s in doc["sequences"] if s["name"] != "beta"])
    code, without = run(tmp_path, yaml.safe_dump(alone), out="alone", cache="c_alone")
    assert code == 0
    assert [s["key"] for s in without["steps"] if s["stage"] == "subject_shape" and s["group"] == "ann"] == [shape["key"]]
    assert (tmp_path / "alone" / "ann" / "shape.ply").read_bytes() == (out / "ann" / "shape.ply").read_bytes()


def test_members_is_checked(tmp_path, capsys):
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["total"]["members"] = "succeeded"  # a sequence stage gathers nothing
    doc["stages"]["subject_shape"]["members"] = "some"
    code, _ = run(tmp_path, yaml.safe_dump(doc), command="status")
    err = capsys.readouterr().err
    assert code == 2
    assert "stages.total.members: only a group or global stage gathers members" in err
    assert "stages.subject_shape.members: expected one of ['all', 'succeeded'], got 'some'" in err


def test_a_folder_name_with_spaces_is_a_sequence_name(tmp_path):
    seq = write_toy_sequence(tmp_path / "in" / "take 2", 2, "ann", 1)
    code, summary = run(tmp_path, PIPELINE, "--input", str(seq))
    assert code == 0 and summary["sequences"] == ["take 2"]
    assert sorted(p.name for p in (tmp_path / "o" / "take 2" / "mesh").iterdir()) == ["000000.ply", "000001.ply"]


def test_a_slice_past_a_sequences_end_fails_that_sequence_with_a_message(tmp_path, capsys):
    """--frames 4:6: gamma (5 frames) runs its frame 4; alpha (4) and beta (3) have none of
    the slice and fail with one line that says so, instead of their later steps failing on
    empty lists."""
    code, summary = run(tmp_path, PIPELINE, "--frames", "4:6")
    err = capsys.readouterr().err
    assert code == 1 and sorted(summary["failed_sequences"]) == ["alpha", "beta"]
    assert "FAILED source[alpha]: --frames 4:6 selects none of its 4 frames" in err
    assert "FAILED source[beta]: --frames 4:6 selects none of its 3 frames" in err
    assert sum(1 for ln in err.splitlines() if ln.startswith("  FAILED")) == 2  # nothing else failed
    assert sorted(p.name for p in (tmp_path / "o" / "gamma" / "mesh").iterdir()) == ["000004.ply"]


def test_gc_prunes_the_records_of_variants_no_run_wants(tmp_path, capsys):
    """Run at scale 2, then 3: gc --prune-records removes the scale-2 steps' records (not the
    last computed of their partitions, not in the last run) and the objects only they kept;
    the scale-3 run stays whole in the cache, and the steps both runs share stay too."""
    code, first = run(tmp_path)
    changed = edit(double={"scale": 3.0})
    code, second = run(tmp_path, changed)
    assert code == 0
    redone = {s["key"] for s in second["steps"] if s["status"] == "done"}
    shared = {s["key"] for s in first["steps"]} & {s["key"] for s in second["steps"]}
    gone = {s["key"] for s in first["steps"]} - shared
    assert gone and shared and redone
    steps = tmp_path / "c" / "steps"
    capsys.readouterr()
    assert main(["gc", "--cache", str(tmp_path / "c"), "--grace", "0", "--prune-records", "--dry-run"]) == 0
    assert f"would remove {len(gone)} step records" in capsys.readouterr().out
    assert all((steps / k[:2] / f"{k}.json").exists() for k in gone)  # a dry run removes nothing
    assert main(["gc", "--cache", str(tmp_path / "c"), "--grace", "0", "--prune-records"]) == 0
    assert not any((steps / k[:2] / f"{k}.json").exists() for k in gone)
    assert all((steps / k[:2] / f"{k}.json").exists() for k in shared | redone)
    code, again = run(tmp_path, changed)
    assert code == 0 and statuses(again) == {"cached": 46}
    code, back = run(tmp_path)  # scale 2 again: its own steps are computed again, the shared ones are cached
    assert code == 0 and {s["key"] for s in back["steps"] if s["status"] == "done"} == gone
