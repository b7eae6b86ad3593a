"""Gaussian-splat renderer: RGB, depth, alpha and per-label weights in one pass.

Image formation is the reference 3DGS rasterizer's (Kerbl et al. 2023):

- EWA splatting: the world covariance R diag(s^2) R^T goes to the image through the
  Jacobian of the perspective map at the mean (x/z and y/z clamped to 1.3x the FOV),
  plus 0.3 px^2 on the diagonal of the 2D covariance.
- A Gaussian is culled when its mean is closer than the near plane (`near`, default the
  camera's) or farther than the camera's far plane, when its 2D covariance is degenerate,
  or when its 3-sigma screen square (radius ceil(3 sqrt(largest eigenvalue))) touches no
  16x16 tile of the image.
- Every tile composites the Gaussians whose square touches it, nearest mean first (view
  depth z). alpha = min(0.99, opacity * exp(-d^T conic d / 2)); alpha < 1/255 is skipped;
  a pixel stops at the Gaussian that would bring its transmittance below 1e-4 (that one is
  not added).
- Colour: spherical harmonics evaluated in the direction camera -> mean (DC only, or all
  bands up to degree 3 when the scene has them), + 0.5, clipped at 0; the pixel gets
  sum(w_i c_i) + background * T_final, clipped to [0, 1], with w_i = alpha_i T_i.

Outputs of one pass (`Frame`): rgb; alpha = 1 - T_final = sum(w_i); depth = the expected
view depth sum(w_i z_i) / alpha (gsplat's "ED" mode; 0 where nothing was hit); and
label_weights[..., l] = sum of w_i over the Gaussians labelled l, which sums to alpha.

Frustum culling (cpu backend, on by default, `cull=False` turns it off): a spatial index
built once per scene (`build_cull_index`: blocks of Gaussians by grid cell, each with the
bounding box of its means and its largest scale) lets a frame project only the Gaussians of
the blocks that can reach the image. The test is conservative (it keeps every Gaussian the
projection would keep; see `_render_kernels.cull_frame`) and the survivors keep their index
order, so a culled frame equals the unculled one bit for bit.

Batches: `render_states` / `render_poses` render B cameras in one numba call, parallel over
frames (each frame serial on one thread); every frame equals the same view rendered alone.

Backends: `cpu` (numba kernels in `_render_kernels`) and `gsplat` (CUDA). Pixel (i, j) of
both samples the ray through image coordinates (x, y) = (j, i) of the camera model (pixel
centres at integers); gsplat puts pixel centres at (j + 0.5, i + 0.5), which
`gsplat_intrinsics` accounts for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.scene import SH_C0, Scene

BACKENDS = ("cpu", "gsplat")
# The reference rasterizer culls at z <= 0.2; a drone flies closer to walls than that, so the
# default is the camera's near plane (0.05 m), and `near=0.2` reproduces the reference.
REFERENCE_NEAR = 0.2


class RenderBackendError(ValueError):
    """The requested render backend cannot run here."""

    exit_code = 2


@dataclass
class Frame:
    """One rendered view. Arrays are float32, row-major (H, W[, C])."""

    rgb: np.ndarray            # (H, W, 3) in [0, 1]
    depth: np.ndarray          # (H, W) expected view depth (m) of what was hit; 0 where empty
    label_weights: np.ndarray  # (H, W, L) composited label one-hots; sums to alpha
    alpha: np.ndarray          # (H, W) accumulated opacity, 1 - final transmittance

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    def rgb_uint8(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB, rounded."""
        return np.clip(np.rint(self.rgb * 255.0), 0, 255).astype(np.uint8)


@dataclass
class FrameBatch:
    """B rendered views as arrays with a leading frame axis; `batch[i]` is frame i as a
    `Frame` of views into these arrays (no copy).

    stats (B, 3) int64 per frame: Gaussians projected (after culling), visible (touching
    a tile), tile entries; all zero for the gsplat backend.
    """

    rgb: np.ndarray            # (B, H, W, 3)
    depth: np.ndarray          # (B, H, W)
    label_weights: np.ndarray  # (B, H, W, L)
    alpha: np.ndarray          # (B, H, W)
    stats: np.ndarray          # (B, 3) int64

    def __len__(self) -> int:
        return int(self.rgb.shape[0])

    def __getitem__(self, i: int) -> Frame:
        return Frame(rgb=self.rgb[i], depth=self.depth[i], label_weights=self.label_weights[i],
                     alpha=self.alpha[i])

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def frames(self) -> list[Frame]:
        return [self[i] for i in range(len(self))]

    @property
    def projected(self) -> np.ndarray:
        return self.stats[:, 0]

    @property
    def visible(self) -> np.ndarray:
        return self.stats[:, 1]

    @property
    def tile_entries(self) -> np.ndarray:
        return self.stats[:, 2]


