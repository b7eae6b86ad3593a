import os

import numpy as np
import pytest

from singer.perception.errors import PerceptionConfigError
from singer.perception.text import EMBED_DIM, TextEncoder, get_text_encoder


def test_embeddings_are_unit_float32_rows(text_encoder):
    e = text_encoder.embed(["green clock", "wall", "red clock"])
    assert e.shape == (3, EMBED_DIM) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert os.environ.get("HF_HUB_OFFLINE") == "1"


def test_language_structure_green_clock(text_encoder):
    q, bottle, red, wall = text_encoder.embed(["green clock", "green spray bottle", "red clock", "wall"])
    assert q @ red > q @ wall
    assert q @ bottle > q @ wall
    assert q @ red > q @ bottle  # same object kind beats same colour


def test_cache_returns_same_vector_regardless_of_batch(text_encoder):
    alone = text_encoder.embed(["orange leaf blower"])[0]
    together = text_encoder.embed(["a much longer query string that pads the batch", "orange leaf blower"])[1]
    assert alone.tobytes() == together.tobytes()
    assert np.array_equal(text_encoder.embed_one("orange leaf blower"), alone)


def test_fresh_encoder_reproduces_bytes(text_encoder):
    other = TextEncoder()
    assert other.embed(["cardboard boxes"]).tobytes() == text_encoder.embed(["cardboard boxes"]).tobytes()


def test_bad_inputs(text_encoder):
    with pytest.raises(TypeError):
        text_encoder.embed("green clock")
    with pytest.raises(PerceptionConfigError):
        text_encoder.embed(["  "])
    assert text_encoder.embed([]).shape == (0, EMBED_DIM)


def test_missing_model_dir_is_config_error(tmp_path):
    with pytest.raises(PerceptionConfigError, match="config.json"):
        TextEncoder(tmp_path / "nothing").embed(["x"])


def test_shared_encoder_is_a_singleton():
    assert get_text_encoder() is get_text_encoder()


def test_thread_count_does_not_change_bytes_and_is_restored(text_encoder):
    import torch

    torch.set_num_threads(2)
    a = TextEncoder().embed(["yellow ladder"])
    assert torch.get_num_threads() == 2
    torch.set_num_threads(1)
    b = TextEncoder().embed(["yellow ladder"])
    assert a.tobytes() == b.tobytes() == text_encoder.embed(["yellow ladder"]).tobytes()
