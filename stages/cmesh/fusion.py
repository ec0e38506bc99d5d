"""Pose-align point-cloud meshes and fuse them into one surface (paper section 5,
"Pose alignment" and "Approximating front and back surfaces").

Each retrieved frame's point-cloud mesh is carried from its tracked pose to the canonical
pose (``skinning.transfer_points``), rendered as a depth map from the input camera, and
integrated into a TSDF (open3d's tensor ``VoxelBlockGrid``; DESIGN.md: the legacy
``ScalableTSDFVolume`` returns empty meshes in open3d 0.20). The back set is in the back
canonical pose, which faces away from the camera, so the camera sees its back: both sets
are rendered from the input camera. Camera frame, metres, OpenCV axes throughout; pixel
(u, v) with depth z is ((u - cx) z / fx, (v - cy) z / fy, z), as the TSDF back-projects it.

Beyond the paper and off by default (``side_align``), the back can be placed by the data
(:func:`back_shift`; docs/cmesh.md has the figures, and why it is off: on one of nine noise
draws of the real subjects it moved the back 29 mm, mostly upwards, and made it worse). Each
set is carried
through its own frames' tracked bodies, so front and back lie on the body as the tracker
placed it in those frames, and the body's depth front to back comes from one view's fit at
frame 0: a body a centimetre too thin or too thick puts the back surface a centimetre off
(docs/cmesh.md). The front and back sets barely overlap (each sees its side, the profiles
only at grazing angles), but a side view sees both halves at about 45 degrees: the frames
nearest to the two side canonical poses (retrieve's ``sides``) are fused as well, each side
surface is registered (a translation, point to plane) onto the front and onto the back where
they overlap, and the back moves by the difference, averaged over the sides that overlap
both. Nothing moves when no side does (a subject that never turned, a side set that fuses
to nothing) or when the shift comes out implausibly large.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
from pykdtree.kdtree import KDTree

from runner.types import Mesh, Output, StageDef
from stages.body.model import BodyModel
from stages.cmesh.skinning import PosedBody, posed_bodies, transfer_points
from stages.rotation import rigid_fit
from stages.o3d import o3d
from stages.seq.camera import Camera
from stages.seq.render import render_depth
from stages.track.meshops import vertex_normals


@dataclass(frozen=True)
class FusionParams:
    voxel_m: float = 0.01          # TSDF voxel edge (DESIGN.md: 1 cm is fast and enough)
    trunc_voxels: float = 4.0      # truncation distance, in voxels
    depth_max_m: float = 6.0       # depth beyond this is ignored
    max_edge_m: float = 0.05       # a reposed triangle with a longer edge is dropped (torn)
    block_count: int = 4000        # VoxelBlockGrid hash capacity (16^3-voxel blocks)
    min_weight: float = 1.0        # a voxel must be seen this many times to be on the surface
    icp_max_m: float = 0.0         # > 0: each pose-aligned cloud is ICP-aligned onto its set's first
                                   # (correspondences within this distance); 0: off
    side_align: bool = False       # True: place the back by the side views (back_shift); False (default):
                                   # the paper's fusion, the back where the back frames' tracked bodies put it
    side_pair_m: float = 0.02      # side -> front / back pairs: nearer than this ...
    side_min_cos: float = 0.8      # ... with normals agreeing to this cosine
    side_min_pairs: int = 100      # a side counts when it has this many pairs with the front and with the back
    side_max_shift_m: float = 0.04  # a larger estimated shift of the back is not applied

    def __post_init__(self) -> None:
        if self.icp_max_m < 0:
            raise ValueError(f"FusionParams.icp_max_m must be >= 0, got {self.icp_max_m}")
        for name in ("side_pair_m", "side_max_shift_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FusionParams.{name} must be > 0, got {getattr(self, name)}")
        if not -1.0 <= self.side_min_cos <= 1.0:
            raise ValueError(f"FusionParams.side_min_cos must be in [-1, 1], got {self.side_min_cos}")
        if self.side_min_pairs < 3:
            raise ValueError(f"FusionParams.side_min_pairs must be >= 3, got {self.side_min_pairs}")
        for name in ("voxel_m", "trunc_voxels", "depth_max_m", "max_edge_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FusionParams.{name} must be > 0, got {getattr(self, name)}")


def transfer_mesh(vertices: np.ndarray, faces: np.ndarray, src: PosedBody, dst: PosedBody,
                  max_edge_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Carry a triangle mesh from pose ``src`` to pose ``dst``, dropping torn triangles.

    Parameters
    ----------
    vertices : (V, 3) float, metres, camera frame, near the body in pose ``src``
    faces : (F, 3) int
    max_edge_m : a triangle whose longest edge exceeds this after the transfer (two of
        its corners followed body vertices that moved apart, e.g. arm and torso) is dropped

    Returns
    -------
    vertices_dst : (V, 3) float64, metres, camera frame, pose ``dst``
    faces_kept : (F', 3) int32
    """
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    v_dst, _, _ = transfer_points(vertices, src, dst)
    if len(f) == 0:
        return v_dst, np.zeros((0, 3), np.int32)
    tri = v_dst[f]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    return v_dst, f[edges.max(axis=1) <= max_edge_m].astype(np.int32)


