"""Vertex-face incidence of a triangle mesh: sums of per-face values onto its vertices.

``face_incidence(faces, n) @ per_face`` adds each face's value (F, ...) to its three
corners, one sparse product. Each row's faces are in ascending order, so every vertex's sum
runs in the order ``np.bincount(faces.ravel(), ...)`` takes: the same result to the bit,
several times faster on a mesh whose connectivity is fixed (the body model's).
``face_cross`` is the per-face value most of them sum: the corners' cross product.
``closed_outward`` tells whether a mesh bounds a volume with its faces turned out.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def face_incidence(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """(N, F) CSR incidence, 1.0 where vertex n is a corner of face f (canonical: each
    row's face indices ascending; a face naming a vertex twice counts it twice)."""
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    n_f = len(f)
    inc = sp.csr_matrix((np.ones(3 * n_f), (f.ravel(), np.repeat(np.arange(n_f), 3))), shape=(n_vertices, n_f))
    inc.sum_duplicates()  # canonical: sorted, one entry per (vertex, face)
    return inc


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Each face's (p1 - p0) x (p2 - p0): twice its area times its unit normal (right-hand
    rule over the face's vertex order), zero for a degenerate face.

    ``vertices`` (N, 3), or (K, N, 3) for K poses of one mesh (each pose's the same as
    alone); ``faces`` (F, 3) int. Returns (F, 3) (or (K, F, 3)), in the vertices' units
    squared. The one place the meshes' face and vertex normals start from.
    """
    v = np.asarray(vertices)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    p0 = v.take(f[:, 0], axis=-2)
    return np.cross(v.take(f[:, 1], axis=-2) - p0, v.take(f[:, 2], axis=-2) - p0)


def closed_outward(vertices: np.ndarray, faces: np.ndarray) -> bool:
    """Whether the mesh is a closed, consistently oriented surface turned outward.

    Closed and consistent: every directed edge (i, j) of the faces (in their vertex order)
    occurs once, and so does its reverse (j, i), in the face across it. Outward: the signed
    volume it encloses, sum p0 . (p1 x p2) / 6, is positive. A few sorts over the 3F
    edges (2 ms on a body model's 14k faces, a quarter of building a ``trimesh.Trimesh`` to
    ask its ``is_watertight`` and ``is_winding_consistent``, and no process of the mesh).

    vertices : (N, 3) float; faces : (F, 3) int.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if not len(f):
        return False
    n = len(v)
    i, j = f.ravel(), f[:, [1, 2, 0]].ravel()
    edges = np.sort(i * n + j)
    reverse = np.sort(j * n + i)
    if np.any(edges[1:] == edges[:-1]) or not np.array_equal(edges, reverse):
        return False
    return float(np.einsum("ij,ij->", v[f[:, 0]], face_cross(v, f))) > 0.0
