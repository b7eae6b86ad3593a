"""Pinhole camera: the reference 640x360 intrinsics scaled to the configured resolution."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from singer.sim import frames


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near: float = 0.05
    far: float = 100.0

    @classmethod
    def scaled(cls, width: int, height: int) -> "Camera":
        """The reference camera resampled to width x height (aspect changes stretch each axis)."""
        if width < 8 or height < 8:
            raise ValueError(f"camera resolution {width}x{height} is too small (at least 8x8)")
        sx = width / frames.CAMERA_WIDTH
        sy = height / frames.CAMERA_HEIGHT
        # Pixel centres: scale the principal point about the image corner at (-0.5, -0.5).
        return cls(
            width=int(width), height=int(height),
            fx=frames.CAMERA_FX * sx, fy=frames.CAMERA_FY * sy,
            cx=(frames.CAMERA_CX + 0.5) * sx - 0.5, cy=(frames.CAMERA_CY + 0.5) * sy - 0.5,
        )

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (M, 2) and depth (M,) of camera-frame points (M, 3)."""
        z = points_cam[..., 2]
        safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
        u = self.fx * points_cam[..., 0] / safe + self.cx
        v = self.fy * points_cam[..., 1] / safe + self.cy
        return np.stack([u, v], axis=-1), z

    def in_view(self, point_world: np.ndarray, cam_pos: np.ndarray, r_wc: np.ndarray, margin: float = 0.0) -> bool:
        """Whether a world point projects inside the image, in front of the camera."""
        pc = r_wc.T @ (np.asarray(point_world, dtype=np.float64) - cam_pos)
        if pc[2] <= self.near:
            return False
        uv, _ = self.project(pc[None])
        u, v = uv[0]
        return (-margin <= u <= self.width - 1 + margin) and (-margin <= v <= self.height - 1 + margin)
