"""Pilot against the torch code paths a flight runs, on frames rendered in the embedded room."""

import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from deploy_helpers import HEIGHT, QUERIES, WIDTH
from singer.deploy import Pilot, PilotError, PilotIntegrityError, UnknownQueryError
from singer.perception.colormap import to_uint8, turbo
from singer.perception.features import centroid_features_batch
from singer.perception.segmenter import segment
from singer.perception.text import load_embeddings
from singer.policy.runtime import PolicyRuntime
from singer.policy.svnet import command_state_from, images_to_tensor, vision_state_from
from singer.sim import frames


def _poses(n, seed=0):
    """n states along a random walk through the embedded room (z-up, level-ish, turning)."""
    from singer.sim.gym import default_world

    scene, _ = default_world()
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(scene.bounds[0]), np.asarray(scene.bounds[1])
    p = rng.uniform(lo, hi)
    yaw = rng.uniform(-np.pi, np.pi)
    states = []
    for _ in range(n):
        p = np.clip(p + rng.normal(0, 0.08, 3), lo, hi)
        yaw += rng.normal(0, 0.15)
        s = frames.hover_state(p, yaw)
        s[3:6] = rng.normal(0, 0.5, 3)
        tilt = frames.quat_normalize(np.array([1.0, *rng.normal(0, 0.05, 2), 0.0]))
        s[6:10] = frames.quat_mul(s[6:10], tilt)
        states.append(s)
    return np.asarray(states)


def _render(states):
    from singer.sim.camera import Camera
    from singer.sim.gym import default_world
    from singer.sim.render import SplatRenderer

    scene, _ = default_world()
    batch = SplatRenderer(scene, Camera.scaled(WIDTH, HEIGHT), threads=1).render_states(states, labels=False)
    return np.clip(np.rint(batch.rgb * 255.0), 0, 255).astype(np.uint8)  # as the rollout's frames


@pytest.fixture(scope="module")
def frames_along_a_walk():
    states = _poses(300)
    return states, _render(states)


def test_pilot_flies_as_the_torch_runtime_on_rendered_frames(random_pilot, frames_along_a_walk):
    folder, policy, segmenter, embeddings = random_pilot
    states, rgb = frames_along_a_walk
    texts, vectors = load_embeddings(embeddings)
    pilot = Pilot.from_dir(folder)
    query = QUERIES[0]
    embed = vectors[texts.index(query)]

    heat_torch = segment(segmenter, rgb, embed)            # LearnedBackend's call
    heat_onnx = pilot.heatmaps(rgb, query)
    heat_diff = float(np.abs(heat_torch - heat_onnx).max())
    level_diff = int(np.abs(to_uint8(heat_torch).astype(int) - to_uint8(heat_onnx).astype(int)).max())
    feats_torch = centroid_features_batch(heat_torch)
    feats_diff = np.abs(feats_torch - pilot.centroid_features(heat_onnx)).max(axis=1)
    # M = {H > P75} is a step function of the map: where rounding swaps the two pixels at the
    # percentile's rank, the centroid moves by what one pixel at the threshold weighs. Elsewhere
    # the features follow the maps' rounding.
    flat_t, flat_o = heat_torch.reshape(len(rgb), -1), heat_onnx.reshape(len(rgb), -1).astype(np.float64)
    swapped = ((flat_t > np.percentile(flat_t.astype(np.float64), 75, axis=1, keepdims=True))
               != (flat_o > np.percentile(flat_o, 75, axis=1, keepdims=True))).sum(axis=1)

    runtime = PolicyRuntime(policy)
    ts = np.arange(len(states)) * 0.05
    runtime.reset(states[0], 0.0)
    pilot.reset(states[0], 0.0)
    command_diff = 0.0
    for k in range(len(states)):
        ct = runtime.act(turbo(heat_torch[k]), states[k], feats_torch[k, :3], ts[k])
        co = pilot.act(rgb[k], states[k], query, ts[k])
        command_diff = max(command_diff, float(np.abs(ct - co).max()))
    print(f"\nrandom weights, {len(states)} frames: heatmap {heat_diff:.3g}, levels {level_diff}, centroid "
          f"{feats_diff[swapped == 0].max():.3g} ({int((swapped > 0).sum())} frames with a swap at P75: "
          f"{feats_diff.max():.3g}), command {command_diff:.3g}")
    assert heat_diff < 1e-5 and level_diff <= 1
    assert feats_diff[swapped == 0].max() < 1e-5
    assert swapped.max() <= 2 and (swapped > 0).mean() < 0.05
    assert command_diff < 1e-3  # closed loop, the swaps included (trained weights: tests/deploy/test_cli.py)
    assert np.ptp(heat_onnx) > 0.05  # the maps vary: the comparison is not of constants


