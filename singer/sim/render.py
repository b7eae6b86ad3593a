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

Backends: `cpu` (numba kernels in `_render_kernels`) and `gsplat` (CUDA).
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

    The renderer owns its scratch buffers: use one renderer per thread (or process).
    """

    def __init__(self, scene: Scene, camera: Camera, *, backend: str = "cpu",
                 background=(0.0, 0.0, 0.0), threads: int | None = None,
                 near: float | None = None):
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
        if backend == "gsplat":
            self._gsplat = _GsplatBackend(self)
            return
        from singer.sim import _render_kernels as kernels
        self._kernels = kernels
        self._tiles_x = -(-camera.width // kernels.TILE)
        self._tiles_y = -(-camera.height // kernels.TILE)
        num_tiles = self._tiles_x * self._tiles_y
        m = max(n, 1)
        # Per-frame scratch, reused across frames.
        self._records = np.zeros((m, kernels.RECORD_WIDTH), dtype=np.float32)
        self._depth = np.zeros(m, dtype=np.float32)
        self._depth_bits = self._depth.view(np.uint32)
        self._rects = np.zeros((m, 4), dtype=np.int32)
        self._tile_counts = np.zeros(m, dtype=np.int32)
        self._visible = np.zeros(m, dtype=np.int32)
        self._sort_scratch = np.zeros(m, dtype=np.int32)
        self._histogram = np.zeros(2048, dtype=np.int64)
        self._tile_offsets = np.zeros(num_tiles + 1, dtype=np.int64)
        self._tile_cursor = np.zeros(num_tiles, dtype=np.int64)
        # Fixed shuffle of the tiles for load balance across threads (see composite_tiles).
        self._tile_order = np.random.default_rng(0).permutation(num_tiles).astype(np.int64)
        self._tile_ids = np.zeros(max(4 * n, 1024), dtype=np.int32)
        import numba
        threads_max = numba.config.NUMBA_NUM_THREADS
        self._tile_scratch = np.zeros((threads_max, kernels.TILE, kernels.ACC_LABELS + self.num_labels,
                                       kernels.TILE), np.float32)
        # Per-thread rows padded to whole cache lines apart: they are written in the inner
        # loop, and two threads sharing a line would stall each other (false sharing).
        self._row_alive = np.zeros((threads_max, kernels.TILE + 64), np.float32)
        self._labels_used = np.zeros((threads_max, self.num_labels + 128), np.bool_)
        self._intrinsics = np.array([camera.fx, camera.fy, camera.cx, camera.cy], dtype=np.float64)
        self.last_visible = 0
        self.last_tile_entries = 0

    def new_frame(self) -> Frame:
        """An output frame of this renderer's size, for `render(..., out=frame)`."""
        h, w = self.camera.height, self.camera.width
        return Frame(rgb=np.empty((h, w, 3), np.float32), depth=np.empty((h, w), np.float32),
                     label_weights=np.empty((h, w, self.num_labels), np.float32),
                     alpha=np.empty((h, w), np.float32))

    def render_state(self, state: np.ndarray, out: Frame | None = None) -> Frame:
        """Render from the onboard camera of a drone in `state` (10,)."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        if state.shape != (frames.STATE_DIM,):
            raise ValueError(f"state must have {frames.STATE_DIM} entries, got {state.shape[0]}")
        cam_pos, r_wc = frames.camera_pose(state)
        return self.render(cam_pos, r_wc, out=out)

    def render(self, cam_pos, r_wc, out: Frame | None = None) -> Frame:
        """Render from a camera at `cam_pos` (3,) with rotation `r_wc` (world <- camera).

        `out` (from `new_frame`) is overwritten in place; otherwise a new Frame is returned.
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
        frame = self.new_frame() if out is None else out
        if self.threads is None or self.threads == 1:
            self._render_cpu(cam_pos, r_wc, frame)
            return frame
        import numba

        # numba's thread count is a per-caller setting: set it for this frame, then restore.
        previous = numba.get_num_threads()
        numba.set_num_threads(self.threads)
        try:
            self._render_cpu(cam_pos, r_wc, frame)
        finally:
            numba.set_num_threads(previous)
        return frame

    def _render_cpu(self, cam_pos: np.ndarray, r_wc: np.ndarray, frame: Frame) -> None:
        k = self._kernels
        serial = self.threads == 1
        project = k.project_gaussians_serial if serial else k.project_gaussians
        composite = k.composite_tiles_serial if serial else k.composite_tiles
        cam = self.camera
        project(self.means, self.cov3d, self.opacity, self.power_min, self.colors,
                            self.sh, self.sh_degree, self.labels, np.ascontiguousarray(r_wc.T),
                            cam_pos, self._intrinsics, cam.width, cam.height, self.near, cam.far,
                            self._tiles_x, self._tiles_y, self._records, self._depth,
                            self._rects, self._tile_counts)
        entries = int(self._tile_counts.sum(dtype=np.int64))
        if entries > self._tile_ids.shape[0]:
            self._tile_ids = np.zeros(int(entries * 1.25) + 1024, dtype=np.int32)
        self.last_visible = k.bin_gaussians(self._tile_counts, self._rects, self._depth_bits,
                                            self._tiles_x, self._visible, self._sort_scratch,
                                            self._histogram, self._tile_offsets,
                                            self._tile_cursor, self._tile_ids)
        self.last_tile_entries = entries
        composite(self._records, self._tile_offsets, self._tile_ids, self._tile_order,
                          self._tiles_x, self.background, frame.rgb, frame.depth, frame.alpha,
                          frame.label_weights, self._tile_scratch, self._row_alive,
                          self._labels_used)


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
        cam = renderer.camera
        self.ks = torch.tensor([[[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]]], **f32)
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
