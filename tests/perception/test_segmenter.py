import json

import numpy as np
import pytest
import torch

from singer.perception.errors import PerceptionConfigError
from singer.perception.segmenter import (
    SegmenterConfig,
    build_segmenter,
    confident_detection,
    count_parameters,
    evaluate_segmenter,
    load_segmenter,
    save_segmenter,
    segment,
    train_segmenter,
)

from .synthetic import coloured_squares


@pytest.fixture(scope="module")
def trained():
    rgb, qids, targets, embeds, absent = coloured_squares(400, seed=0)
    # One thread: on a loaded 2-core machine, two torch threads contend and run far slower.
    model, metrics = train_segmenter(
        rgb, qids, targets, embeds, epochs=8, batch_size=32, lr=3e-3, seed=0,
        val_fraction=0.2, distractor_mask=absent, num_threads=1,
    )
    return model, metrics, embeds


def test_default_size_is_a_few_hundred_thousand_parameters():
    n = count_parameters(build_segmenter())
    assert 200_000 < n < 800_000


def test_output_matches_input_resolution_for_odd_sizes():
    torch.manual_seed(0)
    model = build_segmenter()
    rgb = np.random.default_rng(0).integers(0, 255, (3, 37, 53, 3), dtype=np.uint8)
    out = segment(model, rgb, np.ones(384, np.float32) / np.sqrt(384), batch_size=2)
    assert out.shape == (3, 37, 53) and out.dtype == np.float32
    assert out.min() >= 0.0 and out.max() <= 1.0


def test_training_learns_the_queried_colour(trained):
    model, metrics, embeds = trained
    assert metrics["iou"] > 0.4                       # chance (all positive) is ~0.03
    assert metrics["iou"] > 10 * metrics["iou_all_positive"]
    assert metrics["train_loss"][-1] < metrics["train_loss"][0]
    assert metrics["val_frames"] == 80 and metrics["train_frames"] == 320
    assert metrics["distractor_frames"] > 0
    assert 0.0 <= metrics["distractor_fpr"] <= 1.0
    json.dumps(metrics)  # the stage stores it as its summary

    # The query really conditions the map: the same frame under two queries lights up
    # different squares.
    rgb, qids, targets, _, absent = coloured_squares(40, seed=7, absent_rate=0.0)
    right = segment(model, rgb, embeds[qids])
    wrong = segment(model, rgb, embeds[(qids + 1) % len(embeds)])
    on_target = targets > 0.5
    assert right[on_target].mean() > wrong[on_target].mean() + 0.3


def test_save_load_round_trip_is_exact(trained, tmp_path):
    model, _, embeds = trained
    save_segmenter(model, tmp_path / "w.safetensors", tmp_path / "w.json")
    loaded = load_segmenter(tmp_path / "w.safetensors", tmp_path / "w.json")
    rgb, qids, _, _, _ = coloured_squares(6, seed=3)
    assert segment(model, rgb, embeds[qids]).tobytes() == segment(loaded, rgb, embeds[qids]).tobytes()
    save_segmenter(loaded, tmp_path / "x.safetensors", tmp_path / "x.json")
    assert (tmp_path / "w.safetensors").read_bytes() == (tmp_path / "x.safetensors").read_bytes()
    assert json.loads((tmp_path / "w.json").read_text())["format"] == "singer.text_segmenter.v1"


def test_training_is_deterministic_and_keeps_the_global_rng():
    rgb, qids, targets, embeds, _ = coloured_squares(48, height=18, width=32, seed=5)
    small = SegmenterConfig(widths=(8, 16, 16), film_hidden=16)
    torch.manual_seed(123)
    before = torch.rand(1)
    torch.manual_seed(123)
    a, ma = train_segmenter(rgb, qids, targets, embeds, epochs=2, batch_size=16, seed=4, config=small, num_threads=1)
    after = torch.rand(1)
    b, mb = train_segmenter(rgb, qids, targets, embeds, epochs=2, batch_size=16, seed=4, config=small, num_threads=1)
    assert torch.equal(before, after)
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert ma["train_loss"] == mb["train_loss"]
    c, _ = train_segmenter(rgb, qids, targets, embeds, epochs=2, batch_size=16, seed=5, config=small, num_threads=1)
    assert not torch.equal(a.head.weight, c.head.weight)