def test_the_query_conditions_the_exported_segmenter(random_pilot, frames_along_a_walk):
    pilot = Pilot.from_dir(random_pilot[0])
    _, rgb = frames_along_a_walk
    a, b = pilot.heatmaps(rgb[:8], QUERIES[0]), pilot.heatmaps(rgb[:8], QUERIES[1])
    assert float(np.abs(a - b).max()) > 1e-3
    mixed = pilot.heatmaps(rgb[:8], [QUERIES[0]] * 4 + [QUERIES[1]] * 4)
    np.testing.assert_allclose(mixed, np.concatenate([a[:4], b[4:]]), atol=1e-6)


def test_policy_graph_alone_equals_torch_on_the_same_inputs(random_pilot, frames_along_a_walk):
    folder, policy, _, _ = random_pilot
    states, rgb = frames_along_a_walk
    pilot = Pilot.from_dir(folder)
    rng = np.random.default_rng(1)
    history = rng.normal(0, 1, (len(states), 75)).astype(np.float32)
    centroid = rng.uniform(-1, 1, (len(states), 3)).astype(np.float32)
    raw, arrival = pilot.forward(rgb, states, history, centroid)
    assert arrival is None
    with torch.no_grad():
        ref = policy(images_to_tensor(rgb), torch.as_tensor(vision_state_from(states), dtype=torch.float32),
                     torch.as_tensor(command_state_from(states), dtype=torch.float32), torch.from_numpy(history),
                     torch.from_numpy(centroid)).numpy()
    assert raw.shape == ref.shape == (len(states), 4)
    assert float(np.abs(raw - ref).max()) < 1e-5


def test_commands_are_clipped_and_the_history_advances(random_pilot, frames_along_a_walk):
    pilot = Pilot.from_dir(random_pilot[0])
    states, rgb = frames_along_a_walk
    with pytest.raises(RuntimeError, match="reset"):
        pilot.act(rgb[0], states[0], QUERIES[0])
    pilot.reset(states[0], 2.0)
    with pytest.raises(PilotError, match="reset time"):
        pilot.act(rgb[0], states[0], QUERIES[0], t=2.05)
    first = pilot.act(rgb[0], states[0], QUERIES[0])  # t None: the reset time
    assert first.shape == (4,) and first.dtype == np.float64
    commands = [first]
    for k in range(1, 5):
        c = pilot.act(rgb[k], states[k], QUERIES[1])   # t None: one control period later; the query may change
        assert 0.0 <= c[0] <= 1.0 and np.all(np.abs(c[1:]) <= frames.RATE_BOUND)
        commands.append(c)
    history = pilot.history_features().reshape(5, 15)
    np.testing.assert_allclose(history[:, 0], 0.05, rtol=1e-6)
    # each frame holds the command flown into it: the pilot's own, clipped
    np.testing.assert_array_equal(history[1:, 11:], np.asarray(commands[:4], np.float32))
    pilot.set_executed_command([0.9, 1.0, -1.0, 0.5])
    pilot.act(rgb[5], states[5], QUERIES[1])
    np.testing.assert_allclose(pilot.history_features()[-4:], [0.9, 1.0, -1.0, 0.5], rtol=1e-6)
    assert pilot.last_heatmap.shape == (HEIGHT, WIDTH) and pilot.last_centroid.shape == (4,)
    np.testing.assert_array_equal(pilot.clamp([1.5, -7.0, 7.0, 0.3]), [1.0, -5.0, 5.0, 0.3])


def test_bad_input_names_the_problem(random_pilot, frames_along_a_walk):
    pilot = Pilot.from_dir(random_pilot[0])
    states, rgb = frames_along_a_walk
    pilot.reset(states[0])
    with pytest.raises(UnknownQueryError, match="red chair.*green clock"):
        pilot.act(rgb[0], states[0], "red chair")
    with pytest.raises(PilotError, match=f"uint8 \\(B, {HEIGHT}, {WIDTH}, 3\\)"):
        pilot.act(np.zeros((HEIGHT + 1, WIDTH, 3), np.uint8), states[0], QUERIES[0])
    with pytest.raises(PilotError, match="uint8"):
        pilot.act(rgb[0].astype(np.float32), states[0], QUERIES[0])
    with pytest.raises(PilotError, match="NaN"):
        pilot.act(rgb[0], np.full(10, np.nan), QUERIES[0])
    assert pilot.query_embedding("red clock").shape == (384,)  # a shipped label's text works too


