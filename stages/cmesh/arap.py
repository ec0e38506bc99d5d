"""Repose the consensus mesh to a tracked frame by as-rigid-as-possible deformation
(paper section 5, "Repositioning of Consensus Mesh").

Consensus-mesh vertices that lie close to the body model in the canonical pose are
handles; each handle follows the body's skinning to the frame's pose
(``skinning.transfer_points``); open3d's ``deform_as_rigid_as_possible`` moves the rest.
A consensus mesh in the body model's topology (``poisson.PoissonParams.topology="body"``,
recognised by its vertex count and faces) has vertex i follow body vertex i, and its handles nearer
their body vertex than ``snap_m`` land on it; any other mesh follows the nearest body
vertices. Camera frame, metres, OpenCV axes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from runner.types import Mesh, Output, StageDef
from stages.body.model import BodyModel
from stages.cmesh.skinning import PosedBody, posed_bodies, transfer_points
from stages.o3d import o3d
from stages.rotation import rigid_fit


@dataclass(frozen=True)
class ArapParams:
    handle_dist_m: float = 0.02   # a consensus vertex within this of the body surface (body topology:
                                  # of its own body vertex) is a handle
    max_handles: int = 0          # keep at most this many handles, evenly spread (0: all)
    iterations: int = 5           # ARAP local/global iterations (10 gave the same figures, docs/cmesh.md)
    snap_m: float = 0.01          # consensus mesh in the body's topology: a handle whose offset from its
                                  # body vertex is shorter than this goes to that body vertex (the paper's
                                  # "highly aligned" vertices); a longer offset is kept (0: all kept)

    def __post_init__(self) -> None:
        if not self.handle_dist_m > 0:
            raise ValueError(f"ArapParams.handle_dist_m must be > 0, got {self.handle_dist_m}")
        if self.snap_m < 0:
            raise ValueError(f"ArapParams.snap_m must be >= 0, got {self.snap_m}")
        if self.max_handles < 0 or self.iterations < 1:
            raise ValueError(f"ArapParams needs max_handles >= 0 and iterations >= 1, got "
                             f"{self.max_handles}, {self.iterations}")


def surface_distance(points: np.ndarray, body: PosedBody) -> np.ndarray:
    """(P,) float64 unsigned distance, metres, from each point to the body's triangles."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(body.vertices.astype(np.float32)),
                        o3d.core.Tensor(body.faces.astype(np.uint32)))
    q = o3d.core.Tensor(np.asarray(points, np.float32).reshape(-1, 3))
    return scene.compute_distance(q).numpy().astype(np.float64)


def select_handles(vertices: np.ndarray, body: PosedBody, params: ArapParams) -> np.ndarray:
    """Consensus vertices close to the body surface.

    Parameters
    ----------
    vertices : (V, 3) float, metres, camera frame, the consensus mesh in the body's pose

    Returns
    -------
    (H,) int64, sorted vertex indices; when ``max_handles`` > 0 and more qualify, an
    evenly strided subset of them
    """
    v = np.asarray(vertices, np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must be (V, 3), got {v.shape}")
    return _spread(np.flatnonzero(surface_distance(v, body) <= params.handle_dist_m), params.max_handles)


def _spread(idx: np.ndarray, budget: int) -> np.ndarray:
    """(H,) int64: ``idx``, or an evenly strided ``budget`` of them when budget > 0 and exceeded."""
    if budget and len(idx) > budget:
        idx = idx[np.linspace(0, len(idx) - 1, budget).round().astype(np.int64)]
    return np.asarray(idx, np.int64)


def deform_arap(vertices: np.ndarray, faces: np.ndarray, handles: np.ndarray,
                targets: np.ndarray, iterations: int) -> np.ndarray:
    """As-rigid-as-possible deformation of a mesh with positional handles (open3d).

    Parameters
    ----------
    vertices : (V, 3) float, metres, the rest shape
    faces : (F, 3) int
    handles : (H,) int, constrained vertex indices (H >= 1)
    targets : (H, 3) float, metres, where the handles go

    Returns
    -------
    (V, 3) float64, metres: the deformed vertices (handles exactly on their targets)
    """
    h = np.asarray(handles, np.int64)
    t = np.asarray(targets, np.float64)
    if h.ndim != 1 or len(h) == 0 or t.shape != (len(h), 3):
        raise ValueError(f"need (H,) handles with (H, 3) targets, H >= 1; got {h.shape} and {t.shape}")
    # open3d wants writeable arrays (a body model's faces are read-only): copies
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.array(faces, np.int32)))
    out = mesh.deform_as_rigid_as_possible(o3d.utility.IntVector(h.tolist()),
                                           o3d.utility.Vector3dVector(t), max_iter=iterations)
    return np.asarray(out.vertices, np.float64).copy()


