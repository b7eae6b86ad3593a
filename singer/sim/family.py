"""A family of procedural rooms: room I of family S, every one flyable for the same task.

`build_family_room(family_seed, index)` draws a room from the embedded room's parts (the same
builder, objects, textures, label vocabulary and queries): its size, the count, kinds,
positions and sizes of the obstacles, where the three targets and their look-alikes stand, the
walls' and floor's colours and the light level. A draw is kept only when it passes every check
of `singer.sim.room_checks` (start regions free, goal poses with a line of sight, corridors of
1.2 m, every target in sight from the seen start); otherwise the next draw is tried, up to
`max_draws`, and then `RoomFamilyError` names the check that failed most.

Everything is a function of (family seed, index, draw): room I is the same room in every
process and on every machine, and adding rooms to a list never changes the others. The
Gaussians' jitter and the texture noise follow `seed` as in the embedded room.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np

from . import room as base
from .scene import Scene

SIZE_RANGE = ((6.5, 10.0), (5.0, 8.0), (2.7, 3.3))   # m: x, y, z of the room
OBSTACLE_RANGE = (1, 4)                              # obstacles besides the table
OBSTACLE_KINDS = ("ladder", "shelf", "pillar")
LIGHT_RANGE = (0.75, 1.15)                           # a factor on every colour
MAX_DRAWS = 50  # 27 % of draws passed (rooms 0-19 of families 0 and 1): 50 failing together is ~2e-7
WALL_MARGIN = 0.3                                    # m, flyable volume inside the shell


class RoomFamilyError(ValueError):
    """No valid room in the allowed draws (or bad family parameters); exit 2."""

    exit_code = 2


@dataclass(frozen=True)
class FamilyParams:
    size_range: tuple = SIZE_RANGE
    obstacle_range: tuple = OBSTACLE_RANGE
    light_range: tuple = LIGHT_RANGE
    max_draws: int = MAX_DRAWS

    def validated(self) -> "FamilyParams":
        size = tuple(tuple(float(v) for v in r) for r in self.size_range)
        if len(size) != 3 or any(len(r) != 2 or not 0 < r[0] <= r[1] for r in size):
            raise RoomFamilyError(f"scene.family.size_m must be three [min, max] ranges of positive metres, got "
                                  f"{self.size_range}")
        if min(size[0][0], size[1][0]) < 4.0 or size[2][0] < 2.4:
            raise RoomFamilyError(f"scene.family.size_m {size}: rooms need at least 4 x 4 x 2.4 m for the targets' "
                                  "goal circles and a start region")
        lo, hi = (int(v) for v in self.obstacle_range)
        if not 0 <= lo <= hi:
            raise RoomFamilyError(f"scene.family.obstacles must be [min, max] with 0 <= min <= max, got "
                                  f"{list(self.obstacle_range)}")
        light = tuple(float(v) for v in self.light_range)
        if len(light) != 2 or not 0 < light[0] <= light[1]:
            raise RoomFamilyError(f"scene.family.light must be [min, max] > 0, got {list(self.light_range)}")
        if int(self.max_draws) < 1:
            raise RoomFamilyError(f"scene.family.max_draws must be at least 1, got {self.max_draws}")
        return FamilyParams(size, (lo, hi), light, int(self.max_draws))


class _LitBuilder(base._RoomBuilder):
    """The embedded room's builder with every colour scaled by the room's light level."""

    def __init__(self, seed: int, density: float, light: float):
        super().__init__(seed, density)
        self.light = float(light)

    def _emit(self, points, tangent_u, tangent_v, spacing_u, spacing_v, label, color_fn):
        super()._emit(points, tangent_u, tangent_v, spacing_u, spacing_v, label,
                      lambda p: self.light * color_fn(p))


@dataclass
class _Layout:
    """One draw: everything but the Gaussians."""
    size: np.ndarray
    light: float
    paints: list
    tiles: list
    seen: np.ndarray
    unseen: np.ndarray
    clock: tuple          # (center, facing)
    red_clock: tuple
    leafblower: tuple     # (x, y) of the stand
    boxes: tuple          # (x, y, yaw)
    cardboard: tuple      # (x, y, yaw)
    table: tuple          # (x, y)
    obstacles: list       # (kind, params)


def _footprint_clear(box, taken, gap) -> bool:
    """Whether the 2-D box [x0, y0, x1, y1] keeps `gap` from every box of `taken`."""
    return all(box[2] + gap <= t[0] or t[2] + gap <= box[0] or box[3] + gap <= t[1] or t[3] + gap <= box[1]
               for t in taken)


def _wall_spot(rng, size, along_margin=1.0):
    """A point on a random wall at clock height, and the wall's inward normal."""
    sx, sy, _ = size
    wall = int(rng.integers(4))
    z = float(rng.uniform(1.6, 1.8))
    if wall in (0, 1):   # south (y = 0), north (y = sy)
        x = float(rng.uniform(along_margin, sx - along_margin))
        return (np.array([x, 0.05 if wall == 0 else sy - 0.05, z]), np.array([0.0, 1.0 if wall == 0 else -1.0, 0.0])), wall
    y = float(rng.uniform(along_margin, sy - along_margin))
    return (np.array([0.05 if wall == 2 else sx - 0.05, y, z]), np.array([1.0 if wall == 2 else -1.0, 0.0, 0.0])), wall


