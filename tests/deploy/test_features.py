"""singer.deploy's centroid features are singer.perception.features' own, bit for bit."""

import numpy as np
import pytest

from singer.deploy.errors import PilotError
from singer.deploy.features import FEATURE_NAMES, PERCENTILE, centroid_features_batch
from singer.perception import features as original


def _maps(rng, n, h, w):
    ys, xs = np.mgrid[0:h, 0:w] + 0.5
    out = []
    for _ in range(n):
        kind = rng.integers(6)
        if kind == 0:    # a blob, as a confident segmenter gives
            cx, cy, s = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(1, 8)
            out.append(np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * s * s)))
        elif kind == 1:  # noise, as an unsure one gives
            out.append(rng.random((h, w)))
        elif kind == 2:  # a plateau over more than a quarter of the image (the >= rule)
            m = np.zeros((h, w))
            m[:, : int(w * rng.uniform(0.3, 0.9))] = rng.uniform(0.1, 1.0)
            out.append(m)
        elif kind == 3:  # quantized levels: ties at the percentile
            out.append(np.round(rng.random((h, w)) * 4) / 4)
        elif kind == 4:  # flat, or zero: the degenerate maps
            out.append(np.full((h, w), rng.choice([0.0, 0.3])))
        else:            # sigmoid outputs in float32, as the segmenter's
            out.append((1 / (1 + np.exp(-rng.normal(-3, 2, (h, w))))).astype(np.float32))
    return np.stack(out)


@pytest.mark.parametrize("h,w", [(36, 64), (32, 48), (7, 5)])
def test_features_equal_the_originals_bit_for_bit(h, w):
    rng = np.random.default_rng(h * w)
    maps = _maps(rng, 300, h, w)
    for dtype in (np.float64, np.float32):
        ours = centroid_features_batch(maps.astype(dtype))
        theirs = original.centroid_features_batch(maps.astype(dtype))
        assert ours.dtype == theirs.dtype == np.float32
        np.testing.assert_array_equal(ours, theirs)
    assert np.any(ours[:, 0] != 0) and np.any(ours[:, 3] == 0)  # both the ordinary and the degenerate cases ran


def test_constants_are_trainings():
    assert PERCENTILE == original.PERCENTILE
    assert FEATURE_NAMES == original.FEATURE_NAMES


def test_a_blob_right_of_centre_has_positive_bearing():
    m = np.zeros((10, 20))
    m[4:6, 15:17] = 1.0
    b, e, s, c = centroid_features_batch(m[None])[0]
    assert b == pytest.approx(2 * 16 / 20 - 1) and e == pytest.approx(0.0) and s == pytest.approx(4 / 200)
    assert c == pytest.approx(1.0)


def test_bad_maps_are_refused():
    with pytest.raises(PilotError, match="B, H, W"):
        centroid_features_batch(np.zeros((4, 4)))
    with pytest.raises(PilotError, match="non-finite"):
        centroid_features_batch(np.full((1, 3, 3), np.nan))
