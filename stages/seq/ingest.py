"""The ``ingest`` stage: a sequence directory or an MCAP recording into the pipeline's ports.

The directory layout and every refusal follow ``../shared/specs/sequence-format.md``:
each bad input raises :class:`SequenceError` naming the file and what is wrong, so one
bad sequence fails alone. Depth is converted from ``depth_scale`` units to millimetres
and the mask (when present) is applied.
"""

from __future__ import annotations

import json
import logging
import math
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import trimesh

from runner.types import Mesh, Output, StageDef
from stages.seq.camera import KEYS as CAMERA_KEYS, Camera
from stages.seq.errors import SequenceError
from stages.body.names import SMPL_JOINTS as SMPL_JOINT_NAMES
from stages.seq.mcap_io import read_mcap
from stages.seq.writer import KINDS

log = logging.getLogger(__name__)

REQUIRED = ("camera", "depth_scale", "fps", "subject")
KNOWN = REQUIRED + ("kind",)
_FRAME = re.compile(r"^\d{6}$")


@dataclass(frozen=True)
class SequenceData:
    """A sequence as read from disk.

    Attributes
    ----------
    name : the directory's base name (or the recording's file stem)
    meta : {"name", "subject", "kind", "fps", "n_frames", "camera", "depth_scale"}
    depth_mm : T frames of (H, W) uint16 millimetres, 0 = none, mask applied
    markers : markers.json content or None
    gt : T ground-truth meshes (camera frame, metres) or None
    """

    name: str
    meta: dict
    depth_mm: list
    markers: dict | None
    gt: list | None


