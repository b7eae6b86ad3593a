"""The exporter: what the manifest says, the TorchScript fallback, and what it refuses."""

import json

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from singer.deploy import Pilot, load_manifest
from singer.deploy.manifest import sha256_file
from singer.perception.features import PERCENTILE
from singer.perception.segmenter import build_segmenter
from singer.perception.text import save_embeddings
from singer.policy.export import ExportError, PolicyGraph, _policy_inputs, export_graph, export_pilot
from singer.policy.history import HISTORY_DIM, HISTORY_FRAMES, HOVER_COMMAND
from singer.policy.svnet import COMMAND_STATE_INDEX, VISION_STATE_INDEX, SVNet, SVNetConfig
from singer.sim import frames

W, H = 40, 24


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _models(policy_class=SVNet, **config):
    torch.manual_seed(0)
    return policy_class(SVNetConfig(image_size=(W, H), **config)).eval(), build_segmenter().eval()


def _embeddings(path):
    vectors = np.random.default_rng(0).normal(size=(2, 384))
    save_embeddings(path, ["green clock", "wall"], (vectors / np.linalg.norm(vectors, axis=1, keepdims=True)).astype(np.float32))
    return path


class BranchyNet(SVNet):
    """A data-dependent `if` (always taken): torch.export refuses it, a TorchScript trace keeps it."""

    def command_features(self, *args, **kwargs):
        features = super().command_features(*args, **kwargs)
        if bool(features.abs().sum() >= 0):
            return features
        return -features


class BatchSizeNet(SVNet):
    """A branch on the batch size: torch.export cannot keep the batch axis free, and a trace
    keeps the example's branch only, which the probes of other sizes catch."""

    def command_features(self, *args, **kwargs):
        features = super().command_features(*args, **kwargs)
        if features.shape[0] > 2:
            return -features
        return features


def test_manifest_names_what_the_graphs_take_and_training_used(tmp_path):
    policy, segmenter = _models(centroid=False, arrival=True)
    folder = tmp_path / "pilot"
    manifest = export_pilot(folder, policy, segmenter, _embeddings(tmp_path / "e.npz"), source={"stage": "x@y"})
    assert manifest == load_manifest(folder)
    assert sorted(manifest["files"]) == ["colormap.npy", "policy.onnx", "segmenter.onnx", "step.onnx",
                                         "text_embeddings.npz"]
    for name, entry in manifest["files"].items():
        assert entry["sha256"] == sha256_file(folder / name)
    assert sha256_file(folder / "text_embeddings.npz") == sha256_file(tmp_path / "e.npz")  # shipped byte for byte
    seg, pol, step = manifest["perception"]["segmenter"], manifest["policy"], manifest["step"]
    for part in (seg, pol, step):
        assert part["exporter"] == "dynamo" and part["exporter_notes"] == [] and part["probe_max_abs_difference"] < 1e-5
        graph = onnx.load(str(folder / part["file"]))
        assert {o.domain or "ai.onnx": o.version for o in graph.opset_import}["ai.onnx"] >= 18
        assert all(i["shape"][0] == "batch" for i in part["inputs"] + part["outputs"])
    assert [i["name"] for i in pol["inputs"]] == ["image", "vision_state", "command_state", "history"]  # no centroid
    assert [o["name"] for o in pol["outputs"]] == ["command", "arrival_logit"]
    assert seg["inputs"][0]["shape"] == ["batch", 3, H, W] and seg["outputs"][0]["shape"] == ["batch", H, W]
    assert [i["name"] for i in step["inputs"]] == ["rgb", "query_embedding", "vision_state", "command_state", "history"]
    assert step["inputs"][0] == {"name": "rgb", "shape": ["batch", H, W, 3], "dtype": "uint8"}
    assert [o["name"] for o in step["outputs"]] == ["command", "heatmap", "centroid", "arrival_logit"]
    assert manifest["centroid"]["percentile"] == PERCENTILE and manifest["centroid"]["policy_inputs"] == []
    assert manifest["history"]["frames"] == HISTORY_FRAMES and manifest["history"]["dim"] == HISTORY_DIM
    assert manifest["history"]["start_fill"]["command"] == HOVER_COMMAND.tolist()
    assert manifest["state"]["vision_state_index"] == list(VISION_STATE_INDEX)
    assert manifest["state"]["command_state_index"] == list(COMMAND_STATE_INDEX)
    assert manifest["control"]["rate_hz"] == frames.CONTROL_HZ and manifest["control"]["rate_bound_rad_s"] == frames.RATE_BOUND
    assert manifest["camera"]["width"] == W and manifest["camera"]["height"] == H
    assert manifest["perception"]["text"]["encoder_exported"] is False and manifest["perception"]["text"]["encoder"]
    assert manifest["source"] == {"stage": "x@y"}
    assert json.loads((folder / "manifest.json").read_text()) == manifest

    # a dynamic batch: any size runs, each row as alone
    session = ort.InferenceSession(str(folder / "policy.onnx"), providers=["CPUExecutionProvider"])
    args = _policy_inputs(policy, 7, torch.Generator().manual_seed(1))
    feeds = {i["name"]: a.numpy() for i, a in zip(pol["inputs"], args)}
    command, logit = session.run(None, feeds)
    assert command.shape == (7, 4) and logit.shape == (7,)
    alone = session.run(None, {k: v[2:3] for k, v in feeds.items()})
    np.testing.assert_allclose(alone[0], command[2:3], atol=1e-6)
    with torch.no_grad():
        np.testing.assert_allclose(logit, policy.forward_with_arrival(*args)[1].numpy(), atol=1e-5)

    pilot = Pilot.from_dir(folder)
    assert pilot._step_graph is not None
    state = frames.hover_state([1.0, 1.0, 1.0])
    pilot.reset(state)
    pilot.act(np.zeros((H, W, 3), np.uint8), state, "green clock")
    assert 0.0 < pilot.last_arrival < 1.0
    # the fused graph's arrival is the two graphs' (an RGB frame with structure, a random history)
    rgb = np.random.default_rng(3).integers(0, 256, (2, H, W, 3), dtype=np.uint8)
    states, history = np.stack([state, state]), np.random.default_rng(4).normal(size=(2, 75)).astype(np.float32)
    fused = pilot.step(rgb, states, "green clock", history)
    heat = pilot.heatmaps(rgb, "green clock")
    raw, logit = pilot.forward(pilot.policy_image(rgb, heat), states, history)
    np.testing.assert_allclose(fused["raw"], raw, atol=1e-5)
    np.testing.assert_allclose(fused["arrival"], 1.0 / (1.0 + np.exp(-logit.astype(np.float64))), atol=1e-6)


