"""Pinhole depth-camera intrinsics, as ``sequence.json`` states them.

Pixel (u, v) with depth z (metres) is the camera-frame point
((u - cx) z / fx, (v - cy) z / fy, z): OpenCV axes, x right, y down, z forward, no
distortion (``../shared/specs/sequence-format.md``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

KEYS = ("width", "height", "fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels of a ``width`` x ``height`` depth image."""

    width: int = 512
    height: int = 424
    fx: float = 365.0
    fy: float = 365.0
    cx: float = 256.0
    cy: float = 205.0

    def __post_init__(self) -> None:
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"camera size must be positive, got {self.width}x{self.height}")
        if not (float(self.fx) > 0 and float(self.fy) > 0):
            raise ValueError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for name in ("width", "height"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_meta(cls, camera: Mapping[str, Any]) -> "Camera":
        """The camera of a ``meta["camera"]`` (or sequence.json ``camera``) mapping: its
        width, height, fx, fy, cx, cy; other keys are ignored.

        Raises
        ------
        ValueError naming the missing keys (or the mapping's type).
        """
        if not isinstance(camera, Mapping):
            raise ValueError(f"camera must be a mapping with {list(KEYS)}, got {type(camera).__name__}")
        missing = [k for k in KEYS if k not in camera]
        if missing:
            raise ValueError(f"camera lacks {missing}; has {sorted(camera)}")
        return cls(**{k: camera[k] for k in KEYS})

    def to_json(self) -> dict:
        """The ``camera`` object of sequence.json and of the ``meta`` port."""
        return asdict(self)

    def rays(self) -> np.ndarray:
        """Ray directions through every pixel, (H, W, 3) float32, camera frame, z = 1
        (so that a ray parameter t is the depth z)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return self.rays_at(v.ravel(), u.ravel()).reshape(self.height, self.width, 3)

    def rays_at(self, rows: np.ndarray, cols: np.ndarray, du: np.ndarray | None = None,
                dv: np.ndarray | None = None) -> np.ndarray:
        """(K, 3) float32 ray directions (z = 1) through pixels (rows, cols), each (K,) int.

        ``du``, ``dv`` ((K,) float, pixels) shift where each ray crosses the image.
        """
        u = np.asarray(cols, np.float32)
        v = np.asarray(rows, np.float32)
        if du is not None:
            u = u + du
        if dv is not None:
            v = v + dv
        out = np.empty((len(u), 3), np.float32)
        out[:, 0] = (u - np.float32(self.cx)) / np.float32(self.fx)
        out[:, 1] = (v - np.float32(self.cy)) / np.float32(self.fy)
        out[:, 2] = 1.0
        return out

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points (metres) -> (N, 2) float64 pixel coordinates (u, v)."""
        p = np.asarray(points, np.float64)
        return np.stack([p[:, 0] / p[:, 2] * self.fx + self.cx, p[:, 1] / p[:, 2] * self.fy + self.cy], axis=1)

    def unproject(self, depth_m: np.ndarray) -> np.ndarray:
        """(H, W) depth in metres -> (H, W, 3) float32 camera-frame points (0 depth gives 0)."""
        d = np.asarray(depth_m, np.float32)
        if d.shape != (self.height, self.width):
            raise ValueError(f"depth must be ({self.height}, {self.width}), got {d.shape}")
        return self.rays() * d[..., None]


KINECT_V2 = Camera(width=512, height=424, fx=365.0, fy=365.0, cx=256.0, cy=205.0)
"""Kinect v2 depth intrinsics (DESIGN.md, "Other facts measured here")."""
