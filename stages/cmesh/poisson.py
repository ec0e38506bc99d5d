"""Stitch the fused front and back surfaces with the body model and Poisson-reconstruct
one closed surface (paper section 5, "Stitching everything together").

The back surface (already re-posed to the front pose) joins the front surface; the body
model in the front pose, pushed out by offsets interpolated from the fused surfaces, fills
what neither covers (the left and right profiles) and replaces the hands and feet (which
the sensor resolves poorly); screened Poisson reconstruction closes the surface, which is
cleaned to one closed 2-manifold component. By default (``topology="poisson"``, the
paper's) the consensus mesh is the Poisson surface with its own vertices, decimated to a
budget (about uniform, 1.5-2 cm apart); ``topology="body"`` samples that surface at the
body model's vertices instead (``displace.py``), which scores better against ground
truth laid out like a body model (its own vertices, or a registration in a body model's
layout); docs/cmesh.md, "Which vertices".
Camera frame, metres, OpenCV axes throughout.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Mapping

import numpy as np
import pymeshlab
import scipy.sparse
import scipy.sparse.csgraph
import trimesh
from pykdtree.kdtree import KDTree

from runner.types import Mesh, Output, StageDef
from stages.body.model import BodyModel
from stages.cmesh.displace import displaced, free_length, harmonic_fill, ray_offsets
from stages.cmesh.skinning import posed_bodies, transfer_points
from stages.o3d import o3d

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PoissonParams:
    depth: int = 8                  # screened Poisson octree depth
    cover_radius_m: float = 0.03    # a body vertex with no fused point this near is filled in
    extremity_weight: float = 0.5   # a body vertex whose weight on hand/foot joints exceeds this is taken from the body
    target_vertices: int = 8000     # decimate the result to about this many vertices (0: keep)
    backend: str = "open3d"         # screened Poisson implementation: "open3d" or "pymeshlab"
    topology: str = "poisson"       # "poisson": the Poisson surface's own vertices (the paper's); "body":
                                    # that surface sampled at the body model's vertices (displace.py)
    inside_m: float = 0.03          # offsets along the body normal are sought from this far inside ...
    outside_m: float = 0.10         # ... to this far outside the body surface
    min_cos: float = 0.5            # a surface counts only where it faces like the body (cosine of normals)
    part_radius_m: float = 0.05     # guard: a body part is kept when a share of its (displaced) vertices ...
    part_min_share: float = 0.2     # ... at least this large lies this near the cleaned surface
    retake_levels: int = 2          # a part lost anyway: Poisson again with it and its parent parts from the
                                    # displaced body, up this many levels of the kinematic tree (0: no retry)

    def __post_init__(self) -> None:
        if not 4 <= self.depth <= 12:
            raise ValueError(f"PoissonParams.depth must be in [4, 12], got {self.depth}")
        if not self.cover_radius_m > 0:
            raise ValueError(f"PoissonParams.cover_radius_m must be > 0, got {self.cover_radius_m}")
        if self.backend not in ("open3d", "pymeshlab"):
            raise ValueError(f"PoissonParams.backend must be 'open3d' or 'pymeshlab', got {self.backend!r}")
        if self.topology not in ("body", "poisson"):
            raise ValueError(f"PoissonParams.topology must be 'body' or 'poisson', got {self.topology!r}")
        if not (self.inside_m > 0 and self.outside_m > 0):
            raise ValueError(f"PoissonParams.inside_m and outside_m must be > 0, got {self.inside_m}, {self.outside_m}")
        if self.target_vertices < 0:
            raise ValueError(f"PoissonParams.target_vertices must be >= 0, got {self.target_vertices}")
        if self.retake_levels < 0:
            raise ValueError(f"PoissonParams.retake_levels must be >= 0, got {self.retake_levels}")
        if not (self.part_radius_m > 0 and 0 <= self.part_min_share <= 1):
            raise ValueError(f"PoissonParams.part_radius_m must be > 0 and part_min_share in [0, 1], got "
                             f"{self.part_radius_m}, {self.part_min_share}")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float64 unit area-weighted vertex normals of a closed mesh, turned outwards.

    The winding is taken as outward when the mesh's signed volume is positive, else the
    normals are negated (a body model brought into the camera frame keeps its winding under
    a rotation, but a user's file may be wound either way).
    """
    m = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=False)
    n = np.array(m.vertex_normals, np.float64)
    return -n if m.volume < 0 else n