def _draw_layout(rng: np.random.Generator, params: FamilyParams) -> _Layout | None:
    size = np.array([rng.uniform(*r) for r in params.size_range])
    sx, sy, _ = size
    light = float(rng.uniform(*params.light_range))
    paints = [rng.uniform(0.62, 0.92, 3) for _ in range(4)]
    tiles = [rng.uniform(0.25, 0.65, 3) for _ in range(4)]
    # The seen start region somewhere in the middle of the room, the unseen one 2 m or more away.
    cx, cy = rng.uniform(0.35 * sx, 0.65 * sx), rng.uniform(0.35 * sy, 0.65 * sy)
    seen = np.array([[cx - 0.6, cy - 0.35, 0.8], [cx + 0.6, cy + 0.35, 1.6]])
    for _ in range(50):
        ux, uy = rng.uniform(1.2, sx - 1.2), rng.uniform(1.0, sy - 1.0)
        if math.hypot(ux - cx, uy - cy) >= 2.0:
            break
    else:
        return None
    unseen = np.array([[ux - 0.5, uy - 0.3, 1.0], [ux + 0.5, uy + 0.3, 1.5]])
    taken = [[b[0, 0] - 0.3, b[0, 1] - 0.3, b[1, 0] + 0.3, b[1, 1] + 0.3] for b in (seen, unseen)]

    clock, clock_wall = _wall_spot(rng, size)
    red_clock, red_wall = _wall_spot(rng, size)
    if red_wall == clock_wall and np.linalg.norm(red_clock[0] - clock[0]) < 2.0:
        return None

    def place(width, depth, near_wall: bool, tries=60):
        """A free footprint centre (x, y) for a width x depth object (along a wall if asked)."""
        for _ in range(tries):
            if near_wall:
                side = int(rng.integers(4))
                inset = 0.35 + max(width, depth) / 2
                x = rng.uniform(inset, sx - inset) if side < 2 else (inset if side == 2 else sx - inset)
                y = rng.uniform(inset, sy - inset) if side >= 2 else (inset if side == 0 else sy - inset)
            else:
                x, y = rng.uniform(0.8 + width / 2, sx - 0.8 - width / 2), rng.uniform(0.8 + depth / 2, sy - 0.8 - depth / 2)
            box = [x - width / 2, y - depth / 2, x + width / 2, y + depth / 2]
            if _footprint_clear(box, taken, base.TARGET_CLEARANCE):
                return float(x), float(y), box
        return None

    # Targets on their stands first: their goal circles must stay free of obstacles.
    spot = place(0.45, 1.0, near_wall=True)
    if spot is None:
        return None
    leafblower = spot[:2]
    taken.append(spot[2])
    spot = place(0.7, 0.6, near_wall=True)
    if spot is None:
        return None
    boxes = (*spot[:2], float(rng.uniform(-0.3, 0.3)))
    taken.append(spot[2])
    # Goal circles (r1 of each target) are kept free of every later obstacle.
    goal_discs = [(np.asarray(leafblower), base.TARGET_RADII["leafblower"]), (np.asarray(boxes[:2]), base.TARGET_RADII["boxes"]),
                  (clock[0][:2], base.TARGET_RADII["green clock"])]

    def clear_of_goals(box):
        for centre, r1 in goal_discs:
            nearest = np.clip(centre, [box[0], box[1]], [box[2], box[3]])
            if np.linalg.norm(nearest - centre) < r1 + 0.3:
                return False
        return True

    def place_obstacle(width, depth, near_wall=False):
        for _ in range(40):
            spot = place(width, depth, near_wall)
            if spot is not None and clear_of_goals(spot[2]) and _footprint_clear(spot[2], taken, base.TARGET_CLEARANCE):
                # passages of CORRIDOR_M between obstacles: the corridor check confirms on the field
                taken.append([spot[2][0] - 0.75, spot[2][1] - 0.75, spot[2][2] + 0.75, spot[2][3] + 0.75])
                return spot
        return None

    spot = place_obstacle(1.2, 0.7)
    if spot is None:
        return None
    table = spot[:2]
    spot = place(0.5, 0.4, near_wall=True)
    if spot is None:
        return None
    cardboard = (*spot[:2], float(rng.uniform(-0.5, 0.5)))
    taken.append(spot[2])

    obstacles = []
    for _ in range(int(rng.integers(params.obstacle_range[0], params.obstacle_range[1] + 1))):
        kind = OBSTACLE_KINDS[int(rng.integers(len(OBSTACLE_KINDS)))]
        if kind == "ladder":
            spot = place_obstacle(0.6, 1.0)
            shape = None if spot is None else {"cx": spot[0], "cy": spot[1]}
        elif kind == "pillar":
            spot = place_obstacle(0.5, 0.5)
            shape = None if spot is None else {"cx": spot[0], "cy": spot[1], "radius": float(rng.uniform(0.18, 0.32))}
        else:
            length = float(rng.uniform(1.0, 2.2))
            spot = place_obstacle(length, 0.4, near_wall=bool(rng.integers(2)))
            shape = None if spot is None else {"x0": spot[0] - length / 2, "x1": spot[0] + length / 2,
                                               "y_back": spot[1] - 0.2, "depth_dir": 1,
                                               "height": float(rng.uniform(1.4, 2.0))}
        if shape is None:
            return None
        obstacles.append((kind, shape))
    return _Layout(size, light, paints, tiles, seen, unseen, clock, red_clock, leafblower, boxes, cardboard, table,
                   obstacles)


