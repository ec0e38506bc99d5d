"""Vertex-face incidence of a triangle mesh: sums of per-face values onto its vertices.

``face_incidence(faces, n) @ per_face`` adds each face's value (F, ...) to its three
corners, one sparse product. Each row's faces are in ascending order, so every vertex's sum
runs in the order ``np.bincount(faces.ravel(), ...)`` takes: the same result to the bit,
several times faster on a mesh whose connectivity is fixed (the body model's).
``face_cross`` is the per-face value most of them sum: the corners' cross product.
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