def extremity_mask(weights: np.ndarray, joints: np.ndarray, threshold: float) -> np.ndarray:
    """(N,) bool: body vertices whose summed skinning weight on ``joints`` exceeds ``threshold``.

    Parameters
    ----------
    weights : (N, J) float, skinning weights
    joints : (K,) int, joint indices (the wrists, hands, ankles and feet)
    """
    w = np.asarray(weights, np.float64)
    return w[:, np.asarray(joints, np.int64)].sum(axis=1) > threshold


def assemble_points(surfaces: list[tuple[np.ndarray, np.ndarray]], body_vertices: np.ndarray,
                    body_normals: np.ndarray, body_extremity: np.ndarray, cover_radius_m: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Oriented points for Poisson: fused surfaces, body fill-in, body hands and feet.

    Parameters
    ----------
    surfaces : list of (points (P, 3) float, normals (P, 3) float): fused surfaces in the
        front pose, metres, camera frame, normals pointing out of the body
    body_vertices, body_normals : (N, 3) float, the body model in the front pose, outward normals
    body_extremity : (N,) bool, body vertices of hands and feet
    cover_radius_m : a body vertex farther than this from every fused point is filled in

    Returns
    -------
    points : (M, 3) float64, metres, camera frame
    normals : (M, 3) float64, unit
    """
    bv = np.asarray(body_vertices, np.float64)
    bn = np.asarray(body_normals, np.float64)
    ext = np.asarray(body_extremity, bool)
    if bn.shape != bv.shape or ext.shape != (len(bv),):
        raise ValueError(f"body arrays disagree: vertices {bv.shape}, normals {bn.shape}, mask {ext.shape}")
    pts = [np.asarray(p, np.float64).reshape(-1, 3) for p, _ in surfaces]
    nrm = [np.asarray(n, np.float64).reshape(-1, 3) for _, n in surfaces]
    P = np.concatenate(pts) if pts else np.zeros((0, 3))
    N = np.concatenate(nrm) if nrm else np.zeros((0, 3))
    if P.shape != N.shape:
        raise ValueError(f"surface points {P.shape} and normals {N.shape} disagree")
    # a fused vertex of no triangle (or of degenerate ones only) has no normal: Poisson calls it bad data
    good = np.isfinite(P).all(axis=1) & (np.linalg.norm(N, axis=1) > 1e-6)
    P, N = P[good], N[good]
    if len(P):
        _, nearest_body = KDTree(bv).query(P, k=1)
        keep = ~ext[nearest_body]
        P, N = P[keep], N[keep]
    covered = np.zeros(len(bv), bool)
    if len(P):
        dist, _ = KDTree(P).query(bv, k=1)
        covered = dist <= cover_radius_m
    fill = ext | ~covered
    points = np.concatenate([P, bv[fill]])
    normals = np.concatenate([N, bn[fill]])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return points, normals


def screened_poisson(points: np.ndarray, normals: np.ndarray, depth: int, backend: str = "open3d"
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Screened Poisson surface of oriented points (Kazhdan and Hoppe 2013).

    Parameters
    ----------
    points, normals : (M, 3) float, metres; normals unit, outward
    depth : octree depth
    backend : "open3d" (``create_from_point_cloud_poisson``, one thread) or "pymeshlab"
        (``generate_surface_reconstruction_screened_poisson``). Measured here on 6k points at
        depth 7 with the machine shared: open3d 1.4 s, pymeshlab 7-33 s (its two OpenMP threads
        suffer most from contention), so open3d is the default.

    Returns
    -------
    vertices : (V, 3) float64, metres
    faces : (F, 3) int32
    """
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    if len(P) < 4 or P.shape != N.shape:
        raise ValueError(f"Poisson needs >= 4 oriented points, got points {P.shape}, normals {N.shape}")
    if backend == "open3d":
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
        pc.normals = o3d.utility.Vector3dVector(N)
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pc, depth=depth, n_threads=1)
        return np.asarray(mesh.vertices, np.float64).copy(), np.asarray(mesh.triangles, np.int32).copy()
    if backend == "pymeshlab":
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=P, v_normals_matrix=N))
        ms.generate_surface_reconstruction_screened_poisson(depth=depth, preclean=False, threads=1)
        m = ms.current_mesh()
        # copy out before the MeshSet is collected (DESIGN.md: the arrays read as empty after)
        return np.array(m.vertex_matrix(), np.float64), np.array(m.face_matrix(), np.int32)
    raise ValueError(f"unknown Poisson backend {backend!r}; expected 'open3d' or 'pymeshlab'")


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (vertex-)connected component with the most faces, unreferenced vertices dropped."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        raise ValueError("mesh has no faces")
    n = len(vertices)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    keep = face_label == np.bincount(face_label).argmax()
    return _compact(vertices, f[keep])


