"""Sequence directories: writer -> ingest round trip, and every bad-input case of the spec."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from runner.types import Mesh
from stages.seq.camera import Camera
from stages.seq.errors import SequenceError
from stages.seq.ingest import IngestParams, read_sequence_dir, run
from stages.seq.writer import write_sequence

CAM = Camera(width=40, height=30, fx=36.5, fy=36.5, cx=20.0, cy=15.0)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 4500, (CAM.height, CAM.width)).astype(np.uint16) for _ in range(n)]


def _seq(tmp_path: Path, n: int = 3, **kw) -> Path:
    return write_sequence(tmp_path / "seqA", _frames(n), CAM, fps=30.0, subject="crane", **kw)


def _refused(path: Path, *fragments: str) -> SequenceError:
    with pytest.raises(SequenceError) as e:
        read_sequence_dir(path)
    for frag in fragments:
        assert frag in str(e.value), str(e.value)
    return e.value


def test_round_trip_depth_intrinsics_markers_gt(tmp_path):
    rng = np.random.default_rng(1)
    gt = [Mesh(rng.normal(size=(8, 3)), np.array([[0, 1, 2], [2, 3, 4]], np.int32)) for _ in range(3)]
    markers = {"frame": 0, "joints": {"pelvis": [0.01, 0.12, 2.51], "head": [0.0, -0.55, 2.49]}}
    path = _seq(tmp_path, markers=markers, gt=gt)
    out = run(IngestParams(), source=path)
    assert [d["depth_mm"].tolist() for d in out["depth"]] == [d.tolist() for d in _frames(3)]
    assert out["meta"]["camera"] == CAM.to_json()
    assert out["meta"] | {} == {"name": "seqA", "subject": "crane", "kind": "motion", "fps": 30.0,
                                "depth_scale": 1000.0, "n_frames": 3, "camera": CAM.to_json()}
    assert out["markers"] == markers
    np.testing.assert_allclose(out["gt"][2].vertices, gt[2].vertices)
    np.testing.assert_array_equal(out["gt"][2].faces, gt[2].faces)
    assert out["gt_params"] is None


def test_depth_scale_converts_to_millimetres(tmp_path):
    raw = [np.full((CAM.height, CAM.width), 12500, np.uint16)]  # 2.5 m at 5000 units/m (TUM)
    path = write_sequence(tmp_path / "tum", raw, CAM, fps=30.0, subject="s", depth_scale=5000.0)
    assert np.all(read_sequence_dir(path).depth_mm[0] == 2500)


def test_mask_is_applied(tmp_path):
    mask = np.zeros((CAM.height, CAM.width), np.uint8)
    mask[5:10, 5:10] = 255
    path = _seq(tmp_path, n=2, masks=[mask, mask])
    d = read_sequence_dir(path).depth_mm[1]
    assert np.all(d[mask == 0] == 0) and np.array_equal(d[mask > 0], _frames(2)[1][mask > 0])


def test_unknown_sequence_json_key_is_ignored(tmp_path):
    path = _seq(tmp_path)
    doc = json.loads((path / "sequence.json").read_text()) | {"recorded_by": "someone"}
    (path / "sequence.json").write_text(json.dumps(doc))
    assert read_sequence_dir(path).meta["subject"] == "crane"


def test_missing_directory(tmp_path):
    _refused(tmp_path / "nope", "nope", "missing")


def test_a_file_is_not_a_sequence_directory(tmp_path):
    path = _seq(tmp_path)
    _refused(path / "sequence.json", "sequence.json: is a file, not a sequence directory")


def test_missing_sequence_json(tmp_path):
    path = _seq(tmp_path)
    (path / "sequence.json").unlink()
    _refused(path, "sequence.json: missing file")


def test_sequence_json_does_not_parse(tmp_path):
    path = _seq(tmp_path)
    (path / "sequence.json").write_text('{"camera": {"width": 512,')
    _refused(path, "sequence.json: does not parse as JSON")


def test_sequence_json_lacks_key(tmp_path):
    path = _seq(tmp_path)
    doc = json.loads((path / "sequence.json").read_text())
    del doc["fps"]
    (path / "sequence.json").write_text(json.dumps(doc))
    _refused(path, "sequence.json: lacks required key(s) ['fps']")


def test_camera_lacks_key(tmp_path):
    path = _seq(tmp_path)
    doc = json.loads((path / "sequence.json").read_text())
    del doc["camera"]["cy"]
    (path / "sequence.json").write_text(json.dumps(doc))
    _refused(path, "sequence.json: 'camera' lacks key(s) ['cy']")


def test_bad_kind(tmp_path):
    path = _seq(tmp_path)
    doc = json.loads((path / "sequence.json").read_text()) | {"kind": "dance"}
    (path / "sequence.json").write_text(json.dumps(doc))
    _refused(path, "sequence.json: 'kind' must be one of", "'dance'")


def test_missing_depth_folder(tmp_path):
    path = _seq(tmp_path)
    for p in (path / "depth").iterdir():
        p.unlink()
    (path / "depth").rmdir()
    _refused(path, "depth: missing folder")


def test_gap_in_frame_numbers(tmp_path):
    path = _seq(tmp_path, n=4)
    (path / "depth" / "000002.png").unlink()
    _refused(path, "depth/000002.png: missing: a gap in the frame numbers after 000001.png", "000003.png")


def test_frames_not_starting_at_zero(tmp_path):
    path = _seq(tmp_path, n=2)
    (path / "depth" / "000000.png").unlink()
    _refused(path, "depth/000000.png: missing: frames must start at 000000.png")


def test_unreadable_png(tmp_path):
    path = _seq(tmp_path)
    (path / "depth" / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    _refused(path, "depth/000001.png: unreadable")


def test_png_wrong_size(tmp_path):
    path = _seq(tmp_path)
    cv2.imwrite(str(path / "depth" / "000001.png"), np.zeros((CAM.height, CAM.width + 2), np.uint16))
    _refused(path, "depth/000001.png: is 42x30, sequence.json camera says 40x30")


def test_png_wrong_bit_depth(tmp_path):
    path = _seq(tmp_path)
    cv2.imwrite(str(path / "depth" / "000000.png"), np.zeros((CAM.height, CAM.width), np.uint8))
    _refused(path, "depth/000000.png: is 8-bit, expected a 16-bit depth PNG")


def test_png_wrong_channel_depth(tmp_path):
    path = _seq(tmp_path)
    cv2.imwrite(str(path / "depth" / "000002.png"), np.zeros((CAM.height, CAM.width, 3), np.uint16))
    _refused(path, "depth/000002.png: has 3 channels, expected a single-channel 16-bit depth PNG")


def test_mask_marks_nothing(tmp_path):
    ones = np.ones((CAM.height, CAM.width), np.uint8)
    path = _seq(tmp_path, n=2, masks=[ones, np.zeros_like(ones)])
    _refused(path, "mask/000001.png: marks nothing")


def test_mask_wrong_bit_depth(tmp_path):
    ones = np.ones((CAM.height, CAM.width), np.uint8)
    path = _seq(tmp_path, n=2, masks=[ones, ones])
    cv2.imwrite(str(path / "mask" / "000000.png"), np.ones((CAM.height, CAM.width), np.uint16))
    _refused(path, "mask/000000.png: is 16-bit, expected a 8-bit mask PNG")


def test_mask_frame_count_differs(tmp_path):
    ones = np.ones((CAM.height, CAM.width), np.uint8)
    path = _seq(tmp_path, n=2, masks=[ones, ones])
    (path / "mask" / "000001.png").unlink()
    _refused(path, "mask/000001.png: mask/ has 1 frames, depth/ has 2")


def test_markers_unknown_joint(tmp_path):
    path = _seq(tmp_path, markers={"frame": 0, "joints": {"pelvis": [0, 0, 2], "tail": [0, 0, 2]}})
    _refused(path, "markers.json: unknown joint name(s) ['tail']")


def test_unreadable_gt(tmp_path):
    gt = [Mesh(np.eye(3), np.array([[0, 1, 2]], np.int32)) for _ in range(3)]
    path = _seq(tmp_path, gt=gt)
    (path / "gt" / "000001.ply").write_bytes(b"ply\nformat nonsense\n")
    _refused(path, "gt/000001.ply: unreadable PLY")


def _edit_json(path: Path, **changes) -> None:
    """Rewrite a JSON file with top-level (or ``camera__key``) changes, NaN and Infinity
    written as Python's json writes them (as some tools do)."""
    doc = json.loads(path.read_text())
    for k, v in changes.items():
        if "__" in k:
            outer, inner = k.split("__")
            doc[outer][inner] = v
        else:
            doc[k] = v
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize("change, fragment", [
    ({"camera__cx": float("nan")}, "'camera.cx' must be a finite number, got nan"),
    ({"camera__fx": float("inf")}, "'camera.fx' must be a finite number, got inf"),
    ({"camera__fx": "36.5"}, "'camera.fx' must be a finite number, got '36.5'"),
    ({"camera__width": 40.5}, "'camera.width' must be a positive whole number of pixels, got 40.5"),
    ({"camera__height": True}, "'camera.height' must be a positive whole number of pixels, got True"),
    ({"depth_scale": float("inf")}, "'depth_scale' must be a positive finite number, got inf"),
    ({"fps": "30"}, "'fps' must be a positive finite number, got '30'"),
])
def test_sequence_json_values_of_the_wrong_type_or_not_finite(tmp_path, change, fragment):
    path = _seq(tmp_path)
    _edit_json(path / "sequence.json", **change)
    _refused(path, "sequence.json: " + fragment)


