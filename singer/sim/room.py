"""The embedded default scene: a procedural indoor room of 8 x 6 x 3 m built from Gaussians.

Every surface is a sheet of flat Gaussians (thin along the surface normal, overlapping in the
surface plane so it renders opaque and its means form a dense collision point cloud). Colour
comes from procedural textures (floor planks, wall tiles and paint, ceiling tiles, value
noise) so rendered images have structure to localize against. Everything is a deterministic
function of the seed: the seed drives the jitter of the Gaussians and the texture noise; the
layout is fixed so targets, start regions and corridors are the same for every seed.

Layout (world z-up, metres; inner walls at x = 0 and 8, y = 0 and 6, floor z = 0, ceiling
z = 3; x east, y north; flyable bounds [0.3, 7.7] x [0.3, 5.7] x [0.3, 2.7]):

    y=6 +---------------------[green clock, N wall x=4.8 z=1.7]---------+
        | boxes (1.05, 5.0)        table (3.7, 5.1) + spray bottle         |
        |                                               pillar (5.9, 4.1)  |
        | shelf A x 0.3-1.6, y 2.8-3.2                                     |
        |                  seen x 2.9-4.1, y 2.2-2.9                       |
        |                                           shelf B x 5.6-7.7, y 1.8-2.2
        |          unseen x 2.1-3.1     ladder (4.0, 1.2)  leafblower (6.9, 1.0) |
        |                 y 0.95-1.55                     on a 0.6 m bench, tube -y|
        |          cardboard box (2.8, 0.45)                               |
    y=0 +---------------------[red clock, S wall x=5.6 z=1.7]-----------+
       x=0                                                              x=8

The policy sees the target only through its heatmap, so it cannot search for a hidden
target: from the seen start every target is in sight. The obstacles still shape the
flights: the ladder (1.86 m) and shelf B (1.8 m) flank the corridor to the leafblower's
goal circle, so no flight there is straight from either start; shelf A (1.9 m) and the
table border the boxes' and the clock's approaches. From the unseen start the ladder hides
the leafblower from about 40 % of the region, which makes those launches the hardest. The gaps are >= 1.2 m (ladder to shelf
B 1.3 m, pillar to table 1.35 m, pillar to shelf B 1.65 m). Goal circles (r1: clock 1.6,
leafblower 1.6, boxes 1.8; r2 0.45) have free arcs with a line of sight to the target at
1.0-1.3 m (the clock's south side, the leafblower's west side, the boxes' east side); at
those altitudes each centroid lies within 20 deg of the horizon (the camera's vertical half
field of view is ~21 deg), which is why the leafblower sits on a bench and the boxes are
stacked 1.65 m high. Centroids: clock (4.80, 5.96, 1.70), leafblower (6.90, 0.96, 0.81),
boxes (1.06, 5.01, 0.68).

Start regions: "seen" is where the expert's training branches start (the demonstrations and
the seen-start evaluation protocol); "unseen" is a different part of the room, never used
for training, from which new launches test generalization.
"""

from __future__ import annotations

import math

import numpy as np

from .scene import SH_C0, Scene, Target

ROOM_SIZE = np.array([8.0, 6.0, 3.0])
# Flyable volume: 0.3 m inside the walls, floor and ceiling.
ROOM_BOUNDS = np.array([[0.3, 0.3, 0.3], [7.7, 5.7, 2.7]])
START_REGIONS = {
    "seen": np.array([[2.9, 2.2, 0.8], [4.1, 2.9, 1.6]]),
    "unseen": np.array([[2.1, 0.95, 1.0], [3.1, 1.55, 1.5]]),
}
LABEL_NAMES = [
    "floor", "wall", "ceiling",
    "green clock", "leafblower", "boxes",
    "green spray bottle", "red clock", "cardboard box",
    "ladder", "shelf", "table", "pillar",
]
TARGET_RADII = {"green clock": 1.6, "leafblower": 1.6, "boxes": 1.8}  # r1, m: goals must lie inside the 2 m success radius
TARGET_CLEARANCE = 0.45  # r2, m
ABSENT_QUERIES = ["red chair", "blue bicycle"]  # nothing in the room answers them
# Look-alikes of each target (same kind, or same colour and size), for the distractor regime.
DISTRACTORS = {"green clock": ["red clock"], "leafblower": ["green spray bottle"], "boxes": ["cardboard box"]}
STAND_HEIGHT = 0.6       # m, top of the bench under the leafblower

