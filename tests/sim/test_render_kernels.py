"""The compositor gives the bits of two references, on the room and on random scenes: the kernel
without its shortcut for splats inside a tile's columns (the per-row span test on every row),
and the one-pass compositor it was before its rows' alphas and blends were split
(`one_pass_compositor`)."""

from __future__ import annotations

import math
import types

import numpy as np
import pytest
from numba import njit

from singer.sim import _render_kernels as kernels
from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.render import SplatRenderer
from singer.sim.room import build_room
from tests.sim.test_render import make_scene
from tests.sim.one_pass_compositor import one_pass_composite
from tests.sim.test_render_cull_batch import ROOM_POSES, posed, project_every_gaussian


def _compiled_without_shortcut():
    """`composite_tiles_serial` compiled with SKIP_SPAN_TEST_INSIDE = False: numba freezes a
    function's globals at compile time, so the copies get their own namespace."""
    namespace = dict(vars(kernels), SKIP_SPAN_TEST_INSIDE=False)

    def rebuilt(func, **options):
        py = func.py_func
        clone = types.FunctionType(py.__code__, namespace, py.__name__ + "_every_row", py.__defaults__, py.__closure__)
        return njit(fastmath=kernels.FASTMATH, **options)(clone)

    # The helpers are inlined or called by name: each copy must see the others' copies.
    namespace["_row_alpha"] = rebuilt(kernels._row_alpha, inline="always")
    namespace["_blend_row"] = rebuilt(kernels._blend_row, inline="always")
    namespace["_composite_tile"] = rebuilt(kernels._composite_tile)
    return rebuilt(kernels.composite_tiles_serial)


@pytest.fixture(scope="module")
def every_row():
    return _compiled_without_shortcut()


@pytest.fixture(scope="module", params=["every_row", "one_pass"])
def reference(request):
    """Each reference the kernel must match bit for bit."""
    return request.getfixturevalue("every_row") if request.param == "every_row" else one_pass_composite


def _composite_both(renderer: SplatRenderer, state: np.ndarray, reference, labels: bool):
    """(the kernel, the reference): rgb, depth, alpha, label weights of one frame,
    from the same projected and binned splats."""
    k = kernels
    cam = renderer.camera
    n = renderer.means.shape[0]
    records, depth, rects, counts, entries = project_every_gaussian(renderer, *frames.camera_pose(state))
    num_tiles = renderer._tiles_x * renderer._tiles_y
    tile_offsets = np.zeros(num_tiles + 1, np.int64)
    tile_ids = np.zeros(max(entries, 1), np.int32)
    k.bin_gaussians(counts, rects, depth.view(np.uint32), n, renderer._tiles_x, np.zeros(max(n, 1), np.int64),
                    np.zeros(max(n, 1), np.int64), np.zeros(2048, np.int64), tile_offsets,
                    np.zeros(num_tiles, np.int64), tile_ids)
    n_labels = len(renderer.scene.label_names) if labels else 0
    outputs = []
    for composite in (k.composite_tiles_serial, reference):
        out = (np.zeros((cam.height, cam.width, 3), np.float32), np.zeros((cam.height, cam.width), np.float32),
               np.zeros((cam.height, cam.width), np.float32),
               np.zeros((cam.height, cam.width, n_labels), np.float32))
        scratch = np.zeros((1, k.TILE, k.ACC_LABELS + n_labels, k.TILE), np.float32)
        composite(records, tile_offsets, tile_ids, renderer._tile_order, renderer._tiles_x, renderer.background,
                  out[0], out[1], out[2], out[3], scratch, np.zeros((1, k.TILE), np.float32),
                  np.zeros((1, max(n_labels, 1)), np.bool_))
        outputs.append(out)
    return outputs


def _assert_same_bits(pair, what):
    for name, a, b in zip(("rgb", "depth", "alpha", "label_weights"), *pair):
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32)), f"{what}: {name} differs"


