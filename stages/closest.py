"""Closest points on a triangle mesh as barycentric weights of its vertices (open3d).

One sparse row per query point: the point's closest point on the mesh written as a convex
combination of its triangle's three vertices, so ``W @ V`` puts the points back on the
mesh, and ``W @ V'`` puts them on any other copy of it (another pose, another frame) at
the same place of the surface.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse

from stages.o3d import o3d


def barycentric_projection(V: np.ndarray, F: np.ndarray, points: np.ndarray) -> scipy.sparse.csr_matrix:
    """Barycentric weights of each point's closest point on a mesh.

    Parameters
    ----------
    V : (N, 3) float, the mesh's vertices (metres, any frame)
    F : (M, 3) int, its triangles
    points : (P, 3) float, same frame as ``V``

    Returns
    -------
    (P, N) sparse CSR, three weights per row (open3d's ``compute_closest_points``
    ``primitive_uvs``: weight 1 - u - v on the triangle's first vertex, u, v on the others)
    """
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(V, np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(F, np.int32))
    scene.add_triangles(mesh)
    ans = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points, np.float32)))
    tri = np.asarray(F)[ans["primitive_ids"].numpy().astype(np.int64)]
    uv = ans["primitive_uvs"].numpy().astype(np.float64)
    bary = np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], -1)
    rows = np.repeat(np.arange(len(points)), 3)
    return scipy.sparse.csr_matrix((bary.ravel(), (rows, tri.ravel())), shape=(len(points), len(V)))
