"""Frustum culling and batched rendering give the same bits as the plain one-frame render;
the gsplat intrinsics sample the same rays as the cpu kernels."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.render import (FrameBatch, SplatRenderer, build_cull_index, camera_poses,
                               gsplat_intrinsics)
from singer.sim.room import START_REGIONS, build_room
from singer.sim.scene import Scene

OUTPUTS = ("rgb", "depth", "label_weights", "alpha")
LOOK_X = frames.BODY_FROM_CAMERA.copy()  # camera looking along world +x


def posed(pos, yaw, pitch=0.0, roll=0.0) -> np.ndarray:
    """A drone state at `pos` facing `yaw`, then pitched (nose down > 0) and rolled."""
    state = frames.hover_state(pos, yaw)
    q = frames.quat_mul(state[frames.QUAT], [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    state[frames.QUAT] = frames.quat_mul(q, [math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0])
    return state


# Room poses (walls x = 0 and 8, y = 0 and 6, floor 0, ceiling 3): open views, walls and
# corners up close, ceiling and floor, objects within centimetres, odd attitudes, outside.
ROOM_POSES = {
    "open view": posed([3.5, 2.5, 1.2], 0.0),
    "wall at 30 cm": posed([7.6, 3.0, 1.2], 0.0),
    "wall at the near plane": posed([7.85, 3.0, 1.5], 0.0),  # camera 0.1 m ahead: wall at 5 cm
    "wall at 1 mm": posed([7.899, 3.0, 1.5], 0.0),
    "corner high": posed([7.5, 5.5, 2.6], math.pi / 4),
    "corner low": posed([0.4, 0.4, 0.4], -3 * math.pi / 4),
    "ceiling": posed([4.0, 3.0, 1.0], 0.3, pitch=-1.4),
    "ceiling at 15 cm": posed([4.0, 3.0, 2.75], 0.0, pitch=-math.pi / 2),
    "floor": posed([4.0, 3.0, 1.5], 1.0, pitch=1.5),
    "pillar": posed([5.9, 3.75, 1.2], math.pi / 2),
    "leafblower": posed([6.9, 0.55, 0.9], math.pi / 2),
    "boxes rolled": posed([1.05, 4.6, 0.8], math.pi / 2, roll=0.4),
    "ladder": posed([4.0, 1.6, 1.0], -math.pi / 2),
    "tilted": posed([3.5, 2.5, 1.2], 2.0, pitch=0.2, roll=-0.3),
    "on its side": posed([4.0, 3.0, 1.5], 0.0, roll=math.pi / 2),
    "outside looking in": posed([-2.0, 3.0, 1.5], 0.0),
}


@pytest.fixture(scope="module")
def room() -> Scene:
    return build_room(0)


def assert_same_frame(a, b, what=""):
    for name in OUTPUTS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape, (what, name)
        assert np.array_equal(x, y), f"{what}: {name} differs by up to {np.abs(x - y).max()}"


def project_every_gaussian(renderer: SplatRenderer, cam_pos, r_wc):
    """(records, depth, rects, tile counts, tile entries) of the plain projection of every
    Gaussian, unculled, in index order (serial kernel)."""
    k = renderer._kernels
    cam = renderer.camera
    n = renderer.means.shape[0]
    ids = np.arange(n, dtype=np.int32)
    records = np.zeros((max(n, 1), k.RECORD_WIDTH), np.float32)
    depth = np.zeros(max(n, 1), np.float32)
    rects = np.zeros((max(n, 1), 4), np.int32)
    counts = np.zeros(max(n, 1), np.int32)
    entries = k.project_gaussians_serial(ids, n, 1, renderer.means, renderer.cov3d, renderer.opacity,
                                         renderer.power_min, renderer.colors, renderer.sh, renderer.sh_degree,
                                         renderer.labels, np.ascontiguousarray(r_wc.T), cam_pos,
                                         renderer._intrinsics, cam.width, cam.height, renderer.near, cam.far,
                                         renderer._tiles_x, renderer._tiles_y, records, depth, rects, counts)
    return records, depth, rects, counts, entries


def unculled_visible(renderer: SplatRenderer, cam_pos, r_wc) -> np.ndarray:
    """Indices of the Gaussians the plain projection keeps (tile count > 0)."""
    counts = project_every_gaussian(renderer, cam_pos, r_wc)[3]
    return np.flatnonzero(counts[:renderer.means.shape[0]] > 0)


def cull_candidates(renderer: SplatRenderer, cam_pos, r_wc) -> np.ndarray:
    k = renderer._kernels
    cam = renderer.camera
    ci = renderer.cull_index
    n = max(renderer.means.shape[0], 1)
    bitmap = np.zeros(-(-n // 64), np.uint64)
    cands = np.full(n, -1, np.int32)
    count = k.cull_frame(np.ascontiguousarray(r_wc.T), cam_pos, renderer._intrinsics, cam.width,
                         cam.height, renderer.near, cam.far, renderer._tiles_x, renderer._tiles_y,
                         ci.start, ci.members, ci.centre, ci.half, ci.scale, bitmap, cands)
    assert not bitmap.any()  # left clean for the next frame
    return cands[:count]


def check_cull_conservative(renderer, cam_pos, r_wc) -> tuple[int, int]:
    visible = unculled_visible(renderer, cam_pos, r_wc)
    cands = cull_candidates(renderer, cam_pos, r_wc)
    assert np.all(np.diff(cands) > 0), "candidates must be ascending (the unculled order)"
    missing = np.setdiff1d(visible, cands)
    assert missing.size == 0, f"culling dropped visible Gaussians {missing[:10]}"
    return visible.size, cands.size


@pytest.mark.parametrize("size", [(64, 36), (160, 90)])
def test_culled_room_frames_equal_unculled(room, size):
    renderer = SplatRenderer(room, Camera.scaled(*size), threads=1)
    fractions = {}
    for what, state in ROOM_POSES.items():
        plain = renderer.render_state(state, cull=False)
        stats_plain = (renderer.last_visible, renderer.last_tile_entries, renderer.last_projected)
        culled = renderer.render_state(state, cull=True)
        assert_same_frame(culled, plain, what)
        assert (renderer.last_visible, renderer.last_tile_entries) == stats_plain[:2], what
        assert stats_plain[2] == room.num_gaussians
        fractions[what] = renderer.last_projected / room.num_gaussians
        cam_pos, r_wc = frames.camera_pose(state)
        n_visible, n_cand = check_cull_conservative(renderer, cam_pos, r_wc)
        assert n_visible == renderer.last_visible and n_cand == renderer.last_projected
    # Culling does cull: a view inside the room projects a minority, a wall up close very little.
    inside = [f for what, f in fractions.items() if what != "outside looking in"]
    assert np.mean(inside) < 0.35, fractions
    assert fractions["wall at 30 cm"] < 0.05 and fractions["wall at the near plane"] < 0.05, fractions
    assert fractions["open view"] < 0.5


def test_culling_in_the_parallel_one_frame_path(room):
    renderer = SplatRenderer(room, Camera.scaled(64, 36))  # threads=None: parallel kernels
    for what in ("open view", "corner low", "ceiling", "boxes rolled"):
        state = ROOM_POSES[what]
        plain = renderer.render_state(state, cull=False)
        culled = renderer.render_state(state)  # cull=True is the default
        assert_same_frame(culled, plain, what)
        assert renderer.last_projected < room.num_gaussians


def random_scene(seed: int, n: int, sh_degree: int = 0) -> Scene:
    """Random means/scales/rotations/opacities around a camera at the origin looking along +x:
    many Gaussians near the frustum's sides, behind the camera and around the near plane,
    scales from 1 mm to 5 m (so some cover the whole view from outside it), faint ones."""
    rng = np.random.default_rng(seed)
    k = n // 4
    # A quarter anywhere in a box around the camera, a quarter near the near plane.
    a = rng.uniform([-3.0, -4.0, -3.0], [8.0, 4.0, 3.0], (k, 3))
    b = np.stack([rng.uniform(-0.3, 0.4, k), rng.uniform(-0.5, 0.5, k), rng.uniform(-0.3, 0.3, k)], 1)
    # Half on rays just outside / inside the image border, at all depths.
    m = n - 2 * k
    depth = np.exp(rng.uniform(math.log(0.02), math.log(30.0), m))
    half_x, half_y = math.atan(0.75), math.atan(0.5)
    azimuth = rng.choice([-1.0, 1.0], m) * half_x * rng.uniform(0.8, 1.6, m)
    elevation = rng.choice([-1.0, 1.0], m) * half_y * rng.uniform(0.8, 1.6, m)
    swap = rng.random(m) < 0.5  # some near the side edges, some near top/bottom
    azimuth[swap] = rng.uniform(-half_x, half_x, swap.sum())
    c = np.stack([depth, -depth * np.tan(azimuth), depth * np.tan(elevation)], 1)
    means = np.concatenate([a, b, c])
    log_scales = rng.uniform(math.log(1e-3), math.log(0.3), (n, 3))
    huge = rng.random(n) < 0.05
    log_scales[huge] = rng.uniform(math.log(0.5), math.log(5.0), (huge.sum(), 3))
    thin = rng.random(n) < 0.3
    log_scales[thin, rng.integers(0, 3, thin.sum())] = math.log(1e-3)
    kk = (sh_degree + 1) ** 2
    sh = np.zeros((n, kk, 3))
    sh[:, 0] = rng.normal(0.0, 1.2, (n, 3))
    sh[:, 1:] = rng.normal(0.0, 0.3, (n, kk - 1, 3))
    logits = rng.normal(0.5, 2.5, n)
    logits[rng.random(n) < 0.05] = -8.0  # below 1/255 opacity: never drawn
    return Scene(means=means.astype(np.float32), log_scales=log_scales.astype(np.float32),
                 quats=rng.normal(size=(n, 4)).astype(np.float32),
                 opacity_logits=logits.astype(np.float32), sh=sh.astype(np.float32),
                 labels=rng.integers(0, 5, n).astype(np.int32),
                 label_names=[f"thing {i}" for i in range(5)],
                 bounds=np.array([[-1.0, -4.0, -3.0], [7.0, 4.0, 3.0]]), targets=[])


def random_rotation(rng) -> np.ndarray:
    q = rng.normal(size=4)
    return frames.quat_to_rot(q / np.linalg.norm(q))


@pytest.mark.parametrize("seed,sh_degree,near", [(0, 0, None), (1, 3, None), (2, 0, 0.2)])
def test_culled_random_scene_frames_equal_unculled(seed, sh_degree, near):
    scene = random_scene(seed, 3000, sh_degree)
    renderer = SplatRenderer(scene, Camera.scaled(64, 40), threads=1, near=near)
    rng = np.random.default_rng(100 + seed)
    poses = [(np.zeros(3), LOOK_X)]  # the view the scene was built around
    poses += [(rng.uniform([-3.0, -4.0, -3.0], [8.0, 4.0, 3.0]), random_rotation(rng)) for _ in range(12)]
    poses += [(np.array([-30.0, 0.0, 0.0]), LOOK_X)]  # far outside, everything in view
    culled_fraction = []
    for i, (cam_pos, r_wc) in enumerate(poses):
        plain = renderer.render(cam_pos, r_wc, cull=False)
        stats = (renderer.last_visible, renderer.last_tile_entries)
        culled = renderer.render(cam_pos, r_wc, cull=True)
        assert_same_frame(culled, plain, f"pose {i}")
        assert (renderer.last_visible, renderer.last_tile_entries) == stats
        check_cull_conservative(renderer, cam_pos, r_wc)
        culled_fraction.append(renderer.last_projected / scene.num_gaussians)
    assert plain.alpha.max() > 0.5  # the views do see things
    assert min(culled_fraction) < 0.7  # and some are culled


def test_cull_is_conservative_at_the_frustum_border():
    """Thousands of borderline Gaussians: just outside each side of the image, with the
    screen radius about their distance to the border, and at the near plane."""
    rng = np.random.default_rng(7)
    cam = Camera.scaled(48, 32)
    n = 6000
    z = np.exp(rng.uniform(math.log(0.03), math.log(20.0), n))
    # Pixel position up to ~3 tiles outside the (tile-rounded) image on a random side.
    u = rng.uniform(-40.0, 48 + 40.0, n)
    v = rng.uniform(-40.0, 32 + 40.0, n)
    means_cam = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], 1)
    means = means_cam @ LOOK_X.T
    sigma = np.exp(rng.uniform(math.log(1e-3), math.log(2.0), n)) * z / 10
    scene = Scene(means=means.astype(np.float32),
                  log_scales=np.log(np.stack([sigma, sigma * rng.uniform(0.01, 1.0, n),
                                              sigma * rng.uniform(0.01, 1.0, n)], 1)).astype(np.float32),
                  quats=rng.normal(size=(n, 4)).astype(np.float32),
                  opacity_logits=rng.normal(0.0, 3.0, n).astype(np.float32),
                  sh=rng.normal(0.0, 1.0, (n, 1, 3)).astype(np.float32),
                  labels=np.zeros(n, np.int32), label_names=["thing"],
                  bounds=np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), targets=[])
    renderer = SplatRenderer(scene, cam, threads=1)
    poses = [(np.zeros(3), LOOK_X), (np.array([0.01, -0.005, 0.002]), LOOK_X),
             (np.array([-0.02, 0.0, 0.0]), LOOK_X)]
    for cam_pos, r_wc in poses:
        n_visible, n_cand = check_cull_conservative(renderer, cam_pos, r_wc)
        assert 0 < n_visible <= n_cand < n
        assert_same_frame(renderer.render(cam_pos, r_wc), renderer.render(cam_pos, r_wc, cull=False))
    # Blocks of one Gaussian: the padded per-Gaussian bound itself, with no box slack (this
    # scene needs ~2.97 tz of the 3.36 tz depth padding the bound proves).
    renderer._cull_index = build_cull_index(renderer.means, scene.log_scales, renderer.power_min < 0.0,
                                            max_block=1)
    assert renderer.cull_index.num_blocks == np.count_nonzero(renderer.power_min < 0.0)
    for cam_pos, r_wc in poses:
        n_visible, n_cand = check_cull_conservative(renderer, cam_pos, r_wc)
        assert n_cand < 1.6 * n_visible  # and it is tight
        assert_same_frame(renderer.render(cam_pos, r_wc), renderer.render(cam_pos, r_wc, cull=False))


def test_cull_index_covers_every_drawable_gaussian_once(room):
    renderer = SplatRenderer(room, Camera.scaled(64, 36), threads=1)
    ci = renderer.cull_index
    drawable = np.flatnonzero(renderer.power_min < 0.0)
    assert np.array_equal(np.sort(ci.members), drawable)
    assert ci.start[0] == 0 and ci.start[-1] == ci.members.size and np.all(np.diff(ci.start) > 0)
    block = np.repeat(np.arange(ci.num_blocks), np.diff(ci.start))
    means = renderer.means[ci.members]
    assert np.all(np.abs(means - ci.centre[block]) <= ci.half[block])
    assert np.all(np.exp(room.log_scales[ci.members].astype(np.float64).max(1)) <= ci.scale[block])
    assert 200 < ci.num_blocks < 5000 and ci.half.max() < 1.0  # a fine grid over the room
    # Faint Gaussians (below 1/255 opacity everywhere) are left out; an empty input is fine.
    keep = np.zeros(10, bool)
    empty = build_cull_index(np.zeros((10, 3)), np.zeros((10, 3)), keep)
    assert empty.num_blocks == 0 and empty.members.size == 0


def room_states(n: int, seed: int = 0) -> np.ndarray:
    """Hover states in the room's start regions at 1-1.4 m, random yaw, a few tilted."""
    rng = np.random.default_rng(seed)
    states = []
    for i in range(n):
        lo, hi = START_REGIONS["seen" if i % 2 else "unseen"]
        pos = rng.uniform(lo, hi)
        pos[2] = rng.uniform(1.0, 1.4)
        states.append(posed(pos, rng.uniform(-math.pi, math.pi), pitch=rng.normal(0, 0.1),
                            roll=rng.normal(0, 0.1)))
    return np.stack(states)


