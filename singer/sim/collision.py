"""Collision model: a voxel distance field over a scene's point cloud.

The point cloud (the means of the opaque Gaussians, outlier-filtered) is rasterized into an
occupancy grid whose voxel centres lie at `origin + index * voxel`; the grid covers the
flyable `bounds` grown by `pad` on every side so that walls just outside the bounds still
count. A Euclidean distance transform gives, at each voxel centre, the distance to the
nearest occupied voxel centre; subtracting half a voxel diagonal turns that into a lower
bound on the distance to the nearest *point* (a point lies at most half a diagonal from its
voxel's centre). Queries interpolate the grid trilinearly; because the field is
1-Lipschitz and the corner values are lower bounds, interpolation over-reports the true
clearance by at most ~0.37 voxel (a point obstacle at the middle of a cell) and usually
under-reports it.

Points outside the padded box are dropped; any such point is more than `pad` from the
flyable volume, so clearances below `pad` stay exact. When points were dropped, reported
clearance is capped at `pad` (larger values could be wrong), which keeps it conservative.

Outside `bounds` clearance is 0: leaving the flyable volume counts as a collision.

Objects are surfaces, so the inside of a closed object (a pillar, a box) is not occupied;
getting there means crossing its surface, which any check along the path catches.
"""

from __future__ import annotations

import math
from pathlib import Path

import numba
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

COLLISION_RADIUS_M = 0.15
_FORMAT_VERSION = 1


def _clearance_kernel_py(flat, params, x, y, z):
    # Same arithmetic, in the same order, as DistanceField.clearance, so both paths agree.
    if not (params[0] <= x <= params[3] and params[1] <= y <= params[4] and params[2] <= z <= params[5]):
        return 0.0
    inv = params[9]
    nx, ny, nz = int(params[10]), int(params[11]), int(params[12])
    fx = (x - params[6]) * inv
    fy = (y - params[7]) * inv
    fz = (z - params[8]) * inv
    i = min(int(fx), nx - 2)
    j = min(int(fy), ny - 2)
    k = min(int(fz), nz - 2)
    tx = fx - i
    ty = fy - j
    tz = fz - k
    b = (i * ny + j) * nz + k
    b1 = b + nz
    b2 = b + ny * nz
    b3 = b2 + nz
    c00 = flat[b] * (1 - tz) + flat[b + 1] * tz
    c01 = flat[b1] * (1 - tz) + flat[b1 + 1] * tz
    c10 = flat[b2] * (1 - tz) + flat[b2 + 1] * tz
    c11 = flat[b3] * (1 - tz) + flat[b3 + 1] * tz
    c0 = c00 * (1 - ty) + c01 * ty
    c1 = c10 * (1 - ty) + c11 * ty
    return c0 * (1 - tx) + c1 * tx


# The same function inlined into other compiled kernels (the batched episode step).
clearance_jit = numba.njit(cache=True, inline="always")(_clearance_kernel_py)

_KERNEL_SIGNATURE = "float64(float32[::1], float64[::1], float64, float64, float64)"
_compiled_kernel = None


def _clearance_kernel():
    # Compiled on first use, not at import: one explicit signature (ints convert to float64,
    # so there is a single specialization) cached on disk across processes.
    global _compiled_kernel
    if _compiled_kernel is None:
        _compiled_kernel = numba.njit(_KERNEL_SIGNATURE, cache=True)(_clearance_kernel_py)
    return _compiled_kernel


def collision_masks(scene, opacity_min: float = 0.3, outlier_neighbors: int = 50,
                    outlier_sigma: float = 2.0) -> dict[str, np.ndarray]:
    """Which Gaussians the collision field is built from, rule by rule, (N,) bool each:
    `opaque` (opacity >= opacity_min), `small` (largest std <= the scene's
    collision_max_scale_m: a capture's far background and floaters are not walls), `inlier`
    (not a statistical outlier among the opaque, small ones) and `kept`, all three."""
    opaque = scene.opacities() >= opacity_min
    small = np.ones_like(opaque)
    limit = getattr(scene, "collision_max_scale_m", None)
    if limit is not None:
        small = np.exp(np.asarray(scene.log_scales, dtype=np.float64)).max(axis=1) <= float(limit)
    candidates = opaque & small
    inlier = np.ones_like(opaque)
    if candidates.any():
        inlier[candidates] = statistical_outlier_mask(np.asarray(scene.means, dtype=np.float64)[candidates],
                                                      outlier_neighbors, outlier_sigma)
    return {"opaque": opaque, "small": small, "inlier": inlier, "kept": candidates & inlier}


def statistical_outlier_mask(points: np.ndarray, neighbors: int = 50, sigma: float = 2.0) -> np.ndarray:
    """Keep-mask of points whose mean distance to their `neighbors` nearest others is within
    `sigma` standard deviations of the cloud-wide mean (Open3D's statistical filter)."""
    points = np.asarray(points, dtype=np.float64)
    n = points.shape[0]
    if n <= neighbors:
        return np.ones(n, dtype=bool)
    tree = cKDTree(points)
    dist, _ = tree.query(points, k=neighbors + 1)
    mean_dist = dist[:, 1:].mean(axis=1)  # column 0 is the point itself
    threshold = mean_dist.mean() + sigma * mean_dist.std()
    return mean_dist <= threshold


