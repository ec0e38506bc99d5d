"""MCAP recordings with ROS 2 and Foxglove schemas: round trip and refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from stages.seq.camera import Camera
from stages.seq.errors import SequenceError
from stages.seq.ingest import IngestParams, run
from stages.seq.mcap_io import ROS_IMAGE, ROS_IMAGE_MSGDEF, ROS_INFO, ROS_INFO_MSGDEF, read_mcap, write_mcap

CAM = Camera(width=64, height=48, fx=58.4, fy=58.0, cx=31.5, cy=24.2)


def _frames(n: int = 4) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    d = [rng.integers(500, 4500, (CAM.height, CAM.width)).astype(np.uint16) for _ in range(n)]
    for f in d:
        f[rng.random(f.shape) < 0.3] = 0
    return d


@pytest.mark.parametrize("schema", ["ros2", "foxglove", "foxglove_json"])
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


def _ros_image(t_ns: int, frame: np.ndarray | None, encoding: str = "16UC1", stamp_ns: int | None = None) -> dict:
    """A sensor_msgs/Image message dict (``frame`` None: a 2x2 rgb8 image); header stamp
    ``stamp_ns`` (default: the log time)."""
    s = t_ns if stamp_ns is None else stamp_ns
    header = {"stamp": {"sec": s // 10**9, "nanosec": s % 10**9}, "frame_id": "c"}
    if frame is None:
        return {"header": header, "height": 2, "width": 2, "encoding": encoding, "is_bigendian": 0, "step": 6,
                "data": bytes(12)}
    return {"header": header, "height": frame.shape[0], "width": frame.shape[1], "encoding": encoding,
            "is_bigendian": 0, "step": 2 * frame.shape[1], "data": frame.astype("<u2").tobytes()}


def _ros_info() -> dict:
    k = [CAM.fx, 0.0, CAM.cx, 0.0, CAM.fy, CAM.cy, 0.0, 0.0, 1.0]
    return {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "c"}, "height": CAM.height,
            "width": CAM.width, "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": k, "r": [1.0, 0, 0, 0, 1, 0, 0, 0, 1],
            "p": k[:3] + [0.0] + k[3:6] + [0.0] + k[6:] + [0.0], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}


def _write_ros(path, images: list[tuple[int, dict]], compression: CompressionType = CompressionType.ZSTD):
    """A ROS 2 recording: one CameraInfo, then ``images`` [(log time ns, Image dict)]."""
    with open(path, "wb") as f:
        w = Ros2Writer(f, compression=compression)
        s_img, s_info = w.register_msgdef(ROS_IMAGE, ROS_IMAGE_MSGDEF), w.register_msgdef(ROS_INFO, ROS_INFO_MSGDEF)
        w.write_message("/info", s_info, _ros_info(), log_time=0)
        for t, msg in images:
            w.write_message("/depth", s_img, msg, log_time=t)
        w.finish()
    return path


def test_other_channels_are_not_decoded(tmp_path):
    """A JSON diagnostics channel (no decoder for it) and an rgb8 colour topic beside the depth
    topic: the depth frames are read, the rest skipped."""
    frames = _frames(3)
    path = tmp_path / "diag.mcap"
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        s_img, s_info = w.register_msgdef(ROS_IMAGE, ROS_IMAGE_MSGDEF), w.register_msgdef(ROS_INFO, ROS_INFO_MSGDEF)
        w.write_message("/info", s_info, _ros_info(), log_time=0)
        # another encoding on the same file (through the ROS writer's own mcap writer)
        sid = w._writer.register_schema("diag", "jsonschema", b"{}")
        cid = w._writer.register_channel("/diagnostics", "json", sid)
        for i, d in enumerate(frames):
            t = (i + 1) * 10**8
            w._writer.add_message(cid, t, json.dumps({"ok": True}).encode(), t)
            w.write_message("/color", s_img, _ros_image(t, None, "rgb8"), log_time=t)
            w.write_message("/depth", s_img, _ros_image(t, d), log_time=t)
        w.finish()
    rec = read_mcap(path)
    assert len(rec.depth_mm) == 3 and all(np.array_equal(a, b) for a, b in zip(rec.depth_mm, frames))


def test_a_damaged_chunk_is_refused_not_read(tmp_path):
    """Bytes flipped inside a frame's payload (an uncompressed chunk, so no decompressor can
    notice): the chunk's CRC refuses the file instead of handing on other depth."""
    frames = _frames(3)
    path = _write_ros(tmp_path / "bad.mcap", [((i + 1) * 10**8, _ros_image((i + 1) * 10**8, d))
                                             for i, d in enumerate(frames)], compression=CompressionType.NONE)
    data = bytearray(path.read_bytes())
    at = bytes(data).find(frames[1].astype("<u2").tobytes()[:64])
    assert at > 0
    data[at + 10:at + 20] = bytes(b ^ 0xFF for b in data[at + 10:at + 20])
    path.write_bytes(bytes(data))
    with pytest.raises(SequenceError, match=r"bad\.mcap: damaged: its contents do not match their CRC"):
        read_mcap(path)


def test_frames_in_capture_order_and_fps_from_the_stamps(tmp_path):
    """Log times swapped for two frames (a recorder's queue), and all log times 0: the frames
    come in their header stamps' order, the frame rate from the stamps (15 fps)."""
    frames = _frames(4)
    stamps = [10**9 + i * (10**9 // 15) for i in range(4)]
    swapped = _write_ros(tmp_path / "swap.mcap", [(stamps[i], _ros_image(stamps[i], frames[j], stamp_ns=stamps[j]))
                                                  for i, j in enumerate([0, 2, 1, 3])])
    rec = read_mcap(swapped)
    assert all(np.array_equal(a, b) for a, b in zip(rec.depth_mm, frames))
    assert rec.stamps_ns.tolist() == stamps
    zero = _write_ros(tmp_path / "zero.mcap", [(0, _ros_image(0, d, stamp_ns=s)) for d, s in zip(frames, stamps)])
    assert read_mcap(zero).fps() == pytest.approx(15.0, rel=1e-6)
    # no stamps at all (0): the log times, in the order written
    plain = _write_ros(tmp_path / "plain.mcap", [(s, _ros_image(s, d, stamp_ns=0)) for d, s in zip(frames, stamps)])
    assert read_mcap(plain).stamps_ns.tolist() == stamps


@pytest.mark.parametrize("encoding", ["rgb8", "16UC3"])
def test_a_colour_only_recording_names_the_encoding(tmp_path, encoding):
    path = _write_ros(tmp_path / "rgb.mcap", [(1, _ros_image(1, None, encoding))])
    with pytest.raises(SequenceError, match=rf"rgb\.mcap: holds no depth images: its image topics have encodings "
                                            rf"\{{'/depth': '{encoding}'\}}, expected one of"):
        read_mcap(path)


def test_no_images_at_all(tmp_path):
    path = _write_ros(tmp_path / "calib.mcap", [])
    with pytest.raises(SequenceError, match=r"calib\.mcap: holds no depth images \(no sensor_msgs/msg/Image"):
        read_mcap(path)