@pytest.mark.parametrize("size", [(64, 36), (160, 90)])
def test_kernel_keeps_the_references_bits_on_the_room(reference, size):
    renderer = SplatRenderer(build_room(0), Camera.scaled(*size), threads=1)
    rng = np.random.default_rng(7)
    states = list(ROOM_POSES.values())
    for _ in range(12):  # flight-like hovers in the room's free middle
        states.append(posed(rng.uniform([1.0, 1.0, 0.6], [7.0, 5.0, 2.2]), rng.uniform(-math.pi, math.pi),
                            pitch=rng.uniform(-0.3, 0.3), roll=rng.uniform(-0.3, 0.3)))
    for i, state in enumerate(states):
        _assert_same_bits(_composite_both(renderer, state, reference, labels=i % 2 == 0), f"room pose {i}")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_keeps_the_references_bits_on_random_scenes(reference, seed):
    # Random scenes put splats of every size and tilt at every offset to the tile grid.
    scene = make_scene(seed, 3000, sh_degree=seed % 3)
    renderer = SplatRenderer(scene, Camera.scaled(64, 36), threads=1)
    rng = np.random.default_rng(seed)
    for i in range(6):
        yaw, pitch = rng.uniform(-0.4, 0.4, size=2)
        _assert_same_bits(_composite_both(renderer, posed([0.0, 0.0, 0.0], yaw, pitch=pitch), reference,
                                          labels=i % 2 == 1), f"seed {seed} view {i}")


def _margin_splats(seed: int, count: int = 48) -> tuple[np.ndarray, int]:
    """Records of `count` splats inside one 16x16 tile, each with a top or bottom row inside
    the margin of its y extent: a row the span test drops (its peak exponent is under the
    reach) but that the shortcut blends. Returns (records, how many rows the test drops)."""
    k = kernels
    rng = np.random.default_rng(seed)
    records = np.zeros((count, k.RECORD_WIDTH), np.float32)
    dropped = 0
    for i in range(count):
        while True:
            a, c = rng.uniform(0.3, 3.0, size=2)
            b = rng.uniform(-0.9, 0.9) * math.sqrt(a * c)
            opacity = float(np.float32(rng.choice([rng.uniform(1.02 / 255, 0.05), rng.uniform(0.05, 0.99)])))
            power_min = np.float32(math.log(1.0 / (255.0 * opacity)))
            reach = -2.0 * float(power_min)
            ex = math.sqrt(reach * a) * 1.0001 + 1e-3
            ey = math.sqrt(reach * c) * 1.0001 + 1e-3
            # A row at distance d from the centre peaks at -d^2 / (2 c): under the test's reach
            # (power_min - 1e-3) from `low` on, yet inside the y extent `ey` the kernel iterates.
            low = math.sqrt(c * (reach + 2e-3)) * 1.00001
            if ex < 7.0 and ey < 7.0 and low < ey * 0.99999:
                break
        row = int(rng.integers(1, 15))
        d = 0.5 * (low + ey * 0.99999)
        py = row + d if rng.random() < 0.5 else row - d
        px = rng.uniform(ex, 15.0 - ex)
        det = a * c - b * b
        records[i, [k.R_PX, k.R_PY, k.R_CA, k.R_CB, k.R_CC, k.R_OPACITY]] = px, py, c / det, -b / det, a / det, opacity
        records[i, [k.R_R, k.R_G, k.R_B]] = rng.uniform(0.0, 1.0, size=3)
        records[i, [k.R_DEPTH, k.R_LABEL, k.R_EX, k.R_EY, k.R_POWER_MIN]] = (
            rng.uniform(0.5, 5.0), i % 2, ex, ey, power_min)
        # The span test as the kernel computes it, in float32, on that row.
        r = records[i]
        half_a, half_c = np.float32(-0.5) * r[k.R_CA], np.float32(-0.5) * r[k.R_CC]
        dy = np.float32(row) - r[k.R_PY]
        row_b, row_power = -r[k.R_CB] * dy, half_c * dy * dy
        test_reach = r[k.R_POWER_MIN] - np.float32(1e-3)
        dropped += int(row_b * row_b - np.float32(4.0) * half_a * (row_power - test_reach) < 0.0)
    return records, dropped


