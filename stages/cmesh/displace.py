"""A clothed surface as per-vertex offsets along the body normal (the Poisson input's fill;
the body-topology consensus mesh).

A clothed surface near the body is described by one signed offset per body-model vertex:
vertex i of the clothed mesh is ``V[i] + d[i] * n[i]`` (V the posed body, n its outward
unit vertex normals). Offsets are measured by casting each vertex's normal ray at a
surface (the fused front/back surfaces, then the closed Poisson surface); where no
surface answers (the profiles the camera saw at grazing angles only, gaps), the offsets
are interpolated harmonically over the body mesh from the vertices around them (the
paper's "interpolating vertices of SMPL mesh"), and the hands and feet keep offset 0
(taken from the body model). Camera frame, metres, OpenCV axes throughout.

The offsets do two jobs. They give the Poisson reconstruction the profiles and the
extremities (the displaced body fills what no fused point covers), and with
``PoissonParams.topology="body"`` they are the consensus mesh itself: the surface sampled
where the body model samples it, each vertex following its own skinning. The evaluation
compares vertex sets: that option scores better against ground truth laid out like a body
model (dense on head and hands), the Poisson surface's own vertices (the default) against
ground truth sampled by area, as the real mesh sequences are: docs/cmesh.md, "Which
vertices".
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg

from stages.o3d import o3d


def edge_graph(faces: np.ndarray, n_vertices: int) -> scipy.sparse.csr_matrix:
    """(N, N) symmetric 0/1 adjacency of a triangle mesh's edges (float64, CSR)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) and (f.min() < 0 or f.max() >= n_vertices):
        raise ValueError(f"faces index vertices in [{f.min()}, {f.max()}], mesh has {n_vertices}")
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    A = scipy.sparse.coo_matrix((np.ones(len(a)), (a, b)), shape=(n_vertices, n_vertices)).tocsr()
    A = A + A.T
    A.data[:] = 1.0
    return A


def harmonic_fill(values: np.ndarray, known: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Fill unknown per-vertex values by the graph-harmonic interpolation of the known ones.

    Solves ``L_uu x_u = -L_uk x_k`` with the uniform graph Laplacian ``L = D - A`` of the
    mesh's edges: every unknown value is the mean of its neighbours'.

    Parameters
    ----------
    values : (N,) or (N, C) float, the known values (entries at unknown vertices are ignored)
    known : (N,) bool
    faces : (F, 3) int, the mesh (every unknown vertex must be connected to a known one)

    Returns
    -------
    (N,) or (N, C) float64: ``values`` at known vertices, interpolated elsewhere
    """
    x = np.array(values, np.float64)  # a copy: the input is not modified
    k = np.asarray(known, bool)
    if k.shape != (len(x),):
        raise ValueError(f"known must be ({len(x)},), got {k.shape}")
    if k.all():
        return x
    if not k.any():
        raise ValueError("no known value to interpolate from")
    A = edge_graph(faces, len(x))
    L = scipy.sparse.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    u = np.flatnonzero(~k)
    kn = np.flatnonzero(k)
    L_uu = L[u][:, u].tocsc()
    rhs = -(L[u][:, kn] @ x[kn])
    # a component of unknowns with no known neighbour makes L_uu singular: give it zeros
    reach = scipy.sparse.csgraph.connected_components(A, directed=False)[1]
    orphan = ~np.isin(reach[u], reach[kn])
    if orphan.any():
        L_uu = (L_uu + scipy.sparse.diags(orphan.astype(np.float64))).tocsc()
    sol = scipy.sparse.linalg.spsolve(L_uu, rhs)
    x[u] = np.asarray(sol).reshape(x[u].shape)
    return x


def ray_offsets(vertices: np.ndarray, normals: np.ndarray, surfaces: list[tuple[np.ndarray, np.ndarray]],
                inside_m: float, outside_m: float, min_cos: float) -> tuple[np.ndarray, np.ndarray]:
    """Signed offset of a surface along each vertex's normal ray.

    Each ray starts ``inside_m`` below the vertex (``V - inside_m n``) and runs along
    ``n``; its first hit on the union of ``surfaces`` counts when it lies within
    [-inside_m, outside_m] of the vertex and the surface there faces the same way as
    the vertex (cosine of the two normals >= ``min_cos``: not the inner side of another
    limb's cloth).

    Parameters
    ----------
    vertices : (N, 3) float, metres, camera frame (the posed body)
    normals : (N, 3) float, unit outward vertex normals
    surfaces : list of (vertices (V, 3) float, faces (F, 3) int), wound outwards
    inside_m, outside_m : metres, > 0
    min_cos : in [-1, 1]

    Returns
    -------
    offset : (N,) float64, metres (0 where not hit)
    hit : (N,) bool
    """
    v = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    if v.ndim != 2 or v.shape[1] != 3 or n.shape != v.shape:
        raise ValueError(f"vertices and normals must be matching (N, 3), got {v.shape} and {n.shape}")
    scene = o3d.t.geometry.RaycastingScene()
    for sv, sf in surfaces:
        sf = np.asarray(sf, np.uint32).reshape(-1, 3)
        if len(sf):
            scene.add_triangles(o3d.core.Tensor(np.asarray(sv, np.float32)), o3d.core.Tensor(sf))
    if not any(len(np.asarray(sf).reshape(-1, 3)) for _, sf in surfaces):
        return np.zeros(len(v)), np.zeros(len(v), bool)
    rays = np.concatenate([v - inside_m * n, n], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit_n = ans["primitive_normals"].numpy().astype(np.float64)
    with np.errstate(invalid="ignore"):
        offset = t - inside_m
        ok = np.isfinite(t) & (offset <= outside_m) & (np.einsum("ij,ij->i", hit_n, n) >= min_cos)
    return np.where(ok, offset, 0.0), ok


def free_length(vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray, start_m: float = 1e-3) -> np.ndarray:
    """(N,) float64 metres: how far each vertex's normal ray runs before it meets the mesh itself.

    Rays start ``start_m`` out along the normal (off the vertex's own triangles); inf where the
    ray leaves the mesh. Small for vertices inside a cavity (a mouth, an ear, an armpit),
    which a clothed surface cannot be pushed out from by more than (half) this.

    Parameters
    ----------
    vertices, normals : (N, 3) float, metres, unit outward normals; faces : (F, 3) int
    """
    v = np.asarray(vertices, np.float64)
    n = np.asarray(normals, np.float64)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32)))
    rays = np.concatenate([v + start_m * n, n], axis=1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return np.where(np.isfinite(t), t + start_m, np.inf)


def displaced(vertices: np.ndarray, normals: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """(N, 3) float64: ``vertices + offset[:, None] * normals`` (metres, the vertices' frame)."""
    return np.asarray(vertices, np.float64) + np.asarray(offset, np.float64)[:, None] * np.asarray(normals, np.float64)
