"""Ground truth with its own vertices, as a scan or a registered mesh sequence has them.

A synthetic body-model subject's clothed surface has the body model's vertices. Scored
against that vertex set (specs/outputs.md compares *vertex sets*), the body model gets an
advantage no real ground truth gives it: where there is no cloth its vertices coincide
with the ground truth's, and the true body scores a 50-percentile Hausdorff of 0, while
any other mesh of the same surface (the consensus mesh) pays for sampling it elsewhere.
Real ground truth (``../shared/data/meshseq``: pdance's 7061 vertices, about 1.8 cm
apart, nearly uniform) has no such relation to the body model, which puts 70 % of its
vertices on the head, hands and feet.

``isotropic_map`` remeshes a surface once, uniformly (pymeshlab's isotropic explicit
remeshing, vertices reprojected onto the surface), and records each new vertex as a fixed
point of the old surface: barycentric weights of its closest point on the old faces
(``stages.closest``). ``SurfaceMap.carry`` puts those points on any posed copy of the old
mesh, so vertex i is the same point of the body in every frame (what the drift figure
needs) and lies on that frame's surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse

from stages.closest import barycentric_projection


@dataclass(frozen=True)
class SurfaceMap:
    """New vertices as fixed points of an old triangle mesh.

    faces : (F', 3) int32, the new mesh's faces
    weights : (V', V) sparse CSR, each new vertex's barycentric weights on the old
        vertices (three per row, summing to 1)
    """

    faces: np.ndarray
    weights: scipy.sparse.csr_matrix

    def carry(self, vertices: np.ndarray) -> np.ndarray:
        """The new vertices on a copy of the old mesh.

        Parameters
        ----------
        vertices : (V, 3) float, the old mesh's vertices in any pose and frame (metres)

        Returns
        -------
        (V', 3) float64, same frame as ``vertices``
        """
        return np.asarray(self.weights @ np.asarray(vertices, np.float64))


def isotropic_map(vertices: np.ndarray, faces: np.ndarray, edge_m: float, iterations: int = 5) -> SurfaceMap:
    """Remesh a surface uniformly and map the new vertices onto the old faces.

    Parameters
    ----------
    vertices : (V, 3) float, metres (any frame; a rest pose keeps apart what a pose
        might press together)
    faces : (F, 3) int
    edge_m : target edge length, metres (> 0)
    iterations : rounds of pymeshlab's split / collapse / flip / relax, reprojected onto the
        input surface

    Returns
    -------
    SurfaceMap: deterministic given its inputs
    """
    if not edge_m > 0:
        raise ValueError(f"edge_m must be > 0, got {edge_m}")
    import pymeshlab  # the remesher; imported here as only synthesis needs it

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int32)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(v, f))
    # checksurfdist off: that check (refuse an edit that moves the surface more than
    # maxsurfdist) gave one of two meshes from the same input bytes, by what the process had
    # done before (about 1 run in 5 after a synthesis; docs/tracking.md, "Normals and SIHKS's
    # solves"); without it the result was the same in every run. Reprojection puts every
    # vertex back on the input surface, and the map below is of closest points on it.
    ms.meshing_isotropic_explicit_remeshing(iterations=iterations, targetlen=pymeshlab.PureValue(edge_m),
                                            reprojectflag=True, checksurfdist=False)
    m = ms.current_mesh()
    nv = np.array(m.vertex_matrix(), np.float64)   # copies: the MeshSet owns its buffers
    nf = np.array(m.face_matrix(), np.int64)
    used, inv = np.unique(nf.ravel(), return_inverse=True)
    return SurfaceMap(inv.reshape(-1, 3).astype(np.int32), barycentric_projection(v, f, nv[used]))
