"""Joint limits: the documented table ``data/joint_limits.csv`` as (72,) bounds in radians.

The package reads it as ``stages/body/joint_limits.csv``, a link to ``data/`` in the
repository and the file itself in the built wheel (pyproject.toml's package data).

A bound applies to one component of one joint's axis-angle vector (see the table's header
for the axes and signs). Used by IK (a step that leaves the bounds is rejected) and by
refinement (the paper's E2 = sum |theta - clamp(theta)|^2).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from stages.body.names import JOINT_INDEX, N_JOINTS, N_POSE

DEFAULT_LIMITS_CSV = Path(__file__).resolve().with_name("joint_limits.csv")
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True, eq=False)
class JointLimits:
    """lower, upper : (72,) float64 radians, pose layout (joint-major, x y z)."""

    lower: np.ndarray
    upper: np.ndarray

    def clamp(self, pose: np.ndarray) -> np.ndarray:
        """(..., 72) pose clamped into the bounds (the paper's f(theta)); a new array."""
        return np.clip(np.asarray(pose, dtype=np.float64), self.lower, self.upper)

    def violation(self, pose: np.ndarray) -> np.ndarray:
        """(..., 72) pose - clamp(pose): zero inside the bounds."""
        pose = np.asarray(pose, dtype=np.float64)
        return pose - self.clamp(pose)

    def contains(self, pose: np.ndarray, tol: float = 0.0) -> np.ndarray:
        """(...,) bool: every component within the bounds (plus tol radians)."""
        pose = np.asarray(pose, dtype=np.float64)
        return np.all((pose >= self.lower - tol) & (pose <= self.upper + tol), axis=-1)


def load_joint_limits(path: str | Path = DEFAULT_LIMITS_CSV) -> JointLimits:
    """Read a limits table (``joint,axis,min_deg,max_deg``; ``#`` comment lines).

    Every joint and axis must appear exactly once, with min <= max.
    """
    path = Path(path)
    lo = np.full(N_POSE, np.nan)
    hi = np.full(N_POSE, np.nan)
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(ln for ln in fh if not ln.startswith("#"))]
    for r in rows:
        joint, axis = r["joint"].strip(), r["axis"].strip()
        if joint not in JOINT_INDEX or axis not in _AXES:
            raise ValueError(f"{path.name}: unknown joint/axis {joint!r}/{axis!r}")
        k = 3 * JOINT_INDEX[joint] + _AXES[axis]
        if not np.isnan(lo[k]):
            raise ValueError(f"{path.name}: {joint}/{axis} given twice")
        lo[k], hi[k] = float(r["min_deg"]), float(r["max_deg"])
        if lo[k] > hi[k]:
            raise ValueError(f"{path.name}: {joint}/{axis} min {lo[k]} > max {hi[k]}")
    if np.isnan(lo).any():
        missing = sorted({f"{list(JOINT_INDEX)[k // 3]}/{'xyz'[k % 3]}" for k in np.flatnonzero(np.isnan(lo))})
        raise ValueError(f"{path.name}: no limits for {missing}")
    lower, upper = np.deg2rad(lo), np.deg2rad(hi)
    lower.setflags(write=False)
    upper.setflags(write=False)
    if lower.shape != (3 * N_JOINTS,):
        raise ValueError(f"limits must be (72,), got {lower.shape}")
    return JointLimits(lower, upper)
