"""Mesh helpers shared by the tracking primitives (triangulate, sihks, nricp).

All functions are pure: they take arrays and return new arrays. Vertices are (N, 3)
float arrays in metres, in the camera frame (OpenCV axes: x right, y down, z forward)
unless a function says otherwise; faces are (F, 3) integer vertex indices.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from stages.incidence import face_cross
from stages.o3d import o3d


def check_mesh_arrays(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cast and check a vertex/face pair.

    Returns
    -------
    vertices : (N, 3) float64
    faces : (F, 3) int64, every index in [0, N)
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (N, 3), got {v.shape}")
    if f.size == 0:
        f = np.zeros((0, 3), np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must be (F, 3), got {f.shape}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"face indices must be in [0, {len(v)}), got min {f.min()}, max {f.max()}")
    return v, f


def row_norms(x: np.ndarray) -> np.ndarray:
    """Euclidean norms over the last axis, (..., C) -> (...): ``np.linalg.norm(x, axis=-1)``
    to the bit (the same sum of squares, in the same order, then its square root), without
    its overhead, which on the short rows of 3D points costs more than the sums."""
    x = np.asarray(x)
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (right-hand rule over the face's vertex order) and face areas.

    ``vertices`` (N, 3), or (K, N, 3) for K poses of one mesh (each pose's the same as alone).

    Returns
    -------
    normals : (F, 3) (or (K, F, 3)) float64, unit; zero rows for degenerate (zero-area) faces
    areas : (F,) (or (K, F)) float64, square metres
    """
    cross = face_cross(np.asarray(vertices, dtype=np.float64), faces)
    norm = row_norms(cross)
    with np.errstate(divide="ignore", invalid="ignore"):
        normals = np.where(norm[..., None] > 0, cross / norm[..., None], 0.0)
    return normals, 0.5 * norm


def vertex_normals(vertices: np.ndarray, faces: np.ndarray, *, toward_camera: bool = False,
                   incidence: sp.csr_matrix | None = None) -> np.ndarray:
    """Area-weighted vertex normals.

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    faces : (F, 3) int
    toward_camera : bool
        Flip each normal to face the camera centre (the origin): n . (0 - p) >= 0. Used
        for depth meshes, whose every point was seen from the camera.
    incidence : optional (N, F) :func:`stages.incidence.face_incidence` of ``faces``, made
        once for a fixed connectivity (the body model's): the same normals, faster

    Returns
    -------
    (N, 3) float64, unit. A vertex in no face (or only in degenerate faces) gets the unit
    vector toward the camera, -p / |p| (or +z... -z when p is the origin: (0, 0, -1)).
    """
    v = np.asarray(vertices, dtype=np.float64)
    n = vertex_normals_batch(v[None], faces, incidence=incidence)[0]
    if toward_camera:
        flip = np.einsum("ij,ij->i", n, v) > 0
        n = np.where(flip[:, None], -n, n)
    return n


