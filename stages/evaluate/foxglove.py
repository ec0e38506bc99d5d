"""The ``track_mcap`` stage: ``track.mcap`` for Foxglove (``specs/outputs.md``).

One timeline, the input's: frame i at ``round(i * 1e9 / fps)`` ns (log time, publish time
and every message timestamp; a ``--frames`` slice keeps its frames' own times). Topics and schemas (protobuf, written by mcap-protobuf-support from
foxglove-schemas-protobuf):

==================  ======================  ==========================================
topic               schema                  per frame
==================  ======================  ==========================================
``/tf``             foxglove.FrameTransforms  once, at t = 0: ``world`` <- ``camera``
``/input/points``   foxglove.PointCloud     input point cloud, float32 x, y, z
``/body/mesh``      foxglove.SceneUpdate    entity ``body``: indexed triangle list
``/cmesh/mesh``     foxglove.SceneUpdate    entity ``cmesh`` (only with a consensus mesh)
``/body/skeleton``  foxglove.SceneUpdate    entity ``skeleton``: LINE_LIST joint->parent
==================  ======================  ==========================================

Everything is in frame ``camera`` (the input's camera frame, metres, OpenCV axes). The
static transform puts ``camera`` in a z-up ``world`` (x_w = x_c, y_w = z_c, z_w = -y_c) so
that Foxglove's 3D panel, with display frame ``world``, shows the subject upright.
The bytes depend only on the inputs (no wall-clock time is written).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap_protobuf.writer import Writer

from runner.types import Mesh, Output, StageDef

FRAME_ID = "camera"
TOPICS = {"tf": "/tf", "points": "/input/points", "body": "/body/mesh", "cmesh": "/cmesh/mesh",
          "skeleton": "/body/skeleton"}
# R_world_from_camera is a rotation of -90 degrees about x: (x, y, z)_c -> (x, z, -y)_w.
Q_WORLD_FROM_CAMERA = (-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5))  # (x, y, z, w)


@dataclass(frozen=True)
class TrackMcapParams:
    """Display colours, RGBA in [0, 1]; skeleton_px: line thickness in screen pixels."""

    body_rgba: tuple[float, float, float, float] = (0.55, 0.70, 0.95, 1.0)
    cmesh_rgba: tuple[float, float, float, float] = (0.95, 0.70, 0.45, 0.85)
    skeleton_rgba: tuple[float, float, float, float] = (0.90, 0.15, 0.15, 1.0)
    skeleton_px: float = 4.0


def frame_time_ns(i: int, fps: float) -> int:
    """Time of frame ``i`` on the timeline, nanoseconds: ``round(i * 1e9 / fps)``."""
    return int(round(i * 1e9 / fps))


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _color(rgba: Sequence[float]) -> Color:
    r, g, b, a = (float(x) for x in rgba)
    return Color(r=r, g=g, b=b, a=a)


def point_cloud(points: np.ndarray, ns: int) -> PointCloud:
    """foxglove.PointCloud of (P, 3) points (metres, camera frame), packed float32 x, y, z."""
    p = np.ascontiguousarray(np.asarray(points, dtype="<f4").reshape(-1, 3))
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32) for i, n in enumerate("xyz")]
    pc = PointCloud(timestamp=_stamp(ns), frame_id=FRAME_ID, point_stride=12, fields=fields, data=p.tobytes())
    pc.pose.orientation.w = 1.0  # identity: an unset quaternion would be (0, 0, 0, 0)
    return pc


def mesh_update(mesh: Mesh, entity_id: str, rgba: Sequence[float], ns: int) -> SceneUpdate:
    """foxglove.SceneUpdate replacing entity ``entity_id`` by the mesh as an indexed triangle list.

    Parameters
    ----------
    mesh : Mesh, (N, 3) vertices in metres, camera frame, (F, 3) faces
    entity_id : the entity's id (each update replaces the previous frame's)
    rgba : solid colour in [0, 1]
    ns : timestamp, nanoseconds on the timeline
    """
    tri = TriangleListPrimitive(color=_color(rgba))
    tri.pose.orientation.w = 1.0
    pts = tri.points
    for x, y, z in np.asarray(mesh.vertices, np.float64).tolist():
        pts.add(x=x, y=y, z=z)
    tri.indices.extend(np.asarray(mesh.faces, np.int64).ravel().tolist())
    entity = SceneEntity(timestamp=_stamp(ns), frame_id=FRAME_ID, id=entity_id, triangles=[tri])
    return SceneUpdate(entities=[entity])


def skeleton_update(joints: np.ndarray, parents: np.ndarray, rgba: Sequence[float], px: float,
                    ns: int) -> SceneUpdate:
    """foxglove.SceneUpdate with one LINE_LIST from every non-root joint to its parent.

    Parameters
    ----------
    joints : (J, 3) float, metres, camera frame
    parents : (J,) int, parent joint index, negative for the root
    """
    j = np.asarray(joints, np.float64)
    kids = np.flatnonzero(parents >= 0)
    seg = np.stack([j[parents[kids]], j[kids]], axis=1).reshape(-1, 3)
    line = LinePrimitive(type=LinePrimitive.LINE_LIST, thickness=float(px), scale_invariant=True,
                         color=_color(rgba), points=[Point3(x=a, y=b, z=c) for a, b, c in seg.tolist()])
    line.pose.orientation.w = 1.0
    entity = SceneEntity(timestamp=_stamp(ns), frame_id=FRAME_ID, id="skeleton", lines=[line])
    return SceneUpdate(entities=[entity])


def static_transform() -> FrameTransforms:
    """foxglove.FrameTransforms: ``camera`` in a z-up ``world``, at time 0."""
    qx, qy, qz, qw = Q_WORLD_FROM_CAMERA
    tf = FrameTransform(timestamp=_stamp(0), parent_frame_id="world", child_frame_id=FRAME_ID,
                        translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))
    return FrameTransforms(transforms=[tf])


def parents_from_kintree(kintree_table: np.ndarray) -> np.ndarray:
    """(J,) int64 parent indices from SMPL's (2, J) kintree_table; the root's parent becomes -1."""
    k = np.asarray(kintree_table)
    if k.ndim != 2 or k.shape[0] != 2:
        raise ValueError(f"kintree_table must be (2, J), got {k.shape}")
    n = k.shape[1]
    parents = np.full(n, -1, np.int64)
    raw = k[0].astype(np.int64)
    child = k[1].astype(np.int64)
    ok = (raw >= 0) & (raw < n)
    parents[child[ok]] = raw[ok]
    return parents


def write_track(cloud: Sequence[Mesh], body: Sequence[Mesh], cmesh: Sequence[Mesh] | None,
                joints: Sequence[np.ndarray], parents: np.ndarray, fps: float,
                params: TrackMcapParams = TrackMcapParams(), first_frame: int = 0) -> bytes:
    """track.mcap bytes.

    Parameters
    ----------
    cloud : T Mesh, input point clouds (vertices used), metres, camera frame
    body : T Mesh, tracked body
    cmesh : T Mesh (posed consensus mesh) or None
    joints : T arrays (J, 3), metres, camera frame
    parents : (J,) int, negative for the root
    fps : frames per second (timeline spacing)
    first_frame : the input's frame number of element 0 (a ``--frames`` slice's start): element
        i is at the input's frame time of frame ``first_frame + i``
    """
    n = len(body)
    for name, seq in (("cloud", cloud), ("joints", joints), ("cmesh_posed", cmesh)):
        if seq is not None and len(seq) != n:
            raise ValueError(f"track_mcap: {name} has {len(seq)} frames, body has {n}")
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"track_mcap: fps must be positive, got {fps!r}")
    buf = io.BytesIO()
    writer = Writer(buf)
    writer.write_message(TOPICS["tf"], static_transform(), log_time=0, publish_time=0)
    for i in range(n):
        ns = frame_time_ns(first_frame + i, fps)
        writer.write_message(TOPICS["points"], point_cloud(cloud[i].vertices, ns), log_time=ns, publish_time=ns)
        writer.write_message(TOPICS["body"], mesh_update(body[i], "body", params.body_rgba, ns),
                             log_time=ns, publish_time=ns)
        if cmesh is not None:
            writer.write_message(TOPICS["cmesh"], mesh_update(cmesh[i], "cmesh", params.cmesh_rgba, ns),
                                 log_time=ns, publish_time=ns)
        sk = skeleton_update(joints[i], parents, params.skeleton_rgba, params.skeleton_px, ns)
        writer.write_message(TOPICS["skeleton"], sk, log_time=ns, publish_time=ns)
    writer.finish()
    return buf.getvalue()


def run(params: TrackMcapParams, *, cloud: list[Mesh], body: list[Mesh], cmesh_posed: list[Mesh] | None,
        state: list[Mapping[str, np.ndarray]], meta: dict, model: dict, first_frame: int | None = 0) -> dict:
    """Runner entry point (sequence scope): ``{"mcap": track.mcap bytes}``, on the input's
    timeline (``first_frame``: the runner's slice start)."""
    if "fps" not in meta:
        raise ValueError(f"track_mcap: meta has no 'fps'; keys are {sorted(meta)}")
    parents = parents_from_kintree(model["kintree_table"])
    joints = [np.asarray(s["joints"], np.float64) for s in state]
    for t, j in enumerate(joints):
        if j.shape != (len(parents), 3):
            raise ValueError(f"track_mcap: state[{t}]['joints'] must be ({len(parents)}, 3), got {j.shape}")
    cmesh = cmesh_posed if cmesh_posed else None  # an absent optional port: None or []
    data = write_track(cloud, body, cmesh, joints, parents, float(meta["fps"]), params, int(first_frame or 0))
    return {"mcap": data}


STAGE = StageDef(name="track_mcap", fn=run, scope="sequence",
                 inputs=("cloud", "body", "cmesh_posed", "state", "meta", "model"),
                 outputs={"mcap": Output("file", ext=".mcap")}, params=TrackMcapParams,
                 libraries=("numpy", "mcap", "mcap-protobuf-support", "foxglove-schemas-protobuf", "protobuf"),
                 doc="track.mcap for Foxglove: point cloud, body, consensus mesh, skeleton on one timeline")