def _read_json(path: Path) -> object:
    if not path.is_file():
        raise SequenceError(path, "missing file")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise SequenceError(path, f"unreadable: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise SequenceError(path, f"does not parse as JSON: {e}") from None


def _finite_number(val: object) -> bool:
    """A JSON number (not a bool, not a string) that is finite (json reads NaN and Infinity)."""
    return not isinstance(val, bool) and isinstance(val, (int, float)) and math.isfinite(val)


def read_sequence_json(path: Path) -> tuple[dict, Camera]:
    """Parse and check sequence.json; returns (the checked dict, its camera)."""
    doc = _read_json(path)
    if not isinstance(doc, dict):
        raise SequenceError(path, f"must hold a JSON object, got {type(doc).__name__}")
    missing = [k for k in REQUIRED if k not in doc]
    if missing:
        raise SequenceError(path, f"lacks required key(s) {missing}")
    unknown = sorted(set(doc) - set(KNOWN))
    if unknown:
        log.warning("%s: ignoring unknown key(s) %s", path, unknown)
    cam = doc["camera"]
    if not isinstance(cam, dict):
        raise SequenceError(path, f"'camera' must be an object, got {cam!r}")
    missing = [k for k in CAMERA_KEYS if k not in cam]
    if missing:
        raise SequenceError(path, f"'camera' lacks key(s) {missing}")
    for key in CAMERA_KEYS:  # JSON types as the contract has them: no "365.0", no 512.9, no NaN
        val = cam[key]
        if key in ("width", "height"):
            if isinstance(val, bool) or not isinstance(val, int) or val <= 0:
                raise SequenceError(path, f"'camera.{key}' must be a positive whole number of pixels, got {val!r}")
        elif not _finite_number(val):
            raise SequenceError(path, f"'camera.{key}' must be a finite number, got {val!r}")
    try:
        camera = Camera(**{k: cam[k] for k in CAMERA_KEYS})
    except (TypeError, ValueError) as e:
        raise SequenceError(path, f"bad 'camera' {cam}: {e}") from None
    for key in ("depth_scale", "fps"):
        val = doc[key]
        if not _finite_number(val) or not val > 0:
            raise SequenceError(path, f"'{key}' must be a positive finite number, got {val!r}")
    if not isinstance(doc["subject"], str) or not doc["subject"]:
        raise SequenceError(path, f"'subject' must be a non-empty string, got {doc['subject']!r}")
    kind = doc.get("kind", "motion")
    if kind not in KINDS:
        raise SequenceError(path, f"'kind' must be one of {KINDS}, got {kind!r}")
    return {"subject": doc["subject"], "kind": kind, "fps": float(doc["fps"]),
            "depth_scale": float(doc["depth_scale"])}, camera


def _numbered(folder: Path, ext: str) -> list[Path]:
    """The frame files of a folder, checked to be numbered 000000.. without gaps."""
    if not folder.is_dir():
        raise SequenceError(folder, "missing folder")
    # hidden entries (macOS "._000001.png" resource forks, editors' files) are not frames; the
    # runner's input digest leaves them out too (runner.hashing.tree_digest)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ext and not p.name.startswith("."))
    if not files:
        raise SequenceError(folder, f"holds no {ext} frames")
    bad = [p.name for p in files if not _FRAME.match(p.stem)]
    if bad:
        raise SequenceError(folder / bad[0], f"is not named as a frame number (000000{ext}, 000001{ext}, ...)")
    numbers = [int(p.stem) for p in files]
    for expect, (n, p) in enumerate(zip(numbers, files)):
        if n != expect:
            where = f"frames must start at 000000{ext}" if expect == 0 else f"a gap in the frame numbers after {expect - 1:06d}{ext}"
            raise SequenceError(folder / f"{expect:06d}{ext}", f"missing: {where} (next present is {p.name})")
    return files


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(data: bytes) -> str | None:
    """What is wrong with a PNG file's structure (its chunks' lengths, and its critical
    chunks' CRCs, up to IEND), or None. Checked before decoding, so that a truncated or damaged file gets this one
    message, not libpng's own line on stderr as well."""
    if not data.startswith(_PNG_SIGNATURE):
        return "not a PNG (no PNG signature)"
    at = len(_PNG_SIGNATURE)
    while True:
        if at + 8 > len(data):
            return "truncated (ends before its IEND chunk)"
        length, kind = struct.unpack(">I4s", data[at:at + 8])
        end = at + 8 + length + 4
        if end > len(data):
            return f"truncated (its {kind.decode('latin-1')!r} chunk runs past the end of the file)"
        crc = struct.unpack(">I", data[end - 4:end])[0]
        # a critical chunk (IHDR, PLTE, IDAT, IEND: upper-case first letter) must be intact; an
        # ancillary one (text, time, colour profile) with a bad CRC is skipped, as libpng does
        if kind[:1].isupper() and zlib.crc32(data[at + 4:end - 4]) != crc:
            return f"damaged (its {kind.decode('latin-1')!r} chunk's CRC does not match)"
        if kind == b"IEND":
            return None
        at = end


def read_png(path: Path, camera: Camera, dtype: type, what: str) -> np.ndarray:
    """Read one single-channel PNG of ``dtype`` and the camera's size, or refuse it."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SequenceError(path, f"unreadable ({e.strerror or e})") from None
    problem = _png_problem(data)
    if problem is not None:
        raise SequenceError(path, f"unreadable PNG: {problem}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SequenceError(path, "unreadable (missing or not a PNG)")
    bits = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}.get(img.dtype, img.dtype.itemsize * 8)
    want = np.dtype(dtype).itemsize * 8
    if img.ndim != 2:
        raise SequenceError(path, f"has {img.shape[2]} channels, expected a single-channel {want}-bit {what} PNG")
    if img.dtype != dtype:
        raise SequenceError(path, f"is {bits}-bit, expected a {want}-bit {what} PNG")
    if img.shape != (camera.height, camera.width):
        raise SequenceError(path, f"is {img.shape[1]}x{img.shape[0]}, sequence.json camera says "
                            f"{camera.width}x{camera.height}")
    return img


def to_millimetres(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) uint16 raw depth in ``depth_scale`` units per metre -> (H, W) uint16 mm."""
    if depth_scale == 1000.0:
        return np.asarray(raw, np.uint16).copy()
    mm = np.rint(np.asarray(raw, np.float64) * (1000.0 / depth_scale))
    return np.where(mm <= 65535, mm, 0).astype(np.uint16)


def read_markers(path: Path) -> dict:
    """Parse and check markers.json (SMPL joint names, 3-vectors in metres)."""
    doc = _read_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("joints"), dict):
        raise SequenceError(path, "must be an object with a 'joints' object")
    unknown = sorted(set(doc["joints"]) - set(SMPL_JOINT_NAMES))
    if unknown:
        raise SequenceError(path, f"unknown joint name(s) {unknown}; expected SMPL joint names")
    joints = {}
    for name, p in doc["joints"].items():
        if not isinstance(p, list) or len(p) != 3 or not all(_finite_number(x) for x in p):
            raise SequenceError(path, f"joint {name!r} must be [x, y, z] in metres (finite numbers), got {p!r}")
        joints[name] = [float(x) for x in p]

    frame = doc.get("frame", 0)
    if frame != 0:
        raise SequenceError(path, f"'frame' must be 0 (markers are for frame 0), got {frame!r}")
    return {"frame": 0, "joints": joints}


def read_ply(path: Path) -> Mesh:
    """Read a ground-truth PLY (vertex order kept) as a Mesh."""
    try:
        tm = trimesh.load(str(path), file_type="ply", process=False)
    except Exception as e:  # trimesh raises several types for a damaged PLY
        raise SequenceError(path, f"unreadable PLY ({type(e).__name__}: {e})") from None
    if isinstance(tm, trimesh.PointCloud) and len(tm.vertices):  # trimesh's reading of a PLY without faces
        raise SequenceError(path, "PLY holds vertices but no faces: gt/ must hold surfaces (triangle meshes)")
    v = np.asarray(getattr(tm, "vertices", np.zeros((0, 3))), np.float64)
    if not isinstance(tm, trimesh.Trimesh) or v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise SequenceError(path, f"PLY holds no vertices (shape {v.shape})")
    if not np.isfinite(v).all():
        raise SequenceError(path, "PLY has non-finite vertex coordinates")
    return Mesh(vertices=v, faces=np.asarray(tm.faces, np.int32).reshape(-1, 3))


