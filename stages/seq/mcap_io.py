"""Depth recordings in MCAP: ROS 2 and Foxglove schemas, read and written by their libraries.

Read: ``sensor_msgs/msg/Image`` (16UC1 millimetres, 32FC1 metres) with
``sensor_msgs/msg/CameraInfo`` through mcap-ros2-support, or ``foxglove.RawImage`` with
``foxglove.CameraCalibration`` through mcap-protobuf-support (or in Foxglove's JSON
encoding, decoded here: the standard library's json and base64). Written the same way (for
tests, and for users converting their own data). Problems raise
:class:`stages.seq.errors.SequenceError` naming the file.
"""

from __future__ import annotations

import base64
import json
import os
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Sequence

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.stream_reader import CRCValidationError
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.writer import Writer as ProtobufWriter
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from stages.seq.camera import Camera
from stages.seq.errors import SequenceError

ROS_IMAGE, ROS_INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo"
FOX_IMAGE, FOX_INFO = "foxglove.RawImage", "foxglove.CameraCalibration"
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

_HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
ROS_IMAGE_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string encoding
uint8 is_bigendian
uint32 step
uint8[] data
""" + _HEADER
ROS_INFO_MSGDEF = """std_msgs/Header header
uint32 height
uint32 width
string distortion_model
float64[] d
float64[9] k
float64[9] r
float64[12] p
uint32 binning_x
uint32 binning_y
sensor_msgs/RegionOfInterest roi
""" + _HEADER + """================================================================================
MSG: sensor_msgs/RegionOfInterest
uint32 x_offset
uint32 y_offset
uint32 height
uint32 width
bool do_rectify
"""


@dataclass(frozen=True)
class Recording:
    """Depth frames read from an MCAP file.

    Attributes
    ----------
    depth_mm : T frames of (H, W) uint16 millimetres, 0 = none
    camera : intrinsics from the calibration topic
    stamps_ns : (T,) int64, nanoseconds: the images' capture stamps (ROS ``header.stamp``,
        Foxglove ``timestamp``) when every image has one, else their log times
    """

    depth_mm: list
    camera: Camera
    stamps_ns: np.ndarray

    def fps(self) -> float:
        """Frame rate from the median time between frames (30 when there is one frame)."""
        if len(self.stamps_ns) < 2:
            return 30.0
        dt = float(np.median(np.diff(np.sort(self.stamps_ns)))) * 1e-9
        return 1.0 / dt if dt > 0 else 30.0


class _FoxgloveJsonDecoderFactory(McapDecoderFactory):
    """``foxglove.RawImage`` and ``foxglove.CameraCalibration`` in Foxglove's JSON encoding
    (``jsonschema`` schemas, ``json`` messages, bytes fields in base64), decoded to objects
    with the protobuf messages' field names (``data`` as bytes); other JSON channels are
    not asked of it (:func:`read_mcap` decodes only the image and calibration channels)."""

    def decoder_for(self, message_encoding: str, schema):
        if message_encoding != "json" or schema is None or schema.name not in (FOX_IMAGE, FOX_INFO):
            return None

        def decode(data: bytes):
            doc = json.loads(data)
            if not isinstance(doc, dict):
                raise ValueError(f"a {schema.name} JSON message is not an object")
            if schema.name == FOX_IMAGE:
                doc["data"] = base64.b64decode(doc.get("data", ""), validate=True)
            stamp = doc.get("timestamp") or {}
            doc["timestamp"] = SimpleNamespace(seconds=int(stamp.get("sec", 0)), nanos=int(stamp.get("nsec", 0)))
            return SimpleNamespace(**doc)
        return decode


def _capture_ns(schema_name: str, msg) -> int:
    """An image message's capture stamp in nanoseconds (0 when it has none)."""
    if schema_name == ROS_IMAGE:
        return int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
    return int(msg.timestamp.seconds) * 10**9 + int(msg.timestamp.nanos)


