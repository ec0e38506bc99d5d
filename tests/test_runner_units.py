"""Unit checks of the plan waves, the store's verification and locks, and progress."""

import os
import threading
import time

import numpy as np
import pytest
import yaml

from runner.codec import encode
from runner.plan import READY, SKIPPED, WAITING, FrameSlice, Plan
from runner.progress import Progress
from runner.spec import load_pipeline
from runner.store import Store, artifact_entry
from runner.types import Output, StageDef
from tests.toy_stages import PIPELINE, REGISTRY, SegmentParams, accum_seg, segment_of


@pytest.fixture
def plan(tmp_path):
    path = tmp_path / "pipeline.yaml"
    path.write_text(PIPELINE)
    p = load_pipeline(path, REGISTRY)
    return Plan(p, REGISTRY, p.sequences, FrameSlice(1, 3))


def test_frame_slice():
    assert FrameSlice().frames(5) == range(0, 5)
    assert FrameSlice(1, 3).frames(5) == range(1, 3)
    assert FrameSlice(4, None).frames(3) == range(3, 3)
    assert FrameSlice(None, 99).frames(3) == range(0, 3)


def test_plan_waves_and_selectors(plan):
    first = plan.initial()
    assert sorted((s.node, s.seq) for s in first) == [("const", None), ("source", "alpha"), ("source", "beta"),
                                                      ("source", "gamma")]
    assert all(s.status == READY for s in first)
    assert plan.late == {"subject_shape", "overall", "frame_mesh"}
    made = plan.expand_sequence("alpha", 4)
    by = {(s.node, s.frame): s for s in made}
    assert sorted(f for n, f in by if n == "double") == [1, 2]  # the slice 1:3
    src = plan.index[("source", "alpha", None, None)]
    assert by[("double", 1)].inputs == {"depth": ("elem", src, "depth", 1)}
    assert by[("accum", 1)].inputs["prev"] == ("none",)  # first frame of the slice
    assert by[("accum", 2)].inputs["prev"] == ("one", by[("accum", 1)].id, "state")
    total = by[("total", None)]
    assert total.inputs["states"] == ("list", [("one", by[("accum", f)].id, "state") for f in (1, 2)])
    assert total.status == WAITING and total.waiting == 3
    assert not plan.late_ready()
    # a failed source: its sequence gets no steps; gathering steps are made skipped
    plan.steps[plan.index[("source", "beta", None, None)]].status = "failed"
    assert plan.expand_sequence("beta", None) == []
    plan.expand_sequence("gamma", 2)
    for s in plan.steps:
        if s.node in ("source", "total") and s.status != "failed":
            s.status = "done"
    assert plan.late_ready()
    late = plan.expand_late({"source.meta.subject": {"alpha": "ann", "gamma": "bob"}})
    overall = next(s for s in late if s.node == "overall")
    assert overall.status == SKIPPED and "beta" in overall.reason
    shapes = {s.group: s for s in late if s.node == "subject_shape"}
    assert set(shapes) == {"ann", "bob"}
    assert list(shapes["ann"].inputs["summaries"][1]) == ["alpha"]


