"""Batched rotations: axis-angle (rotation vector) <-> rotation matrix, with derivatives;
and the least-squares rigid fit of two point sets (``rigid_fit``, Kabsch).

Conventions
-----------
- An axis-angle vector ``r`` (..., 3) is ``theta * axis`` with ``theta = |r|`` in radians,
  right-handed (counter-clockwise looking down the axis towards the origin).
- A rotation matrix ``R`` (..., 3, 3) acts on column vectors: ``y = R @ x``.
- Leading ``...`` dimensions are batch dimensions; every function serves one item and a batch.
- All functions compute in float64 and never modify their inputs.

The derivative ``dR/dr`` is exact (closed form with a Taylor series near zero), so that
Jacobians built on it match central finite differences to machine precision.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Below this angle (radians) the coefficient functions use their Taylor series; the
# truncation error there is below 1e-17 relative.
_SMALL_ANGLE = 1e-4


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices.

    Parameters
    ----------
    v : (..., 3) float
        Vectors.

    Returns
    -------
    (..., 3, 3) float64
        ``K`` with ``K @ x == cross(v, x)``.
    """
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"skew expects (..., 3) vectors, got shape {v.shape}")
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rodrigues coefficients and their scaled derivatives, (...,) float64 each.

    a = sin(t)/t, b = (1 - cos(t))/t^2, da = a'(t)/t, db = b'(t)/t, safe at t = 0.
    """
    small = theta < _SMALL_ANGLE
    t = np.where(small, 1.0, theta)
    t2 = t * t
    s, c = np.sin(t), np.cos(t)
    a = s / t
    b = (1.0 - c) / t2
    da = (t * c - s) / (t2 * t)
    db = (t * s - 2.0 * (1.0 - c)) / (t2 * t2)
    q = theta * theta
    a = np.where(small, 1.0 - q / 6.0 + q * q / 120.0, a)
    b = np.where(small, 0.5 - q / 24.0 + q * q / 720.0, b)
    da = np.where(small, -1.0 / 3.0 + q / 30.0 - q * q / 840.0, da)
    db = np.where(small, -1.0 / 12.0 + q / 180.0 - q * q / 6720.0, db)
    return a, b, da, db


def axis_angle_to_matrix(r: np.ndarray) -> np.ndarray:
    """Rodrigues' formula.

    Parameters
    ----------
    r : (..., 3) float
        Axis-angle vectors, radians.

    Returns
    -------
    (..., 3, 3) float64
        Rotation matrices ``R = I + a K + b K^2`` with ``K = skew(r)`` (scipy's conversion,
        the same to rounding as the closed form in the derivative below).
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-1:] != (3,):
        raise ValueError(f"axis-angle vectors must be (..., 3), got shape {r.shape}")
    if r.size == 0:
        return np.zeros(r.shape[:-1] + (3, 3))
    return Rotation.from_rotvec(np.array(r.reshape(-1, 3))).as_matrix().reshape(r.shape[:-1] + (3, 3))


# skew(e_i) for the three unit vectors, (3, 3, 3): _E[i] = skew(e_i).
_E = np.stack([skew(np.eye(3)[i]) for i in range(3)])
_E.setflags(write=False)


def axis_angle_to_matrix_with_jacobian(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation matrices and their exact derivatives with respect to the rotation vector.

    Parameters
    ----------
    r : (..., 3) float
        Axis-angle vectors, radians.

    Returns
    -------
    R : (..., 3, 3) float64
        Rotation matrices.
    dR : (..., 3, 3, 3) float64
        ``dR[..., i, :, :] = dR / dr_i``.
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-1:] != (3,):
        raise ValueError(f"axis-angle vectors must be (..., 3), got shape {r.shape}")
    theta = np.linalg.norm(r, axis=-1)
    a, b, da, db = _coefficients(theta)
    K = skew(r)
    K2 = K @ K
    R = np.eye(3) + a[..., None, None] * K + b[..., None, None] * K2
    Kx = K[..., None, :, :]  # (..., 1, 3, 3) broadcast against _E (3, 3, 3)
    # d(K^2)/dr_i = E_i K + K E_i ; d a / dr_i = a'(t) r_i / t = da * r_i
    dK2 = _E @ Kx + Kx @ _E
    ri = r[..., :, None, None]
    dR = (
        a[..., None, None, None] * _E
        + b[..., None, None, None] * dK2
        + (da[..., None, None, None] * ri) * Kx
        + (db[..., None, None, None] * ri) * K2[..., None, :, :]
    )
    return R, dR


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (scipy's robust conversion, angle in [0, pi]).

    Parameters
    ----------
    R : (..., 3, 3) float
        Rotation matrices (orthonormal, det +1).

    Returns
    -------
    (..., 3) float64
        Axis-angle vectors, radians.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {R.shape}")
    batch = R.shape[:-2]
    if R.size == 0:
        return np.zeros(batch + (3,))
    rv = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec()
    return rv.reshape(batch + (3,))


def compose_axis_angle(r_outer: np.ndarray, r_inner: np.ndarray) -> np.ndarray:
    """Rotation vector of ``R(r_outer) @ R(r_inner)``.

    Parameters
    ----------
    r_outer, r_inner : (..., 3) float
        Axis-angle vectors, radians (broadcast against each other).

    Returns
    -------
    (..., 3) float64
    """
    return matrix_to_axis_angle(axis_angle_to_matrix(r_outer) @ axis_angle_to_matrix(r_inner))


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) float64 T_dst_from_src: the least-squares rigid transform (Kabsch, no reflection).

    Parameters
    ----------
    src, dst : (H, 3) float, metres, corresponding points (H >= 1; H < 3 gives a translation)
    """
    a = np.asarray(src, np.float64)
    b = np.asarray(dst, np.float64)
    T = np.eye(4)
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    if len(a) >= 3:
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = cb - T[:3, :3] @ ca
    return T