def test_a_module_dynamo_cannot_export_falls_back_to_torchscript(tmp_path):
    policy, _ = _models(BranchyNet)
    gen = torch.Generator().manual_seed(0)
    probes = [_policy_inputs(policy, b, gen) for b in (2, 1, 3)]
    names = ["image", "vision_state", "command_state", "history", "centroid"]
    record = export_graph(PolicyGraph(policy), probes[0], probes[1:], names, ["command"], tmp_path / "p.onnx", "policy")
    assert record["exporter"] == "torchscript"
    assert len(record["exporter_notes"]) == 1 and record["exporter_notes"][0].startswith("dynamo exporter failed")
    assert record["probe_max_abs_difference"] < 1e-5


def test_an_untraceable_policy_is_refused_and_leaves_no_folder(tmp_path):
    policy, segmenter = _models(BatchSizeNet)
    folder = tmp_path / "pilot"
    with pytest.raises(ExportError, match="cannot export the policy: dynamo exporter failed.*torchscript exporter "
                                          "failed: ExportError: the graph does not reproduce torch"):
        export_pilot(folder, policy, segmenter, _embeddings(tmp_path / "e.npz"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["e.npz"]


def test_bad_destinations_and_inputs(tmp_path):
    policy, segmenter = _models()
    embeddings = _embeddings(tmp_path / "e.npz")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ExportError, match="exists and is not an empty folder"):
        export_pilot(tmp_path / "full", policy, segmenter, embeddings)
    with pytest.raises(ExportError, match="no embedding for the queries \\['red chair'\\]"):
        export_pilot(tmp_path / "new", policy, segmenter, embeddings, queries=["red chair"])
    with pytest.raises(ExportError, match="must be an SVNet"):
        export_pilot(tmp_path / "new", segmenter, segmenter, embeddings)
    assert not (tmp_path / "new").exists()


def test_an_rgb_policys_step_graph_feeds_it_the_frame(tmp_path):
    policy, segmenter = _models(image_kind="rgb", centroid=True)
    # The TorchScript exporter alone: what is checked is the graph's image, not the exporter (0.3 s a graph, not 5-8)
    export_pilot(tmp_path / "pilot", policy, segmenter, _embeddings(tmp_path / "e.npz"), exporters=("torchscript",))
    pilot = Pilot.from_dir(tmp_path / "pilot")
    assert pilot.image_kind == "rgb" and pilot._step_graph is not None
    rgb = np.random.default_rng(5).integers(0, 256, (3, H, W, 3), dtype=np.uint8)
    states = np.stack([frames.hover_state([1.0, 0.5 * k, 1.0]) for k in range(3)])
    history = np.random.default_rng(6).normal(size=(3, 75)).astype(np.float32)
    fused = pilot.step(rgb, states, "green clock", history)
    heat = pilot.heatmaps(rgb, "green clock")
    raw, _ = pilot.forward(rgb, states, history, pilot.centroid_features(heat)[:, :3])
    np.testing.assert_allclose(fused["raw"], raw, atol=1e-5)


def test_a_step_graph_no_exporter_makes_leaves_the_two_graphs(tmp_path, monkeypatch):
    from singer.policy import export

    def untraceable(self, *args):
        raise RuntimeError("no graph for this")

    monkeypatch.setattr(export.StepGraph, "forward", untraceable)
    policy, segmenter = _models(centroid=True)
    manifest = export_pilot(tmp_path / "pilot", policy, segmenter, _embeddings(tmp_path / "e.npz"),
                            exporters=("torchscript",))
    assert manifest["step"]["file"] is None and "no graph for this" in manifest["step"]["reason"]
    assert "step.onnx" not in manifest["files"] and not (tmp_path / "pilot" / "step.onnx").exists()
    pilot = Pilot.from_dir(tmp_path / "pilot")
    assert pilot._step_graph is None
    state = frames.hover_state([1.0, 1.0, 1.0])
    pilot.reset(state)
    assert pilot.act(np.zeros((H, W, 3), np.uint8), state, "green clock").shape == (4,)
