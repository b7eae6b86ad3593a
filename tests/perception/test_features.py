import numpy as np
import pytest

from singer.perception.errors import PerceptionConfigError
from singer.perception.features import centroid_features, centroid_features_batch


def _gaussian_blob(h, w, cx, cy, sigma):
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    return np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma ** 2))


def test_blob_centroid_maps_to_bearing_elevation():
    h, w = 72, 128
    f = centroid_features(_gaussian_blob(h, w, cx=96.0, cy=18.0, sigma=3.0))
    assert f.bearing == pytest.approx(2 * 96 / w - 1, abs=0.01)
    assert f.elevation == pytest.approx(2 * 18 / h - 1, abs=0.01)
    assert f.confidence > 0.9


def test_centred_square_is_zero_offset_and_size_is_area_share():
    h, w = 40, 60
    m = np.zeros((h, w))
    m[15:25, 25:35] = 1.0
    f = centroid_features(m)
    assert f.bearing == pytest.approx(0.0, abs=1e-6)
    assert f.elevation == pytest.approx(0.0, abs=1e-6)
    assert f.size == pytest.approx(100 / (h * w))
    assert f.confidence == pytest.approx(1.0)


def test_size_is_intensity_weighted_and_plateau_over_quarter_is_kept():
    h, w = 10, 10
    m = np.zeros((h, w))
    m[:, :6] = 0.5                     # a plateau covering 60 % of the image
    f = centroid_features(m)
    assert f.size == pytest.approx(0.6 * 0.5)
    assert f.bearing == pytest.approx(2 * 3.0 / w - 1)
    assert f.elevation == pytest.approx(0.0, abs=1e-6)


def test_only_the_top_quarter_counts():
    h, w = 20, 20
    m = np.full((h, w), 0.1)
    m[:, 15:] = 0.9                    # exactly a quarter of the image, far right
    m[0, 0] = 0.2                      # above the background but below the 75th percentile
    f = centroid_features(m)
    assert f.bearing == pytest.approx(2 * 17.5 / w - 1, abs=1e-6)
    assert 0.0 < f.confidence < 0.9    # peak 0.9, contrast (0.9 - ~0.1) / 0.9


def test_weak_or_flat_maps():
    for flat in (np.zeros((8, 8)), np.full((8, 8), 0.7)):
        f = centroid_features(flat)
        assert (f.bearing, f.elevation, f.size, f.confidence) == (0.0, 0.0, 0.0, 0.0)
    crisp = np.zeros((16, 16))
    crisp[4:8, 4:8] = 1.0
    weak = crisp * 0.2 + 0.1
    assert centroid_features(weak).confidence < 0.25 * centroid_features(crisp).confidence


def test_batch_matches_single_and_is_finite():
    rng = np.random.default_rng(0)
    maps = rng.random((5, 12, 20)).astype(np.float32)
    maps[2] = 0.0
    batch = centroid_features_batch(maps)
    assert batch.shape == (5, 4) and batch.dtype == np.float32
    assert np.all(np.isfinite(batch))
    for i in range(5):
        np.testing.assert_allclose(batch[i], centroid_features(maps[i]).as_array(), atol=1e-6)
    np.testing.assert_array_equal(batch[2], 0.0)
    assert centroid_features_batch(np.zeros((0, 4, 4))).shape == (0, 4)


def test_bad_input():
    with pytest.raises(PerceptionConfigError):
        centroid_features(np.zeros((2, 3, 4)))
    with pytest.raises(PerceptionConfigError):
        centroid_features_batch(np.full((1, 3, 3), np.nan))
