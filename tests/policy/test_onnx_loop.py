"""ONNX Runtime in the closed loop: the exported graphs give torch's outputs up to rounding, and
a row's outputs do not depend on the batch it is computed in."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from singer.perception.segmenter import build_segmenter
from singer.policy.onnx_loop import OnnxPolicyNet, OnnxSegmenter, images_to_array
from singer.policy.runtime import TorchPolicyNet
from singer.policy.svnet import SVNet, SVNetConfig, images_to_tensor

WIDTH, HEIGHT = 32, 24


def _inputs(batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    state = rng.normal(size=(batch, 10))
    state[:, 6:10] /= np.linalg.norm(state[:, 6:10], axis=1, keepdims=True)
    from singer.policy.svnet import command_state_from, vision_state_from

    return (rng.integers(0, 256, (batch, HEIGHT, WIDTH, 3), dtype=np.uint8), vision_state_from(state),
            command_state_from(state), rng.normal(size=(batch, 75)).astype(np.float32),
            rng.uniform(-1, 1, (batch, 3)))


@pytest.fixture(scope="module", params=[False, True], ids=["plain", "arrival"])
def nets(request):
    torch.manual_seed(0)
    model = SVNet(SVNetConfig(image_size=(WIDTH, HEIGHT), arrival=request.param)).eval()
    torch.set_num_threads(1)
    return TorchPolicyNet(model), OnnxPolicyNet(model)


def test_images_convert_as_torch_converts_them():
    images = _inputs(3)[0]
    np.testing.assert_array_equal(images_to_array(images), images_to_tensor(images).numpy())


def test_the_loop_policy_gives_torchs_commands_features_and_arrival_up_to_rounding(nets):
    torch_net, onnx_net = nets
    args = _inputs(8)
    ref, got = torch_net.forward(*args), onnx_net.forward(*args)
    assert onnx_net.export_record["probe_max_abs_difference"] < 1e-5
    np.testing.assert_allclose(got[0], ref[0], atol=1e-5)
    np.testing.assert_allclose(got[1], ref[1], atol=1e-5)
    assert got[0].dtype == np.float64 and got[1].dtype == np.float32
    if torch_net.has_arrival:
        np.testing.assert_allclose(got[2], ref[2], atol=1e-6)
    else:
        assert got[2] is None and ref[2] is None


def test_a_policy_row_keeps_its_bits_at_every_batch_size(nets):
    _, onnx_net = nets
    args = _inputs(20, seed=1)
    full = onnx_net.forward(*args)
    for size in (1, 2, 3, 7, 16, 19):
        for start in (0, 20 - size):
            part = onnx_net.forward(*(a[start:start + size] for a in args))
            for k, (p, f) in enumerate(zip(part, full)):
                if f is not None:
                    np.testing.assert_array_equal(p, f[start:start + size], err_msg=f"output {k}, batch {size}")


def test_the_loop_segmenter_matches_torch_and_keeps_a_rows_bits():
    from singer.perception.segmenter import segment

    torch.manual_seed(0)
    model = build_segmenter().eval()
    torch.nn.init.normal_(model.film[-1].weight, std=0.05)  # FiLM starts as the identity: let the query matter
    runner = OnnxSegmenter(model, WIDTH, HEIGHT)
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (12, HEIGHT, WIDTH, 3), dtype=np.uint8)
    embeds = rng.normal(size=(12, model.config.embed_dim)).astype(np.float32)
    embeds /= np.linalg.norm(embeds, axis=1, keepdims=True)
    full = runner(rgb, embeds)
    np.testing.assert_allclose(full, segment(model, rgb, embeds), atol=1e-5)
    for size in (1, 5, 11):
        np.testing.assert_array_equal(runner(rgb[-size:], embeds[-size:]), full[-size:])
    with pytest.raises(ValueError, match="query embeddings"):
        runner(rgb, embeds[:3])


def test_an_unknown_runtime_is_refused():
    from singer.learn.jobs import load_flight_networks

    with pytest.raises(ValueError, match="unknown rollout runtime 'tensorrt'"):
        load_flight_networks("tensorrt", "w", "c", ("learned",), WIDTH, HEIGHT)