def gsplat_intrinsics(camera: Camera) -> np.ndarray:
    """The 3x3 K to give gsplat so that its pixel (i, j) samples the ray of the cpu kernels'.

    The camera model (and the cpu kernels) put pixel centres at integer image coordinates:
    pixel (i, j) is the ray whose projection fx x/z + cx, fy y/z + cy is (j, i). gsplat
    samples pixel (i, j) at (j + 0.5, i + 0.5) in its K's coordinates, so its principal
    point is ours shifted by half a pixel; the focal lengths are the same.
    """
    return np.array([[camera.fx, 0.0, camera.cx + 0.5],
                     [0.0, camera.fy, camera.cy + 0.5],
                     [0.0, 0.0, 1.0]])


def camera_poses(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`frames.camera_pose` of every state in `states` (B, 10): positions (B, 3) and
    rotations r_wc (B, 3, 3), the same numbers as calling it on each state."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != frames.STATE_DIM:
        raise ValueError(f"states must be (B, {frames.STATE_DIM}), got shape {states.shape}")
    r_wb = frames.quat_to_rot(states[:, frames.QUAT])
    cam_pos = states[:, frames.POS] + r_wb @ frames.CAMERA_OFFSET_BODY
    return cam_pos, r_wb @ frames.BODY_FROM_CAMERA


@dataclass(frozen=True)
class CullIndex:
    """Blocks of Gaussians for frustum culling: block b holds members[start[b]:start[b+1]]
    (Gaussian indices), whose means lie in the box centre[b] +- half[b] and whose largest
    scale (standard deviation, m) is at most scale[b]."""

    start: np.ndarray    # (num_blocks + 1,) int64
    members: np.ndarray  # (M,) int32
    centre: np.ndarray   # (num_blocks, 3) float64
    half: np.ndarray     # (num_blocks, 3) float64
    scale: np.ndarray    # (num_blocks,) float64
    cell: float          # grid cell edge (m)

    @property
    def num_blocks(self) -> int:
        return int(self.start.shape[0] - 1)


def build_cull_index(means: np.ndarray, log_scales: np.ndarray, keep: np.ndarray | None = None, *,
                     per_block: int = 64, max_block: int = 128) -> CullIndex:
    """Group the Gaussians `keep` selects (default all) into blocks for `cull_frame`.

    A uniform grid whose cell is sized so that occupied cells hold about `per_block`
    Gaussians (a few refinements from the bounding-box estimate, so surfaces and volumes
    both work); within a cell, Gaussians are split by size class (a factor of 4 in largest
    scale) so a few huge ones do not widen the padding of the rest, then in index order
    into blocks of at most `max_block`.
    """
    means = np.asarray(means, dtype=np.float64)
    scales = np.exp(np.asarray(log_scales, dtype=np.float64).max(axis=1)) if means.shape[0] else np.zeros(0)
    ids = np.arange(means.shape[0]) if keep is None else np.flatnonzero(keep)
    if ids.size == 0:
        return CullIndex(np.zeros(1, np.int64), np.zeros(0, np.int32), np.zeros((0, 3)),
                         np.zeros((0, 3)), np.zeros(0), 1.0)
    pts, sig = means[ids], scales[ids]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    extent = hi - lo
    span = max(float(extent.max()), 1e-6)
    cell = float(np.prod(np.maximum(extent, span * 1e-3)) * per_block / ids.size) ** (1.0 / 3.0)

    def cell_keys(edge):
        dims = np.floor(extent / edge).astype(np.int64) + 1
        c = np.minimum(((pts - lo) / edge).astype(np.int64), dims - 1)
        return (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]

    for _ in range(3):
        cell = min(max(cell, span / 256.0), span + 1e-6)
        per_cell = ids.size / np.unique(cell_keys(cell)).size
        # Occupied cells of a surface scale with cell^-2: aim the mean occupancy at per_block.
        cell *= math.sqrt(per_block / per_cell)
    cell = min(max(cell, span / 256.0), span + 1e-6)
    size_class = np.clip(np.ceil(np.log2(np.maximum(sig, 1e-30) / (0.25 * cell))), 0, 15).astype(np.int64)
    key = cell_keys(cell) * 16 + size_class
    order = np.lexsort((ids, key))
    key = key[order]
    new_run = np.ones(ids.size, bool)
    new_run[1:] = key[1:] != key[:-1]
    run_start = np.flatnonzero(new_run)
    rank = np.arange(ids.size) - np.repeat(run_start, np.diff(np.append(run_start, ids.size)))
    new_block = new_run | (rank % max_block == 0)
    start = np.append(np.flatnonzero(new_block), ids.size).astype(np.int64)
    p = pts[order]
    bmin = np.minimum.reduceat(p, start[:-1], axis=0)
    bmax = np.maximum.reduceat(p, start[:-1], axis=0)
    # Pad the boxes a hair so rounding in centre +- half never leaves a mean outside.
    tol = 1e-9 * (1.0 + np.abs(p).max())
    return CullIndex(start=start, members=ids[order].astype(np.int32),
                     centre=0.5 * (bmin + bmax), half=0.5 * (bmax - bmin) * (1.0 + 1e-9) + tol,
                     scale=np.maximum.reduceat(sig[order], start[:-1]), cell=cell)


def gaussian_covariances(log_scales: np.ndarray, quats: np.ndarray) -> np.ndarray:
    """World covariances R diag(exp(2 log_scale)) R^T as (N, 6) rows xx, xy, xz, yy, yz, zz."""
    q = np.asarray(quats, dtype=np.float64)
    norms = np.linalg.norm(q, axis=1, keepdims=True)
    if np.any(norms < 1e-12) or not np.all(np.isfinite(q)):
        raise ValueError("scene has a zero or non-finite rotation quaternion")
    rot = frames.quat_to_rot(q / norms)
    var = np.exp(2.0 * np.asarray(log_scales, dtype=np.float64))
    cov = np.einsum("nij,nj,nkj->nik", rot, var, rot)
    return np.ascontiguousarray(cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]])


