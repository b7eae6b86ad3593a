"""The fast splat renderer against a slow per-pixel reference written out plainly here."""

from __future__ import annotations

import math

import numpy as np
import pytest

from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.render import Frame, RenderBackendError, SplatRenderer
from singer.sim.scene import SH_C0, Scene, Target

# Camera at the origin looking along world +x (x right = world -y, y down = world -z).
LOOK_X = frames.BODY_FROM_CAMERA.copy()
ORIGIN = np.zeros(3)


def make_scene(seed: int, n: int, sh_degree: int = 0, scale_range=(0.02, 0.3),
               labels: int = 4) -> Scene:
    rng = np.random.default_rng(seed)
    means = np.stack([rng.uniform(0.5, 6.0, n), rng.uniform(-3.0, 3.0, n),
                      rng.uniform(-2.0, 2.0, n)], axis=1)
    # A few Gaussians behind the camera and inside the near plane exercise culling.
    means[: n // 20, 0] *= -1.0
    means[n // 20: n // 10, 0] = rng.uniform(0.0, 0.04, n // 10 - n // 20)
    k = (sh_degree + 1) ** 2
    sh = np.zeros((n, k, 3))
    sh[:, 0] = rng.normal(0.0, 1.2, (n, 3))
    if k > 1:
        sh[:, 1:] = rng.normal(0.0, 0.3, (n, k - 1, 3))
    return Scene(
        means=means.astype(np.float32),
        log_scales=np.log(rng.uniform(*scale_range, (n, 3))).astype(np.float32),
        quats=rng.normal(size=(n, 4)).astype(np.float32),
        opacity_logits=rng.normal(0.5, 2.0, n).astype(np.float32),
        sh=sh.astype(np.float32),
        labels=rng.integers(0, labels, n).astype(np.int32),
        label_names=[f"thing {i}" for i in range(labels)],
        bounds=np.array([[-1.0, -4.0, -3.0], [7.0, 4.0, 3.0]]),
        targets=[],
    )


def sh_colour(coeffs: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Real SH expansion (3DGS basis and sign convention), + 0.5, clipped at 0."""
    x, y, z = direction
    basis = [SH_C0]
    if len(coeffs) >= 4:
        c1 = 0.4886025119029199
        basis += [-c1 * y, c1 * z, -c1 * x]
    if len(coeffs) >= 9:
        basis += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                  0.31539156525252005 * (2 * z * z - x * x - y * y),
                  -1.0925484305920792 * x * z, 0.5462742152960396 * (x * x - y * y)]
    if len(coeffs) >= 16:
        basis += [-0.5900435899266435 * y * (3 * x * x - y * y),
                  2.890611442640554 * x * y * z,
                  -0.4570457994644658 * y * (4 * z * z - x * x - y * y),
                  0.3731763325901154 * z * (2 * z * z - 3 * x * x - 3 * y * y),
                  -0.4570457994644658 * x * (4 * z * z - x * x - y * y),
                  1.445305721320277 * z * (x * x - y * y),
                  -0.5900435899266435 * x * (x * x - 3 * y * y)]
    return np.maximum(np.asarray(basis) @ coeffs.astype(np.float64) + 0.5, 0.0)


def reference_render(scene: Scene, cam: Camera, cam_pos, r_wc, background=(0.0, 0.0, 0.0),
                     near=None):
    """Per pixel: every Gaussian nearest first, the 3DGS formulas, in float64."""
    near = cam.near if near is None else near
    r_cw = r_wc.T
    tiles_x, tiles_y = math.ceil(cam.width / 16), math.ceil(cam.height / 16)
    lim_x, lim_y = 1.3 * cam.width / (2 * cam.fx), 1.3 * cam.height / (2 * cam.fy)
    splats = []
    for i in range(scene.num_gaussians):
        t = r_cw @ (scene.means[i].astype(np.float64) - cam_pos)
        if t[2] <= near or t[2] > cam.far:
            continue
        q = scene.quats[i].astype(np.float64)
        rot = frames.quat_to_rot(q / np.linalg.norm(q))
        sigma = rot @ np.diag(np.exp(2.0 * scene.log_scales[i].astype(np.float64))) @ rot.T
        xz = np.clip(t[0] / t[2], -lim_x, lim_x)
        yz = np.clip(t[1] / t[2], -lim_y, lim_y)
        jac = np.array([[cam.fx / t[2], 0.0, -cam.fx * xz / t[2]],
                        [0.0, cam.fy / t[2], -cam.fy * yz / t[2]]])
        cov = jac @ r_cw @ sigma @ r_cw.T @ jac.T + 0.3 * np.eye(2)
        det = np.linalg.det(cov)
        if det <= 0:
            continue
        mid = 0.5 * (cov[0, 0] + cov[1, 1])
        radius = math.ceil(3.0 * math.sqrt(mid + math.sqrt(max(0.1, mid * mid - det))))
        u = cam.fx * t[0] / t[2] + cam.cx
        v = cam.fy * t[1] / t[2] + cam.cy
        rect = (min(tiles_x, max(0, int((u - radius) / 16))), min(tiles_y, max(0, int((v - radius) / 16))),
                min(tiles_x, max(0, int((u + radius + 15) / 16))), min(tiles_y, max(0, int((v + radius + 15) / 16))))
        if (rect[2] - rect[0]) * (rect[3] - rect[1]) <= 0:
            continue
        direction = scene.means[i] - cam_pos
        colour = sh_colour(scene.sh[i], direction / np.linalg.norm(direction))
        opacity = 1.0 / (1.0 + math.exp(-float(scene.opacity_logits[i])))
        splats.append((t[2], i, u, v, np.linalg.inv(cov), rect, colour, opacity, int(scene.labels[i])))
    splats.sort(key=lambda s: (s[0], s[1]))

    h, w, n_labels = cam.height, cam.width, len(scene.label_names)
    rgb = np.zeros((h, w, 3))
    depth = np.zeros((h, w))
    alpha = np.zeros((h, w))
    label_weights = np.zeros((h, w, n_labels))
    for y in range(h):
        for x in range(w):
            tx, ty = x // 16, y // 16
            trans = 1.0
            colour_sum = np.zeros(3)
            depth_sum = 0.0
            for z, _, u, v, conic, rect, colour, opacity, label in splats:
                if not (rect[0] <= tx < rect[2] and rect[1] <= ty < rect[3]):
                    continue
                d = np.array([u - x, v - y])
                power = -0.5 * d @ conic @ d
                if power > 0:
                    continue
                a = min(0.99, opacity * math.exp(power))
                if a < 1.0 / 255.0:
                    continue
                if trans * (1.0 - a) < 1e-4:
                    break
                colour_sum += a * trans * colour
                depth_sum += a * trans * z
                label_weights[y, x, label] += a * trans
                trans *= 1.0 - a
            rgb[y, x] = np.clip(colour_sum + np.asarray(background) * trans, 0.0, 1.0)
            alpha[y, x] = 1.0 - trans
            depth[y, x] = depth_sum / (1.0 - trans) if trans < 1.0 else 0.0
    return rgb, depth, alpha, label_weights


def assert_matches_reference(frame: Frame, ref, tol=1e-3):
    rgb, depth, alpha, label_weights = ref
    assert np.abs(frame.rgb - rgb).max() < tol
    assert np.abs(frame.alpha - alpha).max() < tol
    assert np.abs(frame.label_weights - label_weights).max() < tol
    # Depth is normalized by alpha, so compare the composited (unnormalized) depth.
    assert np.abs(frame.depth * frame.alpha - depth * alpha).max() < tol * max(1.0, depth.max())
    assert np.array_equal(frame.depth == 0, alpha == 0)


@pytest.fixture(scope="module")
def small_camera():
    return Camera.scaled(48, 32)


@pytest.mark.parametrize("seed,n", [(0, 300), (1, 500)])
def test_matches_reference_on_random_scenes(small_camera, seed, n):
    scene = make_scene(seed, n)
    renderer = SplatRenderer(scene, small_camera)
    frame = renderer.render(ORIGIN, LOOK_X)
    ref = reference_render(scene, small_camera, ORIGIN, LOOK_X)
    assert ref[2].max() > 0.9  # the scene really covers the view
    assert_matches_reference(frame, ref)
    assert frame.rgb.dtype == np.float32 and frame.label_weights.shape == (32, 48, 4)


def test_matches_reference_with_sh_bands_background_and_tilted_pose(small_camera):
    scene = make_scene(2, 300, sh_degree=3)
    yaw, pitch = 0.3, -0.2
    state = frames.hover_state([0.2, -0.3, 0.1], yaw)
    state[frames.QUAT] = frames.quat_mul(state[frames.QUAT], [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    cam_pos, r_wc = frames.camera_pose(state)
    background = (0.2, 0.5, 0.9)
    renderer = SplatRenderer(scene, small_camera, background=background)
    frame = renderer.render_state(state)
    assert_matches_reference(frame, reference_render(scene, small_camera, cam_pos, r_wc, background))
    # Higher bands change the colour: the DC-only render of the same scene differs.
    dc_only = make_scene(2, 300, sh_degree=0)
    dc_only.sh = scene.sh[:, :1].copy()
    other = SplatRenderer(dc_only, small_camera, background=background).render(cam_pos, r_wc)
    assert np.abs(other.rgb - frame.rgb).max() > 0.05


def test_large_splats_touching_many_tiles_and_reference_near_plane():
    cam = Camera.scaled(64, 40)
    scene = make_scene(3, 260, scale_range=(0.2, 0.8))
    renderer = SplatRenderer(scene, cam, near=0.2)
    frame = renderer.render(ORIGIN, LOOK_X)
    assert renderer.last_tile_entries > 4 * scene.num_gaussians  # scratch had to grow
    assert_matches_reference(frame, reference_render(scene, cam, ORIGIN, LOOK_X, near=0.2))


def test_label_weights_sum_to_alpha_and_outputs_are_consistent(small_camera):
    scene = make_scene(4, 400)
    frame = SplatRenderer(scene, small_camera).render(ORIGIN, LOOK_X)
    np.testing.assert_allclose(frame.label_weights.sum(axis=2), frame.alpha, atol=1e-5)
    assert frame.alpha.min() >= 0.0 and frame.alpha.max() <= 1.0
    assert frame.rgb.min() >= 0.0 and frame.rgb.max() <= 1.0
    hit = frame.alpha > 0
    assert np.all(frame.depth[hit] > small_camera.near) and np.all(frame.depth[~hit] == 0)
    u8 = frame.rgb_uint8()
    assert u8.dtype == np.uint8 and u8.shape == (32, 48, 3)
    assert np.array_equal(u8, np.rint(frame.rgb * 255).astype(np.uint8))


def single_gaussian_scene(positions, scale=0.15, colour=(1.0, 0.0, 0.0)) -> Scene:
    n = len(positions)
    dc = (np.asarray(colour) - 0.5) / SH_C0
    return Scene(
        means=np.asarray(positions, np.float32),
        log_scales=np.full((n, 3), math.log(scale), np.float32),
        quats=np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1)),
        opacity_logits=np.full(n, 4.0, np.float32),
        sh=np.tile(dc.astype(np.float32), (n, 1, 1)),
        labels=np.arange(n, dtype=np.int32),
        label_names=[f"blob {i}" for i in range(n)],
        bounds=np.array([[-5.0, -5.0, -5.0], [5.0, 5.0, 5.0]]),
        targets=[],
    )


def test_gaussians_behind_camera_or_inside_near_plane_are_culled(small_camera):
    # Big blobs behind the camera and 3 cm in front of it would cover the whole view.
    scene = single_gaussian_scene([[-1.0, 0.0, 0.0], [0.03, 0.0, 0.0]], scale=0.5)
    frame = SplatRenderer(scene, small_camera, background=(0.1, 0.2, 0.3)).render(ORIGIN, LOOK_X)
    assert frame.alpha.max() == 0.0 and frame.depth.max() == 0.0
    np.testing.assert_allclose(frame.rgb, np.broadcast_to([0.1, 0.2, 0.3], frame.rgb.shape), atol=1e-6)
    # Moved in front, the same blob is drawn.
    scene.means[0] = [1.0, 0.0, 0.0]
    assert SplatRenderer(scene, small_camera).render(ORIGIN, LOOK_X).alpha.max() > 0.9


def test_camera_looks_along_body_x_with_image_left_on_body_left():
    cam = Camera.scaled(64, 36)
    cam_height = 1.0
    state = frames.hover_state([0.0, 0.0, cam_height], yaw=0.0)
    ahead = [3.0, 0.0, cam_height]
    left = [3.0, 1.2, cam_height]
    above = [3.0, 0.0, cam_height + 0.8]
    frame = SplatRenderer(single_gaussian_scene([ahead, left, above]), cam).render_state(state)

    def peak(label):
        y, x = np.unravel_index(np.argmax(frame.label_weights[..., label]), frame.alpha.shape)
        assert frame.label_weights[y, x, label] > 0.5
        return x, y

    x, y = peak(0)
    assert abs(x - cam.cx) <= 1 and abs(y - cam.cy) <= 1
    x, y = peak(1)
    assert x < cam.width / 2 - 5 and abs(y - cam.cy) <= 1
    x, y = peak(2)
    assert y < cam.height / 2 - 5 and abs(x - cam.cx) <= 1
    # Depth at the centre is the distance along the optical axis (camera 0.1 m ahead of body).
    assert abs(frame.depth[round(cam.cy), round(cam.cx)] - 2.9) < 0.05
    # Yawed by 90 degrees the drone faces world +y: the "left" blob is now ahead-right... and
    # the one straight ahead (world +x) is out of view (to the right, behind the FOV edge).
    turned = SplatRenderer(single_gaussian_scene([ahead]), cam).render_state(
        frames.hover_state([0.0, 0.0, cam_height], yaw=math.pi / 2))
    assert turned.alpha.max() < 1e-3


def test_reused_output_threads_and_render_state_agree(small_camera):
    scene = make_scene(5, 300)
    state = frames.hover_state([0.0, 0.0, 0.0], yaw=0.1)
    cam_pos, r_wc = frames.camera_pose(state)
    renderer = SplatRenderer(scene, small_camera)
    first = renderer.render_state(state)
    out = renderer.new_frame()
    renderer.render(ORIGIN, LOOK_X, out=out)  # fill with another view first
    again = renderer.render(cam_pos, r_wc, out=out)
    assert again is out
    # threads=1 runs the serial (batch) build of the kernels; every build calls the same
    # per-Gaussian and per-tile functions, so the bits are the same too.
    single = SplatRenderer(scene, small_camera, threads=1)
    single_frame = single.render(cam_pos, r_wc)
    for name in ("rgb", "depth", "alpha", "label_weights"):
        assert np.array_equal(getattr(first, name), getattr(again, name))
        assert np.array_equal(getattr(single_frame, name), getattr(first, name))
    assert np.array_equal(single.render(cam_pos, r_wc).rgb, single_frame.rgb)


def test_empty_scene_renders_background(small_camera):
    scene = single_gaussian_scene(np.zeros((0, 3)))
    scene.label_names = ["nothing"]
    frame = SplatRenderer(scene, small_camera, background=(1.0, 1.0, 1.0)).render(ORIGIN, LOOK_X)
    assert np.all(frame.rgb == 1.0) and np.all(frame.alpha == 0.0)


def test_bad_arguments_raise_clear_errors(small_camera):
    scene = make_scene(6, 20)
    with pytest.raises(ValueError, match="unknown render backend"):
        SplatRenderer(scene, small_camera, backend="vulkan")
    with pytest.raises(ValueError, match="threads"):
        SplatRenderer(scene, small_camera, threads=0)
    with pytest.raises(ValueError, match="background"):
        SplatRenderer(scene, small_camera, background=(2.0, 0.0, 0.0))
    renderer = SplatRenderer(scene, small_camera)
    with pytest.raises(ValueError, match="orthonormal"):
        renderer.render(ORIGIN, 2.0 * LOOK_X)
    with pytest.raises(ValueError, match="state"):
        renderer.render_state(np.zeros(7))
    scene.labels[0] = 9
    with pytest.raises(ValueError, match="labels"):
        SplatRenderer(scene, small_camera)


def test_gsplat_backend_needs_cuda(small_camera):
    torch = pytest.importorskip("torch")
    try:
        import gsplat  # noqa: F401
        has_gsplat = True
    except ImportError:
        has_gsplat = False
    scene = make_scene(7, 200)
    if has_gsplat and torch.cuda.is_available():
        # Same outputs within tolerance as the cpu backend (run wherever a GPU is at hand).
        fast = SplatRenderer(scene, small_camera).render(ORIGIN, LOOK_X)
        gpu = SplatRenderer(scene, small_camera, backend="gsplat").render(ORIGIN, LOOK_X)
        assert np.abs(gpu.rgb - fast.rgb).max() < 2e-2
        assert np.abs(gpu.alpha - fast.alpha).max() < 2e-2
        assert np.abs(gpu.label_weights - fast.label_weights).max() < 2e-2
        return
    with pytest.raises(RenderBackendError, match="gsplat") as err:
        SplatRenderer(scene, small_camera, backend="gsplat")
    assert err.value.exit_code == 2 and isinstance(err.value, ValueError)


def test_cli_renders_a_ply_scene_and_the_room(tmp_path, capsys):
    cv2 = pytest.importorskip("cv2")
    from singer.sim.ply import write_scene
    from singer.sim.render_cli import main

    scene = make_scene(8, 300)
    scene.targets = [Target(query="thing 0", label_id=0, centroid=np.array([3.0, 0.0, 0.0]), r1=1.0, r2=0.4)]
    ply, _ = write_scene(scene, tmp_path / "scene.ply")
    out = tmp_path / "views" / "frame.png"
    assert main(["--scene", str(ply), "--pose", "0,0,0,0", "--width", "48", "--height", "32",
                 "--repeat", "2", "--background", "0,0,1", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "ms per frame over 2 frames" in printed and str(out) in printed
    image = cv2.imread(str(out))
    assert image.shape == (32, 48, 3)
    # PNG holds BGR: the blue background must land in channel 0 where nothing is drawn.
    expected = SplatRenderer(make_scene(8, 300), Camera.scaled(48, 32), background=(0, 0, 1)).render_state(
        frames.hover_state([0.0, 0.0, 0.0], 0.0)).rgb_uint8()
    assert np.abs(image[..., ::-1].astype(int) - expected).max() <= 1

    room_png = tmp_path / "room.png"
    assert main(["--width", "32", "--height", "18", "--repeat", "1", "--out", str(room_png)]) == 0
    assert cv2.imread(str(room_png)).std() > 5  # the room has visual structure


def test_cli_takes_negative_numbers_after_pose_and_background(tmp_path, capsys):
    # `--pose -0.35,...` used to be read as an unknown flag; it must mean the same as `--pose=-0.35,...`.
    cv2 = pytest.importorskip("cv2")
    from singer.sim.ply import write_scene
    from singer.sim.render_cli import main

    scene = make_scene(8, 300)
    scene.targets = [Target(query="thing 0", label_id=0, centroid=np.array([3.0, 0.0, 0.0]), r1=1.0, r2=0.4)]
    ply, _ = write_scene(scene, tmp_path / "scene.ply")
    out = tmp_path / "negative.png"
    assert main(["--scene", str(ply), "--pose", "-0.35,0,0.2,-10", "--width", "40", "--height", "24",
                 "--repeat", "1", "--background", "-0,0.5,1", "--out", str(out)]) == 0
    assert "pose x=-0.35 y=0.00 z=0.20 yaw=-10.0 deg" in capsys.readouterr().out
    image = cv2.imread(str(out))
    assert image.shape == (24, 40, 3)
    expected = SplatRenderer(make_scene(8, 300), Camera.scaled(40, 24), background=(0, 0.5, 1)).render_state(
        frames.hover_state([-0.35, 0.0, 0.2], math.radians(-10.0))).rgb_uint8()
    assert np.abs(image[..., ::-1].astype(int) - expected).max() <= 1
    assert image.std() > 5

    # A value that is not a number list is still an error, not silently taken as the pose.
    assert main(["--scene", str(ply), "--pose", "-1,2", "--out", str(tmp_path / "bad.png")]) == 2
    assert "--pose must be 4 comma-separated numbers" in capsys.readouterr().err
    assert main(["--scene", str(ply), "--pose", "--width", "40", "--out", str(tmp_path / "bad.png")]) == 2
    assert not (tmp_path / "bad.png").exists()


@pytest.mark.parametrize("argv", [
    ["--pose", "1,2", "--out", "x.png"],
    ["--out", "frame.jpg"],
    ["--width", "4", "--out", "x.png"],
    ["--repeat", "0", "--out", "x.png"],
    ["--scene", "does-not-exist.ply", "--out", "x.png"],
    ["--backend", "vulkan", "--out", "x.png"],
    ["--width", "wide", "--out", "x.png"],
    [],
])
def test_cli_bad_arguments_exit_2(argv, tmp_path, monkeypatch, capsys):
    from singer.sim.render_cli import main

    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "error" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