def test_confident_detection_rule():
    maps = np.zeros((3, 20, 20), np.float32)
    maps[1, :2, :1] = 0.9      # 2 of 400 pixels = 0.5 %: counts
    maps[2, :1, :1] = 0.9      # 1 pixel = 0.25 %: noise
    maps[0] = 0.49             # everywhere just below the threshold
    np.testing.assert_array_equal(confident_detection(maps), [False, True, False])


def test_distractor_fpr_counts_detections_on_distractor_frames(trained):
    model, _, embeds = trained
    rgb, qids, targets, _, _ = coloured_squares(10, seed=11, absent_rate=0.0)
    mask = np.zeros(10, bool)
    mask[:4] = True
    result = evaluate_segmenter(model, rgb, qids, targets, embeds, mask)
    detected = confident_detection(segment(model, rgb, embeds[qids]))
    assert result["distractor_frames"] == 4
    assert result["distractor_fpr"] == pytest.approx(detected[:4].mean())
    assert evaluate_segmenter(model, rgb, qids, targets, embeds)["distractor_fpr"] is None


def test_bad_inputs(tmp_path):
    rgb, qids, targets, embeds, _ = coloured_squares(8, height=12, width=16)
    with pytest.raises(PerceptionConfigError, match="uint8"):
        train_segmenter(rgb.astype(np.float32), qids, targets, embeds, epochs=1)
    with pytest.raises(PerceptionConfigError, match="query_ids"):
        train_segmenter(rgb, qids + 10, targets, embeds, epochs=1)
    with pytest.raises(PerceptionConfigError, match="targets"):
        train_segmenter(rgb, qids, targets * 2.0, embeds, epochs=1)
    with pytest.raises(PerceptionConfigError, match="does not exist"):
        load_segmenter(tmp_path / "a.safetensors", tmp_path / "a.json")
    (tmp_path / "a.safetensors").write_bytes(b"not safetensors")
    (tmp_path / "a.json").write_text(json.dumps(SegmenterConfig().to_json_dict()))
    with pytest.raises(PerceptionConfigError, match="cannot read"):
        load_segmenter(tmp_path / "a.safetensors", tmp_path / "a.json")
    (tmp_path / "a.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(PerceptionConfigError, match="format"):
        load_segmenter(tmp_path / "a.safetensors", tmp_path / "a.json")
    torch.manual_seed(0)
    save_segmenter(build_segmenter(SegmenterConfig(widths=(8, 16))), tmp_path / "b.safetensors", tmp_path / "b.json")
    (tmp_path / "b.json").write_text(json.dumps(SegmenterConfig().to_json_dict()))
    with pytest.raises(PerceptionConfigError, match="do not match"):
        load_segmenter(tmp_path / "b.safetensors", tmp_path / "b.json")


@pytest.mark.skipif(not __import__("singer.precision", fromlist=["x"]).bf16_supported(), reason="no bf16 on this CPU")
def test_bf16_training_is_deterministic_learns_and_saves_contiguous(tmp_path):
    rgb, qids, targets, embeds, _ = coloured_squares(64, height=18, width=32, seed=6)
    small = SegmenterConfig(widths=(8, 16, 16), film_hidden=16)
    runs = [train_segmenter(rgb, qids, targets, embeds, epochs=3, batch_size=16, lr=3e-3, seed=2, config=small,
                            num_threads=1, precision=precision) for precision in ("bf16", "bf16", "fp32")]
    (a, ma), (b, mb), (f, mf) = runs
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    assert not torch.equal(a.head.weight, f.head.weight)  # autocast really changed the arithmetic
    assert ma["train_loss"][-1] < ma["train_loss"][0]
    assert ma["val_loss"][-1] == pytest.approx(mf["val_loss"][-1], rel=0.25)  # same quality as fp32
    save_segmenter(a, tmp_path / "seg.safetensors", tmp_path / "seg.json")
    loaded = load_segmenter(tmp_path / "seg.safetensors", tmp_path / "seg.json")
    assert np.array_equal(segment(loaded, rgb[:4], embeds[qids[:4]]), segment(a, rgb[:4], embeds[qids[:4]]))


def test_precision_must_be_resolved():
    rgb, qids, targets, embeds, _ = coloured_squares(8, height=18, width=32, seed=6)
    with pytest.raises(PerceptionConfigError, match="precision"):
        train_segmenter(rgb, qids, targets, embeds, epochs=1, precision="auto")