SURFACE_SPACING = 0.08   # m between Gaussians on large surfaces at density 1
OBJECT_SPACING = 0.04    # m on objects, which are seen up close and carry the detail
SPLAT_SIGMA = 0.75       # in-plane std as a fraction of the spacing: neighbours overlap
NORMAL_SIGMA = 0.005     # m, the sheet thickness
OPACITY = 0.98
JITTER = 0.15            # in-plane position jitter as a fraction of the spacing


# ---------------------------------------------------------------------------- noise
def _hash01(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1)
         ^ iy.astype(np.uint64) * np.uint64(0x85EBCA77)
         ^ iz.astype(np.uint64) * np.uint64(0xC2B2AE3D)
         ^ np.uint64((seed * 0x27D4EB2F + 0x165667B1) & 0xFFFFFFFF))
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2C1B3C6D)
    h &= np.uint64(0xFFFFFFFFFFFF)
    h ^= h >> np.uint64(12)
    h *= np.uint64(0x297A2D39)
    h &= np.uint64(0xFFFFFFFFFFFF)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFFFF)).astype(np.float64) / float(1 << 24)


def value_noise(points: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with features of size `cell` metres."""
    f = points / cell + 1000.0  # keep lattice indices positive for the unsigned hash
    i = np.floor(f).astype(np.int64)
    t = f - i
    t = t * t * (3 - 2 * t)
    out = np.zeros(points.shape[0])
    for dx in (0, 1):
        wx = t[:, 0] if dx else 1 - t[:, 0]
        for dy in (0, 1):
            wy = t[:, 1] if dy else 1 - t[:, 1]
            for dz in (0, 1):
                wz = t[:, 2] if dz else 1 - t[:, 2]
                out += wx * wy * wz * _hash01(i[:, 0] + dx, i[:, 1] + dy, i[:, 2] + dz, seed)
    return out


def _fractal(points: np.ndarray, cell: float, seed: int, octaves: int = 3) -> np.ndarray:
    total, amp, norm = np.zeros(points.shape[0]), 1.0, 0.0
    for k in range(octaves):
        total += amp * value_noise(points, cell / (2 ** k), seed + 7919 * k)
        norm += amp
        amp *= 0.5
    return total / norm


# ---------------------------------------------------------------------------- rotations
def _matrices_to_quats(r: np.ndarray) -> np.ndarray:
    """Unit quaternions wxyz (w >= 0) of rotation matrices (N, 3, 3), vectorized Shepperd."""
    r = np.asarray(r, dtype=np.float64)
    m00, m11, m22 = r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]
    trace = m00 + m11 + m22
    q = np.empty((r.shape[0], 4))
    case = np.argmax(np.stack([trace, m00, m11, m22], axis=1), axis=1)
    for c in range(4):
        sel = case == c
        if not np.any(sel):
            continue
        m = r[sel]
        if c == 0:
            s = np.sqrt(1.0 + trace[sel]) * 2
            q[sel] = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                               (m[:, 1, 0] - m[:, 0, 1]) / s], axis=1)
        elif c == 1:
            s = np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2]) * 2
            q[sel] = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                               (m[:, 0, 2] + m[:, 2, 0]) / s], axis=1)
        elif c == 2:
            s = np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2]) * 2
            q[sel] = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, 0.25 * s,
                               (m[:, 1, 2] + m[:, 2, 1]) / s], axis=1)
        else:
            s = np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]) * 2
            q[sel] = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                               (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _orthonormal_frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


# ---------------------------------------------------------------------------- builder
class _RoomBuilder:
    """Accumulates Gaussians surface by surface."""

    def __init__(self, seed: int, density: float):
        if not density > 0:
            raise ValueError(f"density must be positive, got {density}")
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        # Spacings below are given at density 1 and scaled here, so the count scales ~ density.
        self.spacing_scale = 1.0 / math.sqrt(density)
        self.means: list[np.ndarray] = []
        self.sigmas: list[np.ndarray] = []
        self.rotations: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.labels: list[np.ndarray] = []

    def _emit(self, points, tangent_u, tangent_v, spacing_u, spacing_v, label, color_fn):
        n = points.shape[0]
        normal = np.cross(tangent_u, tangent_v)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        jitter = self.rng.uniform(-JITTER, JITTER, size=(n, 2))
        points = points + jitter[:, :1] * spacing_u[:, None] * tangent_u + jitter[:, 1:] * spacing_v[:, None] * tangent_v
        rgb = np.clip(color_fn(points), 0.0, 1.0)
        self.means.append(points)
        self.sigmas.append(np.stack([SPLAT_SIGMA * spacing_u, SPLAT_SIGMA * spacing_v, np.full(n, NORMAL_SIGMA)], axis=1))
        self.rotations.append(np.stack([tangent_u, tangent_v, normal], axis=2))
        self.colors.append(rgb)
        self.labels.append(np.full(n, LABEL_NAMES.index(label), dtype=np.int32))

    def rect(self, corner, edge_u, edge_v, label, color_fn, spacing=None):
        """Parallelogram corner + a * edge_u + b * edge_v, a, b in [0, 1]; `spacing` (m between
        Gaussians at density 1) defaults to OBJECT_SPACING."""
        spacing = (spacing or OBJECT_SPACING) * self.spacing_scale
        corner, edge_u, edge_v = (np.asarray(v, dtype=np.float64) for v in (corner, edge_u, edge_v))
        len_u, len_v = np.linalg.norm(edge_u), np.linalg.norm(edge_v)
        nu, nv = max(1, math.ceil(len_u / spacing)), max(1, math.ceil(len_v / spacing))
        a, b = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv, indexing="ij")
        points = corner + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
        n = points.shape[0]
        tu = np.tile(edge_u / len_u, (n, 1))
        tv = np.tile(edge_v / len_v, (n, 1))
        self._emit(points, tu, tv, np.full(n, len_u / nu), np.full(n, len_v / nv), label, color_fn)

    def box(self, center, size, label, color_fn, yaw=0.0, bottom=False, spacing=None):
        """Axis-aligned (up to yaw) box; the bottom face is skipped when it rests on something."""
        rot = _yaw_matrix(yaw)
        c = np.asarray(center, dtype=np.float64)
        hx, hy, hz = (0.5 * np.asarray(size, dtype=np.float64) * np.eye(3)) @ rot.T
        # Each face: corner and two edges ordered so that edge_u x edge_v points outward.
        faces = [
            (c + hx - hy - hz, 2 * hy, 2 * hz), (c - hx + hy - hz, -2 * hy, 2 * hz),
            (c + hy + hx - hz, -2 * hx, 2 * hz), (c - hy - hx - hz, 2 * hx, 2 * hz),
            (c + hz - hx - hy, 2 * hx, 2 * hy),
        ]
        if bottom:
            faces.append((c - hz - hx + hy, 2 * hx, -2 * hy))
        for corner, eu, ev in faces:
            self.rect(corner, eu, ev, label, color_fn, spacing)

    def cylinder(self, base, axis, radius, length, label, color_fn, caps=True, spacing=None):
        cap_spacing = spacing
        spacing = (spacing or OBJECT_SPACING) * self.spacing_scale
        base, axis = np.asarray(base, dtype=np.float64), np.asarray(axis, dtype=np.float64)
        axis = axis / np.linalg.norm(axis)
        e1, e2 = _orthonormal_frame(axis)
        n_theta = max(8, math.ceil(2 * math.pi * radius / spacing))
        n_len = max(1, math.ceil(length / spacing))
        theta, s = np.meshgrid((np.arange(n_theta) + 0.5) * 2 * math.pi / n_theta,
                               (np.arange(n_len) + 0.5) / n_len * length, indexing="ij")
        theta, s = theta.ravel(), s.ravel()
        radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
        points = base + s[:, None] * axis + radius * radial
        tangent = -np.sin(theta)[:, None] * e1 + np.cos(theta)[:, None] * e2
        n = points.shape[0]
        # tangent x axis = radial: the sheet normal points out of the cylinder.
        self._emit(points, tangent, np.tile(axis, (n, 1)), np.full(n, 2 * math.pi * radius / n_theta),
                   np.full(n, length / n_len), label, color_fn)
        if caps:
            self.disk(base + length * axis, axis, radius, label, color_fn, cap_spacing)
            self.disk(base, -axis, radius, label, color_fn, cap_spacing)

    def disk(self, center, normal, radius, label, color_fn, spacing=None):
        spacing = (spacing or OBJECT_SPACING) * self.spacing_scale
        center, normal = np.asarray(center, dtype=np.float64), np.asarray(normal, dtype=np.float64)
        normal = normal / np.linalg.norm(normal)
        e1, e2 = _orthonormal_frame(normal)
        n_rings = max(1, math.ceil(radius / spacing))
        points, tu, tv, su, sv = [], [], [], [], []
        for k in range(n_rings):
            r = (k + 0.5) * radius / n_rings
            n_theta = max(3, math.ceil(2 * math.pi * r / spacing))
            theta = (np.arange(n_theta) + 0.5 * (k % 2)) * 2 * math.pi / n_theta
            radial = np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
            tangent = -np.sin(theta)[:, None] * e1 + np.cos(theta)[:, None] * e2
            points.append(center + r * radial)
            tu.append(radial)
            tv.append(tangent)  # radial x tangent = normal
            su.append(np.full(n_theta, radius / n_rings))
            sv.append(np.full(n_theta, 2 * math.pi * r / n_theta))
        self._emit(np.concatenate(points), np.concatenate(tu), np.concatenate(tv),
                   np.concatenate(su), np.concatenate(sv), label, color_fn)

    def scene(self) -> Scene:
        means = np.concatenate(self.means)
        sigmas = np.concatenate(self.sigmas)
        rotations = np.concatenate(self.rotations)
        rgb = np.concatenate(self.colors)
        labels = np.concatenate(self.labels)
        n = means.shape[0]
        sh = ((rgb - 0.5) / SH_C0).astype(np.float32).reshape(n, 1, 3)
        targets = []
        for query, r1 in TARGET_RADII.items():
            label_id = LABEL_NAMES.index(query)
            centroid = means[labels == label_id].mean(axis=0)
            targets.append(Target(query, label_id, centroid.astype(np.float64), r1, TARGET_CLEARANCE))
        return Scene(
            means=means.astype(np.float32),
            log_scales=np.log(sigmas).astype(np.float32),
            quats=_matrices_to_quats(rotations).astype(np.float32),
            opacity_logits=np.full(n, math.log(OPACITY / (1 - OPACITY)), dtype=np.float32),
            sh=sh,
            labels=labels,
            label_names=list(LABEL_NAMES),
            bounds=ROOM_BOUNDS.copy(),
            targets=targets,
            start_regions={k: v.copy() for k, v in START_REGIONS.items()},
            name=f"room-seed{self.seed}",
            absent_queries=list(ABSENT_QUERIES),
            distractors={k: list(v) for k, v in DISTRACTORS.items()},
        )


# ---------------------------------------------------------------------------- textures
def _solid(rgb, noise_amp=0.05, cell=0.05, seed=0):
    base = np.asarray(rgb, dtype=np.float64)

    def color(p):
        n = value_noise(p, cell, seed) - 0.5
        return base * (1.0 + noise_amp * 2 * n[:, None])
    return color


def _floor_planks(seed):
    plank_w, plank_l = 0.2, 1.2

    def color(p):
        row = np.floor(p[:, 1] / plank_w)
        offset = _hash01(row.astype(np.int64), np.zeros_like(row, dtype=np.int64), np.zeros_like(row, dtype=np.int64), seed) * plank_l
        col = np.floor((p[:, 0] + offset) / plank_l)
        tone = _hash01(row.astype(np.int64), col.astype(np.int64), np.ones_like(row, dtype=np.int64), seed)
        base = np.array([0.55, 0.38, 0.22]) * (0.75 + 0.5 * tone[:, None])
        # Grain and seams coarser than the Gaussian spacing: finer detail would only alias.
        grain = 0.5 + 0.5 * np.sin(p[:, 0] * 12 + 4 * value_noise(p * np.array([1, 8, 1]), 0.5, seed + 1))
        return base * (0.85 + 0.2 * grain[:, None])
    return color


def _wall(paint, tile, seed):
    paint, tile = np.asarray(paint), np.asarray(tile)
    tile_size, wainscot = 0.4, 1.0

    def color(p):
        # Horizontal coordinate along whichever wall this is (walls are axis-aligned).
        along = np.where(np.abs(p[:, 0] - np.round(p[:, 0] / 8) * 8) < 0.05, p[:, 1], p[:, 0])
        z = p[:, 2]
        rgb = paint * (0.92 + 0.16 * _fractal(p, 0.6, seed)[:, None])
        low = z < wainscot
        ia, iz = np.floor(along / tile_size).astype(np.int64), np.floor(z / tile_size).astype(np.int64)
        checker = ((ia + iz) % 2 == 0)[:, None]
        tone = 0.9 + 0.2 * _hash01(ia, iz, np.full_like(ia, 3), seed)[:, None]
        tiles = np.where(checker, tile, tile * 0.7) * tone
        rgb[low] = tiles[low]
        band = (z >= wainscot) & (z < wainscot + 0.12)
        rgb[band] = np.array([0.35, 0.22, 0.15])
        # A painted stripe pattern high on the wall, different period per wall via `along`.
        stripe = (z > 2.3) & (z < 2.5) & (np.mod(along, 0.5) < 0.25)
        rgb[stripe] *= 0.75
        return rgb
    return color


def _ceiling(seed):
    tile_size = 0.6

    def color(p):
        ia, ib = np.floor(p[:, 0] / tile_size).astype(np.int64), np.floor(p[:, 1] / tile_size).astype(np.int64)
        tone = 0.85 + 0.1 * _hash01(ia, ib, np.full_like(ia, 5), seed)
        speckle = 0.9 + 0.15 * value_noise(p, 0.15, seed + 2)
        rgb = np.array([0.9, 0.9, 0.86]) * (tone * speckle)[:, None]
        lights = (np.mod(ia, 4) == 1) & (np.mod(ib, 3) == 1)
        rgb[lights] = np.array([1.0, 0.98, 0.9])
        return rgb
    return color


def _cardboard(center, yaw, size, tone, seed):
    rot = _yaw_matrix(yaw)
    base = np.array([0.66, 0.48, 0.3]) * tone

    def color(p):
        local = (p - np.asarray(center)) @ rot  # world -> box frame
        rgb = base * (0.9 + 0.2 * _fractal(p, 0.08, seed)[:, None])
        tape = (np.abs(local[:, 0]) < 0.03) & (local[:, 2] > size[2] / 2 - 0.1)
        rgb[tape] = np.array([0.78, 0.66, 0.45])
        label_patch = (np.abs(local[:, 1] + size[1] / 2) < 0.01) & (np.abs(local[:, 0] - 0.1) < 0.07) & (np.abs(local[:, 2]) < 0.05)
        rgb[label_patch] = np.array([0.95, 0.95, 0.92])
        return rgb
    return color


def _clock_face(center, normal_axis, rim_rgb, radius):
    center = np.asarray(center, dtype=np.float64)
    # The face hangs on a vertical wall: "up" is world z, "right" as seen from the front.
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(up, np.asarray(normal_axis, dtype=np.float64))

    def color(p):
        d = p - center
        x, y = d @ right, d @ up
        r = np.hypot(x, y)
        ang = np.arctan2(x, y)  # 0 at 12 o'clock, clockwise positive
        rgb = np.tile(np.array([0.95, 0.94, 0.88]), (p.shape[0], 1))
        rgb[r > radius * 0.82] = rim_rgb
        tick = (r > radius * 0.66) & (r < radius * 0.8) & (np.abs(np.mod(ang + math.pi / 12, math.pi / 6) - math.pi / 12) < 0.06)
        rgb[tick] = 0.1
        hour = (np.abs(np.sin(ang - 2.1)) * r < 0.012) & (np.cos(ang - 2.1) > 0) & (r < radius * 0.45)
        minute = (np.abs(np.sin(ang + 0.6)) * r < 0.008) & (np.cos(ang + 0.6) > 0) & (r < radius * 0.7)
        rgb[hour | minute | (r < 0.015)] = 0.08
        return rgb
    return color


# ---------------------------------------------------------------------------- objects
def _clock(b: _RoomBuilder, center, facing, rim_rgb, label, radius=0.2, depth=0.05):
    """A wall clock: a face disk `depth` off the wall, facing `facing`, with a coloured rim."""
    facing = np.asarray(facing, dtype=np.float64)
    center = np.asarray(center, dtype=np.float64)
    b.disk(center, facing, radius, label, _clock_face(center, facing, rim_rgb, radius), spacing=0.015)
    b.cylinder(center - depth * facing, facing, radius, depth, label, _solid(rim_rgb, 0.08, 0.02, b.seed + 11),
               caps=False, spacing=0.015)


def _leafblower(b: _RoomBuilder, x, y, z, yaw, seed):
    """A leafblower standing at height z: engine body, intake, handle, and the blower tube
    along the body's -x, turned by `yaw` about world z."""
    orange = np.array([0.95, 0.45, 0.08])
    black = np.array([0.08, 0.08, 0.09])
    rot = _yaw_matrix(yaw)
    base = np.array([x, y, z + 0.17])

    def at(offset):
        return base + rot @ np.asarray(offset, dtype=np.float64)

    def axis(direction):
        return rot @ np.asarray(direction, dtype=np.float64)

    b.box(at((0, 0, 0)), (0.42, 0.26, 0.3), "leafblower", _solid(orange, 0.08, 0.03, seed), yaw=yaw, spacing=0.025)
    b.box(at((0.05, 0.0, -0.12)), (0.36, 0.28, 0.06), "leafblower", _solid(black, 0.1, 0.03, seed), yaw=yaw,
          spacing=0.025)
    for side in (-1, 1):  # air intakes on both flanks
        b.disk(at((0.0, side * 0.131, 0.0)), axis((0, side, 0)), 0.1, "leafblower",
               _solid(black * 2.5, 0.3, 0.01, seed), spacing=0.015)
    for dx in (-0.12, 0.12):  # handle posts
        b.cylinder(at((dx, 0.0, 0.15)), (0, 0, 1), 0.02, 0.13, "leafblower", _solid(black), spacing=0.015)
    b.cylinder(at((-0.15, 0.0, 0.28)), axis((1, 0, 0)), 0.025, 0.3, "leafblower", _solid(black), spacing=0.015)
    b.cylinder(at((-0.2, 0.0, 0.02)), axis((-1.0, 0.0, -0.04)), 0.045, 0.75, "leafblower",
               _solid(orange * 0.9, 0.1, 0.05, seed + 1), spacing=0.02)
    b.cylinder(at((-0.93, 0.0, -0.01)), axis((-1.0, 0.0, -0.04)), 0.055, 0.06, "leafblower", _solid(black),
               spacing=0.015)


def _ladder(b: _RoomBuilder, cx, cy, seed):
    height, half_w, foot_y, top_y = 1.8, 0.25, 0.45, 0.05
    rail_rgb = _solid((0.75, 0.76, 0.78), 0.12, 0.05, seed)
    for side in (-1, 1):
        for frame in (-1, 1):  # front (-y) and back (+y) frames of the A
            base = np.array([cx + side * half_w, cy + frame * foot_y, 0.0])
            top = np.array([cx + side * (half_w - 0.04), cy + frame * top_y, height])
            b.cylinder(base, top - base, 0.022, float(np.linalg.norm(top - base)), "ladder", rail_rgb,
                       caps=False, spacing=0.03)
        # Spreader bar on each side.
        b.cylinder(np.array([cx + side * half_w, cy - 0.25, 0.8]), (0, 1, 0), 0.01, 0.5, "ladder",
                   _solid((0.3, 0.3, 0.3)), caps=False, spacing=0.02)
    for k in range(1, 6):  # steps on the front frame
        z = k * 0.3
        y = cy - foot_y + (foot_y - top_y) * z / height
        b.box((cx, y, z), (2 * half_w - 0.05, 0.1, 0.025), "ladder", _solid((0.35, 0.35, 0.38), 0.1, 0.04, seed),
              bottom=True, spacing=0.03)
    for k in (1, 3):  # braces on the back frame
        z = k * 0.45
        y = cy + foot_y - (foot_y - top_y) * z / height
        b.cylinder((cx - half_w, y, z), (1, 0, 0), 0.012, 2 * half_w, "ladder", rail_rgb, caps=False, spacing=0.03)
    b.box((cx, cy, height + 0.03), (2 * half_w, 0.22, 0.06), "ladder", _solid((0.95, 0.7, 0.1), 0.1, 0.05, seed),
          bottom=True, spacing=0.025)


def _shelf(b: _RoomBuilder, x0, x1, y_back, depth_dir, height, seed):
    """A bookcase from x0 to x1 with its back panel at y_back, opening toward depth_dir (+1/-1)."""
    depth, board = 0.4, 0.025
    y_mid = y_back + depth_dir * depth / 2
    wood = _solid((0.5, 0.33, 0.18), 0.15, 0.1, seed)
    length = x1 - x0
    back_y = y_back + depth_dir * board / 2
    b.box(((x0 + x1) / 2, back_y, height / 2), (length, board, height), "shelf", wood, spacing=0.08)
    for x in (x0 + board / 2, x1 - board / 2):
        b.box((x, y_mid, height / 2), (board, depth, height), "shelf", wood, spacing=0.08)
    n_boards = 5
    rng = np.random.default_rng([seed, int(x0 * 100), 17])
    for k in range(n_boards):
        z = 0.08 + k * (height - 0.1) / (n_boards - 1)
        b.box(((x0 + x1) / 2, y_mid, z), (length - 2 * board, depth - board, board), "shelf", wood,
              bottom=True, spacing=0.08)
        if k == n_boards - 1:
            break
        x = x0 + 0.06
        while x < x1 - 0.3:  # books and bins on each board: clutter with colour
            w = rng.uniform(0.04, 0.25)
            h = rng.uniform(0.15, 0.33)
            d = rng.uniform(0.18, 0.3)
            rgb = rng.uniform(0.15, 0.85, size=3)
            b.box((x + w / 2, y_back + depth_dir * (board + d / 2 + 0.01), z + board / 2 + h / 2), (w, d, h), "shelf",
                  _solid(rgb, 0.1, 0.05, seed), spacing=0.07)
            x += w + rng.uniform(0.02, 0.2)


def _table(b: _RoomBuilder, cx, cy, seed):
    length, width, height = 1.2, 0.7, 0.75
    top = _solid((0.72, 0.7, 0.66), 0.1, 0.2, seed)
    b.box((cx, cy, height - 0.02), (length, width, 0.04), "table", top, bottom=True, spacing=0.05)
    for sx in (-1, 1):
        for sy in (-1, 1):
            b.box((cx + sx * (length / 2 - 0.05), cy + sy * (width / 2 - 0.05), (height - 0.04) / 2),
                  (0.05, 0.05, height - 0.04), "table", _solid((0.2, 0.2, 0.22)), spacing=0.03)


def _stand(b: _RoomBuilder, cx, cy, seed):
    """A low workbench (labelled "table") along y that holds the leafblower."""
    width, length = 0.45, 1.0
    b.box((cx, cy, STAND_HEIGHT - 0.02), (width, length, 0.04), "table", _solid((0.45, 0.3, 0.2), 0.15, 0.1, seed),
          bottom=True, spacing=0.04)
    for sy in (-1, 1):
        b.box((cx, cy + sy * (length / 2 - 0.04), (STAND_HEIGHT - 0.04) / 2), (width - 0.04, 0.05, STAND_HEIGHT - 0.04),
              "table", _solid((0.3, 0.2, 0.14)), spacing=0.04)


def _spray_bottle(b: _RoomBuilder, x, y, z):
    green = np.array([0.15, 0.7, 0.3])
    b.cylinder((x, y, z), (0, 0, 1), 0.045, 0.2, "green spray bottle", _solid(green, 0.1, 0.02, 5), spacing=0.015)
    b.cylinder((x, y, z + 0.2), (0, 0, 1), 0.018, 0.04, "green spray bottle", _solid((0.95, 0.95, 0.95)), spacing=0.01)
    b.box((x + 0.02, y, z + 0.26), (0.08, 0.03, 0.04), "green spray bottle", _solid((0.95, 0.95, 0.95)),
          bottom=True, spacing=0.01)


def build_room(seed: int = 0, *, density: float = 1.0) -> Scene:
    """The embedded default scene, deterministic in (seed, density); see the module docstring
    for the layout. `density` scales the number of Gaussians (spacing ~ 1 / sqrt(density))."""
    b = _RoomBuilder(int(seed), float(density))
    sx, sy, sz = ROOM_SIZE
    s = SURFACE_SPACING
    b.rect((0, 0, 0), (sx, 0, 0), (0, sy, 0), "floor", _floor_planks(b.seed), spacing=s)
    b.rect((0, sy, sz), (sx, 0, 0), (0, -sy, 0), "ceiling", _ceiling(b.seed), spacing=s)
    # Walls: edges ordered so the normal points into the room; each wall its own paint.
    b.rect((0, 0, 0), (0, 0, sz), (sx, 0, 0), "wall", _wall((0.72, 0.8, 0.86), (0.3, 0.45, 0.6), b.seed), spacing=s)
    b.rect((0, sy, 0), (sx, 0, 0), (0, 0, sz), "wall", _wall((0.88, 0.82, 0.7), (0.6, 0.35, 0.3), b.seed + 1), spacing=s)
    b.rect((0, 0, 0), (0, sy, 0), (0, 0, sz), "wall", _wall((0.84, 0.84, 0.8), (0.35, 0.5, 0.35), b.seed + 2), spacing=s)
    b.rect((sx, 0, 0), (0, 0, sz), (0, sy, 0), "wall", _wall((0.9, 0.78, 0.74), (0.5, 0.5, 0.55), b.seed + 3), spacing=s)

    # Targets.
    _clock(b, (4.8, sy - 0.05, 1.7), (0, -1, 0), np.array([0.1, 0.62, 0.22]), "green clock")
    # The leafblower stands on a low bench so that, like the other targets, it is in the
    # camera's vertical field of view (+-21 deg) from a level hover at 1.0-1.3 m on its circle.
    # Tube toward -y (along the bench) so the approach from the west sees it in profile.
    _leafblower(b, 6.9, 1.15, STAND_HEIGHT, math.pi / 2, b.seed + 20)
    _stand(b, 6.9, 0.85, b.seed + 21)
    for i, (cx, cy, z0, size, yaw, tone) in enumerate([
            (0.78, 5.05, 0.0, (0.55, 0.45, 0.50), 0.05, 1.0),
            (1.38, 4.98, 0.0, (0.50, 0.50, 0.50), -0.10, 0.9),
            (1.05, 5.00, 0.50, (0.60, 0.45, 0.45), 0.15, 1.08),
            (1.00, 5.02, 0.95, (0.45, 0.40, 0.40), -0.20, 0.95),
            (1.05, 4.98, 1.35, (0.35, 0.30, 0.30), 0.10, 1.04)]):
        center = (cx, cy, z0 + size[2] / 2)
        b.box(center, size, "boxes", _cardboard(center, yaw, size, tone, b.seed + 30 + i), yaw=yaw, spacing=0.035)

    # Distractors.
    _clock(b, (5.6, 0.05, 1.7), (0, 1, 0), np.array([0.8, 0.1, 0.1]), "red clock")
    box_center, box_size = (2.8, 0.45, 0.2), (0.5, 0.4, 0.4)
    b.box(box_center, box_size, "cardboard box", _cardboard(box_center, 0.3, box_size, 1.0, b.seed + 40),
          yaw=0.3, spacing=0.03)
    _spray_bottle(b, 3.45, 5.0, 0.75)

    # Obstacles.
    _ladder(b, 4.0, 1.2, b.seed + 50)
    _shelf(b, 0.3, 1.6, 3.2, -1, 1.9, b.seed + 60)   # shelf A, opens south
    _shelf(b, 5.6, 7.7, 1.8, +1, 1.8, b.seed + 61)   # shelf B, opens north
    _table(b, 3.7, 5.1, b.seed + 70)
    b.cylinder((5.9, 4.1, 0.0), (0, 0, 1), 0.25, sz, "pillar",
               lambda p: np.array([0.62, 0.6, 0.57]) * (0.8 + 0.4 * _fractal(p, 0.15, b.seed + 80))[:, None]
               * np.where(np.mod(p[:, 2], 0.5) < 0.02, 0.6, 1.0)[:, None],
               caps=False, spacing=0.05)
    return b.scene()