def integrate_depths(depths: list[np.ndarray], camera: Camera, params: FusionParams
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TSDF-fuse depth maps taken from one static camera into a triangle mesh.

    Parameters
    ----------
    depths : list of (height, width) float32, metres, 0 = none
    camera : the camera all maps were taken with (at the origin of the camera frame)

    Returns
    -------
    vertices : (V, 3) float64, metres, camera frame
    faces : (F, 3) int32
    normals : (V, 3) float64, unit, pointing out of the surface (towards the camera side)
    """
    if not depths:
        raise ValueError("no depth map to integrate")
    core = o3d.core
    device = core.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"), attr_dtypes=(core.float32, core.float32),
        attr_channels=((1), (1)), voxel_size=params.voxel_m, block_resolution=16,
        block_count=params.block_count, device=device)
    # open3d's integration looks a projected voxel up in pixel floor(u); pixel u's ray is
    # through u itself, so shift the principal point by half a pixel (measured here: without
    # it a sphere's fused surface is offset by about half a pixel towards +x, +y)
    K = core.Tensor(np.array([[camera.fx, 0, camera.cx + 0.5], [0, camera.fy, camera.cy + 0.5], [0, 0, 1]]))
    T_cam_from_world = core.Tensor(np.eye(4))
    n_integrated = 0
    for d in depths:
        d = np.ascontiguousarray(d, np.float32)
        if d.shape != (camera.height, camera.width):
            raise ValueError(f"depth map must be {(camera.height, camera.width)}, got {d.shape}")
        if not (d > 0).any():
            continue
        img = o3d.t.geometry.Image(core.Tensor(d))
        blocks = vbg.compute_unique_block_coordinates(
            img, K, T_cam_from_world, 1.0, params.depth_max_m, params.trunc_voxels)
        vbg.integrate(blocks, img, K, T_cam_from_world, 1.0, params.depth_max_m, params.trunc_voxels)
        n_integrated += 1
    if n_integrated == 0 or vbg.hashmap().size() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros((0, 3))
    # weight_threshold: open3d's default (3) drops surfaces seen in fewer than 3 frames
    # (a voxel of one map has weight 1: never ask for more views than there were)
    mesh = vbg.extract_triangle_mesh(weight_threshold=min(params.min_weight, n_integrated - 0.5)).to_legacy()
    v = np.asarray(mesh.vertices, np.float64).copy()
    f = np.asarray(mesh.triangles, np.int32).copy()
    if len(f) == 0:
        return v, f.reshape(0, 3), np.zeros_like(v)
    v, f = canonical_order(v, f)
    n = vertex_normals(v, f)
    n[np.bincount(f.ravel(), minlength=len(v)) == 0] = 0.0  # in no face: no normal (Poisson drops it)
    # orient: the camera sees this surface, so its normals face the camera (-view ray)
    if np.einsum("ij,ij->", n, v) > 0:
        n, f = -n, f[:, ::-1].copy()
    return v, f, n


def canonical_order(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same mesh with its vertices sorted by (x, y, z) and its faces by their vertices.

    open3d's VoxelBlockGrid lists the extracted vertices in an order that changes from run
    to run (its hash map, filled by several threads); Poisson and the decimation downstream
    depend on that order, so without this a rebuild from the same inputs is not the same
    mesh. Each face keeps its winding (rotated to start at its smallest index).

    vertices : (V, 3) float; faces : (F, 3) int. Returns new arrays (float64, int32).
    """
    v = np.asarray(vertices)
    order = np.lexsort((v[:, 2], v[:, 1], v[:, 0]))
    rank = np.empty(len(v), np.int64)
    rank[order] = np.arange(len(v))
    f = rank[np.asarray(faces, np.int64)]
    shift = np.argmin(f, axis=1)
    f = np.take_along_axis(f, (shift[:, None] + np.arange(3)[None, :]) % 3, axis=1)
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return np.asarray(v[order], np.float64), f.astype(np.int32)


def fuse_clouds(clouds: list[tuple[np.ndarray, np.ndarray]], bodies: list[PosedBody],
                canonical: PosedBody, camera: Camera, params: FusionParams
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose-align point-cloud meshes to one canonical pose and TSDF-fuse them.

    Parameters
    ----------
    clouds : list of (vertices (V, 3) float metres camera frame, faces (F, 3) int):
        the retrieved frames' point-cloud meshes
    bodies : list of PosedBody, each cloud's tracked body model (same order)
    canonical : PosedBody in the pose to fuse in

    Returns
    -------
    vertices (V, 3) float64, faces (F, 3) int32, normals (V, 3) float64: the fused
    surface in the canonical pose, camera frame
    """
    if len(clouds) != len(bodies):
        raise ValueError(f"{len(clouds)} clouds but {len(bodies)} bodies")
    depths, ref = [], None
    for (v, f), body in zip(clouds, bodies):
        v_c, f_c = transfer_mesh(v, f, body, canonical, params.max_edge_m)
        if ref is None:
            ref = v_c
        elif params.icp_max_m > 0:
            T_ref_from_c = icp_align(v_c, ref, params.icp_max_m)
            v_c = v_c @ T_ref_from_c[:3, :3].T + T_ref_from_c[:3, 3]
        depths.append(render_depth(v_c, f_c, camera).depth_m)
    return integrate_depths(depths, camera, params)


def icp_align(points: np.ndarray, reference: np.ndarray, max_dist_m: float) -> np.ndarray:
    """(4, 4) float64 T_ref_from_points: point-to-plane ICP (open3d) of a pose-aligned cloud
    onto the set's first one, from the identity (the tracked poses' residual misalignment:
    Kinect fusion's camera tracking, here correcting the tracker).

    Parameters
    ----------
    points, reference : (P, 3), (R, 3) float, metres, camera frame
    max_dist_m : correspondences farther apart than this are ignored
    """
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(reference, np.float64)))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * max_dist_m, max_nn=20))
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, max_dist_m, np.eye(4), o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30))
    return np.asarray(reg.transformation, np.float64).copy()


def register_translation(points: np.ndarray, normals: np.ndarray, ref_points: np.ndarray,
                         ref_normals: np.ndarray, pair_m: float, min_cos: float, min_pairs: int,
                         iterations: int = 20) -> tuple[np.ndarray | None, int]:
    """The translation that moves a surface onto another where they overlap (point to plane).

    Each round pairs every moved point with its nearest reference point (kept when nearer
    than ``pair_m`` and their normals agree to ``min_cos``) and solves the least-squares
    translation along the reference normals; rounds stop when the step falls under 10 um.

    Parameters
    ----------
    points, normals : (P, 3) float, metres, camera frame; unit normals
    ref_points, ref_normals : (R, 3) float, the reference surface, same frame

    Returns
    -------
    t : (3,) float64 metres (``points + t`` lies on the reference), or None when fewer than
        ``min_pairs`` pairs remain or the pairs leave a direction unconstrained
    pairs : the number of pairs of the last round
    """
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    q = np.asarray(ref_points, np.float64)
    m = np.asarray(ref_normals, np.float64)
    if len(p) == 0 or len(q) == 0:
        return None, 0
    tree = KDTree(q)
    t = np.zeros(3)
    count = 0
    for _ in range(iterations):
        d, i = tree.query(p + t)
        ok = (d < pair_m) & (np.einsum("ij,ij->i", n, m[i]) >= min_cos)
        count = int(ok.sum())
        if count < min_pairs:
            return None, count
        nk = m[i[ok]]
        r = np.einsum("ij,ij->i", nk, p[ok] + t - q[i[ok]])
        A = nk.T @ nk
        if np.linalg.eigvalsh(A)[0] < 1e-3 * count:  # a flat overlap: one direction is free
            return None, count
        step = -np.linalg.solve(A, nk.T @ r)
        t = t + step
        if np.linalg.norm(step) < 1e-5:
            break
    return t, count


def back_shift(front: tuple[np.ndarray, np.ndarray], back: tuple[np.ndarray, np.ndarray],
               sides: list[tuple[np.ndarray, np.ndarray]], params: FusionParams = FusionParams()
               ) -> tuple[np.ndarray, dict]:
    """How far to move the back surface so that it agrees with the front through the sides.

    Every surface is (points (P, 3), unit outward normals (P, 3)), metres, camera frame, all
    in the front canonical pose. A side surface registered onto the front by ``t_f`` and onto
    the back by ``t_b`` (:func:`register_translation`) says the back lies ``t_f - t_b`` from
    where it agrees with the front; the estimates of the sides that overlap both are averaged.

    Returns
    -------
    shift : (3,) float64 metres, camera frame (zeros when no side overlaps both, or when the
        estimate exceeds ``side_max_shift_m``)
    info : json-able dict: shift_m, applied, and per side to_front_m, to_back_m, pairs
    """
    estimates, rows = [], []
    for p, n in sides:
        t_f, n_f = register_translation(p, n, *front, params.side_pair_m, params.side_min_cos, params.side_min_pairs)
        t_b, n_b = register_translation(p, n, *back, params.side_pair_m, params.side_min_cos, params.side_min_pairs)
        rows.append({"to_front_m": None if t_f is None else t_f.tolist(),
                     "to_back_m": None if t_b is None else t_b.tolist(), "pairs": [n_f, n_b]})
        if t_f is not None and t_b is not None:
            estimates.append(t_f - t_b)
    shift = np.mean(estimates, axis=0) if estimates else np.zeros(3)
    applied = bool(estimates) and float(np.linalg.norm(shift)) <= params.side_max_shift_m
    return (shift if applied else np.zeros(3)), {"shift_m": shift.tolist(), "applied": applied, "sides": rows}


# ---------------------------------------------------------------------- runner entry point
def camera_from_meta(meta: dict) -> Camera:
    """The depth camera of a sequence's meta json (``camera``: width, height, fx, fy, cx, cy)."""
    return Camera.from_meta(meta.get("camera"))


def _frame_bodies(model: BodyModel, state: Mapping[str, list[dict]], picks: list) -> list[PosedBody]:
    rows = [state[seq][int(i)] for seq, i in picks]
    pose = np.stack([np.asarray(r["pose"], np.float64) for r in rows])
    betas = np.stack([np.asarray(r["betas"], np.float64) for r in rows])
    trans = np.stack([np.asarray(r["trans"], np.float64) for r in rows])
    return posed_bodies(model, pose, betas, trans)


def _fuse_set(params: FusionParams, cloud: Mapping[str, list[Mesh]], state: Mapping[str, list[dict]],
              model: BodyModel, picks: list, body: PosedBody, camera: Camera, what: str,
              required: bool = True) -> Mesh | None:
    """One retrieved set fused in ``body``'s pose; an empty result is an error for a
    ``required`` set (front, back) and None otherwise (a side: the back then stays put)."""
    clouds = [(cloud[seq][int(i)].vertices, cloud[seq][int(i)].faces) for seq, i in picks]
    v, f, n = fuse_clouds(clouds, _frame_bodies(model, state, picks), body, camera, params)
    if len(f) == 0:
        if not required:
            return None
        raise ValueError(f"fused {what} surface is empty ({len(picks)} frames {picks})")
    return Mesh(v, f, vertex_normals=n.astype(np.float32))


def _in_front_pose(mesh: Mesh, src: PosedBody, front: PosedBody) -> tuple[np.ndarray, np.ndarray]:
    p, n, _ = transfer_points(np.asarray(mesh.vertices, np.float64), src, front,
                              normals=np.asarray(mesh.vertex_normals, np.float64))
    return p, n


def fuse_group(params: FusionParams, cloud: Mapping[str, list[Mesh]], state: Mapping[str, list[dict]],
               meta: Mapping[str, dict], model: BodyModel, canon: Mapping[str, np.ndarray],
               selection: dict) -> tuple[Mesh, Mesh | None, dict]:
    """Front and back fused surfaces of one subject.

    Returns
    -------
    front : Mesh in the front canonical pose, camera frame, normals out of the body
    back : Mesh in the back canonical pose (facing away from the camera), camera frame,
        moved by :func:`back_shift` when ``side_align`` and the side views allow it; None
        when no frame was retrieved for the back (a subject that never turned away)
    alignment : json-able dict, :func:`back_shift`'s info plus the side frames (``applied``
        False and no sides when it did not run)
    """
    camera = camera_from_meta(meta[selection["sequences"][0]])
    body_front, body_back = posed_bodies(model, np.stack([canon["front_pose"], canon["back_pose"]]),
                                         canon["betas"], canon["trans"])
    if not selection["front"]:
        raise ValueError("no frame retrieved for the front canonical pose")
    front = _fuse_set(params, cloud, state, model, selection["front"], body_front, camera, "front")
    alignment = {"shift_m": [0.0, 0.0, 0.0], "applied": False, "sides": []}
    if not selection["back"]:
        return front, None, alignment
    back = _fuse_set(params, cloud, state, model, selection["back"], body_back, camera, "back")
    side_picks = selection.get("sides", [])
    if params.side_align and "side_poses" in canon and any(side_picks):
        side_bodies = posed_bodies(model, np.asarray(canon["side_poses"], np.float64), canon["betas"], canon["trans"])
        fused = [(_fuse_set(params, cloud, state, model, picks, body, camera, "side", required=False), body)
                 for picks, body in zip(side_picks, side_bodies) if picks]
        sides = [_in_front_pose(mesh, body, body_front) for mesh, body in fused if mesh is not None]
        front_pn = (np.asarray(front.vertices, np.float64), np.asarray(front.vertex_normals, np.float64))
        shift, alignment = back_shift(front_pn, _in_front_pose(back, body_back, body_front), sides, params)
        alignment["side_frames"] = [picks for picks in side_picks if picks]
        if alignment["applied"]:
            # the back pose is the front pose turned about the vertical: the same shift, turned back
            T_front_from_back = rigid_fit(body_back.vertices, body_front.vertices)
            back = Mesh(np.asarray(back.vertices, np.float64) + T_front_from_back[:3, :3].T @ shift, back.faces,
                        vertex_normals=back.vertex_normals)
    return front, back, alignment


def run(params: FusionParams, *, cloud: Mapping[str, list[Mesh]], state: Mapping[str, list[dict]],
        meta: Mapping[str, dict], model: dict, canon: dict, selection: dict) -> dict:
    front, back, alignment = fuse_group(params, cloud, state, meta, BodyModel.from_arrays(model), canon, selection)
    return {"front": front, "back": back, "alignment": alignment}


STAGE = StageDef(
    name="fusion", fn=run, scope="group",
    inputs=("cloud", "state", "meta", "model", "canon", "selection"),
    outputs={"front": Output("mesh"), "back": Output("mesh", optional=True), "alignment": Output("json")},
    params=FusionParams,
    libraries=("numpy", "open3d", "pykdtree"),
    doc="pose-aligned TSDF fusion of the retrieved frames, front and back (paper section 5)")
