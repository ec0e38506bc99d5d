"""The ``evaluate`` stage: metrics.json as ``specs/outputs.md`` lays it out, and fit.json.

With ground truth (``gt``): drift and 50/75/95 percentile Hausdorff distance of the
tracked body, and of the posed consensus mesh when there is one, per frame and per
sequence, plus ``reduction_pct`` (the paper's Table 1). For every sequence, with ground
truth or not, the fit figures (fit.json, layout in docs/outputs.md): the tracker's own
``residual_m`` per frame, percentiles of the distance from the input points (an even
subsample of at most ``EvaluateParams.residual_points``) to the tracked surface, and the
share of the surface that lies where the depth frame saw empty space
(``stages.evaluate.conflict``): the residuals miss a limb fitted where the subject has
none, as long as the points lie near some part of the body; the free-space share does not.

Per-frame lists: ``hausdorff_m`` and residual lists have one entry per frame;
``drift_m`` has one entry per transition (T - 1 entries; entry t is frame t -> t+1).
A figure that cannot be computed is ``null``: drift when the ground truth's vertex
count changes between frames (no fixed correspondences, sequence-format.md), a
reduction whose body figure is 0.

With ground truth and the body model (``model``), also ``parts`` (exported as
``parts.json``, beyond outputs.md; docs/outputs.md): where the tracked body is off, per
body part (``stages.body.names.BODY_PARTS``) the mean distance of its vertices to the
nearest ground-truth vertex, per frame and over the sequence.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from runner.types import Mesh, Output, StageDef
from stages.body.names import BODY_PARTS, vertex_parts
from stages.evaluate.conflict import FREE_SPACE_TOL_M, free_space_share
from stages.evaluate.metrics import PERCENTILES, mean_abs_drift, sequence_figures
from stages.o3d import o3d
from stages.seq.camera import Camera
from stages.track.freespace import depth_view

KEYS: tuple[str, ...] = tuple(str(p) for p in PERCENTILES)
ZERO_M = 1e-12  # figures below this (metres) are numerical zeros


@dataclass(frozen=True)
class EvaluateParams:
    """residual_points: at most this many input points per frame enter fit.json's
    cloud-to-surface percentiles (an even stride over the cloud's vertex order, deterministic;
    point-to-triangle distance costs about 4 us a point, so all of a 25k-point frame would dominate).
    free_space_tol_m: metres; fit.json's ``free_space_share`` counts the surface that lies
    deeper than this in the space the depth frame saw empty (``stages.evaluate.conflict``)."""

    residual_points: int = 2000
    free_space_tol_m: float = FREE_SPACE_TOL_M

    def __post_init__(self) -> None:
        if self.residual_points < 1:
            raise ValueError(f"residual_points must be >= 1, got {self.residual_points}")
        if not (np.isfinite(self.free_space_tol_m) and self.free_space_tol_m >= 0):
            raise ValueError(f"free_space_tol_m must be finite and >= 0, got {self.free_space_tol_m}")


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _stack_fixed(frames: Sequence[np.ndarray]) -> np.ndarray | None:
    """(T, N, 3) float64 when every frame has the same vertex count, else None."""
    if len({len(f) for f in frames}) != 1:
        return None
    return np.stack([np.asarray(f, np.float64) for f in frames])


def mesh_figures(tracked: Sequence[np.ndarray], reference: Sequence[np.ndarray], hausdorff: np.ndarray) -> dict:
    """Sequence and per-frame figures of one tracked sequence against the ground truth.

    Parameters
    ----------
    tracked : T arrays (N, 3) float, metres, camera frame, fixed topology
    reference : T arrays (M, 3) float, metres, camera frame
    hausdorff : (T, 3) float64, metres, per-frame 50/75/95 percentile Hausdorff distance

    Returns
    -------
    {"summary": {"drift_mean_abs_m", "hausdorff_m"}, "per_frame": {"drift_m", "hausdorff_m"}},
    JSON-able, metres
    """
    a = _stack_fixed(tracked)
    b = _stack_fixed(reference)
    if a is None or b is None:
        drift, per_transition = None, []
    else:
        mean, per = mean_abs_drift(a, b)
        drift, per_transition = float(mean), per.tolist()
    return {
        "summary": {"drift_mean_abs_m": drift,
                    "hausdorff_m": {k: float(hausdorff[:, i].mean()) for i, k in enumerate(KEYS)}},
        "per_frame": {"drift_m": per_transition,
                      "hausdorff_m": {k: hausdorff[:, i].tolist() for i, k in enumerate(KEYS)}},
    }


def reduction_pct(body: dict, cmesh: dict) -> dict:
    """``100 (body - cmesh) / body`` per figure (Table 1); None where the body figure is missing or
    below 1e-12 m (numerical zero: a rigidly offset body has a drift of ~1e-17 m, not a real figure).

    Parameters
    ----------
    body, cmesh : {"drift_mean_abs_m": float | None, "hausdorff_m": {"50", "75", "95": float}}

    Returns
    -------
    {"drift", "50", "75", "95": float | None}, percent
    """
    def pct(b: float | None, c: float | None) -> float | None:
        if b is None or c is None or abs(b) < ZERO_M:
            return None
        return 100.0 * (b - c) / b

    out = {"drift": pct(body["drift_mean_abs_m"], cmesh["drift_mean_abs_m"])}
    out.update({k: pct(body["hausdorff_m"][k], cmesh["hausdorff_m"][k]) for k in KEYS})
    return out


def evaluate_gt(body: Sequence[np.ndarray], cmesh: Sequence[np.ndarray] | None,
                gt: Sequence[np.ndarray]) -> dict:
    """metrics.json against ground truth (outputs.md layout, exactly).

    Parameters
    ----------
    body : T arrays (N, 3) float, metres, camera frame: tracked body vertices
    cmesh : T arrays (K, 3) float, metres, camera frame: posed consensus mesh, or None
    gt : T arrays (M_t, 3) float, metres, camera frame: ground-truth vertices

    Returns
    -------
    JSON-able dict: frames, body, [cmesh, reduction_pct], per_frame
    """
    return evaluate_gt_parts(body, cmesh, gt, None)[0]


def evaluate_gt_parts(body: Sequence[np.ndarray], cmesh: Sequence[np.ndarray] | None,
                      gt: Sequence[np.ndarray], weights: np.ndarray | None) -> tuple[dict, dict | None]:
    """metrics.json and, with the body model's skinning weights, parts.json, from one pass of
    nearest-neighbour queries (the body's distances to the ground truth serve both).

    Parameters
    ----------
    body, cmesh, gt : as :func:`evaluate_gt`
    weights : (N, 24) the body model's skinning weights, or None for no parts

    Returns
    -------
    (metrics, parts): :func:`evaluate_gt`'s dict, and :func:`parts_json`' (None without
    ``weights``)
    """
    tracked: dict[str, Sequence[np.ndarray]] = {"body": body}
    if cmesh is not None:
        tracked["cmesh"] = cmesh
    labels = None if weights is None else vertex_parts(weights)
    hd, pm = sequence_figures(tracked, gt, PERCENTILES,
                              parts=None if labels is None else {"body": (labels, len(BODY_PARTS))})
    figs = {name: mesh_figures(frames, gt, hd[name]) for name, frames in tracked.items()}
    out: dict = {"frames": len(gt)}
    for name in tracked:
        out[name] = figs[name]["summary"]
    if cmesh is not None:
        out["reduction_pct"] = reduction_pct(out["body"], out["cmesh"])
    out["per_frame"] = {name: figs[name]["per_frame"] for name in tracked}
    parts = None if labels is None else parts_json(pm["body"], labels)
    return out, parts


def cloud_to_surface(cloud: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Distance from every input point to the nearest point of a triangle surface.

    Parameters
    ----------
    cloud : (P, 3) float, metres, camera frame
    mesh : Mesh with faces, metres, camera frame

    Returns
    -------
    (P,) float64, metres (point-to-triangle, open3d RaycastingScene.compute_distance)
    """
    if len(mesh.faces) == 0:
        raise ValueError(f"cloud_to_surface needs a triangle mesh, got {len(mesh.vertices)} vertices and no faces")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    q = o3d.core.Tensor(np.ascontiguousarray(cloud, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)


def strided(points: np.ndarray, max_points: int) -> np.ndarray:
    """(min(P, ~max_points), 3): every k-th point, k = ceil(P / max_points), first point kept."""
    step = max(1, -(-len(points) // max_points))
    return np.asarray(points)[::step]


def evaluate_residuals(body: Sequence[Mesh], cmesh: Sequence[Mesh] | None, cloud: Sequence[Mesh],
                       state: Sequence[Mapping[str, np.ndarray]], max_points: int = 2000,
                       depth: Sequence[np.ndarray] | None = None, camera: Camera | None = None,
                       free_space_tol_m: float = FREE_SPACE_TOL_M) -> dict:
    """fit.json: the fit figures, which need no ground truth (docs/outputs.md).

    Parameters
    ----------
    body : T Mesh, tracked body, camera frame, metres
    cmesh : T Mesh or None, posed consensus mesh
    cloud : T Mesh, input point clouds (vertices used), camera frame, metres
    state : T dicts with ``residual_m`` 0-d float, metres (the tracker's own figure)
    max_points : at most this many input points per frame (see :func:`strided`)
    depth : T (H, W) segmented depth frames (millimetres, 0 = none), or None: then no
        ``free_space_share``
    camera : the frames' Camera (needed with ``depth``)
    free_space_tol_m : metres, see :func:`stages.evaluate.conflict.free_space_mask`

    Returns
    -------
    JSON-able dict: frames, body/cmesh {"fit_residual_m"?, "cloud_distance_m": {50, 75, 95},
    "free_space_share"?: mean and "free_space_share_max": worst frame's}, per_frame likewise
    (lists of T; ``null`` for a frame whose cloud is empty, whose mesh has no faces, or
    whose surface lies wholly outside the image), and ``free_space_tol_m`` with the shares
    """
    if depth is not None and len(depth) != len(body):
        raise ValueError(f"evaluate: {len(depth)} depth frames for {len(body)} body frames")
    if depth is not None and camera is None:
        raise ValueError("evaluate: depth frames given without their camera")
    out: dict = {"frames": len(body)}
    if depth is not None:
        out["free_space_tol_m"] = float(free_space_tol_m)
    per_frame: dict = {}
    tracked = {"body": body} if cmesh is None else {"body": body, "cmesh": cmesh}
    shares = {name: np.full(len(body), np.nan) for name in tracked}
    for t in range(len(body) if depth is not None else 0):
        view = depth_view(depth[t], camera)  # one frame's at a time (3.7 MB at 512x424)
        for name, meshes in tracked.items():
            shares[name][t] = free_space_share(view, meshes[t].vertices, meshes[t].faces, free_space_tol_m)
    for name, meshes in tracked.items():
        pct = np.full((len(meshes), len(PERCENTILES)), np.nan)
        for t, (m, c) in enumerate(zip(meshes, cloud)):
            if len(c.vertices) and len(m.faces):  # a point set (no faces) has no surface to measure to
                pct[t] = np.percentile(cloud_to_surface(strided(c.vertices, max_points), m), PERCENTILES)
        summary = {"cloud_distance_m": {k: _finite_or_none(np.nanmean(pct[:, i])) if np.isfinite(pct[:, i]).any()
                                        else None for i, k in enumerate(KEYS)}}
        frames = {"cloud_distance_m": {k: [_finite_or_none(x) for x in pct[:, i]] for i, k in enumerate(KEYS)}}
        if depth is not None:
            share = shares[name]
            some = np.isfinite(share).any()
            summary["free_space_share"] = _finite_or_none(np.nanmean(share)) if some else None
            summary["free_space_share_max"] = _finite_or_none(np.nanmax(share)) if some else None
            frames["free_space_share"] = [_finite_or_none(x) for x in share]
        if name == "body":
            res = np.array([float(s["residual_m"]) for s in state], np.float64)
            summary = {"fit_residual_m": _finite_or_none(res.mean()), **summary}
            frames = {"fit_residual_m": [_finite_or_none(x) for x in res], **frames}
        out[name] = summary
        per_frame[name] = frames
    out["per_frame"] = per_frame
    return out


def parts_json(d: np.ndarray, labels: np.ndarray) -> dict:
    """``parts.json`` from the per-frame part means: per body part, the mean distance
    (metres) of the tracked body's vertices to the nearest ground-truth vertex.

    Parameters
    ----------
    d : (T, len(BODY_PARTS)) float, metres, each part's mean distance per frame (NaN: no vertex)
    labels : (V,) int, each body vertex's part (:func:`stages.body.names.vertex_parts`: its
        heaviest joint's)

    Returns
    -------
    {"frames": T, "parts": [{"name", "joints", "vertices", "mean_m", "worst_frame",
    "worst_m", "per_frame_m": [T floats]}, ...]} in ``BODY_PARTS`` order; a part without
    vertices has null figures
    """
    counts = np.bincount(labels, minlength=len(BODY_PARTS))
    rows = []
    for k, (name, joints) in enumerate(BODY_PARTS.items()):
        col = d[:, k]
        ok = bool(counts[k]) and bool(np.isfinite(col).all())
        rows.append({"name": name, "joints": list(joints), "vertices": int(counts[k]),
                     "mean_m": float(col.mean()) if ok else None,
                     "worst_frame": int(np.argmax(col)) if ok else None,
                     "worst_m": float(col.max()) if ok else None,
                     "per_frame_m": [_finite_or_none(x) for x in col]})
    return {"frames": len(d), "parts": rows}


def _check_lengths(n: int, **lists: Sequence | None) -> None:
    for name, value in lists.items():
        if value is not None and len(value) != n:
            raise ValueError(f"evaluate: {name} has {len(value)} frames, body has {n}")


def run(params: EvaluateParams, *, body: list[Mesh], cmesh_posed: list[Mesh] | None, gt: list[Mesh] | None,
        state: list[dict], cloud: list[Mesh], model: Mapping[str, np.ndarray] | None = None,
        depth: list[Mapping[str, np.ndarray]] | None = None, meta: Mapping | None = None) -> dict:
    """Runner entry point (sequence scope): ``{"metrics": metrics.json dict or None, "parts":
    parts.json dict or None, "fit": fit.json dict}``. With ground truth, ``metrics``
    (outputs.md's layout) and ``parts`` (which needs the body model's arrays, ``model``, for
    its skinning weights); ``fit`` always: the figures that need no ground truth (the
    residuals, and with ``depth`` and ``meta`` the free-space share). outputs.md has
    metrics.json only "when the sequence has gt/", so a consumer may take its presence to
    mean the evaluation numbers (until 24 Dec, thirty-second, the fit figures went to
    metrics.json, in another layout; until 25 Dec, thirty-third, fit.json was written only
    without gt/). None: nothing exported.

    ``depth``: T {"depth_mm": (H, W) uint16} segmented depth frames (triangulate's, the
    leftovers dropped, as the tracker saw them); ``meta``: the sequence's, for its camera."""
    n = len(body)
    if n == 0:
        raise ValueError("evaluate: body has 0 frames")
    # An absent optional fanout port may arrive as None or as an empty list.
    gt = gt if gt else None
    cmesh_posed = cmesh_posed if cmesh_posed else None
    depth = depth if depth else None
    _check_lengths(n, cmesh_posed=cmesh_posed, gt=gt, state=state, cloud=cloud, depth=depth)
    frames = camera = None
    if depth is not None:
        if meta is None or "camera" not in meta:
            raise ValueError("evaluate: depth frames given without the sequence's meta camera")
        frames, camera = [np.asarray(d["depth_mm"]) for d in depth], Camera.from_meta(meta["camera"])
    fit = evaluate_residuals(body, cmesh_posed, cloud, state, params.residual_points, frames, camera,
                             params.free_space_tol_m)
    if gt is None:
        return {"metrics": None, "parts": None, "fit": fit}
    weights = None
    if model is not None:
        weights = np.asarray(model["weights"])
        if any(len(m.vertices) != len(weights) for m in body):
            raise ValueError(f"evaluate: the body meshes do not have the model's {len(weights)} vertices")
    metrics, parts = evaluate_gt_parts([m.vertices for m in body],
                                       None if cmesh_posed is None else [m.vertices for m in cmesh_posed],
                                       [m.vertices for m in gt], weights)
    return {"metrics": metrics, "parts": parts, "fit": fit}


STAGE = StageDef(name="evaluate", fn=run, scope="sequence",
                 inputs=("body", "cmesh_posed", "gt", "state", "cloud", "model", "depth", "meta"),
                 outputs={"metrics": Output("json", optional=True), "parts": Output("json", optional=True),
                          "fit": Output("json", optional=True)}, params=EvaluateParams,
                 libraries=("numpy", "pykdtree", "open3d"),
                 doc="drift and percentile Hausdorff vs gt (outputs.md metrics.json); the fit residuals and "
                     "the free-space share (fit.json), which need no gt")