class DistanceField:
    """Clearance (metres to the nearest obstacle point) on a voxel grid; O(1) queries."""

    def __init__(self, grid: np.ndarray, origin: np.ndarray, voxel: float, bounds: np.ndarray,
                 max_clearance: float = math.inf):
        grid = np.ascontiguousarray(grid, dtype=np.float32)
        if grid.ndim != 3 or min(grid.shape) < 2:
            raise ValueError(f"distance grid must be 3-D with at least 2 voxels per axis, got shape {grid.shape}")
        bounds = np.asarray(bounds, dtype=np.float64)
        if bounds.shape != (2, 3) or not np.all(bounds[1] > bounds[0]):
            raise ValueError(f"bounds must be (2, 3) with high > low, got {bounds.tolist()}")
        if not voxel > 0:
            raise ValueError(f"voxel must be positive, got {voxel}")
        self.grid = grid
        self.origin = np.asarray(origin, dtype=np.float64).reshape(3)
        self.voxel = float(voxel)
        self.bounds = bounds
        self.max_clearance = float(max_clearance)
        grid_high = self.origin + (np.array(grid.shape) - 1) * self.voxel
        if np.any(bounds[0] < self.origin - 1e-9) or np.any(bounds[1] > grid_high + 1e-9):
            raise ValueError(f"bounds {bounds.tolist()} are not inside the grid "
                             f"[{self.origin.tolist()}, {grid_high.tolist()}]")
        self._scalar = None
        self._kernel_arrays = None

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_points(cls, points: np.ndarray, bounds: np.ndarray, voxel: float = 0.05,
                    pad: float = 0.5) -> "DistanceField":
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (M, 3), got shape {points.shape}")
        if not np.all(np.isfinite(points)):
            raise ValueError("points contain NaN or infinite values")
        bounds = np.asarray(bounds, dtype=np.float64)
        if bounds.shape != (2, 3) or not np.all(bounds[1] > bounds[0]):
            raise ValueError(f"bounds must be (2, 3) with high > low, got {np.asarray(bounds).tolist()}")
        if not voxel > 0:
            raise ValueError(f"voxel must be positive, got {voxel}")
        if pad < 0:
            raise ValueError(f"pad must be >= 0, got {pad}")
        origin = bounds[0] - pad
        shape = np.maximum(np.ceil((bounds[1] + pad - origin) / voxel - 1e-9).astype(int) + 1, 2)
        index = np.rint((points - origin) / voxel).astype(np.int64)
        inside = np.all((index >= 0) & (index < shape), axis=1)
        dropped = not bool(np.all(inside))
        index = index[inside]
        free = np.ones(tuple(shape), dtype=bool)
        free[index[:, 0], index[:, 1], index[:, 2]] = False
        if index.shape[0] == 0:
            # No obstacle at all: clearance is unbounded by points; the cap below bounds it.
            grid = np.full(tuple(shape), np.float32(pad if dropped else 1e6))
        else:
            edt = ndimage.distance_transform_edt(free, sampling=voxel)
            grid = np.maximum(edt - 0.5 * math.sqrt(3.0) * voxel, 0.0).astype(np.float32)
        max_clearance = pad if dropped else math.inf
        if dropped:
            np.minimum(grid, np.float32(pad), out=grid)
        return cls(grid, origin, voxel, bounds, max_clearance)

    @classmethod
    def from_scene(cls, scene, voxel: float = 0.05, opacity_min: float = 0.3,
                   outlier_neighbors: int = 50, outlier_sigma: float = 2.0,
                   pad: float = 0.5) -> "DistanceField":
        masks = collision_masks(scene, opacity_min, outlier_neighbors, outlier_sigma)
        if not masks["opaque"].any():
            raise ValueError(f"scene {scene.name!r} has no Gaussian with opacity >= {opacity_min}")
        points = np.asarray(scene.means, dtype=np.float64)[masks["kept"]]
        return cls.from_points(points, scene.bounds, voxel=voxel, pad=pad)

    # ------------------------------------------------------------------ queries
    def in_bounds(self, p: np.ndarray) -> bool | np.ndarray:
        """Whether p (3,) or each row of p (M, 3) lies inside the flyable bounds (inclusive)."""
        p = np.asarray(p, dtype=np.float64)
        inside = np.all((p >= self.bounds[0]) & (p <= self.bounds[1]), axis=-1)
        return bool(inside) if p.ndim == 1 else inside

    def clearance(self, points: np.ndarray) -> np.ndarray | float:
        """Clearance (M,) in metres at points (M, 3), trilinear; 0 outside the bounds.
        A single point (3,) gives a float."""
        p = np.asarray(points, dtype=np.float64)
        single = p.ndim == 1
        p = p.reshape(-1, 3)
        shape = np.array(self.grid.shape)
        f = (p - self.origin) / self.voxel
        i0 = np.clip(np.floor(f).astype(np.int64), 0, shape - 2)
        t = np.clip(f - i0, 0.0, 1.0)
        g = self.grid
        x0, y0, z0 = i0[:, 0], i0[:, 1], i0[:, 2]
        tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]
        c00 = g[x0, y0, z0] * (1 - tz) + g[x0, y0, z0 + 1] * tz
        c01 = g[x0, y0 + 1, z0] * (1 - tz) + g[x0, y0 + 1, z0 + 1] * tz
        c10 = g[x0 + 1, y0, z0] * (1 - tz) + g[x0 + 1, y0, z0 + 1] * tz
        c11 = g[x0 + 1, y0 + 1, z0] * (1 - tz) + g[x0 + 1, y0 + 1, z0 + 1] * tz
        c0 = c00 * (1 - ty) + c01 * ty
        c1 = c10 * (1 - ty) + c11 * ty
        out = c0 * (1 - tx) + c1 * tx
        out[~np.all((p >= self.bounds[0]) & (p <= self.bounds[1]), axis=1)] = 0.0
        return float(out[0]) if single else out

    def clearance_at(self, x: float, y: float, z: float) -> float:
        """Scalar clearance for per-state callbacks such as OMPL's validity checker: one
        compiled call (~1 us) instead of numpy dispatch; equals `clearance` to float rounding."""
        if self._scalar is None:
            self._scalar = self._make_scalar()
        return self._scalar(x, y, z)

    def kernel_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(flat float32 grid, float64 params) as the compiled clearance kernels take them:
        params = bounds lo (3), bounds hi (3), origin (3), 1 / voxel, grid shape (3)."""
        if self._kernel_arrays is None:
            nx, ny, nz = self.grid.shape
            params = np.array([*self.bounds[0], *self.bounds[1], *self.origin, 1.0 / self.voxel, nx, ny, nz],
                              dtype=np.float64)
            self._kernel_arrays = (np.ascontiguousarray(self.grid.ravel(), dtype=np.float32), params)
        return self._kernel_arrays

    def _make_scalar(self):
        flat, params = self.kernel_arrays()
        kernel = _clearance_kernel()

        def clearance_at(x, y, z):
            return kernel(flat, params, x, y, z)

        return clearance_at

    def collides(self, position: np.ndarray, radius: float = COLLISION_RADIUS_M) -> bool | np.ndarray:
        """Collision when clearance < radius or outside the bounds; (3,) -> bool, (M, 3) -> (M,)."""
        p = np.asarray(position, dtype=np.float64)
        hit = (self.clearance(p.reshape(-1, 3)) < radius) | ~self.in_bounds(p.reshape(-1, 3))
        return bool(hit[0]) if p.ndim == 1 else hit

    def segment_clear(self, a: np.ndarray, b: np.ndarray, min_clearance: float,
                      resolution: float = 0.1) -> bool:
        """Whether every sample along a->b (spacing <= resolution, both ends included) has
        clearance >= min_clearance. Between samples clearance can dip by at most
        resolution / 2 (the field is 1-Lipschitz)."""
        a = np.asarray(a, dtype=np.float64).reshape(3)
        b = np.asarray(b, dtype=np.float64).reshape(3)
        if not resolution > 0:
            raise ValueError(f"resolution must be positive, got {resolution}")
        n = max(int(math.ceil(np.linalg.norm(b - a) / resolution)), 1) + 1
        s = np.linspace(0.0, 1.0, n)[:, None]
        samples = a + s * (b - a)
        return bool(np.all(self.clearance(samples) >= min_clearance) and np.all(self.in_bounds(samples)))

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        """Write an .npz (plain arrays only, no pickle)."""
        with open(path, "wb") as fh:
            np.savez_compressed(
                fh, format_version=np.int64(_FORMAT_VERSION), grid=self.grid, origin=self.origin,
                voxel=np.float64(self.voxel), bounds=self.bounds,
                max_clearance=np.float64(self.max_clearance))

    @classmethod
    def load(cls, path: str | Path) -> "DistanceField":
        try:
            with np.load(path, allow_pickle=False) as data:
                version = int(data["format_version"])
                if version != _FORMAT_VERSION:
                    raise ValueError(f"{path}: distance field format version {version}, expected {_FORMAT_VERSION}")
                return cls(data["grid"], data["origin"], float(data["voxel"]), data["bounds"],
                           float(data["max_clearance"]))
        except (KeyError, OSError, EOFError) as exc:
            raise ValueError(f"{path}: not a readable distance field ({exc})") from exc

    def __repr__(self) -> str:
        return (f"DistanceField(shape={self.grid.shape}, voxel={self.voxel}, "
                f"bounds={self.bounds.tolist()})")