def test_camera_poses_match_camera_pose():
    states = np.concatenate([room_states(9), np.stack(list(ROOM_POSES.values()))])
    cam_pos, r_wc = camera_poses(states)
    for i, state in enumerate(states):
        p, r = frames.camera_pose(state)
        assert np.array_equal(cam_pos[i], p) and np.array_equal(r_wc[i], r)
    with pytest.raises(ValueError, match="states"):
        camera_poses(np.zeros((3, 7)))


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_frames_equal_single_renders(room, threads):
    if threads > numba.config.NUMBA_NUM_THREADS:
        pytest.skip("needs 2 numba threads")
    states = np.concatenate([room_states(5), np.stack(list(ROOM_POSES.values())[:6])])  # B = 11
    cam = Camera.scaled(64, 36)
    batcher = SplatRenderer(room, cam, threads=threads)
    serial = SplatRenderer(room, cam, threads=1)
    parallel = SplatRenderer(room, cam)  # parallel one-frame kernels
    before = numba.get_num_threads()
    batch = batcher.render_states(states)
    assert numba.get_num_threads() == before  # the thread count is restored
    assert isinstance(batch, FrameBatch) and len(batch) == len(states)
    assert batch.rgb.shape == (len(states), 36, 64, 3) and batch.label_weights.shape[-1] == len(room.label_names)
    for i, state in enumerate(states):
        one = serial.render_state(state)
        assert_same_frame(batch[i], one, f"frame {i} vs threads=1")
        assert tuple(batch.stats[i]) == (serial.last_projected, serial.last_visible, serial.last_tile_entries)
        assert_same_frame(batch[i], parallel.render_state(state), f"frame {i} vs parallel")
    # Unculled batches are the same frames too; `out` is reused in place.
    out = batcher.new_batch(len(states))
    again = batcher.render_states(states, out=out, cull=False)
    assert again is out and np.all(out.projected == room.num_gaussians)
    for i in range(len(states)):
        assert_same_frame(out[i], batch[i], f"frame {i} unculled")
    # Frames are views into the batch arrays.
    frame = batch[3]
    assert np.shares_memory(frame.rgb, batch.rgb) and frame.rgb_uint8().shape == (36, 64, 3)
    assert [f.height for f in batch.frames()] == [36] * len(states)