def test_a_member_already_failed_when_its_group_is_wired_is_left_out(tmp_path):
    """``members: succeeded`` where the member's failure is known before the gathering step
    exists (``Plan._wire``, not the scheduler's propagation): the step is made without the
    member, waits on the others alone, and names what it left out; with the default (all
    members) it is made skipped."""
    def late_steps(members: str) -> dict:
        doc = yaml.safe_load(PIPELINE)
        for node in ("subject_shape", "overall"):
            doc["stages"][node]["members"] = members
        path = tmp_path / f"{members}.yaml"
        path.write_text(yaml.safe_dump(doc))
        p = load_pipeline(path, REGISTRY)
        plan = Plan(p, REGISTRY, p.sequences, FrameSlice())
        plan.initial()
        for seq, n in (("alpha", 4), ("beta", 3), ("gamma", 5)):
            plan.expand_sequence(seq, n)
        for s in plan.steps:
            if s.node == "total" and s.seq == "beta":
                s.status = "failed"
            elif s.status in (READY, WAITING):
                s.status = "done"
        assert plan.late_ready()
        late = plan.expand_late({"source.meta.subject": {"alpha": "ann", "beta": "ann", "gamma": "bob"}})
        return plan, {(s.node, s.group): s for s in late}

    plan, by = late_steps("all")
    assert by[("subject_shape", "ann")].status == SKIPPED and "beta" in by[("subject_shape", "ann")].reason
    assert by[("subject_shape", "bob")].status == READY
    plan, by = late_steps("succeeded")
    ann, overall = by[("subject_shape", "ann")], by[("overall", None)]
    assert ann.status == READY and list(ann.inputs["summaries"][1]) == ["alpha"]
    assert list(ann.dropped) == ["beta"] and "beta left out of subject_shape" in ann.dropped["beta"]
    beta_total = plan.index[("total", "beta", None, None)]
    assert beta_total not in ann.deps and ann.id not in plan.steps[beta_total].dependents
    # the global step leaves beta out of its gathered summaries and waits on both groups' shapes
    assert overall.status == WAITING and sorted(overall.inputs["summaries"][1]) == ["alpha", "gamma"]
    assert overall.waiting == 2 and list(overall.dropped) == ["beta"]
    assert plan.members_of("subject_shape", "ann") == ["alpha"]


def test_a_chain_in_segments_waits_on_no_other_segment(tmp_path):
    """A chain stage with segments (StageDef.segment): at a segment's first frame the
    ``@prev`` wire is None and the step does not depend on the segment before; a segment
    on a stage that is not a chain is refused."""
    doc = yaml.safe_load(PIPELINE)
    doc["stages"]["seg"] = {"stage": "accum_seg", "params": {"segment": 2},
                            "inputs": {"x": "double.x", "prev": "seg.state@prev"}}
    path = tmp_path / "pipeline.yaml"
    path.write_text(yaml.safe_dump(doc))
    p = load_pipeline(path, REGISTRY)
    plan = Plan(p, REGISTRY, p.sequences, FrameSlice())
    plan.initial()
    by = {(s.node, s.frame): s for s in plan.expand_sequence("gamma", 5)}
    assert plan.segment_frames("seg") == 2 and plan.segment_frames("accum") == 0
    assert [by[("seg", f)].inputs["prev"] == ("none",) for f in range(5)] == [True, False, True, False, True]
    assert by[("seg", 1)].id not in by[("seg", 2)].deps and by[("seg", 2)].id in by[("seg", 3)].deps
    with pytest.raises(ValueError, match="only a chain stage has segments"):
        StageDef(name="bad", fn=accum_seg, scope="frame", inputs=("x", "prev"), params=SegmentParams,
                 outputs={"state": Output("arrays")}, segment=segment_of)


def test_store_verification_deletes_corrupt_objects(tmp_path):
    store = Store(tmp_path)
    out = Output("arrays")
    path, digest = encode(out, {"a": np.arange(3)}, store.objects)
    art = artifact_entry(path, digest, ".mcap")
    assert store.verify_artifact(art) and store.verify_artifact(art, full=True)
    st = path.stat()
    data = bytearray(path.read_bytes())
    data[5] ^= 1
    path.write_bytes(bytes(data))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert store.verify_artifact(art)  # the stat shortcut trusts equal (size, mtime)
    assert not store.verify_artifact(art, full=True) and not path.exists()
    record = {"key": "k" * 32, "outputs": {"a": art}}
    store.write_record(record)
    assert store.read_record("k" * 32) == record and store.complete("k" * 32) is None
    assert store.read_record("z" * 32) is None


