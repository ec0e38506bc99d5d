"""MCAP recordings with ROS 2 and Foxglove schemas: round trip and refusals."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from stages.seq.camera import Camera
from stages.seq.errors import SequenceError
from stages.seq.ingest import IngestParams, run
from stages.seq.mcap_io import ROS_IMAGE, ROS_IMAGE_MSGDEF, read_mcap, write_mcap

CAM = Camera(width=64, height=48, fx=58.4, fy=58.0, cx=31.5, cy=24.2)


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    d = [rng.integers(500, 4500, (CAM.height, CAM.width)).astype(np.uint16) for _ in range(n)]
    for f in d:
        f[rng.random(f.shape) < 0.3] = 0
    return d


@pytest.mark.parametrize("schema", ["ros2", "foxglove"])
@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_round_trip(tmp_path, schema, encoding):
    frames = _frames()
    path = write_mcap(tmp_path / "take1.mcap", frames, CAM, fps=15.0, schema=schema, encoding=encoding)
    out = run(IngestParams(subject="crane", kind="turntable"), source=path)
    got = [d["depth_mm"] for d in out["depth"]]
    assert len(got) == 4 and all(np.array_equal(a, b) for a, b in zip(got, frames))
    meta = out["meta"]
    assert meta["camera"] == CAM.to_json()
    assert (meta["name"], meta["subject"], meta["kind"], meta["n_frames"]) == ("take1", "crane", "turntable", 4)
    assert meta["fps"] == pytest.approx(15.0, rel=1e-6)
    assert out["markers"] is None and out["gt"] is None and out["gt_params"] is None


def test_no_camera_info(tmp_path):
    path = tmp_path / "nocal.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s = w.register_msgdef(ROS_IMAGE, ROS_IMAGE_MSGDEF)
        w.write_message("/depth", s, {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "c"},
                                      "height": 2, "width": 2, "encoding": "16UC1", "is_bigendian": 0,
                                      "step": 4, "data": bytes(8)}, log_time=0)
        w.finish()
    with pytest.raises(SequenceError, match=r"nocal\.mcap: found 0 camera calibration topics"):
        read_mcap(path)


def test_wrong_topic_named(tmp_path):
    path = write_mcap(tmp_path / "r.mcap", _frames(1), CAM, schema="foxglove")
    with pytest.raises(SequenceError, match=r"r\.mcap: no image topic '/rgb'"):
        read_mcap(path, topic="/rgb")


def test_not_an_mcap(tmp_path):
    path = tmp_path / "junk.mcap"
    path.write_bytes(b"definitely not mcap")
    with pytest.raises(SequenceError, match=r"junk\.mcap: not a readable MCAP recording"):
        read_mcap(path)


def test_missing_file(tmp_path):
    with pytest.raises(SequenceError, match=r"gone\.mcap: cannot open"):
        read_mcap(tmp_path / "gone.mcap")