@pytest.mark.parametrize("seed", [0, 1])
def test_rows_the_span_test_drops_change_nothing(reference, seed):
    k = kernels
    records, dropped = _margin_splats(seed)
    assert dropped >= len(records) // 2  # the rows the shortcut blends and the test would drop
    order = np.random.default_rng(seed).permutation(len(records)).astype(np.int32)
    tile_offsets = np.array([0, len(records)], np.int64)
    results = []
    for composite in (k.composite_tiles_serial, reference):
        out = (np.zeros((16, 16, 3), np.float32), np.zeros((16, 16), np.float32), np.zeros((16, 16), np.float32),
               np.zeros((16, 16, 2), np.float32))
        composite(records, tile_offsets, order, np.zeros(1, np.int64), 1, np.array([0.2, 0.3, 0.4], np.float32),
                  *out, np.zeros((1, k.TILE, k.ACC_LABELS + 2, k.TILE), np.float32), np.zeros((1, k.TILE), np.float32),
                  np.zeros((1, 2), np.bool_))
        results.append(out)
    assert results[0][2].max() > 0.0  # the splats were drawn
    _assert_same_bits(results, f"margin splats, seed {seed}")


def _round_splats(centres, sigma: float, opacity: float, depth0: float) -> np.ndarray:
    """Records of isotropic splats (std `sigma` px) at `centres` inside one 16x16 tile, in depth order."""
    k = kernels
    records = np.zeros((len(centres), k.RECORD_WIDTH), np.float32)
    power_min = np.float32(math.log(1.0 / (255.0 * opacity)))
    extent = math.sqrt(-2.0 * float(power_min) * sigma * sigma) * 1.0001 + 1e-3
    for i, (px, py) in enumerate(centres):
        records[i, [k.R_PX, k.R_PY, k.R_CA, k.R_CB, k.R_CC, k.R_OPACITY]] = px, py, 1 / sigma**2, 0.0, 1 / sigma**2, opacity
        records[i, [k.R_R, k.R_G, k.R_B]] = 0.2 + 0.03 * (i % 20), 0.5, 0.9 - 0.02 * (i % 30)
        records[i, [k.R_DEPTH, k.R_LABEL, k.R_EX, k.R_EY, k.R_POWER_MIN]] = depth0 + 0.01 * i, i % 2, extent, extent, power_min
    return records


def test_splats_reaching_only_finished_pixels_change_nothing(reference):
    # Twenty near-opaque layers finish the left of the tile (its right stays open, so the tile
    # goes on); small splats behind them reach only finished pixels, rows the kernel skips.
    k = kernels
    walls = _round_splats([(3.5, 7.5)] * 20, sigma=6.0, opacity=0.99, depth0=1.0)
    rng = np.random.default_rng(3)
    small = _round_splats(list(zip(rng.uniform(2.0, 5.0, 24), rng.uniform(1.0, 14.0, 24))), sigma=0.5,
                          opacity=0.9, depth0=3.0)
    results = []
    for records, composite in ((walls, k.composite_tiles_serial), (np.concatenate([walls, small]), k.composite_tiles_serial),
                               (np.concatenate([walls, small]), reference)):
        out = (np.zeros((16, 16, 3), np.float32), np.zeros((16, 16), np.float32), np.zeros((16, 16), np.float32),
               np.zeros((16, 16, 2), np.float32))
        composite(records, np.array([0, len(records)], np.int64), np.arange(len(records), dtype=np.int32),
                  np.zeros(1, np.int64), 1, np.array([0.2, 0.3, 0.4], np.float32), *out,
                  np.zeros((1, k.TILE, k.ACC_LABELS + 2, k.TILE), np.float32), np.zeros((1, k.TILE), np.float32),
                  np.zeros((1, 2), np.bool_))
        results.append(out)
    covered = results[0][2]
    # A pixel finishes with its transmittance under 1e-2 (the blend that would take it under
    # 1e-4 is not applied), so coverage tells done from open only roughly; that the small
    # splats, at opacity 0.9, change no bit at all shows that every pixel they reach was done.
    assert (covered[:, :6] > 0.99).all() and (covered[:, 15] < 0.99).all()
    _assert_same_bits(results[:2], "the small splats changed a finished pixel")
    _assert_same_bits(results[1:], "kernel against the reference")
