"""A small, fast SMPL-layout model for unit tests: one capsule-like tube per bone.

24 joints in SMPL order and positions close to SMPL's mean T pose (model frame: metres,
Y up, X to the subject's left, Z to the front, pelvis at the origin); 28 tubes (one per
bone, plus end pieces for head, hands and feet) of ``n_around * n_rings`` vertices each
(504 by default). Skinning weights blend smoothly between a bone's joint and its
neighbours near the ends. Shape direction 0 scales the body about the pelvis (height and
girth), 1 thickens every tube (girth), the rest are smooth seeded perturbations. Each
joint is the mean of the first ring of the tubes it owns, so joints follow shape.
"""

from __future__ import annotations

import numpy as np

from stages.body.names import N_BETAS, N_JOINTS, SMPL_PARENTS

# Approximate SMPL mean T-pose joints, metres, pelvis at the origin.
TOY_JOINTS = np.array([
    [0.00, 0.00, 0.00], [0.06, -0.09, 0.00], [-0.06, -0.09, 0.00], [0.00, 0.11, -0.02],
    [0.10, -0.46, 0.00], [-0.10, -0.46, 0.00], [0.00, 0.25, 0.00], [0.09, -0.86, -0.04],
    [-0.09, -0.86, -0.04], [0.00, 0.31, 0.02], [0.12, -0.92, 0.08], [-0.12, -0.92, 0.08],
    [0.00, 0.51, -0.01], [0.08, 0.42, 0.00], [-0.08, 0.42, 0.00], [0.00, 0.60, 0.04],
    [0.18, 0.45, -0.01], [-0.18, 0.45, -0.01], [0.44, 0.43, -0.03], [-0.44, 0.43, -0.03],
    [0.70, 0.44, -0.02], [-0.70, 0.44, -0.02], [0.78, 0.43, -0.02], [-0.78, 0.43, -0.02],
])
TOY_JOINTS.setflags(write=False)

# Leaf joints get an end piece along this direction (metres).
_END_PIECES = {10: (0.0, -0.02, 0.08), 11: (0.0, -0.02, 0.08), 15: (0.0, 0.2, 0.0),
               22: (0.08, 0.0, 0.0), 23: (-0.08, 0.0, 0.0)}


def _radius(owner: int) -> float:
    if owner in (0, 3, 6, 9):
        return 0.09
    if owner in (1, 2, 4, 5):
        return 0.06
    if owner in (12, 15):
        return 0.06
    return 0.04


def _frame(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to d (3,) and to each other."""
    a = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(d, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


def make_toy_model(n_around: int = 6, n_rings: int = 3, with_posedirs: bool = False,
                   seed: int = 0) -> dict[str, np.ndarray]:
    """SMPL-layout arrays of the toy model (feed to ``BodyModel.from_arrays``).

    Parameters
    ----------
    n_around, n_rings : int, vertices around and along each tube (>= 3 and >= 2)
    with_posedirs : bool, fill posedirs with small seeded values (to exercise pose correctives)
    seed : int, seed of the smooth perturbations in shape directions 2..9 (and posedirs)

    Returns
    -------
    dict with v_template (N,3), shapedirs (N,3,10), posedirs (N,3,207), J_regressor (24,N),
    weights (N,24), kintree_table (2,24), f (F,3) int32; N = 28 * n_around * n_rings.
    """
    if n_around < 3 or n_rings < 2:
        raise ValueError(f"need n_around >= 3 and n_rings >= 2, got {n_around}, {n_rings}")
    parents = np.array(SMPL_PARENTS)
    tubes = [(int(parents[j]), TOY_JOINTS[parents[j]], TOY_JOINTS[j], j) for j in range(1, N_JOINTS)]
    tubes += [(j, TOY_JOINTS[j], TOY_JOINTS[j] + np.array(d), -1) for j, d in _END_PIECES.items()]
    ang = 2 * np.pi * np.arange(n_around) / n_around
    s = np.linspace(0.0, 1.0, n_rings)
    verts, weights, radial, faces, first_ring = [], [], [], [], [[] for _ in range(N_JOINTS)]
    for owner, a, b, child in tubes:
        d = b - a
        e1, e2 = _frame(d / np.linalg.norm(d))
        rad = _radius(owner)
        dirs = np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2  # (A,3)
        base = len(verts) and sum(len(v) for v in verts)
        ring_pts = a + s[:, None, None] * d + rad * dirs[None]  # (R,A,3)
        verts.append(ring_pts.reshape(-1, 3))
        radial.append(np.broadcast_to(dirs[None], ring_pts.shape).reshape(-1, 3))
        w = np.zeros((n_rings, N_JOINTS))
        t_end = np.clip((s - 0.6) / 0.4, 0, 1) ** 2 * 0.5 if child >= 0 else np.zeros_like(s)
        t_start = np.clip((0.4 - s) / 0.4, 0, 1) ** 2 * 0.5 if parents[owner] >= 0 else np.zeros_like(s)
        w[:, owner] = 1.0 - t_end - t_start
        if child >= 0:
            w[:, child] += t_end
        if parents[owner] >= 0:
            w[:, parents[owner]] += t_start
        weights.append(np.repeat(w, n_around, axis=0))
        first_ring[owner].extend(range(base, base + n_around))
        i = np.arange(n_rings - 1)[:, None] * n_around
        k = np.arange(n_around)[None]
        k1 = (k + 1) % n_around
        q00, q01, q10, q11 = base + i + k, base + i + k1, base + i + n_around + k, base + i + n_around + k1
        faces.append(np.stack([q00, q01, q11], -1).reshape(-1, 3))
        faces.append(np.stack([q00, q11, q10], -1).reshape(-1, 3))
    v = np.concatenate(verts)
    n = len(v)
    jr = np.zeros((N_JOINTS, n))
    for j, idx in enumerate(first_ring):
        jr[j, idx] = 1.0 / len(idx)
    rng = np.random.default_rng(seed)
    shapedirs = np.zeros((n, 3, N_BETAS))
    shapedirs[:, :, 0] = 0.05 * v  # +5 % scale per unit beta
    shapedirs[:, :, 1] = 0.01 * np.concatenate(radial)
    k = rng.normal(size=(N_BETAS - 2, 3, 3)) * 0.01  # smooth: linear fields of position
    shapedirs[:, :, 2:] = np.einsum("kab,nb->nak", k, v)
    posedirs = np.zeros((n, 3, 207))
    if with_posedirs:
        posedirs = rng.normal(size=(n, 3, 207)) * 1e-3
    kt = np.stack([parents, np.arange(N_JOINTS)])
    return {
        "v_template": v, "shapedirs": shapedirs, "posedirs": posedirs, "J_regressor": jr,
        "weights": np.concatenate(weights), "kintree_table": kt,
        "f": np.concatenate(faces).astype(np.int32),
    }
