import numpy as np
import pytest
import torch

from singer.perception.backend import BACKENDS, make_heatmap_backend
from singer.perception.clipseg import ClipSegBackend, write_random_clipseg
from singer.perception.errors import PerceptionConfigError
from singer.perception.segmenter import SegmenterConfig, build_segmenter, save_segmenter, segment
from singer.perception.similarity import similarity_heatmap

LABELS = ["green clock", "red clock", "wall", "floor"]


def _label_weights(batch, h, w):
    weights = np.zeros((batch, h, w, len(LABELS)), np.float16)
    weights[..., 2] = 1.0
    weights[:, 2:5, 3:7] = 0.0
    weights[:, 2:5, 3:7, 0] = 1.0      # the green clock
    weights[:, 6:8, 0:3] = 0.0
    weights[:, 6:8, 0:3, 1] = 1.0      # the red clock
    return weights


def test_similarity_backend(text_encoder):
    backend = make_heatmap_backend("similarity", label_names=LABELS, text_encoder=text_encoder)
    assert backend.needs_label_weights and not backend.needs_rgb
    weights = _label_weights(2, 10, 12)
    maps = backend.heatmaps(None, weights, "green clock")
    assert maps.shape == (2, 10, 12) and maps.dtype == np.float32
    assert maps[0, 3, 4] == pytest.approx(1.0, abs=1e-5)
    assert 0.0 < maps[0, 7, 1] < 0.9 and maps[0, 0, 0] == 0.0
    expected = similarity_heatmap(weights, text_encoder.embed(LABELS), text_encoder.embed_one("green clock"))
    assert maps.tobytes() == expected.tobytes()
    # A query naming nothing in the scene is embedded too.
    unknown = backend.heatmaps(None, weights, "a purple umbrella")
    assert unknown.max() < maps.max()
    with pytest.raises(PerceptionConfigError, match="label weights"):
        backend.heatmaps(np.zeros((2, 10, 12, 3), np.uint8), None, "green clock")
    with pytest.raises(PerceptionConfigError, match="disagree"):
        backend.heatmaps(np.zeros((2, 9, 12, 3), np.uint8), weights, "green clock")


def test_learned_backend_from_model_and_from_paths(text_encoder, tmp_path):
    torch.manual_seed(0)
    model = build_segmenter(SegmenterConfig(widths=(8, 16, 16), film_hidden=16))
    save_segmenter(model, tmp_path / "s.safetensors", tmp_path / "s.json")
    rgb = np.random.default_rng(0).integers(0, 255, (5, 18, 32, 3), dtype=np.uint8)
    direct = make_heatmap_backend("learned", text_encoder=text_encoder, segmenter=model, batch_size=2)
    loaded = make_heatmap_backend(
        "learned", text_encoder=text_encoder, segmenter=(tmp_path / "s.safetensors", tmp_path / "s.json")
    )
    a = direct.heatmaps(rgb, None, "green clock")
    b = loaded.heatmaps(rgb, None, "green clock")
    assert a.shape == (5, 18, 32) and a.min() >= 0.0 and a.max() <= 1.0
    np.testing.assert_allclose(a, b, atol=1e-6)
    np.testing.assert_array_equal(b, segment(model, rgb, text_encoder.embed_one("green clock")))
    with pytest.raises(PerceptionConfigError, match="trained segmenter"):
        make_heatmap_backend("learned", text_encoder=text_encoder)
    with pytest.raises(PerceptionConfigError, match="does not exist"):
        make_heatmap_backend("learned", text_encoder=text_encoder, segmenter=(tmp_path / "x", tmp_path / "y"))


def test_clipseg_backend_is_the_same_code_path(tmp_path, text_encoder):
    path = write_random_clipseg(tmp_path / "tiny", size="tiny", seed=0)
    backend = make_heatmap_backend("clipseg", clipseg_path=path, batch_size=4)
    rgb = np.random.default_rng(2).integers(0, 255, (3, 20, 30, 3), dtype=np.uint8)
    maps = backend.heatmaps(rgb, None, "green clock")
    assert maps.tobytes() == ClipSegBackend(path, batch_size=4).heatmaps(rgb, "green clock").tobytes()
    with pytest.raises(PerceptionConfigError, match="perception.clipseg.path"):
        make_heatmap_backend("clipseg")
    with pytest.raises(PerceptionConfigError, match="huggingface-cli"):
        make_heatmap_backend("clipseg", clipseg_path=tmp_path / "none")


def test_unknown_backend():
    assert BACKENDS == ("similarity", "learned", "clipseg")
    with pytest.raises(PerceptionConfigError, match="unknown heatmap backend 'clip'"):
        make_heatmap_backend("clip")