def _build(layout: _Layout, seed: int, density: float, name: str) -> Scene:
    b = _LitBuilder(int(seed), float(density), layout.light)
    sx, sy, sz = (float(v) for v in layout.size)
    s = base.SURFACE_SPACING
    b.rect((0, 0, 0), (sx, 0, 0), (0, sy, 0), "floor", base._floor_planks(b.seed), spacing=s)
    b.rect((0, sy, sz), (sx, 0, 0), (0, -sy, 0), "ceiling", base._ceiling(b.seed), spacing=s)

    def wall(k, shift=0.0):
        # The embedded room's wall texture runs along y on walls at x = 0 or 8 m: the east wall
        # at x = sx is shifted onto x = 8 so its tiles run along it.
        texture = base._wall(layout.paints[k], layout.tiles[k], b.seed + k)
        return texture if shift == 0.0 else (lambda p: texture(p + np.array([shift, 0.0, 0.0])))

    b.rect((0, 0, 0), (0, 0, sz), (sx, 0, 0), "wall", wall(0), spacing=s)
    b.rect((0, sy, 0), (sx, 0, 0), (0, 0, sz), "wall", wall(1), spacing=s)
    b.rect((0, 0, 0), (0, sy, 0), (0, 0, sz), "wall", wall(2), spacing=s)
    b.rect((sx, 0, 0), (0, 0, sz), (0, sy, 0), "wall", wall(3, 8.0 - sx), spacing=s)

    center, facing = layout.clock
    base._clock(b, center, facing, np.array([0.1, 0.62, 0.22]), "green clock")
    lx, ly = layout.leafblower
    base._leafblower(b, lx, ly + 0.3, base.STAND_HEIGHT, math.pi / 2, b.seed + 20)
    base._stand(b, lx, ly, b.seed + 21)
    bx, by, byaw = layout.boxes
    for i, (dx, dy, z0, size, yaw, tone) in enumerate([
            (-0.27, 0.05, 0.0, (0.55, 0.45, 0.50), 0.05, 1.0),
            (0.33, -0.02, 0.0, (0.50, 0.50, 0.50), -0.10, 0.9),
            (0.0, 0.0, 0.50, (0.60, 0.45, 0.45), 0.15, 1.08),
            (-0.05, 0.02, 0.95, (0.45, 0.40, 0.40), -0.20, 0.95),
            (0.0, -0.02, 1.35, (0.35, 0.30, 0.30), 0.10, 1.04)]):
        c, s_ = math.cos(byaw), math.sin(byaw)
        box_center = (bx + c * dx - s_ * dy, by + s_ * dx + c * dy, z0 + size[2] / 2)
        b.box(box_center, size, "boxes", base._cardboard(box_center, yaw + byaw, size, tone, b.seed + 30 + i),
              yaw=yaw + byaw, spacing=0.035)

    center, facing = layout.red_clock
    base._clock(b, center, facing, np.array([0.8, 0.1, 0.1]), "red clock")
    cx, cy, cyaw = layout.cardboard
    box_center, box_size = (cx, cy, 0.2), (0.5, 0.4, 0.4)
    b.box(box_center, box_size, "cardboard box", base._cardboard(box_center, cyaw, box_size, 1.0, b.seed + 40),
          yaw=cyaw, spacing=0.03)
    tx, ty = layout.table
    base._table(b, tx, ty, b.seed + 70)
    base._spray_bottle(b, tx - 0.25, ty - 0.1, 0.75)
    for k, (kind, p) in enumerate(layout.obstacles):
        if kind == "ladder":
            base._ladder(b, p["cx"], p["cy"], b.seed + 50 + k)
        elif kind == "shelf":
            base._shelf(b, p["x0"], p["x1"], p["y_back"], p["depth_dir"], p["height"], b.seed + 60 + k)
        else:
            pillar_seed = b.seed + 80 + k
            b.cylinder((p["cx"], p["cy"], 0.0), (0, 0, 1), p["radius"], sz, "pillar",
                       lambda q, ps=pillar_seed: np.array([0.62, 0.6, 0.57]) * (0.8 + 0.4 * base._fractal(q, 0.15, ps))[:, None],
                       caps=False, spacing=0.05)
    scene = b.scene()
    bounds = np.array([[WALL_MARGIN] * 3, [sx - WALL_MARGIN, sy - WALL_MARGIN, sz - WALL_MARGIN]])
    return replace(scene, bounds=bounds, start_regions={"seen": layout.seen, "unseen": layout.unseen}, name=name)