def vertex_normals_batch(vertices: np.ndarray, faces: np.ndarray,
                         incidence: sp.csr_matrix | None = None) -> np.ndarray:
    """:func:`vertex_normals` of K poses of one mesh at once (each pose's sums in the order
    a single pose's take, so bit for bit the same).

    Parameters
    ----------
    vertices : (K, N, 3) float, metres, camera frame
    faces : (F, 3) int
    incidence : optional (N, F) :func:`stages.incidence.face_incidence` of ``faces``
        (the sums by one sparse product, in the same order: the same normals)

    Returns
    -------
    (K, N, 3) float64, unit (a vertex in no face: the unit vector toward the camera)
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vertices must be (K, N, 3), got {v.shape}")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    K, N = v.shape[:2]
    fn, area = face_normals(v, f)  # (K, F, 3), (K, F)
    weighted = fn * area[..., None]
    if incidence is not None:  # (N, F) @ (F, 3K): each vertex's faces in ascending order, as bincount's
        if incidence.shape != (N, len(f)):
            raise ValueError(f"incidence must be ({N}, {len(f)}), got {incidence.shape}")
        acc = (incidence @ weighted.transpose(1, 0, 2).reshape(len(f), 3 * K)).reshape(N, K, 3).transpose(1, 0, 2)
    else:  # one bincount over the batch: pose k's entries keep their order, so each sum is the same
        idx = (f.ravel()[None, :] + N * np.arange(K)[:, None]).ravel()
        acc = np.stack([np.bincount(idx, np.repeat(weighted[..., c], 3, axis=1).ravel(), minlength=K * N)
                        for c in range(3)], axis=1).reshape(K, N, 3)
    norm_v = row_norms(acc)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = acc / norm_v[..., None]
    kk, ii = np.nonzero(~(norm_v > 0))  # vertices in no face (rare): toward the camera
    if len(kk):
        p = v[kk, ii]
        dist = row_norms(p)
        with np.errstate(divide="ignore", invalid="ignore"):
            out[kk, ii] = np.where(dist[:, None] > 0, -p / dist[:, None], np.array([0.0, 0.0, -1.0]))
    return out


def _first_hits(vertices: np.ndarray, faces: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(R,) float32 distance from the camera centre along each unit direction (R, 3) float32
    to the first face of the mesh (float32 vertices (N, 3), faces (G, 3)); inf for none."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(faces.astype(np.uint32)))
    rays = np.zeros((len(directions), 6), np.float32)
    rays[:, 3:] = directions
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def _rays_that_may_hit(corners: np.ndarray, direction: np.ndarray, reach: np.ndarray, ask: np.ndarray,
                       margin: float = 1e-4) -> np.ndarray:
    """Ids of the asked rays that can meet a triangle with these corners before their reach.

    A triangle wholly in front of the camera (every corner at z > 0) projects into the
    convex hull of its corners' image points x/z, y/z, so a ray whose image point lies
    outside the box around all corners' points (widened by ``margin``, in normalised image
    units) misses it; every point of such a triangle lies at a ray length of at least the
    corners' least z, so a ray whose vertex is no farther than that (``reach``, the
    vertex's distance less the occlusion tolerance) cannot be occluded by it. A ray left
    out would find no hit that changes its vertex's visibility. Corners at z <= 0: every
    asked ray.

    corners : (C, 3) float, metres, camera frame; direction : (N, 3) float32 unit rays;
    reach : (N,) float, metres; ask : (N,) bool. Returns (R,) int64 ray ids, ascending.
    """
    ii = np.flatnonzero(ask)
    z = corners[:, 2]
    if not len(ii) or not len(corners) or z.min() <= 0.0:
        return ii
    ii = ii[reach[ii] > z.min() - 1e-5]  # 1e-5: the float32 scene and its hit distances
    uv = corners[:, :2] / z[:, None]
    lo, hi = uv.min(axis=0) - margin, uv.max(axis=0) + margin
    d = direction[ii].astype(np.float64)
    ahead = d[:, 2] > 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        duv = d[:, :2] / d[:, 2:3]
    inside = np.all((duv >= lo) & (duv <= hi), axis=1)
    return ii[~ahead | inside]


def camera_facing_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) bool: the faces whose front (right-hand rule over their vertex order) faces the
    camera at the origin, ``n . (0 - p0) > 0``: exact for a planar triangle, the same sign
    at every point of it. Edge-on and degenerate faces are not facing.

    vertices : (N, 3) float, metres, camera frame; faces : (F, 3) int.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return np.einsum("ij,ij->i", face_cross(v, f), v[f[:, 0]]) < 0.0


def visible_vertex_masks(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, *,
                         occlusion_tol_m: float = 0.01, closed: bool = False) -> np.ndarray:
    """:func:`visible_vertex_mask` of K poses of one mesh at once.

    The poses of a search differ in a few joints (one limb re-aimed), so most vertices sit
    in the same place in every pose. The first hit along a ray is the nearer of the first
    hits on two sets of faces, so the faces whose vertices do not move over the batch are
    put in one ray-casting scene, built once, and only the faces that move in a scene per
    pose: the same test as :func:`visible_vertex_mask` pose by pose, with most of its
    cost paid once. A vertex that does not move is cast against the still faces once for
    all poses, and the moving faces only against the rays that can meet them before
    their vertex (:func:`_rays_that_may_hit`): the same masks, bit for bit.

    ``closed``: the mesh is a closed surface with its faces turned outward (a body model's),
    seen from outside. A ray from the camera then enters the surface before it can leave
    it, so the first face it meets faces the camera, and the faces turned away can be left
    out of the scene (:func:`camera_facing_faces`): about half the faces, and the ray
    casting's cost is building the scene over them. The masks are the same except where a
    ray grazes a face, or where skinning folds a surface inside out (a sliver whose back
    faces the camera in front of its front). Without ``closed`` (an open mesh: a back face
    may be the first one a ray meets) every face is cast.

    Parameters
    ----------
    vertices : (K, N, 3) float, metres, camera frame (the camera at the origin)
    faces : (F, 3) int
    normals : (K, N, 3) float, unit vertex normals
    occlusion_tol_m : float, metres
    closed : bool, cast against the camera-facing faces only (see above)

    Returns
    -------
    (K, N) bool
    """
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vertices must be (K, N, 3), got {v.shape}")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    K, N = v.shape[:2]
    facing = np.einsum("kij,kij->ki", np.asarray(normals, dtype=np.float64), -v) > 0
    if len(f) == 0 or not facing.any():
        return facing
    dist = row_norms(v)
    ask = facing & (dist > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        direction = (v / dist[..., None]).astype(np.float32)  # as visible_vertex_mask casts its rays
    v32 = v.astype(np.float32)
    still = np.all(v == v[:1], axis=(0, 2))  # (N,) the vertices every pose puts in the same place
    still_faces = still[f].all(axis=1)
    t_hit = np.full((K, N), np.inf, np.float32)
    # a still face faces the camera alike in every pose (its corners are the same)
    cast_still = still_faces & camera_facing_faces(v[0], f) if closed else still_faces
    if cast_still.any():  # the faces that do not move: one scene, all poses' rays in one cast
        # a still vertex's ray is the same in every pose: cast once, not once per pose
        once = np.flatnonzero(ask.any(axis=0) & still)
        kk, ii = np.nonzero(ask & ~still)
        hits = _first_hits(v32[0], f[cast_still], np.concatenate([direction[0, once], direction[kk, ii]]))
        t_hit[:, once] = hits[:len(once)]
        t_hit[kk, ii] = hits[len(once):]
    if not still_faces.all():
        moving = f[~still_faces]
        corners = np.unique(moving)
        for k in range(K):
            ii = _rays_that_may_hit(v[k, corners], direction[k], dist[k] - occlusion_tol_m, ask[k])
            cast = moving[camera_facing_faces(v[k], moving)] if closed else moving
            if len(ii) and len(cast):
                t_hit[k, ii] = np.minimum(t_hit[k, ii], _first_hits(v32[k], cast, direction[k, ii]))
    return ask & (t_hit >= dist - occlusion_tol_m)


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """(3F,) int64 keys i * base + j (i < j) of every face edge, and the base."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    base = int(f.max()) + 1 if f.size else 1
    return e[:, 0] * base + e[:, 1], base


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges of a triangle mesh.

    Returns
    -------
    (E, 2) int64, each row (i, j) with i < j, rows sorted, no duplicates.
    """
    keys, base = _edge_keys(faces)
    keys = np.unique(keys)
    e = np.stack([keys // base, keys % base], axis=1)
    return e[e[:, 0] != e[:, 1]]


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices on an edge that belongs to exactly one face (holes and outer borders).

    Returns
    -------
    (N,) bool
    """
    keys, base = _edge_keys(faces)
    uniq, counts = np.unique(keys, return_counts=True)
    once = uniq[counts == 1]
    mask = np.zeros(n_vertices, bool)
    mask[once // base] = True
    mask[once % base] = True
    return mask


def component_labels(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected-component label of each vertex (a vertex in no face is its own component).

    Returns
    -------
    (N,) int32 labels in [0, n_components)
    """
    e = unique_edges(faces)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, labels = connected_components(adj, directed=False)
    return labels.astype(np.int32)


def cotangent_laplacian(vertices: np.ndarray, faces: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """Cotangent Laplacian (positive semi-definite) and lumped (barycentric) mass.

    Parameters
    ----------
    vertices : (N, 3) float, metres
    faces : (F, 3) int; degenerate faces (zero area) contribute nothing

    Returns
    -------
    L : (N, N) float64 csr, symmetric, L = sum over edges (ij) of w_ij (e_i - e_j)(e_i - e_j)^T
        with w_ij = (cot a_ij + cot b_ij) / 2 (dimensionless)
    mass : (N,) float64, square metres: a third of the area of the faces around each vertex
        (0 for a vertex in no non-degenerate face)
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = len(v)
    _, area = face_normals(v, f)
    f = f[area > 0]
    area = area[area > 0]
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        a, b = v[i] - v[o], v[j] - v[o]
        cot = np.einsum("ij,ij->i", a, b) / (2.0 * area)
        rows.append(i)
        cols.append(j)
        vals.append(0.5 * cot)
    i = np.concatenate(rows)
    j = np.concatenate(cols)
    w = np.concatenate(vals)
    off = sp.coo_matrix((np.concatenate([-w, -w]), (np.concatenate([i, j]), np.concatenate([j, i]))), shape=(n, n))
    diag = np.bincount(i, w, minlength=n) + np.bincount(j, w, minlength=n)
    L = (off + sp.diags(diag)).tocsr()
    return L, _lumped(f, area, n)


def _lumped(faces: np.ndarray, area: np.ndarray, n: int) -> np.ndarray:
    """(n,) a third of each face's ``area`` summed onto its three vertices."""
    return np.bincount(faces.ravel(), np.repeat(area / 3.0, 3), minlength=n)


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) float64 square metres: the lumped (barycentric) mass of :func:`cotangent_laplacian`,
    a third of the area of the faces around each vertex; faces of no area, or with a
    non-finite vertex, count 0."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        _, area = face_normals(v, f)
    keep = area > 0  # False for NaN too
    return _lumped(f[keep], area[keep], len(v))


def visible_vertex_mask(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    *,
    occlusion_tol_m: float = 0.01,
    closed: bool = False,
) -> np.ndarray:
    """Which vertices the camera (at the origin) sees.

    A vertex p with normal n is visible when it faces the camera, n . (0 - p) > 0, and
    the ray from the camera centre toward p hits no face of the mesh more than
    ``occlusion_tol_m`` before reaching p (open3d ``RaycastingScene``). ``closed``: the
    mesh is closed with outward faces, so only its camera-facing faces are cast
    (:func:`visible_vertex_masks`).

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame
    faces : (F, 3) int (no faces: only the facing test applies)
    normals : (N, 3) float, unit vertex normals
    occlusion_tol_m : float, metres

    Returns
    -------
    (N,) bool
    """
    v = np.asarray(vertices, dtype=np.float64)
    return visible_vertex_masks(v[None], faces, np.asarray(normals, dtype=np.float64)[None],
                                occlusion_tol_m=occlusion_tol_m, closed=closed)[0]