def test_markers_not_finite(tmp_path):
    path = _seq(tmp_path, markers={"frame": 0, "joints": {"pelvis": [0.0, 0.1, 2.5], "head": [0.0, -0.5, 2.5]}})
    doc = json.loads((path / "markers.json").read_text())
    doc["joints"]["head"][2] = float("nan")
    (path / "markers.json").write_text(json.dumps(doc))
    _refused(path, "markers.json: joint 'head' must be [x, y, z] in metres (finite numbers)")


def test_hidden_files_are_not_frames(tmp_path):
    """macOS leaves ``._000001.png`` beside each file it copies: not a frame, not an error."""
    path = _seq(tmp_path)
    (path / "depth" / "._000001.png").write_bytes(b"\x00\x05\x16\x07 resource fork")
    (path / "depth" / ".DS_Store").write_bytes(b"\x00")
    data = read_sequence_dir(path)
    assert len(data.depth_mm) == 3 and all(np.array_equal(a, b) for a, b in zip(data.depth_mm, _frames(3)))


def test_truncated_png_gets_one_message(tmp_path, capfd):
    path = _seq(tmp_path)
    png = path / "depth" / "000001.png"
    png.write_bytes(png.read_bytes()[: len(png.read_bytes()) // 2])
    _refused(path, "depth/000001.png: unreadable PNG: truncated")
    assert "libpng" not in capfd.readouterr().err  # not a second line from the decoder
    data = bytearray((path / "depth" / "000000.png").read_bytes())
    data[60] ^= 0xFF  # a byte of the first chunks: their CRC no longer holds
    (path / "depth" / "000000.png").write_bytes(bytes(data))
    _refused(path, "depth/000000.png: unreadable PNG: damaged")


def test_gt_point_cloud_is_refused_as_such(tmp_path):
    path = _seq(tmp_path, gt=[Mesh(np.random.default_rng(0).random((20, 3)), np.array([[0, 1, 2]], np.int32))] * 3)
    trimesh.PointCloud(np.random.default_rng(1).random((20, 3))).export(path / "gt" / "000001.ply")
    _refused(path, "gt/000001.ply: PLY holds vertices but no faces")


def test_mcap_needs_subject(tmp_path):
    with pytest.raises(SequenceError, match=r"rec\.mcap: an MCAP recording needs the 'subject' parameter"):
        run(IngestParams(), source=tmp_path / "rec.mcap")


KINECT_V1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "kinect_v1" / "skeltrack_depth.npz"


@pytest.mark.shared
@pytest.mark.skipif(not KINECT_V1.is_file(), reason="../shared/data/kinect_v1 is absent")
def test_real_kinect_v1_frames_ingest(tmp_path):
    with np.load(KINECT_V1, allow_pickle=False) as z:
        frames = z["depth_mm"]
    cam = Camera(width=640, height=480, fx=585.0, fy=585.0, cx=320.0, cy=240.0)
    path = write_sequence(tmp_path / "skeltrack", list(frames), cam, fps=30.0, subject="skeltrack")
    out = run(IngestParams(), source=path)
    assert len(out["depth"]) == len(frames) == 12
    for d, f in zip(out["depth"], frames):
        np.testing.assert_array_equal(d["depth_mm"], f)
    pts = cam.unproject(out["depth"][0]["depth_mm"] / 1000.0)[out["depth"][0]["depth_mm"] > 0]
    assert len(pts) > 5000 and 0.8 < np.median(pts[:, 2]) < 1.8  # a person about 1.2-1.4 m away
