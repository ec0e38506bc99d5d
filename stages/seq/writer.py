"""Write a depth sequence as a sequence directory (``../shared/specs/sequence-format.md``).

The directory is assembled under a temporary sibling name and renamed into place, so
a crash never leaves a directory that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import trimesh

from runner.types import Mesh
from stages.seq.camera import Camera

FRAME_NAME = "{:06d}"
KINDS = ("motion", "turntable")


def write_depth_png(path: Path, depth: np.ndarray) -> None:
    """Write (H, W) uint16 depth (raw units) as a 16-bit single-channel PNG."""
    d = np.asarray(depth)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise ValueError(f"depth must be (H, W) uint16, got {d.shape} {d.dtype}")
    if not cv2.imwrite(str(path), d):
        raise OSError(f"{path}: could not write PNG")


def write_ply(path: Path, mesh: Mesh) -> None:
    """Write a Mesh (metres, camera frame) as binary PLY, vertex order kept."""
    tm = trimesh.Trimesh(np.asarray(mesh.vertices, np.float64), mesh.faces, process=False)
    Path(path).write_bytes(tm.export(file_type="ply", encoding="binary"))


def sequence_json(camera: Camera, fps: float, subject: str, kind: str, depth_scale: float = 1000.0) -> dict:
    """The sequence.json content for these settings (checked)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    if not subject:
        raise ValueError("subject must be a non-empty string")
    return {"camera": camera.to_json(), "depth_scale": float(depth_scale), "fps": float(fps),
            "subject": str(subject), "kind": kind}


def write_sequence(
    directory: str | os.PathLike,
    depth: Sequence[np.ndarray],
    camera: Camera,
    *,
    fps: float,
    subject: str,
    kind: str = "motion",
    depth_scale: float = 1000.0,
    masks: Sequence[np.ndarray] | None = None,
    markers: dict | None = None,
    gt: Sequence[Mesh] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a sequence directory; its base name is the sequence name.

    Parameters
    ----------
    directory : the sequence directory to create
    depth : T frames of (H, W) uint16 raw depth (``depth_scale`` units per metre)
    camera : intrinsics; every frame must be camera.height x camera.width
    fps, subject, kind, depth_scale : as sequence.json defines them
    masks : optional T frames of (H, W) uint8, non-zero = subject
    markers : optional markers.json content
    gt : optional T ground-truth meshes, camera frame, metres
    overwrite : replace an existing directory

    Returns
    -------
    The directory written.
    """
    out = Path(directory)
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: already exists (pass overwrite=True to replace it)")
    meta = sequence_json(camera, fps, subject, kind, depth_scale)
    if len(depth) == 0:
        raise ValueError("a sequence needs at least one depth frame, got 0")
    shape = (camera.height, camera.width)
    for name, frames in (("masks", masks), ("gt", gt)):
        if frames is not None and len(frames) != len(depth):
            raise ValueError(f"{name} has {len(frames)} frames, depth has {len(depth)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        (tmp / "depth").mkdir()
        for i, d in enumerate(depth):
            if np.shape(d) != shape:
                raise ValueError(f"depth frame {i} is {np.shape(d)}, camera says {shape}")
            write_depth_png(tmp / "depth" / f"{FRAME_NAME.format(i)}.png", d)
        if masks is not None:
            (tmp / "mask").mkdir()
            for i, m in enumerate(masks):
                m8 = np.asarray(m).astype(np.uint8)
                if m8.shape != shape:
                    raise ValueError(f"mask frame {i} is {m8.shape}, camera says {shape}")
                cv2.imwrite(str(tmp / "mask" / f"{FRAME_NAME.format(i)}.png"), m8)
        if gt is not None:
            (tmp / "gt").mkdir()
            for i, mesh in enumerate(gt):
                write_ply(tmp / "gt" / f"{FRAME_NAME.format(i)}.ply", mesh)
        if markers is not None:
            (tmp / "markers.json").write_text(json.dumps(markers, indent=1))
        (tmp / "sequence.json").write_text(json.dumps(meta, indent=1))
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
