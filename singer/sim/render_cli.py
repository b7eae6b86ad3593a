"""`singer render`: render one view of a scene to a PNG and time the renderer."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np


class _ArgumentError(ValueError):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse would exit; the caller turns this into exit code 2
        raise _ArgumentError(message)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="singer render", description=(
        "Render a view of a scene (a 3DGS PLY with its YAML, or the embedded room) to a PNG "
        "and print the median milliseconds per frame."))
    p.add_argument("--scene", metavar="PLY", help="3DGS PLY (metadata YAML beside it); default: the embedded room")
    p.add_argument("--seed", type=int, default=0, help="seed of the embedded room (default 0)")
    p.add_argument("--pose", metavar="X,Y,Z,YAW", help="drone position (m, world z-up) and yaw in degrees "
                   "(0 = facing +x, 90 = facing +y); default: the middle of the seen start region "
                   "(or near a corner of the bounds) facing the middle of the scene")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=360, help="image height in pixels (default 360)")
    p.add_argument("--repeat", type=int, default=5, help="timed frames after one warm-up frame (default 5)")
    p.add_argument("--backend", default="cpu", help="cpu (default) or gsplat (needs CUDA)")
    p.add_argument("--threads", type=int, help="numba threads for the cpu backend (default: all cores)")
    p.add_argument("--background", metavar="R,G,B", default="0,0,0", help="background colour in [0, 1] (default 0,0,0)")
    p.add_argument("--out", required=True, metavar="PNG", help="output image path (.png)")
    return p


# Options whose value is a comma-separated list of numbers, which may start with '-'.
_NUMBER_LIST_OPTIONS = ("--pose", "--background")


def _is_number_list(text: str) -> bool:
    try:
        [float(v) for v in text.split(",")]
    except ValueError:
        return False
    return True


def _attach_negative_values(argv: list[str]) -> list[str]:
    """`--pose -0.35,0,1.2,0` -> `--pose=-0.35,0,1.2,0`: argparse would take a value that
    starts with '-' (and is not a plain negative number) for an option and fail."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--":
            out.extend(argv[i:])
            break
        if (arg in _NUMBER_LIST_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-")
                and _is_number_list(argv[i + 1])):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _floats(text: str, count: int, what: str) -> list[float]:
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise _ArgumentError(f"{what} must be {count} comma-separated numbers, got {text!r}")
    return values


def default_pose(scene) -> tuple[np.ndarray, float]:
    """Position and yaw (rad) of a view into the scene: from the seen start region (else a
    point 15% in from the low corner of the bounds, at mid-height) towards the bounds' middle."""
    lo, hi = np.asarray(scene.bounds, dtype=np.float64)
    centre = 0.5 * (lo + hi)
    region = scene.start_regions.get("seen") if scene.start_regions else None
    if region is not None:
        position = 0.5 * (np.asarray(region[0], np.float64) + np.asarray(region[1], np.float64))
    else:
        position = lo + 0.15 * (hi - lo)
        position[2] = centre[2]
    delta = centre - position
    yaw = math.atan2(delta[1], delta[0]) if np.hypot(delta[0], delta[1]) > 1e-6 else 0.0
    return position, yaw


def _load_scene(args):
    if args.scene is not None:
        from singer.sim.ply import read_scene

        path = Path(args.scene)
        if not path.is_file():
            raise _ArgumentError(f"scene file {path} does not exist")
        return read_scene(path)
    from singer.sim.room import build_room

    if args.seed < 0:
        raise _ArgumentError(f"--seed {args.seed}: expected a non-negative integer (numpy seeds are)")
    return build_room(args.seed)


def main(argv: list[str]) -> int:
    try:
        args = build_parser().parse_args(_attach_negative_values(list(argv)))
    except _ArgumentError as error:
        print(f"singer render: error: {error}", file=sys.stderr)
        return 2
    except SystemExit as done:  # --help
        return int(done.code or 0)
    try:
        return _run(args)
    except (_ArgumentError, ValueError, OSError) as error:
        print(f"singer render: error: {error}", file=sys.stderr)
        return int(getattr(error, "exit_code", 2))


def _run(args) -> int:
    import cv2

    from singer.sim import frames
    from singer.sim.camera import Camera
    from singer.sim.render import SplatRenderer

    out = Path(args.out)
    if out.suffix.lower() != ".png":
        raise _ArgumentError(f"--out must name a .png file, got {args.out!r}")
    if args.repeat < 1:
        raise _ArgumentError(f"--repeat must be at least 1, got {args.repeat}")
    background = _floats(args.background, 3, "--background")
    camera = Camera.scaled(args.width, args.height)
    scene = _load_scene(args)
    if args.pose is not None:
        x, y, z, yaw_deg = _floats(args.pose, 4, "--pose")
        position, yaw = np.array([x, y, z]), math.radians(yaw_deg)
    else:
        position, yaw = default_pose(scene)
    renderer = SplatRenderer(scene, camera, backend=args.backend, background=background, threads=args.threads)
    state = frames.hover_state(position, yaw)

    t0 = time.perf_counter()
    frame = renderer.render_state(state)  # the first call compiles or loads the JIT kernels
    first_ms = (time.perf_counter() - t0) * 1e3
    times = []
    reuse = renderer.new_frame() if args.backend == "cpu" else None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        renderer.render_state(state, out=reuse)
        times.append((time.perf_counter() - t0) * 1e3)

    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), cv2.cvtColor(frame.rgb_uint8(), cv2.COLOR_RGB2BGR)):
        raise _ArgumentError(f"could not write {out}")
    print(f"scene {scene.name}: {scene.num_gaussians} Gaussians, {len(scene.label_names)} labels")
    print(f"pose x={position[0]:.2f} y={position[1]:.2f} z={position[2]:.2f} yaw={math.degrees(yaw):.1f} deg; "
          f"{camera.width}x{camera.height}, backend {args.backend}; covered {100 * float((frame.alpha > 0.5).mean()):.1f}% of pixels")
    print(f"median {float(np.median(times)):.2f} ms per frame over {len(times)} frames "
          f"(first frame, with JIT warm-up, {first_ms:.1f} ms, excluded)")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