def is_closed_manifold(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """True when the mesh is one connected, closed, consistently wound 2-manifold.

    Closed and edge-manifold: every undirected edge is shared by exactly two faces, used
    once in each direction. Vertex-manifold: the faces around every vertex form one fan
    (checked by open3d). One component: face adjacency is connected.
    """
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return False
    n = int(f.max()) + 1
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    directed = a * n + b
    if len(np.unique(directed)) != len(directed):
        return False  # an edge used twice in one direction: inconsistent winding or non-manifold
    _, ucounts = np.unique(np.minimum(a, b) * n + np.maximum(a, b), return_counts=True)
    if not np.all(ucounts == 2):
        return False
    graph = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    if np.unique(labels[a]).size != 1:
        return False
    om = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, np.float64)),
                                   o3d.utility.Vector3iVector(f.astype(np.int32)))
    return bool(om.is_vertex_manifold())


def clean_closed(vertices: np.ndarray, faces: np.ndarray, rounds: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Clean a Poisson surface to one closed 2-manifold component.

    Keeps the largest component; while it is not closed and manifold (a few edges of
    marching cubes' ambiguous cells are shared by four faces), cuts out the faces within
    two rings of every edge of more than two faces (from the second round on: of every
    edge still defective), closes the holes, repairs what non-manifold vertices remain and
    re-winds the faces coherently (pymeshlab; measured here: a closed hole was sometimes
    wound backwards), then keeps the largest component again; at most ``rounds`` times.

    The cut comes first because pymeshlab's non-manifold edge repair, run on such edges
    themselves, depends on the order of the faces. On one pdance_back Poisson surface
    (21 Dec, sixteenth; 15 defective vertices) it left 3 of 6 orders of the same
    triangles beyond repair, and it had kept the upper body alone in 3 of 4 rebuilds
    (when the TSDF's vertex order still changed from run to run); cutting first closed
    all 6 orders into the same surface.

    Raises
    ------
    ValueError
        when the repaired surface still is not a closed 2-manifold.
    """
    v, f = largest_component(vertices, faces)
    for r in range(rounds):
        if is_closed_manifold(v, f):
            return v, f
        # round 0: edges of more than two faces; later: any edge a previous round left defective
        defects = _defect_vertices(f, nonmanifold_only=r == 0)
        if len(defects):
            v, f = largest_component(v, _drop_around(f, defects, rings=2))
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
        ms.set_selection_none(allfaces=True, allverts=True)  # hole closing must not see stray flags
        ms.meshing_remove_duplicate_faces()
        ms.meshing_repair_non_manifold_edges()
        ms.meshing_repair_non_manifold_vertices()
        ms.meshing_close_holes(maxholesize=1000, selected=False)
        ms.meshing_re_orient_faces_coherently()  # closed holes may come wound against their rim
        m = ms.current_mesh()
        v, f = largest_component(np.array(m.vertex_matrix(), np.float64), np.array(m.face_matrix(), np.int64))
    if not is_closed_manifold(v, f):
        raise ValueError(f"Poisson surface ({len(v)} vertices, {len(f)} faces) is not a closed "
                         f"2-manifold after {rounds} rounds of repair")
    return v, f


def _defect_vertices(faces: np.ndarray, nonmanifold_only: bool = False) -> np.ndarray:
    """(K,) int64: vertices of edges that are not shared by exactly two faces wound oppositely
    (``nonmanifold_only``: of edges shared by more than two faces; not a hole's rim, not a
    face wound against its neighbours, which hole closing and re-winding mend in place)."""
    f = np.asarray(faces, np.int64)
    n = int(f.max()) + 1
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    _, inv, cnt = np.unique(np.minimum(a, b) * n + np.maximum(a, b), return_inverse=True, return_counts=True)
    if nonmanifold_only:
        bad = cnt[inv] > 2
        return np.unique(np.concatenate([a[bad], b[bad]]))
    _, dinv, dcnt = np.unique(a * n + b, return_inverse=True, return_counts=True)
    bad = (cnt[inv] != 2) | (dcnt[dinv] > 1)
    return np.unique(np.concatenate([a[bad], b[bad]]))


def _drop_around(faces: np.ndarray, vertices: np.ndarray, rings: int) -> np.ndarray:
    """The faces that do not touch ``vertices`` or their ``rings``-ring neighbourhood."""
    f = np.asarray(faces, np.int64)
    mark = np.zeros(int(f.max()) + 1, bool)
    mark[np.asarray(vertices, np.int64)] = True
    for _ in range(rings):
        mark[f[mark[f].any(axis=1)].ravel()] = True
    return f[~mark[f].any(axis=1)]


def decimate_closed(vertices: np.ndarray, faces: np.ndarray, target_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to about ``target_vertices`` that keeps a closed 2-manifold closed.

    open3d's quadric decimation first (0.3 s on a 14k-vertex Poisson surface here); when
    its result is not one closed 2-manifold, pymeshlab's edge collapse with
    ``preservetopology`` (1-2.5 s); when neither is, the input is returned.
    (fast-simplification, though faster still, left non-manifold edges on Poisson surfaces.)

    Parameters
    ----------
    vertices : (V, 3) float, metres; faces : (F, 3) int, one closed 2-manifold
    target_vertices : int (<= 0 or >= V: no decimation)

    Returns
    -------
    vertices (V', 3) float64, faces (F', 3) int32
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int32)
    if target_vertices <= 0 or len(v) <= target_vertices:
        return v, f
    n_faces = 2 * target_vertices - 4  # a closed genus-0 triangle mesh has F = 2 V - 4
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.copy()))
    small = mesh.simplify_quadric_decimation(n_faces)
    v2, f2 = _compact(np.asarray(small.vertices, np.float64), np.asarray(small.triangles, np.int64))
    if is_closed_manifold(v2, f2):
        return v2, f2
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    ms.meshing_decimation_quadric_edge_collapse(targetfacenum=n_faces, preservetopology=True,
                                                preservenormal=True, qualitythr=0.5)
    m = ms.current_mesh()
    v2, f2 = _compact(np.array(m.vertex_matrix(), np.float64), np.array(m.face_matrix(), np.int64))
    if is_closed_manifold(v2, f2):
        return v2, f2
    return v, f


class LostPartsError(ValueError):
    """The cleaned Poisson surface does not cover some body parts (:func:`lost_parts`);
    ``parts`` lists them (joint indices)."""

    def __init__(self, message: str, parts: list[int]):
        super().__init__(message)
        self.parts = parts


def consensus_surface(surfaces: list[tuple[np.ndarray, np.ndarray]], body_vertices: np.ndarray,
                      body_faces: np.ndarray, body_extremity: np.ndarray, params: PoissonParams,
                      body_parts: np.ndarray | None = None, parents: np.ndarray | None = None,
                      part_names: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The consensus mesh from fused surfaces and the body model, all in the front pose.

    ``body_parts`` ((N,) int, each body vertex's part): when given, the cleaned surface must
    cover every part (:func:`lost_parts`), else :class:`LostPartsError`. With ``parents``
    ((J,) int, the kinematic tree, -1 for the root) a lost part is retaken first: the body
    takes over the lost parts and their parent parts (the fused points over them dropped, as
    on the hands and feet) and Poisson runs again, up to ``params.retake_levels`` levels up the
    tree. A hand the Poisson surface left as an island of its own (the fused forearm tracked
    a few centimetres off the body's, so the body's hand did not meet it) comes back joined
    through the body's forearm. ``part_names`` name the parts in the log and the error (else
    their indices).

    Returns
    -------
    vertices : (V, 3) float64, metres, camera frame, front canonical pose
    faces : (F, 3) int32, one closed 2-manifold component, wound outwards

    Raises
    ------
    ValueError
        when the surface cannot be repaired to a closed 2-manifold, or (LostPartsError) loses
        a body part
    """
    bn = vertex_normals(body_vertices, body_faces)

    def named(parts) -> str:
        return ", ".join(part_names[j] if part_names is not None else str(j) for j in sorted(parts))

    taken = np.asarray(body_extremity, bool)
    retaken: set[int] = set()
    levels = params.retake_levels if parents is not None else 0
    for attempt in range(levels + 1):
        P, N = assemble_points(surfaces, body_vertices, bn, taken, params.cover_radius_m)
        v, f = screened_poisson(P, N, params.depth, params.backend)
        v, f = clean_closed(v, f)
        if body_parts is None:
            break
        lost = lost_parts(body_vertices, body_parts, v, params.part_radius_m, params.part_min_share)
        if not len(lost):
            if retaken:
                log.warning("the Poisson surface lost body parts until they were taken from the body model: "
                            "%s come from the (displaced) body", named(retaken))
            break
        if attempt == levels:
            raise LostPartsError(f"the cleaned Poisson surface ({len(v)} vertices, {np.ptp(v[:, 1]):.2f} m "
                                 f"tall) does not cover body parts {lost.tolist()} ({named(lost)})"
                                 + (f"; {named(retaken)} retaken from the body model" if retaken else ""),
                                 lost.tolist())
        # the lost parts and one level more of their ancestors come from the body model
        retaken |= {int(j) for j in lost}
        retaken |= {int(parents[j]) for j in retaken if parents[j] >= 0}
        taken = taken | np.isin(body_parts, sorted(retaken))
    v, f = decimate_closed(v, f, params.target_vertices)
    if trimesh.Trimesh(v, f, process=False).volume < 0:
        f = f[:, ::-1].copy()
    return v, f.astype(np.int32)


def lost_parts(body_vertices: np.ndarray, parts: np.ndarray, surface_vertices: np.ndarray, radius_m: float,
               min_share: float) -> np.ndarray:
    """Body parts the surface does not cover: the guard after the cleanup, which keeps the
    largest component (a surface split in two keeps one piece, a whole limb lost).

    Parameters
    ----------
    body_vertices : (N, 3) float, metres: the body model displaced onto the fused surfaces
        (where the consensus mesh should be), front pose, camera frame
    parts : (N,) int, each vertex's body part (its joint of largest skinning weight)
    surface_vertices : (V, 3) float, metres: the cleaned surface's vertices (dense: before
        decimation)
    radius_m, min_share : a part is covered when at least ``min_share`` of its vertices lie
        within ``radius_m`` of a surface vertex

    Returns
    -------
    (K,) int64, the parts not covered, ascending (empty: all covered)
    """
    d, _ = KDTree(np.asarray(surface_vertices, np.float64)).query(np.asarray(body_vertices, np.float64), k=1)
    parts = np.asarray(parts, np.int64)
    n = np.bincount(parts)
    near = np.bincount(parts, weights=(d <= radius_m).astype(np.float64), minlength=len(n))
    return np.flatnonzero((n > 0) & (near < min_share * np.maximum(n, 1)))


def _compact(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used, inv = np.unique(np.asarray(faces, np.int64).ravel(), return_inverse=True)
    return np.asarray(vertices, np.float64)[used], inv.reshape(-1, 3).astype(np.int32)


# ---------------------------------------------------------------------- runner entry point
EXTREMITY_JOINTS = ("left_wrist", "right_wrist", "left_hand", "right_hand",
                    "left_ankle", "right_ankle", "left_foot", "right_foot")


def consensus_mesh(params: PoissonParams, front: Mesh, back: Mesh | None, model: BodyModel,
                   canon: Mapping[str, np.ndarray]) -> Mesh:
    """The subject's consensus mesh from its fused front and back surfaces.

    1. The back surface is carried to the front pose; both are wound outwards.
    2. Offsets along the body normals to them (``displace.ray_offsets``); where neither
       answers (the profiles), offsets interpolated over the body (``harmonic_fill``);
       hands and feet get offset 0 (from the body model).
    3. Screened Poisson of the fused points (not on hands and feet) plus the displaced body
       where no fused point is near (the filled profiles, hands and feet), cleaned to one
       closed 2-manifold component. A body part the cleaned surface does not cover (a hand
       left an island of its own) is taken from the displaced body with its parent parts, and
       Poisson runs again (``retake_levels``); still lost, the displaced body stands (with a
       warning) when the body model is closed.
    4. ``topology="poisson"`` (default): the Poisson surface itself, decimated to
       ``target_vertices``. ``topology="body"``: the body model's vertices moved along their
       normals onto that surface (offsets of step 2 where a ray misses it; 0 on hands and
       feet): the body's closed topology, vertex i over body vertex i.

    Parameters
    ----------
    front : Mesh in the front canonical pose (vertex normals out of the body)
    back : Mesh in the back canonical pose, or None (no back frames: the body model fills the back)
    canon : retrieve's canonical parameters (front_pose, back_pose, betas, trans)

    Returns
    -------
    Mesh in the front canonical pose, camera frame: one closed 2-manifold component
    """
    body_front, body_back = posed_bodies(model, np.stack([canon["front_pose"], canon["back_pose"]]),
                                         canon["betas"], canon["trans"])
    bv, faces = body_front.vertices, body_front.faces
    bn = vertex_normals(bv, faces)
    ext = extremity_mask(model.weights, [model.joint_names.index(j) for j in EXTREMITY_JOINTS],
                         params.extremity_weight)
    surfaces, meshes = [], []
    for mesh, body in ((front, body_front), (back, body_back)):
        if mesh is None:
            continue
        n = mesh.vertex_normals
        if n is None:
            n = vertex_normals(mesh.vertices, mesh.faces)
        p, n, _ = transfer_points(mesh.vertices, body, body_front, normals=n)
        surfaces.append((p, n))
        meshes.append((p, mesh.faces))
    # a vertex whose normal ray meets the body itself (a cavity such as the mouth, an armpit, between
    # touching thighs) is pushed out by at most half that gap: its ray would otherwise reach the
    # clothes of the other side
    room = 0.5 * free_length(bv, bn, faces)
    d, hit = ray_offsets(bv, bn, meshes, params.inside_m, params.outside_m, params.min_cos)
    hit &= d <= room
    d = np.minimum(harmonic_fill(np.where(ext, 0.0, d), hit | ext, faces), room)
    filled = displaced(bv, bn, d)
    body_closed = is_closed_manifold(bv, faces)
    body_topology = params.topology == "body" and body_closed
    try:
        v, f = consensus_surface(surfaces, filled, faces, ext,
                                 replace(params, target_vertices=0 if body_topology else params.target_vertices),
                                 body_parts=np.argmax(model.weights, axis=1), parents=model.parents,
                                 part_names=list(model.joint_names))
    except ValueError as exc:
        if not body_closed:
            raise exc from None
        # Poisson surface beyond repair or missing a part: the displaced body of step 2 stands
        log.warning("%s; the consensus mesh is the body model moved onto the fused surfaces instead", exc)
        if not body_topology:
            v, f = filled, np.asarray(faces, np.int32)
            return Mesh(v, f, vertex_normals=vertex_normals(v, f).astype(np.float32))
        v, f = filled, np.zeros((0, 3), np.int32)
    if body_topology:
        d_s, hit_s = ray_offsets(bv, bn, [(v, f)], params.inside_m, params.outside_m, params.min_cos)
        d = np.where(ext, 0.0, np.minimum(np.where(hit_s, d_s, d), room))
        v, f = displaced(bv, bn, d), np.asarray(faces, np.int32)
    return Mesh(v, f, vertex_normals=vertex_normals(v, f).astype(np.float32))


def run(params: PoissonParams, *, front: Mesh, back: Mesh | None, model: dict, canon: dict) -> dict:
    return {"cmesh": consensus_mesh(params, front, back, BodyModel.from_arrays(model), canon)}


STAGE = StageDef(
    name="poisson", fn=run, scope="group", inputs=("front", "back", "model", "canon"),
    outputs={"cmesh": Output("mesh")}, params=PoissonParams,
    libraries=("numpy", "scipy", "pymeshlab", "trimesh", "open3d", "pykdtree"),
    doc="stitch front, back and body model; screened Poisson; one closed 2-manifold (paper section 5)")