def _check_poses(cam_pos, r_wc) -> tuple[np.ndarray, np.ndarray]:
    cam_pos = np.asarray(cam_pos, dtype=np.float64)
    r_wc = np.asarray(r_wc, dtype=np.float64)
    if cam_pos.ndim != 2 or cam_pos.shape[1] != 3 or r_wc.shape != (cam_pos.shape[0], 3, 3):
        raise ValueError(f"camera positions must be (B, 3) and rotations (B, 3, 3), got shapes "
                         f"{cam_pos.shape} and {r_wc.shape}")
    if not (np.all(np.isfinite(cam_pos)) and np.all(np.isfinite(r_wc))):
        raise ValueError("camera positions and rotations must be finite")
    gram = np.einsum("bki,bkj->bij", r_wc, r_wc)
    if cam_pos.shape[0] and np.abs(gram - np.eye(3)).max() > 1e-5:
        raise ValueError("camera rotation r_wc is not orthonormal")
    return cam_pos, r_wc


def _check_pose(cam_pos, r_wc) -> tuple[np.ndarray, np.ndarray]:
    cam_pos = np.asarray(cam_pos, dtype=np.float64).reshape(-1)
    r_wc = np.asarray(r_wc, dtype=np.float64)
    if cam_pos.shape != (3,) or not np.all(np.isfinite(cam_pos)):
        raise ValueError(f"camera position must be 3 finite numbers, got {cam_pos!r}")
    if r_wc.shape != (3, 3) or not np.all(np.isfinite(r_wc)):
        raise ValueError(f"camera rotation must be a finite 3x3 matrix, got shape {r_wc.shape}")
    if np.abs(r_wc.T @ r_wc - np.eye(3)).max() > 1e-5:
        raise ValueError("camera rotation r_wc is not orthonormal")
    return cam_pos, r_wc