def test_lock_excludes_and_gc_removes_only_free_locks(tmp_path):
    store = Store(tmp_path)
    events = []

    def hold():
        with store.lock("a" * 32):
            events.append("held")
            time.sleep(0.3)
            events.append("released")

    t = threading.Thread(target=hold)
    t.start()
    while not events:
        time.sleep(0.01)
    assert not store.try_remove_lock(store.lock_path("a" * 32))  # held (another open file description)
    with store.lock("a" * 32):
        events.append("second")
    t.join()
    assert events == ["held", "released", "second"]
    assert not store.lock_path("a" * 32).exists()  # the holder removes its lock file
    stale = store.lock_path("b" * 32)
    stale.parent.mkdir(parents=True, exist_ok=True)
    stale.write_text("")  # as a killed holder leaves it
    assert store.try_remove_lock(stale) and not stale.exists()


def test_progress_counts_and_table(plan):
    steps = plan.initial()
    prog = Progress(live=False)
    prog.new(steps)
    for s in steps:
        s.status = "done"
        prog.change(s)
    assert prog.counts[("alpha", "source")]["done"] == 1
    table = prog._table()
    assert table.row_count == 4 and [c.header for c in table.columns] == ["sequence", "const", "source"]


def _npz_ref(store: Store, arrays: dict) -> list:
    store.objects.mkdir(parents=True, exist_ok=True)
    path, digest = encode(Output("npz"), arrays, store.objects)
    return ["a", "npz", ".npz", digest]


def test_decoded_cache_serves_a_large_input_to_later_batches_read_only(tmp_path, monkeypatch):
    """A large npz input is read and decoded once per worker process, not once per batch (a
    chain's steps come one per batch); each use gets its own dict of read-only arrays; a
    small input is decoded each time, as before."""
    from runner import worker

    store = Store(tmp_path / "cache")
    rng = np.random.default_rng(0)
    big = _npz_ref(store, {"w": rng.standard_normal((600, 1000))})  # 4.8 MB
    small = _npz_ref(store, {"w": rng.standard_normal((10, 10))})
    calls = []
    real = worker.decode
    monkeypatch.setattr(worker, "decode", lambda *a, **k: calls.append(a[1].name) or real(*a, **k))
    cache = worker.DecodedCache(max_bytes=64 << 20, min_bytes=1 << 20)
    first = worker._resolve(big, store, {}, cache)
    second = worker._resolve(big, store, {}, cache)  # a later batch: a memo of its own
    assert len(calls) == 1 and cache.hits == 1
    assert first is not second and first["w"] is second["w"]
    with pytest.raises(ValueError, match="read-only"):
        second["w"][0, 0] = 1.0
    second["extra"] = np.zeros(1)  # a stage's own dict: the next use does not see it
    assert "extra" not in worker._resolve(big, store, {}, cache)
    worker._resolve(small, store, {}, cache)
    worker._resolve(small, store, {}, cache)
    assert len(calls) == 3  # the small one twice
    assert worker._resolve(small, store, {}, cache)["w"].flags.writeable


def test_decoded_cache_drops_the_least_recently_used_beyond_its_budget():
    from runner.worker import DecodedCache

    cache = DecodedCache(max_bytes=3 * 800, min_bytes=0)
    for name in "abc":
        cache.put(name, {"x": np.zeros(100)})  # 800 bytes each
    assert cache.get("a") is not None  # a is now the most recently used
    cache.put("d", {"x": np.zeros(100)})
    assert cache.get("b") is None and cache.get("a") is not None and cache.get("d") is not None
    cache.put("huge", {"x": np.zeros(1000)})  # over the whole budget: not kept, nothing dropped
    assert cache.get("huge") is None and cache.get("c") is not None


def test_progress_logs_a_heartbeat_while_a_long_step_runs(caplog):
    """Not on a terminal, a progress line comes every heartbeat_s even when no step finishes."""
    import time as _time

    from runner.progress import Progress

    with caplog.at_level("INFO", logger="runner"):
        with Progress(live=False, heartbeat_s=0.05):
            _time.sleep(0.3)
    assert caplog.text.count("progress: 0 of 0 steps resolved") >= 3