def read_sequence_dir(directory: str | Path) -> SequenceData:
    """Read and check a sequence directory (``../shared/specs/sequence-format.md``)."""
    root = Path(directory)
    if root.is_file():
        raise SequenceError(root, "is a file, not a sequence directory (nor a .mcap recording)")
    if not root.is_dir():
        raise SequenceError(root, "not a sequence directory (missing)")
    meta, camera = read_sequence_json(root / "sequence.json")
    depth_files = _numbered(root / "depth", ".png")
    mask_files = None
    if (root / "mask").exists():
        mask_files = _numbered(root / "mask", ".png")
        if len(mask_files) != len(depth_files):
            first = min(len(mask_files), len(depth_files))
            raise SequenceError(root / "mask" / f"{first:06d}.png",
                                f"mask/ has {len(mask_files)} frames, depth/ has {len(depth_files)}")
    depth = []
    for i, p in enumerate(depth_files):
        d = to_millimetres(read_png(p, camera, np.uint16, "depth"), meta["depth_scale"])
        if mask_files is not None:
            m = read_png(mask_files[i], camera, np.uint8, "mask")
            if not m.any():
                raise SequenceError(mask_files[i], "marks nothing (all zero): no subject in this frame")
            d = np.where(m > 0, d, 0).astype(np.uint16)
        depth.append(d)
    markers = read_markers(root / "markers.json") if (root / "markers.json").exists() else None
    gt = None
    if (root / "gt").exists():
        gt_files = _numbered(root / "gt", ".ply")
        if len(gt_files) != len(depth_files):
            raise SequenceError(root / "gt", f"has {len(gt_files)} frames, depth/ has {len(depth_files)}")
        gt = [read_ply(p) for p in gt_files]
    meta = {"name": root.name, **meta, "n_frames": len(depth), "camera": camera.to_json()}
    return SequenceData(name=root.name, meta=meta, depth_mm=depth, markers=markers, gt=gt)


@dataclass(frozen=True)
class IngestParams:
    """For MCAP recordings only (a directory's sequence.json says all of this itself).

    subject : who is in the recording (required for MCAP)
    kind : "motion" or "turntable"
    topic, camera_topic : depth image and calibration topics; empty = the only one
    fps : frame rate; 0 = from the message times
    """

    subject: str = ""
    kind: str = "motion"
    topic: str = ""
    camera_topic: str = ""
    fps: float = 0.0


def read_source(source: str | Path, params: IngestParams = IngestParams()) -> SequenceData:
    """Read a sequence directory or a .mcap recording."""
    path = Path(source)
    if path.suffix.lower() != ".mcap":
        return read_sequence_dir(path)
    if not params.subject:
        raise SequenceError(path, "an MCAP recording needs the 'subject' parameter: add --set source.subject=NAME "
                            "(and --set source.kind=turntable for a turntable) or set source.params in pipeline.yaml")
    if params.kind not in KINDS:
        raise SequenceError(path, f"parameter 'kind' must be one of {KINDS}, got {params.kind!r}")
    rec = read_mcap(path, params.topic, params.camera_topic)
    if not rec.depth_mm:
        raise SequenceError(path, "holds no depth images")
    fps = params.fps if params.fps > 0 else rec.fps()
    meta = {"name": path.stem, "subject": params.subject, "kind": params.kind, "fps": float(fps),
            "depth_scale": 1000.0, "n_frames": len(rec.depth_mm), "camera": rec.camera.to_json()}
    return SequenceData(name=path.stem, meta=meta, depth_mm=rec.depth_mm, markers=None, gt=None)


def run(params: IngestParams, *, source) -> dict:
    """Runner entry point: ``source`` is the path of a sequence directory or .mcap file."""
    seq = read_source(source, params)
    return {
        "depth": [{"depth_mm": d} for d in seq.depth_mm],
        "meta": seq.meta,
        "markers": seq.markers,
        "gt": seq.gt,
        "gt_params": None,
    }


OUTPUTS = {
    "depth": Output("arrays", fanout=True),
    "meta": Output("json"),
    "markers": Output("json", optional=True),
    "gt": Output("mesh", fanout=True, optional=True),
    "gt_params": Output("arrays", optional=True),
}

STAGE = StageDef(
    name="ingest", fn=run, scope="sequence", inputs=("source",), outputs=OUTPUTS, params=IngestParams,
    libraries=("numpy", "opencv-python-headless", "trimesh", "mcap", "mcap-ros2-support", "mcap-protobuf-support"),
    doc="Read a sequence directory or MCAP recording (specs/sequence-format.md) into depth/meta/markers/gt.",
)
