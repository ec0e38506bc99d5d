"""Vertex-face incidence of a triangle mesh: sums of per-face values onto its vertices.

``face_incidence(faces, n) @ per_face`` adds each face's value (F, ...) to its three
corners, one sparse product. Each row's faces are in ascending order, so every vertex's sum
runs in the order ``np.bincount(faces.ravel(), ...)`` takes: the same result to the bit,
several times faster on a mesh whose connectivity is fixed (the body model's).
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