def test_batch_of_large_splats_grows_its_tile_lists():
    scene = random_scene(3, 400, sh_degree=3)  # view-dependent colour in the batch kernel too
    scene.log_scales[:] = np.log(np.random.default_rng(0).uniform(0.3, 1.0, (400, 3))).astype(np.float32)
    cam = Camera.scaled(64, 40)
    renderer = SplatRenderer(scene, cam, threads=2 if numba.config.NUMBA_NUM_THREADS >= 2 else 1)
    rng = np.random.default_rng(1)
    cam_pos = np.concatenate([np.zeros((1, 3)), rng.uniform(-1.0, 1.0, (4, 3))])
    r_wc = np.stack([LOOK_X] + [random_rotation(rng) for _ in range(4)])
    capacity = renderer._tile_capacity
    batch = renderer.render_poses(cam_pos, r_wc)
    assert batch.tile_entries.max() > capacity  # temporaries were needed ...
    assert renderer._tile_capacity >= batch.tile_entries.max()  # ... and the lists grew
    single = SplatRenderer(scene, cam, threads=1)
    for i in range(5):
        assert_same_frame(batch[i], single.render(cam_pos[i], r_wc[i]), f"frame {i}")
    assert_same_frame(renderer.render_poses(cam_pos, r_wc)[4], batch[4], "again, grown")