def family_rng(family_seed: int, index: int, draw: int) -> np.random.Generator:
    return np.random.default_rng([int(family_seed), int(index), int(draw), 0x5EED])


def build_family_room(family_seed: int, index: int, *, seed: int = 0, density: float = 1.0,
                      params: FamilyParams | None = None, field_options: dict | None = None,
                      progress=None) -> tuple[Scene, dict]:
    """Room `index` of family `family_seed`, and a record of how it was drawn (the draw kept,
    what failed before it, the layout's numbers). Raises RoomFamilyError after `max_draws`."""
    from .collision import DistanceField
    from .room_checks import room_failures

    if int(family_seed) < 0 or int(index) < 0:
        raise RoomFamilyError(f"scene.family.seed and index must be non-negative, got {family_seed}, {index}")
    params = (params or FamilyParams()).validated()
    failures: Counter = Counter()
    examples: dict[str, str] = {}
    for draw in range(params.max_draws):
        layout = _draw_layout(family_rng(family_seed, index, draw), params)
        if layout is None:
            failures["placement"] += 1
            examples.setdefault("placement", "the objects and start regions did not fit with their clearances")
            continue
        scene = _build(layout, seed, density, f"family{int(family_seed)}-room{int(index)}-seed{int(seed)}")
        field = DistanceField.from_scene(scene, **(field_options or {}))
        failed = room_failures(scene, field)
        if progress is not None:
            progress(draw, failed)
        if not failed:
            record = {"family_seed": int(family_seed), "index": int(index), "draw": draw,
                      "rejected": dict(failures), "size_m": [round(float(v), 3) for v in layout.size],
                      "light": round(layout.light, 3), "obstacles": [k for k, _ in layout.obstacles]}
            return scene, record
        for name, reasons in failed.items():
            failures[name] += 1
            examples.setdefault(name, reasons[0])
    worst = failures.most_common(1)[0][0]
    counts = ", ".join(f"{name} {n}" for name, n in failures.most_common())
    raise RoomFamilyError(f"room {index} of family {family_seed}: no valid room in {params.max_draws} draws; "
                          f"failed checks: {counts}; most often '{worst}', e.g. {examples[worst]}")
