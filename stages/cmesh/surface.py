"""The reposed consensus mesh fitted to each frame's depth along its normals (beyond the paper).

ARAP (:mod:`stages.cmesh.arap`) carries the consensus mesh to a frame through the tracked
body, so the posed mesh inherits the frame's tracking error: where the tracked body sits a
few millimetres inside or outside the subject, so does the clothed template. The camera
saw that frame's surface, though. This step moves every vertex the camera faces along its
own normal onto the frame's point-cloud mesh, by a signed offset:

- a ray from ``max_offset_m`` below the vertex along its outward normal; its first hit on
  the cloud mesh counts when it lies within ``max_offset_m`` of the vertex and the cloud
  faces the same way there (cosine of the two normals >= ``min_cos``: not the other
  side of a limb) (:func:`stages.cmesh.displace.ray_offsets`);
- an outward offset is at most half the vertex's own free room along its normal (a vertex
  inside the mouth or an ear is not pushed out onto the face in front of it);
- vertices facing away from the camera keep offset 0 (the template stands where nothing
  was seen), camera-facing vertices no ray answered (holes, grazing profiles) are
  interpolated harmonically from their neighbours (:func:`displace.harmonic_fill`), so the
  seen patch blends into the unseen part without a step;
- a vertex keeps what the camera told of it when the camera no longer sees it
  (``fill_unseen``, on by default): in the frames where no ray answered for it (the far
  side, holes), its offset is interpolated in time between the frames where one did, and
  held before the first and after the last. A vertex no ray ever answered keeps the
  per-frame values above (harmonic on the camera-facing side, 0 on the far side). The
  offset corrects the template where the tracked body carried it: a part turned away from
  the camera is still that part, reposed by the same body;
- the offsets, one per vertex and frame, are smoothed over time per vertex (Savitzky-Golay,
  ``window`` frames, order ``order``) before they are applied: a single frame's offsets
  follow the sensor's noise (about 3 mm), which would add frame-to-frame jitter.

Only motion along the normal is allowed, so vertices cannot slide over the surface (a
per-vertex fit in 3D did that: docs/cmesh.md). The consensus mesh's topology and vertex
order are kept. Camera frame, metres, OpenCV axes (the camera at the origin, looking
along +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from runner.types import Mesh, Output, StageDef
from stages.cmesh.displace import free_length, harmonic_fill, ray_offsets
from stages.track.meshops import vertex_normals


@dataclass(frozen=True)
class SurfaceParams:
    """max_offset_m : farthest a vertex moves (metres; 0: the step is off);
    min_cos : the cloud must face the vertex's way (cosine of the normals);
    window, order : Savitzky-Golay filter of each vertex's offset over frames (window odd;
    1: no smoothing); a sequence shorter than the window uses the longest odd window it has;
    fill_unseen : a vertex's offset in the frames where no ray answered for it is
    interpolated in time from the frames where one did (:func:`fill_in_time`); False: the
    far side keeps 0 and the unanswered camera-facing vertices their harmonic values."""

    max_offset_m: float = 0.03
    min_cos: float = 0.5
    window: int = 31
    order: int = 2
    fill_unseen: bool = True

    def __post_init__(self) -> None:
        if self.max_offset_m < 0:
            raise ValueError(f"SurfaceParams.max_offset_m must be >= 0, got {self.max_offset_m}")
        if not -1.0 <= self.min_cos <= 1.0:
            raise ValueError(f"SurfaceParams.min_cos must be in [-1, 1], got {self.min_cos}")
        if self.window < 1 or self.window % 2 == 0:
            raise ValueError(f"SurfaceParams.window must be odd and >= 1, got {self.window}")
        if self.order < 0 or (self.window > 1 and self.order >= self.window):
            raise ValueError(f"SurfaceParams.order must be in [0, window), got {self.order}")


def depth_offsets(vertices: np.ndarray, faces: np.ndarray, cloud: Mesh, params: SurfaceParams = SurfaceParams(),
                  normals: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One frame's signed offsets of a mesh onto the frame's point-cloud mesh, along its normals.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame: the posed consensus mesh
    faces : (F, 3) int, wound outwards
    cloud : the frame's point-cloud mesh (camera frame, metres, faces wound toward the camera)
    normals : (N, 3) unit outward vertex normals of the mesh, or None to compute them
        (:func:`stages.track.meshops.vertex_normals`)

    Returns
    -------
    offset : (N,) float64 metres along each vertex's outward normal: measured where a ray
        answered, interpolated on the rest of the camera-facing side, 0 on the far side
    seen : (N,) bool, where a ray answered
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    zero = np.zeros(len(v)), np.zeros(len(v), bool)
    if params.max_offset_m == 0 or len(cloud.faces) == 0 or len(v) == 0:
        return zero
    n = vertex_normals(v, f) if normals is None else np.asarray(normals, np.float64)
    facing = np.einsum("ij,ij->i", n, v) < 0  # the camera at the origin sees the outward side
    off, hit = ray_offsets(v, n, [(np.asarray(cloud.vertices), np.asarray(cloud.faces))],
                           params.max_offset_m, params.max_offset_m, params.min_cos)
    seen = hit & facing
    if not seen.any():
        return zero
    # a vertex in a cavity of the mesh itself (the mouth, a nostril, an ear) must not be
    # pushed out onto the surface in front of it: at most half its own free room outwards,
    # as the consensus mesh's offsets are limited (stages.cmesh.displace.free_length)
    off = np.minimum(off, 0.5 * free_length(v, n, f))
    known = seen | ~facing
    return harmonic_fill(np.where(seen, off, 0.0), known, f), seen


def smooth_offsets(offsets: np.ndarray, params: SurfaceParams = SurfaceParams()) -> np.ndarray:
    """(T, N) offsets filtered over time per vertex (Savitzky-Golay, zero phase); a new array.

    A sequence shorter than ``window`` uses its longest odd window; one too short for the
    polynomial (fewer than order + 2 frames) is returned as it is.
    """
    o = np.array(offsets, np.float64)
    if o.ndim != 2:
        raise ValueError(f"offsets must be (T, N), got {o.shape}")
    w = min(params.window, len(o) if len(o) % 2 else len(o) - 1)
    if w < max(3, params.order + 2):
        return o
    return savgol_filter(o, w, params.order, axis=0, mode="interp")


def fill_in_time(offsets: np.ndarray, measured: np.ndarray, block: int = 1024) -> np.ndarray:
    """(T, N) offsets with every vertex's unmeasured frames filled from its measured ones; a new array.

    Vertex i's offset at an unmeasured frame t is interpolated linearly in time between its
    nearest measured frames before and after t, or equals the nearest one when t lies before
    the first or after the last. A vertex measured in no frame keeps its values.

    Parameters
    ----------
    offsets : (T, N) float, metres along each vertex's normal, one row per frame
    measured : (T, N) bool, where the offset was measured (a ray answered)
    block : vertices filled at a time (bounds the temporaries' memory on long sequences)
    """
    o = np.array(offsets, np.float64)  # a copy: the input is not modified
    m = np.asarray(measured, bool)
    if o.ndim != 2 or m.shape != o.shape:
        raise ValueError(f"offsets and measured must be the same (T, N) shape, got {o.shape} and {m.shape}")
    if block < 1:
        raise ValueError(f"block must be >= 1, got {block}")
    T = len(o)
    if T == 0:
        return o
    t = np.arange(T)[:, None]
    for a in range(0, o.shape[1], block):  # blocks of vertices: temporaries of (T, block), not (T, N)
        ob, mb = o[:, a:a + block], m[:, a:a + block]
        before = np.maximum.accumulate(np.where(mb, t, -1), axis=0)            # last measured frame <= t
        after = np.minimum.accumulate(np.where(mb, t, T)[::-1], axis=0)[::-1]  # first measured frame >= t
        lo = np.where(before >= 0, before, after)  # before the first: the first; after the last: the last
        hi = np.where(after < T, after, before)
        fill = ~mb & mb.any(axis=0)[None, :]
        o_lo = np.take_along_axis(ob, np.clip(lo, 0, T - 1), axis=0)
        o_hi = np.take_along_axis(ob, np.clip(hi, 0, T - 1), axis=0)
        w = (t - lo) / np.maximum(hi - lo, 1)
        ob[fill] = (o_lo + w * (o_hi - o_lo))[fill]  # a view: writes into o
    return o


def fit_sequence(meshes: list[Mesh], clouds: list[Mesh], params: SurfaceParams = SurfaceParams()) -> list[Mesh]:
    """Every frame's posed consensus mesh moved along its normals onto that frame's cloud.

    Parameters
    ----------
    meshes : T posed consensus meshes (one topology: the same vertex count and faces)
    clouds : T point-cloud meshes of the same frames

    Returns
    -------
    T meshes, the same faces, vertex i moved by its time-smoothed offset along its normal
    (with ``fill_unseen``, filled in time where the vertex was not measured)
    """
    if len(meshes) != len(clouds):
        raise ValueError(f"{len(meshes)} posed meshes but {len(clouds)} clouds: one of each per frame")
    if not meshes:
        return []
    sizes = {len(m.vertices) for m in meshes}
    if len(sizes) != 1:
        raise ValueError(f"posed meshes must share one topology, got vertex counts {sorted(sizes)}")
    rows, seen, normals = [], [], []
    for m, c in zip(meshes, clouds):
        normals.append(vertex_normals(m.vertices, m.faces))
        off, hit = depth_offsets(m.vertices, m.faces, c, params, normals[-1])
        rows.append(off)
        seen.append(hit)
    offsets = np.stack(rows)
    if params.fill_unseen:
        offsets = fill_in_time(offsets, np.stack(seen))
    offsets = smooth_offsets(offsets, params)
    return [Mesh(np.asarray(m.vertices, np.float64) + offsets[t][:, None] * normals[t], m.faces)
            for t, m in enumerate(meshes)]


def run(params: SurfaceParams, *, cmesh_posed: list[Mesh], cloud: list[Mesh]) -> dict:
    """Runner entry point (sequence scope): the fitted posed consensus mesh of every frame."""
    return {"cmesh_posed": fit_sequence(list(cmesh_posed), list(cloud), params)}


STAGE = StageDef(
    name="surface", fn=run, scope="sequence", inputs=("cmesh_posed", "cloud"),
    outputs={"cmesh_posed": Output("mesh", fanout=True)}, params=SurfaceParams,
    libraries=("numpy", "scipy", "open3d"),
    doc="reposed consensus mesh moved along its normals onto each frame's depth, smoothed over time")
