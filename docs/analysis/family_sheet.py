"""A sheet of a room family's top-down maps (docs/images/family-rooms.png, shown in docs/rooms.md).

    .venv/bin/python docs/analysis/family_sheet.py [--family 0] [--rooms 8] [--out PATH]

Each tile is `singer scene check`'s map of room I (occupancy at the start regions' heights,
targets with their r1 circles, the seen and unseen start regions), at the scale of the room, so
the rooms' sizes compare; under it the room's size, light level, obstacles and the draw kept.
Also prints each room's generation time and Gaussian count.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
COLLISION_RADIUS = 0.15  # m, conf/sim: the drone's collision radius


def sheet(family: int, rooms: int, out: Path, density: float = 0.5, columns: int = 4) -> Path:
    import cv2

    from singer.sim.collision import DistanceField
    from singer.sim.family import build_family_room
    from singer.sim.scene_check import draw_map

    tiles = []
    with tempfile.TemporaryDirectory() as scratch:
        for index in range(rooms):
            start = time.perf_counter()
            scene, record = build_family_room(family, index, density=density)
            seconds = time.perf_counter() - start
            field = DistanceField.from_scene(scene)
            image = cv2.imread(str(draw_map(scene, field, COLLISION_RADIUS, Path(scratch) / f"{index}.png")))
            caption = (f"room {index}: {record['size_m'][0]:.1f} x {record['size_m'][1]:.1f} x {record['size_m'][2]:.1f} m, "
                       f"light {record['light']:.2f}")
            kinds = ", ".join(record["obstacles"]) or "no obstacles"
            print(f"room {index}: {seconds:.1f} s, {scene.num_gaussians} Gaussians, draw {record['draw']}, {kinds}")
            tiles.append((image, [caption, f"table, {kinds}; draw {record['draw']}"]))
    width = max(t.shape[1] for t, _ in tiles) + 20
    height = max(t.shape[0] for t, _ in tiles) + 60
    rows = int(np.ceil(len(tiles) / columns))
    canvas = np.full((rows * height, columns * width, 3), 255, np.uint8)
    for k, (image, lines) in enumerate(tiles):
        y, x = (k // columns) * height + 10, (k % columns) * width + 10
        canvas[y:y + image.shape[0], x:x + image.shape[1]] = image
        for j, line in enumerate(lines):
            cv2.putText(canvas, line, (x, y + image.shape[0] + 18 + 18 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                        (0, 0, 0), 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), canvas)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", type=int, default=0)
    parser.add_argument("--rooms", type=int, default=8)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "images" / "family-rooms.png")
    args = parser.parse_args()
    print(sheet(args.family, args.rooms, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