class SplatRenderer:
    """Renders a `Scene` through a `Camera`; per-Gaussian terms are precomputed once.

    backend: "cpu" (numba) or "gsplat" (needs `gsplat` and CUDA, else RenderBackendError).
    background: RGB in [0, 1] seen through uncovered pixels.
    threads: numba threads for the cpu backend, set for each frame and restored after
        (None: numba's current setting, all cores unless the caller lowered it). 1 runs
        serial builds of the kernels, which also work in worker processes forked after
        the parent used numba's OpenMP threads (the parallel builds abort there).
    near: near-plane distance (m); default the camera's.
    cull: frustum-cull blocks of Gaussians before projecting (cpu backend; the image is the
        same bit for bit, only faster). Each render call can override it.

    Single views: `render(cam_pos, r_wc)`, `render_state(state)` -> Frame. Batches:
    `render_poses(cam_pos, r_wc)`, `render_states(states)` -> FrameBatch, parallel over frames
    on `threads` threads. With threads=1 both run the serial kernel builds; with more, a
    single view is parallel over Gaussians and tiles instead.

    The renderer owns its scratch buffers: use one renderer per thread (or process).
    """

    def __init__(self, scene: Scene, camera: Camera, *, backend: str = "cpu",
                 background=(0.0, 0.0, 0.0), threads: int | None = None,
                 near: float | None = None, cull: bool = True):
        if backend not in BACKENDS:
            raise ValueError(f"unknown render backend {backend!r}; choose one of {', '.join(BACKENDS)}")
        self.scene = scene
        self.camera = camera
        self.backend = backend
        self.near = float(camera.near if near is None else near)
        if not (0.0 < self.near < camera.far):
            raise ValueError(f"near plane {self.near} must lie in (0, far={camera.far})")
        bg = np.asarray(background, dtype=np.float64).reshape(-1)
        if bg.shape != (3,) or not np.all((bg >= 0.0) & (bg <= 1.0)):
            raise ValueError(f"background must be 3 numbers in [0, 1], got {background!r}")
        self.background = bg
        self.num_labels = len(scene.label_names)
        if self.num_labels < 1:
            raise ValueError("scene has no label names; every Gaussian needs a label")

        n = scene.num_gaussians
        means = np.ascontiguousarray(scene.means, dtype=np.float64)
        if means.shape != (n, 3):
            raise ValueError(f"scene means must be (N, 3), got {means.shape}")
        sh = np.ascontiguousarray(scene.sh, dtype=np.float32)
        if sh.ndim != 3 or sh.shape[0] != n or sh.shape[2] != 3 or sh.shape[1] not in (1, 4, 9, 16):
            raise ValueError(f"scene SH must be (N, K, 3) with K in 1, 4, 9, 16; got {sh.shape}")
        labels = np.ascontiguousarray(scene.labels, dtype=np.int32).reshape(-1)
        if labels.shape != (n,):
            raise ValueError(f"scene labels must be (N,), got {labels.shape}")
        if n and (labels.min() < 0 or labels.max() >= self.num_labels):
            raise ValueError(f"scene labels must lie in [0, {self.num_labels}), "
                             f"found {labels.min()}..{labels.max()}")
        for name, arr in (("means", means), ("sh", sh), ("log_scales", scene.log_scales),
                          ("opacity_logits", scene.opacity_logits)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"scene {name} contain non-finite values")

        self.means = means
        self.cov3d = gaussian_covariances(scene.log_scales, scene.quats) if n else np.zeros((0, 6))
        if not np.all(np.isfinite(self.cov3d)):
            raise ValueError("scene log_scales are too large: a Gaussian's covariance overflows")
        self.opacity = np.ascontiguousarray(scene.opacities(), dtype=np.float64).reshape(-1)
        # alpha >= 1/255 needs exp(power) >= 1 / (255 o): power >= ln(1 / (255 o)).
        with np.errstate(divide="ignore"):
            self.power_min = -np.log(255.0 * self.opacity)
        self.sh_degree = int(round(math.sqrt(sh.shape[1]))) - 1
        self.sh = sh
        self.colors = np.ascontiguousarray(np.maximum(0.5 + SH_C0 * sh[:, 0, :], 0.0), dtype=np.float32)
        self.labels = labels

        self.threads = _check_threads(threads)
        self.cull = bool(cull)
        self.last_visible = 0
        self.last_tile_entries = 0
        self.last_projected = 0
        if backend == "gsplat":
            self._gsplat = _GsplatBackend(self)
            return
        from singer.sim import _render_kernels as kernels
        self._kernels = kernels
        self._tiles_x = -(-camera.width // kernels.TILE)
        self._tiles_y = -(-camera.height // kernels.TILE)
        self._num_tiles = self._tiles_x * self._tiles_y
        self._cull_index = build_cull_index(means, scene.log_scales, self.power_min < 0.0) if n \
            else build_cull_index(np.zeros((0, 3)), np.zeros((0, 3)))
        self._all_ids = np.arange(n, dtype=np.int32)
        # Per-frame scratch, one slot per concurrently rendered frame (see _ensure_slots).
        self._slots: dict[str, np.ndarray] = {}
        self._num_slots = 0
        self._tile_capacity = max(4 * n, 1024)
        self._ensure_slots(1)
        # Fixed shuffle of the tiles for load balance across threads (see composite_tiles).
        self._tile_order = np.random.default_rng(0).permutation(self._num_tiles).astype(np.int64)
        import numba
        threads_max = numba.config.NUMBA_NUM_THREADS
        self._tile_scratch = np.zeros((threads_max, kernels.TILE, kernels.ACC_LABELS + self.num_labels,
                                       kernels.TILE), np.float32)
        # Per-thread rows padded to whole cache lines apart: they are written in the inner
        # loop, and two threads sharing a line would stall each other (false sharing).
        self._row_alive = np.zeros((threads_max, kernels.TILE + 64), np.float32)
        self._labels_used = np.zeros((threads_max, self.num_labels + 128), np.bool_)
        self._intrinsics = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float64)

    @property
    def cull_index(self) -> CullIndex | None:
        """The frustum-culling blocks (cpu backend), None for gsplat."""
        return getattr(self, "_cull_index", None)

    def _ensure_slots(self, count: int, tile_entries: int = 0) -> None:
        """Scratch for `count` frames at once (arrays with a leading slot axis), with tile
        lists of at least `tile_entries`. Records are packed by candidate, so a slot holds
        all N Gaussians; untouched pages of a culled renderer cost no memory."""
        k = self._kernels
        if tile_entries > self._tile_capacity:
            self._tile_capacity = int(tile_entries * 1.25) + 1024
        elif count <= self._num_slots and self._slots["tile_ids"].shape[1] >= self._tile_capacity:
            return
        count = max(count, self._num_slots)
        m = max(self.means.shape[0], 1)
        if count > self._num_slots:
            sl = {
                "bitmap": np.zeros((count, -(-m // 64)), np.uint64),
                "cands": np.zeros((count, m), np.int32),
                "records": np.zeros((count, m, k.RECORD_WIDTH), np.float32),
                "depth": np.zeros((count, m), np.float32),
                "rects": np.zeros((count, m, 4), np.int32),
                "tile_counts": np.zeros((count, m), np.int32),
                "visible": np.zeros((count, m), np.int64),
                "sort_scratch": np.zeros((count, m), np.int64),
                "histogram": np.zeros((count, 2048), np.int64),
                "tile_offsets": np.zeros((count, self._num_tiles + 1), np.int64),
                "tile_cursor": np.zeros((count, self._num_tiles), np.int64),
            }
            sl["depth_bits"] = sl["depth"].view(np.uint32)
            self._slots.update(sl)
            self._num_slots = count
        self._slots["tile_ids"] = np.zeros((count, self._tile_capacity), np.int32)

    def new_frame(self) -> Frame:
        """An output frame of this renderer's size, for `render(..., out=frame)`."""
        h, w = self.camera.height, self.camera.width
        return Frame(rgb=np.empty((h, w, 3), np.float32), depth=np.empty((h, w), np.float32),
                     label_weights=np.empty((h, w, self.num_labels), np.float32),
                     alpha=np.empty((h, w), np.float32))

    def new_batch(self, size: int, *, labels: bool = True) -> FrameBatch:
        """Output arrays for `size` frames, for `render_states(..., out=batch)`; without
        `labels` the label weights have no channels (B, H, W, 0)."""
        h, w, b = self.camera.height, self.camera.width, int(size)
        return FrameBatch(rgb=np.empty((b, h, w, 3), np.float32), depth=np.empty((b, h, w), np.float32),
                          label_weights=np.empty((b, h, w, self.num_labels if labels else 0), np.float32),
                          alpha=np.empty((b, h, w), np.float32), stats=np.zeros((b, 3), np.int64))

    def render_state(self, state: np.ndarray, out: Frame | None = None, *,
                     cull: bool | None = None) -> Frame:
        """Render from the onboard camera of a drone in `state` (10,)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if state.shape != (frames.STATE_DIM,):
            raise ValueError(f"state must have {frames.STATE_DIM} entries, got {state.shape[0]}")
        cam_pos, r_wc = frames.camera_pose(state)
        return self.render(cam_pos, r_wc, out=out, cull=cull)

    def render(self, cam_pos, r_wc, out: Frame | None = None, *, cull: bool | None = None) -> Frame:
        """Render from a camera at `cam_pos` (3,) with rotation `r_wc` (world <- camera).

        `out` (from `new_frame`) is overwritten in place; otherwise a new Frame is returned.
        cull: override the renderer's `cull` for this frame.
        """
        cam_pos, r_wc = _check_pose(cam_pos, r_wc)
        if out is not None and (out.rgb.shape != (self.camera.height, self.camera.width, 3)
                                or out.label_weights.shape[2] != self.num_labels):
            raise ValueError("output frame does not match this renderer's size or label count")
        if self.backend == "gsplat":
            frame = self._gsplat.render(cam_pos, r_wc)
            if out is None:
                return frame
            for name in ("rgb", "depth", "label_weights", "alpha"):
                getattr(out, name)[...] = getattr(frame, name)
            return out
        cull = self.cull if cull is None else bool(cull)
        frame = self.new_frame() if out is None else out
        target = frame if _kernel_ready(frame) else self.new_frame()
        if self.threads == 1:
            stats = np.zeros((1, 3), np.int64)
            self._render_slots(cull, np.ascontiguousarray(r_wc.T)[None], cam_pos[None], target.rgb[None],
                               target.depth[None], target.alpha[None], target.label_weights[None],
                               stats, 1)
            self.last_projected, self.last_visible, self.last_tile_entries = (int(v) for v in stats[0])
        elif self.threads is None:
            self._render_parallel(cam_pos, r_wc, target, cull)
        else:
            import numba

            # numba's thread count is a per-caller setting: set it for this frame, then restore.
            previous = numba.get_num_threads()
            numba.set_num_threads(self.threads)
            try:
                self._render_parallel(cam_pos, r_wc, target, cull)
            finally:
                numba.set_num_threads(previous)
        if target is not frame:
            for name in ("rgb", "depth", "label_weights", "alpha"):
                getattr(frame, name)[...] = getattr(target, name)
        return frame

    def render_states(self, states: np.ndarray, out: FrameBatch | None = None, *,
                      cull: bool | None = None, labels: bool = True) -> FrameBatch:
        """Render the onboard cameras of drones in `states` (B, 10) in one call: frame i is
        `render_state(states[i])` exactly. `out` (from `new_batch(B)`) is overwritten.
        labels=False skips the label weights (about 15 % of the compositing work); rgb,
        depth and alpha are the same bits either way."""
        cam_pos, r_wc = camera_poses(states)
        return self.render_poses(cam_pos, r_wc, out=out, cull=cull, labels=labels)

    render_batch = render_states

    def render_poses(self, cam_pos, r_wc, out: FrameBatch | None = None, *,
                     cull: bool | None = None, labels: bool = True) -> FrameBatch:
        """Render B cameras at `cam_pos` (B, 3) with rotations `r_wc` (B, 3, 3) in one call.

        cpu: one numba call, parallel over frames on `threads` threads (numba's current
        count when None), each frame serial on one thread; frame i equals
        `render(cam_pos[i], r_wc[i])`. gsplat: one frame after another.
        """
        cam_pos, r_wc = _check_poses(cam_pos, r_wc)
        b = cam_pos.shape[0]
        h, w = self.camera.height, self.camera.width
        if out is None:
            out = self.new_batch(b, labels=labels)
        elif (out.rgb.shape != (b, h, w, 3) or out.label_weights.shape != (b, h, w, self.num_labels if labels else 0)
              or out.depth.shape != (b, h, w) or out.alpha.shape != (b, h, w) or out.stats.shape != (b, 3)):
            raise ValueError("output batch does not match the number of poses, this renderer's size "
                             "or label count")
        if self.backend == "gsplat":
            for i in range(b):
                if labels:
                    self.render(cam_pos[i], r_wc[i], out=out[i])
                    continue
                frame = self.render(cam_pos[i], r_wc[i])
                for name in ("rgb", "depth", "alpha"):
                    getattr(out, name)[i] = getattr(frame, name)
            out.stats[...] = 0
            return out
        if b == 0:
            return out
        cull = self.cull if cull is None else bool(cull)
        arrays = (out.rgb, out.depth, out.alpha, out.label_weights, out.stats)
        target = out if all(_c_array(a) for a in arrays) else self.new_batch(b, labels=labels)
        r_cw = np.ascontiguousarray(np.swapaxes(r_wc, 1, 2))
        import numba

        # One frame or one thread: the serial build, which never starts numba's threading layer.
        slots = 1 if b == 1 or self.threads == 1 else min(
            numba.get_num_threads() if self.threads is None else self.threads, b)
        if slots == 1:
            self._render_slots(cull, r_cw, cam_pos, target.rgb, target.depth, target.alpha,
                               target.label_weights, target.stats, 1)
        else:
            previous = numba.get_num_threads()
            numba.set_num_threads(slots)
            try:
                self._render_slots(cull, r_cw, cam_pos, target.rgb, target.depth, target.alpha,
                                   target.label_weights, target.stats, slots)
            finally:
                numba.set_num_threads(previous)
        if target is not out:
            for name in ("rgb", "depth", "label_weights", "alpha", "stats"):
                getattr(out, name)[...] = getattr(target, name)
        return out

    def _render_slots(self, cull, r_cw, cam_pos, rgb, depth, alpha, label_weights, stats,
                      slots: int) -> None:
        """`render_frames` (parallel, `slots` threads) or its serial build (slots = 1)."""
        k = self._kernels
        self._ensure_slots(slots)
        sl = self._slots
        ci = self._cull_index
        cam = self.camera
        kernel = k.render_frames_serial if slots == 1 else k.render_frames
        scratch = [sl[name][:slots] for name in (
            "bitmap", "cands", "records", "depth", "depth_bits", "rects", "tile_counts", "visible",
            "sort_scratch", "histogram", "tile_offsets", "tile_cursor", "tile_ids")]
        kernel(cull, r_cw, cam_pos, self._intrinsics, cam.width, cam.height, self.near, cam.far,
               self._tiles_x, self._tiles_y, self.means, self.cov3d, self.opacity, self.power_min,
               self.colors, self.sh, self.sh_degree, self.labels, self._all_ids,
               ci.start, ci.members, ci.centre, ci.half, ci.scale, self.background, *scratch,
               self._tile_scratch[:slots], self._row_alive[:slots], self._labels_used[:slots],
               rgb, depth, alpha, label_weights, stats)
        # Frames with more tile entries than the lists hold used temporaries: grow for next time.
        self._ensure_slots(slots, int(stats[:, 2].max()))

    def _render_parallel(self, cam_pos: np.ndarray, r_wc: np.ndarray, frame: Frame, cull: bool) -> None:
        """One frame, parallel over Gaussians and over tiles (numba's current thread count)."""
        k = self._kernels
        sl = self._slots
        cam = self.camera
        r_cw = np.ascontiguousarray(r_wc.T)
        if cull:
            ci = self._cull_index
            ids = sl["cands"][0]
            n_cand = k.cull_frame(r_cw, cam_pos, self._intrinsics, cam.width, cam.height, self.near,
                                  cam.far, self._tiles_x, self._tiles_y, ci.start, ci.members,
                                  ci.centre, ci.half, ci.scale, sl["bitmap"][0], ids)
        else:
            ids, n_cand = self._all_ids, self._all_ids.shape[0]
        records, depth, rects, tile_counts = (sl[name][0] for name in ("records", "depth", "rects", "tile_counts"))
        import numba

        chunks = max(1, min(int(n_cand), 4 * numba.get_num_threads()))
        entries = k.project_gaussians(ids, n_cand, chunks, self.means, self.cov3d, self.opacity, self.power_min,
                                      self.colors, self.sh, self.sh_degree, self.labels, r_cw, cam_pos,
                                      self._intrinsics, cam.width, cam.height, self.near, cam.far,
                                      self._tiles_x, self._tiles_y, records, depth, rects, tile_counts)
        if entries > sl["tile_ids"].shape[1]:
            self._ensure_slots(1, entries)
        tile_offsets, tile_ids = sl["tile_offsets"][0], sl["tile_ids"][0]
        self.last_visible = k.bin_gaussians(tile_counts, rects, sl["depth_bits"][0], n_cand, self._tiles_x,
                                            sl["visible"][0], sl["sort_scratch"][0], sl["histogram"][0],
                                            tile_offsets, sl["tile_cursor"][0], tile_ids)
        self.last_projected = int(n_cand)
        self.last_tile_entries = int(entries)
        k.composite_tiles(records, tile_offsets, tile_ids, self._tile_order, self._tiles_x, self.background,
                          frame.rgb, frame.depth, frame.alpha, frame.label_weights, self._tile_scratch,
                          self._row_alive, self._labels_used)


def _c_array(a: np.ndarray) -> bool:
    return a.flags.c_contiguous and a.flags.writeable


def _kernel_ready(frame: Frame) -> bool:
    """Whether the kernels can write `frame` in place (else a temporary and a copy)."""
    return (all(_c_array(getattr(frame, name)) for name in ("rgb", "depth", "label_weights", "alpha"))
            and all(getattr(frame, name).dtype == np.float32 for name in ("rgb", "depth", "label_weights", "alpha")))


def _check_threads(threads: int | None) -> int | None:
    if threads is None:
        return None
    import numba
    available = numba.config.NUMBA_NUM_THREADS
    if not isinstance(threads, (int, np.integer)) or not (1 <= threads <= available):
        raise ValueError(f"threads must be an integer in [1, {available}], got {threads!r}")
    return int(threads)


class _GsplatBackend:
    """`gsplat.rasterization` on CUDA with the same camera, scene and outputs as `cpu`.

    DC-only scenes: one call that rasterizes [colour, label one-hots] as channels with
    render_mode "RGB+ED" (the background is zero on the label channels). Scenes with higher
    SH bands: one call on the SH coefficients for RGB + expected depth, and one on the
    label one-hots (gsplat evaluates SH only when all channels are SH colour).
    """

    def __init__(self, renderer: SplatRenderer):
        try:
            import gsplat
            import torch
        except ImportError as exc:
            raise RenderBackendError(
                f"render backend 'gsplat' needs the gsplat package and a CUDA GPU ({exc}); "
                "use backend 'cpu'") from exc
        if not torch.cuda.is_available():
            raise RenderBackendError("render backend 'gsplat' needs a CUDA GPU, and none is available; "
                                     "use backend 'cpu'")
        self.torch = torch
        self.rasterization = gsplat.rasterization
        self.renderer = renderer
        dev = torch.device("cuda")
        scene = renderer.scene
        n, n_labels = renderer.means.shape[0], renderer.num_labels
        quats = np.asarray(scene.quats, dtype=np.float64)
        quats = quats / np.linalg.norm(quats, axis=1, keepdims=True)
        f32 = dict(device=dev, dtype=torch.float32)
        self.means = torch.as_tensor(renderer.means, **f32)
        self.quats = torch.as_tensor(quats, **f32)
        self.scales = torch.as_tensor(np.exp(np.asarray(scene.log_scales, np.float64)), **f32)
        self.opacities = torch.as_tensor(renderer.opacity, **f32)
        one_hot = np.zeros((n, n_labels), np.float32)
        one_hot[np.arange(n), renderer.labels] = 1.0
        if renderer.sh_degree == 0:
            self.features = torch.as_tensor(np.concatenate([renderer.colors, one_hot], axis=1), **f32)
            background = np.concatenate([renderer.background, np.zeros(n_labels)])
        else:
            self.features = torch.as_tensor(renderer.sh, **f32)
            self.one_hot = torch.as_tensor(one_hot, **f32)
            background = renderer.background
        self.background = torch.as_tensor(background[None], **f32)
        # Half-pixel shift: gsplat samples pixel centres at (j + 0.5, i + 0.5), the cpu kernels at (j, i).
        self.ks = torch.as_tensor(gsplat_intrinsics(renderer.camera)[None], **f32)
        self.device = dev

    def render(self, cam_pos: np.ndarray, r_wc: np.ndarray) -> Frame:
        torch = self.torch
        r = self.renderer
        cam = r.camera
        viewmat = np.eye(4)  # world -> camera, OpenCV axes (x right, y down, z forward) as ours
        viewmat[:3, :3] = r_wc.T
        viewmat[:3, 3] = -r_wc.T @ cam_pos
        viewmats = torch.as_tensor(viewmat[None], device=self.device, dtype=torch.float32)
        common = dict(viewmats=viewmats, Ks=self.ks, width=cam.width, height=cam.height,
                      near_plane=r.near, far_plane=cam.far, eps2d=0.3, packed=False,
                      tile_size=16, rasterize_mode="classic")
        with torch.no_grad():
            if r.sh_degree == 0:
                channels, alphas, _ = self.rasterization(
                    self.means, self.quats, self.scales, self.opacities, self.features,
                    sh_degree=None, backgrounds=self.background, render_mode="RGB+ED", **common)
                channels = channels[0].float().cpu().numpy()
                rgb, labels = channels[..., :3], channels[..., 3:-1]
            else:
                channels, alphas, _ = self.rasterization(
                    self.means, self.quats, self.scales, self.opacities, self.features,
                    sh_degree=r.sh_degree, backgrounds=self.background, render_mode="RGB+ED", **common)
                label_channels, _, _ = self.rasterization(
                    self.means, self.quats, self.scales, self.opacities, self.one_hot,
                    sh_degree=None, render_mode="RGB", **common)
                channels = channels[0].float().cpu().numpy()
                rgb, labels = channels[..., :3], label_channels[0].float().cpu().numpy()
        return Frame(rgb=np.ascontiguousarray(np.clip(rgb, 0.0, 1.0)),
                     depth=np.ascontiguousarray(channels[..., -1]),
                     label_weights=np.ascontiguousarray(labels),
                     alpha=np.ascontiguousarray(alphas[0, ..., 0].float().cpu().numpy()))
