import numpy as np
import pytest

from singer.perception.errors import PerceptionConfigError
from singer.perception.similarity import DEFAULT_TAU, label_relevance, similarity_heatmap


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def test_relevance_formula_on_known_cosines():
    query = np.array([1.0, 0.0])
    labels = np.stack([_unit([1, 0]), _unit([0.7, np.sqrt(1 - 0.49)]), _unit([0.2, np.sqrt(0.96)])])
    rel = label_relevance(labels, query, tau=0.4, gamma=1.5)
    np.testing.assert_allclose(rel, [1.0, ((0.7 - 0.4) / 0.6) ** 1.5, 0.0], atol=1e-6)


def test_heatmap_combines_weights_and_relevance():
    labels = np.stack([_unit([1, 0]), _unit([0.7, np.sqrt(0.51)]), _unit([0, 1])])
    query = np.array([1.0, 0.0])
    weights = np.zeros((2, 3, 3), np.float16)
    weights[0, 0] = [1, 0, 0]          # the target
    weights[0, 1] = [0, 1, 0]          # a distractor
    weights[0, 2] = [0, 0, 1]          # unrelated
    weights[1, 0] = [0.5, 0, 0.5]      # half-covered target
    weights[1, 1] = [0, 0, 0]          # background: nothing rendered
    weights[1, 2] = [0.8, 0.8, 0]      # overlapping sums above 1 are clipped
    heat = similarity_heatmap(weights, labels, query)
    distractor = ((0.7 - DEFAULT_TAU) / (1 - DEFAULT_TAU)) ** 1.5
    assert heat.dtype == np.float32 and heat.shape == (2, 3)
    np.testing.assert_allclose(heat, [[1.0, distractor, 0.0], [0.5, 0.0, 1.0]], atol=1e-3)
    batched = similarity_heatmap(np.stack([weights, weights[::-1]]), labels, query)
    assert batched.shape == (2, 2, 3)
    np.testing.assert_array_equal(batched[0], heat)


def test_real_embeddings_rank_target_over_distractors_over_background(text_encoder):
    names = ["green clock", "red clock", "green spray bottle", "wall", "floor"]
    rel = label_relevance(text_encoder.embed(names), text_encoder.embed_one("green clock"))
    assert rel[0] == pytest.approx(1.0, abs=1e-5)
    assert 0.05 < rel[1] < 0.9           # a real distractor lights up partially
    assert rel[1] > rel[2] >= rel[3]
    assert rel[3] == 0.0 and rel[4] == 0.0


def test_bad_shapes_and_params():
    labels = np.eye(3)
    with pytest.raises(PerceptionConfigError, match="labels"):
        similarity_heatmap(np.zeros((4, 4, 2)), labels, labels[0])
    with pytest.raises(PerceptionConfigError):
        similarity_heatmap(np.zeros((4, 4)), labels, labels[0])
    with pytest.raises(PerceptionConfigError, match="tau"):
        label_relevance(labels, labels[0], tau=1.0)
    with pytest.raises(PerceptionConfigError):
        label_relevance(labels, np.zeros(3))