def _image_to_mm(path: Path, idx: int, msg, little_endian: bool) -> np.ndarray:
    h, w, step, enc = int(msg.height), int(msg.width), int(msg.step), str(msg.encoding)
    if enc not in DEPTH_ENCODINGS:
        raise SequenceError(path, f"depth image {idx} has encoding {enc!r}, expected one of {DEPTH_ENCODINGS}")
    bpp = 4 if enc == "32FC1" else 2
    data = bytes(msg.data)
    if step < w * bpp or len(data) < step * h:
        raise SequenceError(path, f"depth image {idx}: {len(data)} bytes for {w}x{h} {enc} with step {step}")
    rows = np.frombuffer(data, np.uint8, count=step * h).reshape(h, step)[:, : w * bpp]
    order = "<" if little_endian else ">"
    if enc == "32FC1":
        z = rows.copy().view(f"{order}f4").reshape(h, w).astype(np.float64)
        mm = np.rint(np.where(np.isfinite(z) & (z > 0), z, 0.0) * 1000.0)
        return np.where(mm <= 65535, mm, 0).astype(np.uint16)
    return rows.copy().view(f"{order}u2").reshape(h, w).astype(np.uint16)


def read_mcap(path: str | os.PathLike, topic: str = "", camera_topic: str = "") -> Recording:
    """Read depth frames and intrinsics from an MCAP recording.

    Only the image and calibration channels are decoded (ROS 2 CDR, or Foxglove's schemas
    in protobuf or JSON); any other channel (diagnostics, transforms, in any encoding) is
    skipped, and so is an image topic whose first message is not a depth encoding (a colour
    stream). Chunk CRCs are checked: a damaged file is refused, never read as other depth.

    Parameters
    ----------
    path : the .mcap file
    topic : the depth image topic; empty = the only image topic carrying depth encodings
    camera_topic : the calibration topic; empty = the only one

    Returns
    -------
    Recording, frames in capture order (the images' own stamps when every image has one,
    else log-time order).
    """
    path = Path(path)
    try:
        stream = open(path, "rb")
    except OSError as e:
        raise SequenceError(path, f"cannot open: {e.strerror or e}") from None
    factories = [Ros2DecoderFactory(), ProtobufDecoderFactory(), _FoxgloveJsonDecoderFactory()]
    decoders: dict[int, object] = {}
    encodings: dict[str, str] = {}  # image topic -> its first message's encoding
    images: dict[str, list] = {}  # depth image topic -> [(schema name, log time, decoded)]
    infos: dict[str, list] = {}
    unreadable: dict[str, str] = {}  # topic -> what its channel holds, no decoder for it
    with stream:
        try:
            reader = make_reader(stream, validate_crcs=True)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                name = schema.name if schema is not None else ""
                is_image = name in (ROS_IMAGE, FOX_IMAGE)
                if not (is_image or name in (ROS_INFO, FOX_INFO)):
                    continue
                if is_image and encodings.get(channel.topic, DEPTH_ENCODINGS[0]) not in DEPTH_ENCODINGS:
                    continue  # a colour stream: its later messages are not decoded
                if channel.id not in decoders:
                    decoder = next((d for d in (f.decoder_for(channel.message_encoding, schema) for f in factories)
                                    if d is not None), None)
                    if decoder is None:  # said only if no other topic can stand in for it
                        unreadable[channel.topic] = f"{name} in message encoding {channel.message_encoding!r}"
                    decoders[channel.id] = decoder
                if decoders[channel.id] is None:
                    continue
                decoded = decoders[channel.id](message.data)
                if is_image:
                    encodings.setdefault(channel.topic, str(decoded.encoding))
                    images.setdefault(channel.topic, []).append((name, message.log_time, decoded))
                else:
                    infos.setdefault(channel.topic, []).append((name, decoded))
        except SequenceError:
            raise
        except CRCValidationError as e:
            raise SequenceError(path, f"damaged: its contents do not match their CRC ({e})") from None
        except Exception as e:  # the mcap readers raise many types for a damaged file
            raise SequenceError(path, f"not a readable MCAP recording ({type(e).__name__}: {e})") from None
    depth_topics = {t: m for t, m in images.items() if encodings[t] in DEPTH_ENCODINGS}
    cannot = (f"; cannot decode {unreadable} (readable: cdr, protobuf, and json for the Foxglove schemas)"
              if unreadable else "")
    if topic:
        if topic not in encodings:
            raise SequenceError(path, f"no image topic {topic!r}; image topics: {sorted(encodings)}{cannot}")
        if topic not in depth_topics:
            raise SequenceError(path, f"image topic {topic!r} has encoding {encodings[topic]!r}, expected one of "
                                f"{DEPTH_ENCODINGS}")
        msgs = depth_topics[topic]
    elif len(depth_topics) == 1:
        msgs = next(iter(depth_topics.values()))
    elif not encodings:
        raise SequenceError(path, f"holds no depth images (no {ROS_IMAGE} or {FOX_IMAGE} messages){cannot}")
    elif not depth_topics:
        raise SequenceError(path, f"holds no depth images: its image topics have encodings {encodings}, "
                            f"expected one of {DEPTH_ENCODINGS}{cannot}")
    else:
        raise SequenceError(
            path, f"found {len(depth_topics)} depth image topics {sorted(depth_topics)} "
            f"(of image topics {sorted(encodings)}); name one with the 'topic' parameter")
    if camera_topic:
        if camera_topic not in infos:
            raise SequenceError(path, f"no calibration topic {camera_topic!r}; calibration topics: {sorted(infos)}")
        info_msgs = infos[camera_topic]
    elif len(infos) == 1:
        info_msgs = next(iter(infos.values()))
    else:
        raise SequenceError(
            path, f"found {len(infos)} camera calibration topics {sorted(infos)} "
            f"(expected {ROS_INFO} or {FOX_INFO}); name one with the 'camera_topic' parameter{cannot}")
    kind, info = info_msgs[0]
    k = np.asarray(info.k if kind == ROS_INFO else info.K, np.float64)
    if k.size != 9 or k[0] <= 0 or k[4] <= 0:
        raise SequenceError(path, f"camera calibration has no usable K matrix: {k.tolist()}")
    try:
        camera = Camera(int(info.width), int(info.height), k[0], k[4], k[2], k[5])
    except ValueError as e:
        raise SequenceError(path, f"camera calibration: {e}") from None
    depth, logged, captured = [], [], []
    for i, (name, stamp, msg) in enumerate(msgs):
        little = name == FOX_IMAGE or not bool(msg.is_bigendian)
        d = _image_to_mm(path, i, msg, little)
        if d.shape != (camera.height, camera.width):
            raise SequenceError(path, f"depth image {i} is {d.shape[1]}x{d.shape[0]}, calibration says "
                                f"{camera.width}x{camera.height}")
        depth.append(d)
        logged.append(stamp)
        captured.append(_capture_ns(name, msg))
    # capture order: log times are when a message was written (a recorder's queue can swap
    # two frames), the image's own stamp is when it was taken; without one on every image,
    # the log times
    stamps = np.asarray(captured if all(c > 0 for c in captured) else logged, np.int64)
    order = np.argsort(stamps, kind="stable")
    return Recording(depth_mm=[depth[i] for i in order], camera=camera, stamps_ns=stamps[order])


