import numpy as np
import pytest
import torch

from singer.perception.backend import BACKENDS, make_heatmap_backend
from singer.perception.clipseg import write_random_clipseg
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


def _clipseg_reference(path, rgb, query):
    """What the clipseg backend should give, computed here with plain transformers: the
    processor's normalization by hand (frames already at the model's 32x32 input, or one
    colour, so any resampler gives the same pixels), the model's own text path
    (input_ids), a per-frame sigmoid and a bilinear, half-pixel resize back to the frame."""
    import torch.nn.functional as F
    from transformers import CLIPSegForImageSegmentation, CLIPTokenizer

    model = CLIPSegForImageSegmentation.from_pretrained(str(path), local_files_only=True).eval()
    tokenizer = CLIPTokenizer.from_pretrained(str(path), local_files_only=True)
    side = model.config.vision_config.image_size
    batch, height, width = rgb.shape[:3]
    frames = torch.from_numpy(rgb).permute(0, 3, 1, 2).double() / 255.0
    if (height, width) != (side, side):
        assert all(np.ptp(frame.reshape(-1, 3), axis=0).max() == 0 for frame in rgb), "needs one-colour frames"
        frames = frames[:, :, :1, :1].expand(-1, -1, side, side)
    mean = torch.tensor([0.485, 0.456, 0.406], dtype=torch.float64).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225], dtype=torch.float64).view(1, 3, 1, 1)
    pixels = ((frames - mean) / std).float()
    tokens = tokenizer([query] * batch, padding=True, return_tensors="pt")
    with torch.no_grad():
        logits = model(input_ids=tokens["input_ids"], attention_mask=tokens["attention_mask"],
                       pixel_values=pixels).logits.reshape(batch, 1, side, side)
    probs = torch.sigmoid(logits)
    return F.interpolate(probs, size=(height, width), mode="bilinear", align_corners=False)[:, 0].numpy()


def test_clipseg_backend_matches_a_plain_transformers_forward(tmp_path):
    path = write_random_clipseg(tmp_path / "tiny", size="tiny", seed=3)
    backend = make_heatmap_backend("clipseg", clipseg_path=path, batch_size=2)
    assert backend.needs_rgb and not backend.needs_label_weights

    # Frames at the model's input size: the map is the model's sigmoid, pixel for pixel.
    rgb = np.random.default_rng(2).integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
    maps = backend.heatmaps(rgb, None, "green clock")
    assert maps.shape == (3, 32, 32) and maps.dtype == np.float32
    np.testing.assert_allclose(maps, _clipseg_reference(path, rgb, "green clock"), atol=2e-5)
    assert backend.heatmaps(rgb, None, "green clock").tobytes() == maps.tobytes()
    np.testing.assert_allclose(backend.heatmaps(rgb, None, "wall"), _clipseg_reference(path, rgb, "wall"), atol=2e-5)
    assert np.abs(backend.heatmaps(rgb, None, "wall") - maps).max() > 1e-3          # the query matters
    assert np.abs(backend.heatmaps(rgb[::-1].copy(), None, "green clock") - maps[::-1]).max() < 1e-5

    # Frames of another size (one colour each, so the resize in is exact): the 32x32 map is
    # resized bilinearly back to (H, W), not cropped, padded or transposed.
    colours = np.array([[200, 30, 30], [20, 180, 40]], np.uint8)
    flat = np.broadcast_to(colours[:, None, None, :], (2, 20, 48, 3)).copy()
    maps = backend.heatmaps(flat, None, "red clock")
    assert maps.shape == (2, 20, 48)
    np.testing.assert_allclose(maps, _clipseg_reference(path, flat, "red clock"), atol=2e-5)
    assert np.abs(maps[0] - maps[1]).max() > 1e-3                                    # the image matters


def test_clipseg_backend_map_is_the_sigmoid_of_the_logits(tmp_path):
    """A decoder head with zero weights and bias b makes every logit b: every heatmap pixel
    must then be sigmoid(b), whatever the frame or query (no min/max rescaling, no raw logits)."""
    from transformers import CLIPSegForImageSegmentation

    path = write_random_clipseg(tmp_path / "tiny", size="tiny", seed=0)
    model = CLIPSegForImageSegmentation.from_pretrained(str(path), local_files_only=True)
    head = model.decoder.transposed_convolution
    head = head[-1] if isinstance(head, torch.nn.Sequential) else head
    with torch.no_grad():
        head.weight.zero_()
        head.bias.fill_(-1.25)
    model.save_pretrained(str(path))
    backend = make_heatmap_backend("clipseg", clipseg_path=path, batch_size=3)
    rgb = np.random.default_rng(5).integers(0, 255, (4, 18, 26, 3), dtype=np.uint8)
    for query in ("green clock", "a purple umbrella"):
        maps = backend.heatmaps(rgb, None, query)
        assert maps.shape == (4, 18, 26)
        np.testing.assert_allclose(maps, 1.0 / (1.0 + np.exp(1.25)), atol=1e-6)


def test_clipseg_backend_config_errors(tmp_path):
    with pytest.raises(PerceptionConfigError, match="perception.clipseg.path"):
        make_heatmap_backend("clipseg")
    with pytest.raises(PerceptionConfigError, match="huggingface-cli"):
        make_heatmap_backend("clipseg", clipseg_path=tmp_path / "none")
    path = write_random_clipseg(tmp_path / "tiny", size="tiny", seed=0)
    backend = make_heatmap_backend("clipseg", clipseg_path=path)
    with pytest.raises(PerceptionConfigError, match="uint8"):
        backend.heatmaps(None, None, "green clock")
    with pytest.raises(PerceptionConfigError, match="query"):
        backend.heatmaps(np.zeros((1, 8, 8, 3), np.uint8), None, " ")


def test_unknown_backend():
    assert BACKENDS == ("similarity", "learned", "clipseg")
    with pytest.raises(PerceptionConfigError, match="unknown heatmap backend 'clip'"):
        make_heatmap_backend("clip")