def repose(vertices: np.ndarray, faces: np.ndarray, canonical: PosedBody, target: PosedBody,
           params: ArapParams) -> tuple[np.ndarray, np.ndarray]:
    """The consensus mesh carried from the canonical pose to a frame's pose.

    Parameters
    ----------
    vertices : (V, 3) float, metres, camera frame, consensus mesh in the canonical pose
    faces : (F, 3) int
    canonical, target : PosedBody of one body model in the canonical and the frame's pose

    Returns
    -------
    vertices_posed : (V, 3) float64, metres, camera frame, in the frame's pose
    handles : (H,) int64, the handle vertices used (empty: no vertex near the body,
        and the mesh then follows the skinning vertex by vertex)
    """
    v = np.asarray(vertices, np.float64)
    # a consensus mesh in the body's topology (poisson.PoissonParams.topology="body"): vertex i
    # follows body vertex i's skinning; any other mesh: each vertex follows its nearest body vertex
    own = len(v) == len(canonical.vertices) and np.array_equal(faces, canonical.faces)
    if own:
        near = np.flatnonzero(np.linalg.norm(v - canonical.vertices, axis=1) <= params.handle_dist_m)
        handles = _spread(near, params.max_handles)
    else:
        handles = select_handles(v, canonical, params)
    if len(handles) == 0:
        moved, _, _ = transfer_points(v, canonical, target, index=np.arange(len(v)) if own else None)
        return moved, handles
    if own:
        # where the consensus mesh lies within snap_m of the body, the tracked body (fitted to
        # this very frame's points) is taken as right: a tracker that refits the shape every
        # frame absorbs tight clothes, and adding the canonical frame's offset again there
        # counts them twice (measured: docs/cmesh.md)
        offset = v[handles] - canonical.vertices[handles]
        keep = (np.linalg.norm(offset, axis=1) >= params.snap_m)[:, None]
        targets, _, _ = transfer_points(canonical.vertices[handles] + keep * offset, canonical, target,
                                        index=handles)
    else:
        targets, _, _ = transfer_points(v[handles], canonical, target)
    # open3d's ARAP starts from the rest shape: move it rigidly onto the handles' targets
    # first (ARAP's energy is rigid-invariant), so the iterations spend themselves on the
    # articulation, not on a global turn of the subject
    T_target_from_canon = rigid_fit(v[handles], targets)
    v_aligned = v @ T_target_from_canon[:3, :3].T + T_target_from_canon[:3, 3]
    return deform_arap(v_aligned, faces, handles, targets, params.iterations), handles


# ---------------------------------------------------------------------- runner entry point
def repose_frame(params: ArapParams, cmesh: Mesh, canon: Mapping[str, np.ndarray], state: Mapping[str, np.ndarray],
                 model: BodyModel) -> Mesh:
    """The consensus mesh reposed to one tracked frame (Mesh, camera frame, metres)."""
    canonical, target = posed_bodies(
        model, np.stack([np.asarray(canon["front_pose"], np.float64), np.asarray(state["pose"], np.float64)]),
        np.stack([np.asarray(canon["betas"], np.float64), np.asarray(state["betas"], np.float64)]),
        np.stack([np.asarray(canon["trans"], np.float64), np.asarray(state["trans"], np.float64)]))
    v, _ = repose(cmesh.vertices, cmesh.faces, canonical, target, params)
    return Mesh(v, cmesh.faces)


def run(params: ArapParams, *, cmesh: Mesh, canon: dict, state: dict, model: dict) -> dict:
    return {"cmesh_posed": repose_frame(params, cmesh, canon, state, BodyModel.from_arrays(model))}


STAGE = StageDef(
    name="arap", fn=run, scope="frame", inputs=("cmesh", "canon", "state", "model"),
    outputs={"cmesh_posed": Output("mesh")}, params=ArapParams,
    libraries=("numpy", "open3d", "pykdtree"),
    doc="consensus mesh reposed to each tracked frame by ARAP with body-following handles")
