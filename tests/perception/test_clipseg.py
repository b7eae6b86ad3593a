import json

import numpy as np
import pytest

from singer.perception.clipseg import ClipSegBackend, check_clipseg_dir, write_random_clipseg
from singer.perception.errors import PerceptionConfigError


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return write_random_clipseg(tmp_path_factory.mktemp("clipseg") / "tiny", size="tiny", seed=0)


def test_heatmaps_shape_range_and_determinism(tiny_dir):
    backend = ClipSegBackend(tiny_dir, batch_size=2)
    rgb = np.random.default_rng(0).integers(0, 255, (3, 36, 64, 3), dtype=np.uint8)
    maps = backend.heatmaps(rgb, "green clock")
    assert maps.shape == (3, 36, 64) and maps.dtype == np.float32
    assert maps.min() >= 0.0 and maps.max() <= 1.0 and maps.std() > 0.0
    assert backend.heatmaps(rgb, "green clock").tobytes() == maps.tobytes()
    # Per-frame: a frame's map does not depend on the other frames of the batch.
    np.testing.assert_allclose(backend.heatmaps(rgb[1:2], "green clock")[0], maps[1], atol=1e-5)
    assert np.abs(backend.heatmaps(rgb, "wall") - maps).max() > 1e-3
    assert backend.heatmaps(rgb[:0], "wall").shape == (0, 36, 64)


def test_reloaded_random_model_is_reproducible(tmp_path, tiny_dir):
    other = write_random_clipseg(tmp_path / "again", size="tiny", seed=0)
    rgb = np.random.default_rng(1).integers(0, 255, (2, 20, 30, 3), dtype=np.uint8)
    a = ClipSegBackend(tiny_dir).heatmaps(rgb, "red clock")
    b = ClipSegBackend(other).heatmaps(rgb, "red clock")
    assert a.tobytes() == b.tobytes()


def test_missing_or_wrong_directories_say_how_to_get_weights(tmp_path, tiny_dir):
    with pytest.raises(PerceptionConfigError, match="does not exist.*huggingface-cli download"):
        ClipSegBackend(tmp_path / "absent")
    assert PerceptionConfigError.exit_code == 2 and issubclass(PerceptionConfigError, ValueError)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(PerceptionConfigError, match="no config.json"):
        check_clipseg_dir(empty)
    (empty / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(PerceptionConfigError, match="not CLIPSeg"):
        check_clipseg_dir(empty)
    (empty / "config.json").write_text((tiny_dir / "config.json").read_text())
    with pytest.raises(PerceptionConfigError, match="lacks weights"):
        check_clipseg_dir(empty)


def test_bad_frames(tiny_dir):
    backend = ClipSegBackend(tiny_dir)
    with pytest.raises(PerceptionConfigError, match="uint8"):
        backend.heatmaps(np.zeros((1, 8, 8, 3), np.float32), "x")
    with pytest.raises(PerceptionConfigError, match="query"):
        backend.heatmaps(np.zeros((1, 8, 8, 3), np.uint8), "")


def test_rows_with_their_own_queries_in_one_forward(tiny_dir):
    from singer.perception.backend import ClipSegHeatmapBackend

    backend = ClipSegBackend(tiny_dir, batch_size=4)
    rgb = np.random.default_rng(2).integers(0, 255, (4, 36, 64, 3), dtype=np.uint8)
    queries = ["green clock", "wall", "green clock", "boxes"]
    rows = backend.heatmaps_rows(rgb, queries)
    assert rows.shape == (4, 36, 64)
    for i, q in enumerate(queries):  # each row is its own query's map (to batch rounding)
        np.testing.assert_allclose(rows[i], backend.heatmaps(rgb[i:i + 1], q)[0], atol=1e-5)
    assert np.abs(rows[1] - backend.heatmaps(rgb[1:2], "green clock")[0]).max() > 1e-3
    wrapped = ClipSegHeatmapBackend(tiny_dir, batch_size=4)
    assert wrapped.heatmaps_rows(rgb, None, queries).tobytes() == rows.tobytes()
    with pytest.raises(PerceptionConfigError, match="one query per frame"):
        backend.heatmaps_rows(rgb, queries[:3])
    with pytest.raises(PerceptionConfigError, match="non-empty"):
        backend.heatmaps_rows(rgb, ["a", "b", "", "c"])
