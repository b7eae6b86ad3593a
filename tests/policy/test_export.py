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
    assert sorted(manifest["files"]) == ["colormap.npy", "policy.onnx", "segmenter.onnx", "text_embeddings.npz"]
    for name, entry in manifest["files"].items():
        assert entry["sha256"] == sha256_file(folder / name)
    assert sha256_file(folder / "text_embeddings.npz") == sha256_file(tmp_path / "e.npz")  # shipped byte for byte
    seg, pol = manifest["perception"]["segmenter"], manifest["policy"]
    for part in (seg, pol):
        assert part["exporter"] == "dynamo" and part["exporter_notes"] == [] and part["probe_max_abs_difference"] < 1e-5
        graph = onnx.load(str(folder / part["file"]))
        assert {o.domain or "ai.onnx": o.version for o in graph.opset_import}["ai.onnx"] >= 18
        assert all(i["shape"][0] == "batch" for i in part["inputs"] + part["outputs"])
    assert [i["name"] for i in pol["inputs"]] == ["image", "vision_state", "command_state", "history"]  # no centroid
    assert [o["name"] for o in pol["outputs"]] == ["command", "arrival_logit"]
    assert seg["inputs"][0]["shape"] == ["batch", 3, H, W] and seg["outputs"][0]["shape"] == ["batch", H, W]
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
    state = frames.hover_state([1.0, 1.0, 1.0])
    pilot.reset(state)
    pilot.act(np.zeros((H, W, 3), np.uint8), state, "green clock")
    assert 0.0 < pilot.last_arrival < 1.0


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