def test_batch_edge_cases(room):
    renderer = SplatRenderer(room, Camera.scaled(32, 18), threads=1)
    empty = renderer.render_states(np.zeros((0, 10)))
    assert len(empty) == 0 and empty.rgb.shape == (0, 18, 32, 3)
    one = renderer.render_states(room_states(1))
    assert_same_frame(one[0], renderer.render_state(room_states(1)[0]))
    with pytest.raises(ValueError, match="states"):
        renderer.render_states(np.zeros(10))
    with pytest.raises(ValueError, match="output batch"):
        renderer.render_states(room_states(2), out=renderer.new_batch(3))
    bad = room_states(2)
    bad[1, frames.QUAT] = [1.0, 1.0, 0.0, 0.0]  # not unit: r_wc is not a rotation
    with pytest.raises(ValueError, match="orthonormal"):
        renderer.render_states(bad)
    assert renderer.render_batch == renderer.render_states


def test_gsplat_intrinsics_put_cpu_pixel_centres_at_half_integers():
    rng = np.random.default_rng(0)
    for width, height in [(64, 36), (160, 90), (640, 360), (50, 31)]:
        cam = Camera.scaled(width, height)
        k = gsplat_intrinsics(cam)
        assert k.shape == (3, 3) and k[2, 2] == 1.0 and k[0, 0] == cam.fx and k[1, 1] == cam.fy
        # Points that the cpu projection maps exactly to integer pixels (u, v) ...
        u = rng.integers(0, width, 50).astype(np.float64)
        v = rng.integers(0, height, 50).astype(np.float64)
        z = rng.uniform(0.1, 20.0, 50)
        points = np.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], 1)
        uv, _ = cam.project(points)
        np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-9)
        # ... land on gsplat's pixel centres (u + 0.5, v + 0.5) under the K passed to gsplat.
        h = points @ k.T
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], np.stack([u + 0.5, v + 0.5], 1), atol=1e-9)


@pytest.mark.parametrize("threads", [1, 2])
def test_batch_without_labels_gives_the_same_pixels(room, threads):
    if threads > numba.config.NUMBA_NUM_THREADS:
        pytest.skip("needs 2 numba threads")
    states = np.concatenate([room_states(4), np.stack(list(ROOM_POSES.values())[:4])])
    renderer = SplatRenderer(room, Camera.scaled(64, 36), threads=threads)
    full = renderer.render_states(states)
    bare = renderer.render_states(states, labels=False)
    assert bare.label_weights.shape == (len(states), 36, 64, 0)
    assert full.label_weights.sum() > 0  # the room's labels are really composited when asked for
    for name in ("rgb", "depth", "alpha", "stats"):
        assert np.array_equal(getattr(bare, name), getattr(full, name)), name
    # A labelled `out` does not fit a label-free call, and the other way round.
    with pytest.raises(ValueError, match="output batch"):
        renderer.render_states(states, out=renderer.new_batch(len(states)), labels=False)
    with pytest.raises(ValueError, match="output batch"):
        renderer.render_states(states, out=renderer.new_batch(len(states), labels=False))