def _k(camera: Camera) -> list[float]:
    return [camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0]


def _p(camera: Camera) -> list[float]:
    return [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]


def write_mcap(
    path: str | os.PathLike,
    depth_mm: Sequence[np.ndarray],
    camera: Camera,
    fps: float = 30.0,
    *,
    schema: str = "ros2",
    encoding: str = "16UC1",
    topic: str = "/camera/depth/image_raw",
    camera_topic: str = "/camera/depth/camera_info",
    frame_id: str = "depth_camera",
) -> Path:
    """Write depth frames as an MCAP recording.

    Parameters
    ----------
    path : the .mcap file to write
    depth_mm : T frames of (H, W) uint16 millimetres, 0 = none
    camera, fps : intrinsics (one calibration message) and frame rate (message times)
    schema : "ros2" (sensor_msgs Image + CameraInfo), "foxglove" (RawImage + CameraCalibration in
        protobuf) or "foxglove_json" (the same in Foxglove's JSON encoding, bytes in base64)
    encoding : "16UC1" (millimetres) or "32FC1" (metres, 0 = none)
    """
    if schema not in ("ros2", "foxglove", "foxglove_json"):
        raise ValueError(f"schema must be 'ros2', 'foxglove' or 'foxglove_json', got {schema!r}")
    if encoding not in ("16UC1", "32FC1"):
        raise ValueError(f"encoding must be '16UC1' or '32FC1', got {encoding!r}")
    path = Path(path)
    t0 = 1_700_000_000 * 10**9
    times = [t0 + int(round(i * 1e9 / fps)) for i in range(len(depth_mm))]

    def payload(d: np.ndarray) -> tuple[bytes, int]:
        d = np.asarray(d, np.uint16)
        if encoding == "16UC1":
            return d.astype("<u2").tobytes(), 2 * d.shape[1]
        return (d.astype("<f4") * np.float32(1e-3)).astype("<f4").tobytes(), 4 * d.shape[1]

    with open(path, "wb") as f:
        if schema == "ros2":
            w = Ros2Writer(f)
            s_img = w.register_msgdef(ROS_IMAGE, ROS_IMAGE_MSGDEF)
            s_info = w.register_msgdef(ROS_INFO, ROS_INFO_MSGDEF)
            header = {"stamp": {"sec": t0 // 10**9, "nanosec": 0}, "frame_id": frame_id}
            w.write_message(camera_topic, s_info, {
                "header": header, "height": camera.height, "width": camera.width,
                "distortion_model": "plumb_bob", "d": [0.0] * 5, "k": _k(camera),
                "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": _p(camera), "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                log_time=t0)
            for i, (d, t) in enumerate(zip(depth_mm, times)):
                data, step = payload(d)
                w.write_message(topic, s_img, {
                    "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": frame_id},
                    "height": camera.height, "width": camera.width, "encoding": encoding,
                    "is_bigendian": 0, "step": step, "data": data}, log_time=t, sequence=i)
            w.finish()
        elif schema == "foxglove_json":
            w = McapWriter(f)
            w.start(profile="", library="clothcap")
            channels = {}
            for name, t in ((FOX_INFO, camera_topic), (FOX_IMAGE, topic)):
                sid = w.register_schema(name, "jsonschema", json.dumps({"title": name, "type": "object"}).encode())
                channels[name] = w.register_channel(t, "json", sid)

            def stamp(t: int) -> dict:
                return {"sec": t // 10**9, "nsec": t % 10**9}
            info = {"timestamp": stamp(t0), "frame_id": frame_id, "width": camera.width, "height": camera.height,
                    "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": _k(camera),
                    "R": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "P": _p(camera)}
            w.add_message(channels[FOX_INFO], t0, json.dumps(info).encode(), t0)
            for i, (d, t) in enumerate(zip(depth_mm, times)):
                data, step = payload(d)
                msg = {"timestamp": stamp(t), "frame_id": frame_id, "width": camera.width, "height": camera.height,
                       "encoding": encoding, "step": step, "data": base64.b64encode(data).decode("ascii")}
                w.add_message(channels[FOX_IMAGE], t, json.dumps(msg).encode(), t, sequence=i)
            w.finish()
        else:
            w = ProtobufWriter(f)
            w.write_message(camera_topic, CameraCalibration(
                timestamp=Timestamp(seconds=t0 // 10**9), frame_id=frame_id, width=camera.width,
                height=camera.height, distortion_model="plumb_bob", D=[0.0] * 5, K=_k(camera),
                R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=_p(camera)), log_time=t0)
            for i, (d, t) in enumerate(zip(depth_mm, times)):
                data, step = payload(d)
                w.write_message(topic, RawImage(
                    timestamp=Timestamp(seconds=t // 10**9, nanos=t % 10**9), frame_id=frame_id,
                    width=camera.width, height=camera.height, encoding=encoding, step=step, data=data),
                    log_time=t, sequence=i)
            w.finish()
    return path
