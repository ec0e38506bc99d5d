"""track.mcap (issue 7): read back with the mcap reader and the protobuf decoder."""

import io
from collections import Counter

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from runner.types import Mesh
from stages.evaluate import foxglove

SMPL_PARENTS = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21])


def _inputs(rng, T=4, with_cmesh=True):
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], np.int32)
    body = [Mesh(rng.normal(size=(4, 3)) + [0, 0, 2], faces) for _ in range(T)]
    cmesh = [Mesh(rng.normal(size=(6, 3)) + [0, 0, 2], np.array([[0, 1, 2], [3, 4, 5]])) for _ in range(T)]
    cloud = [Mesh(rng.normal(size=(10 + t, 3)), np.zeros((0, 3))) for t in range(T)]
    state = [{"joints": rng.normal(size=(24, 3))} for _ in range(T)]
    kintree = np.stack([np.where(SMPL_PARENTS < 0, 4294967295, SMPL_PARENTS), np.arange(24)]).astype(np.int64)
    model = {"kintree_table": kintree}
    return dict(cloud=cloud, body=body, cmesh_posed=cmesh if with_cmesh else None, state=state,
                meta={"fps": 30.0}, model=model)


def _read(data):
    reader = make_reader(io.BytesIO(data), decoder_factories=[DecoderFactory()])
    return reader, list(reader.iter_decoded_messages())


def test_parents_from_kintree_maps_root_to_minus_one():
    kintree = np.stack([np.where(SMPL_PARENTS < 0, 4294967295, SMPL_PARENTS), np.arange(24)])
    np.testing.assert_array_equal(foxglove.parents_from_kintree(kintree), SMPL_PARENTS)


def test_track_mcap_topics_schemas_counts_and_decoding():
    rng = np.random.default_rng(0)
    T = 4
    inp = _inputs(rng, T)
    data = foxglove.run(foxglove.TrackMcapParams(), **inp)["mcap"]
    reader, msgs = _read(data)
    summary = reader.get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas == {"/tf": "foxglove.FrameTransforms", "/input/points": "foxglove.PointCloud",
                       "/body/mesh": "foxglove.SceneUpdate", "/cmesh/mesh": "foxglove.SceneUpdate",
                       "/body/skeleton": "foxglove.SceneUpdate"}
    assert all(s.encoding == "protobuf" for s in summary.schemas.values())
    counts = Counter(m.channel.topic for m in msgs)
    assert counts == {"/tf": 1, "/input/points": T, "/body/mesh": T, "/cmesh/mesh": T, "/body/skeleton": T}
    assert summary.statistics.message_count == 1 + 4 * T

    by_topic = {}
    for m in msgs:
        by_topic.setdefault(m.channel.topic, []).append(m)
    for i, m in enumerate(by_topic["/input/points"]):
        ns = round(i * 1e9 / 30.0)
        assert m.message.log_time == ns
        pc = m.decoded_message
        assert pc.frame_id == "camera" and pc.timestamp.seconds * 10**9 + pc.timestamp.nanos == ns
        pts = np.frombuffer(pc.data, "<f4").reshape(-1, 3)
        np.testing.assert_array_equal(pts, inp["cloud"][i].vertices.astype(np.float32))
        assert [f.name for f in pc.fields] == ["x", "y", "z"] and pc.point_stride == 12
        assert pc.pose.orientation.w == 1.0
    for i, m in enumerate(by_topic["/body/mesh"]):
        tri = m.decoded_message.entities[0].triangles[0]
        assert m.decoded_message.entities[0].id == "body" and tri.pose.orientation.w == 1.0
        v = np.array([[p.x, p.y, p.z] for p in tri.points])
        np.testing.assert_array_equal(v, inp["body"][i].vertices)
        np.testing.assert_array_equal(np.array(tri.indices).reshape(-1, 3), inp["body"][i].faces)
    for i, m in enumerate(by_topic["/body/skeleton"]):
        line = m.decoded_message.entities[0].lines[0]
        seg = np.array([[p.x, p.y, p.z] for p in line.points]).reshape(-1, 2, 3)
        assert len(seg) == 23
        j = inp["state"][i]["joints"]
        np.testing.assert_array_equal(seg[:, 0], j[SMPL_PARENTS[1:]])
        np.testing.assert_array_equal(seg[:, 1], j[1:])
    tf = by_topic["/tf"][0].decoded_message.transforms[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("world", "camera")
    # The quaternion maps camera y (down) to world -z and camera z (forward) to world y.
    q = np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z])
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 1, 0], atol=1e-12)


def test_track_mcap_is_deterministic_and_cmesh_optional():
    a = foxglove.run(foxglove.TrackMcapParams(), **_inputs(np.random.default_rng(1)))["mcap"]
    b = foxglove.run(foxglove.TrackMcapParams(), **_inputs(np.random.default_rng(1)))["mcap"]
    assert a == b
    c = foxglove.run(foxglove.TrackMcapParams(), **_inputs(np.random.default_rng(1), with_cmesh=False))["mcap"]
    _, msgs = _read(c)
    assert "/cmesh/mesh" not in {m.channel.topic for m in msgs}


def test_a_slice_is_on_the_inputs_timeline():
    """A --frames slice from frame 10: element i is at the input's time of frame 10 + i."""
    inp = _inputs(np.random.default_rng(0), 3)
    _, msgs = _read(foxglove.run(foxglove.TrackMcapParams(), **inp, first_frame=10)["mcap"])
    times = [m.message.log_time for m in msgs if m.channel.topic == "/input/points"]
    assert times == [round((10 + i) * 1e9 / 30.0) for i in range(3)]


def test_track_mcap_rejects_mismatched_lengths():
    inp = _inputs(np.random.default_rng(2))
    inp["state"] = inp["state"][:2]
    with pytest.raises(ValueError, match="joints has 2 frames"):
        foxglove.run(foxglove.TrackMcapParams(), **inp)