def test_a_changed_file_is_refused(random_pilot, tmp_path):
    folder = tmp_path / "pilot"
    shutil.copytree(random_pilot[0], folder)
    Pilot.from_dir(folder)
    data = bytearray((folder / "policy.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit of one weight
    (folder / "policy.onnx").write_bytes(bytes(data))
    with pytest.raises(PilotIntegrityError, match="policy.onnx does not match the manifest"):
        Pilot.from_dir(folder)
    shutil.copyfile(random_pilot[0] / "policy.onnx", folder / "policy.onnx")
    (folder / "colormap.npy").unlink()
    with pytest.raises(PilotIntegrityError, match="colormap.npy is missing"):
        Pilot.from_dir(folder)
    shutil.copyfile(random_pilot[0] / "colormap.npy", folder / "colormap.npy")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["format"] = "singer.pilot/0"
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(PilotError, match="format 'singer.pilot/0'"):
        Pilot.from_dir(folder)
    with pytest.raises(PilotError, match="no manifest.json"):
        Pilot.from_dir(tmp_path)


def test_the_fused_step_graph_computes_the_two_graphs_step(random_pilot, frames_along_a_walk):
    """step.onnx against the two graphs with numpy between them, on the same frames, states,
    histories and queries: the same heatmaps and features, the command to float32 rounding."""
    folder, _, _, _ = random_pilot
    states, rgb = frames_along_a_walk
    pilot = Pilot.from_dir(folder)
    assert pilot.manifest["step"]["file"] == "step.onnx" and "step.onnx" in pilot.manifest["files"]
    assert pilot._step_graph is not None
    history = np.random.default_rng(2).normal(0, 1, (len(states), 75)).astype(np.float32)
    queries = [QUERIES[k % len(QUERIES)] for k in range(len(states))]
    fused = pilot.step(rgb, states, queries, history)
    heat = pilot.heatmaps(rgb, queries)
    feats = pilot.centroid_features(heat)
    raw, _ = pilot.forward(pilot.policy_image(rgb, heat), states, history, feats[:, :3])
    assert float(np.abs(fused["heatmap"] - heat).max()) < 1e-6
    assert float(np.abs(fused["centroid"] - feats).max()) < 1e-6
    assert float(np.abs(fused["raw"] - raw).max()) < 1e-5
    assert np.ptp(feats[:, 0]) > 0.05  # the centroids move: the comparison is not of constants


def _features_graph(tmp_path, width, height, percentile=75.0):
    """The step graph's centroid features alone, exported and loaded in onnxruntime."""
    import onnxruntime as ort

    from deploy_helpers import random_models
    from singer.policy.export import StepGraph, turbo_table

    policy, segmenter = random_models(0)
    graph = StepGraph(policy, segmenter, turbo_table(), percentile)
    graph.width, graph.height = width, height
    n = width * height
    virtual = (n - 1) * percentile / 100.0
    below = min(int(np.floor(virtual)), n - 1)
    graph.gamma, graph.top_k, graph.has_next = virtual - below, n - below, below + 1 < n
    graph.xs = torch.from_numpy(np.tile(np.arange(width) + 0.5, height))
    graph.ys = torch.from_numpy(np.repeat(np.arange(height) + 0.5, width))

    class Features(torch.nn.Module):
        def forward(self, heatmap):
            return graph.centroid_features(heatmap)

    path = tmp_path / "features.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notes
        torch.onnx.export(Features(), (torch.rand(2, height, width),), str(path), dynamo=False, opset_version=18,
                          input_names=["heatmap"], output_names=["centroid"],
                          dynamic_axes={"heatmap": {0: "batch"}, "centroid": {0: "batch"}})
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return lambda maps: session.run(None, {"heatmap": maps.astype(np.float32)})[0]


def test_the_step_graphs_features_are_numpys_on_degenerate_maps(tmp_path):
    """The cases the features' rules single out, through onnxruntime against
    singer.perception.features: a blob, a plateau at the maximum over more than a quarter (the
    >= rule), a flat map, an all-zero map, a single bright pixel, random maps."""
    h, w = 36, 64
    rng = np.random.default_rng(0)
    blob = np.zeros((h, w)); blob[5:12, 40:50] = 0.9
    plateau = np.full((h, w), 0.2); plateau[:, : w // 2] = 1.0
    flat = np.full((h, w), 0.5)
    single = np.zeros((h, w)); single[30, 3] = 0.7
    maps = np.stack([blob, plateau, flat, np.zeros((h, w)), single, *rng.uniform(0, 1, (4, h, w)),
                     *(rng.uniform(0, 1, (3, h, w)) ** 6)]).astype(np.float32)
    graph = _features_graph(tmp_path, w, h)
    got, ref = graph(maps), centroid_features_batch(maps)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
    assert ref[1, 2] > 0.25 and ref[1, 0] < 0  # the plateau's mask (the >= rule): the left half
    assert (ref[2:4] == 0).all() and ref[0, 2] > 0 and ref[4, 3] > 0  # flat and zero maps: all four 0
    # Another size: the percentile's rank and interpolation weight are taken from the size.
    small = rng.uniform(0, 1, (3, 5, 7)).astype(np.float32)
    np.testing.assert_allclose(_features_graph(tmp_path, 7, 5)(small), centroid_features_batch(small), atol=1e-6)
