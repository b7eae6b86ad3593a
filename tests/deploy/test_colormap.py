"""The shipped turbo table gives the policy the image OpenCV's colour map gave it in training."""

import numpy as np

from singer.deploy.colormap import colorize, quantize
from singer.perception.colormap import to_uint8, turbo
from singer.policy.export import turbo_table


def test_table_colours_equal_opencvs_for_every_level_and_map():
    lut = turbo_table()
    assert lut.shape == (256, 3) and lut.dtype == np.uint8
    rng = np.random.default_rng(0)
    maps = np.concatenate([rng.random((20, 36, 64)), rng.normal(0.5, 0.6, (20, 36, 64))]).astype(np.float32)
    maps[0, 0, :4] = (0.5 / 255, 1.5 / 255, 254.5 / 255, 1.0)  # rounding ties at the level boundaries
    np.testing.assert_array_equal(quantize(maps), to_uint8(maps))
    np.testing.assert_array_equal(colorize(maps, lut), turbo(maps))
    levels = np.arange(256, dtype=np.uint8).reshape(16, 16)
    np.testing.assert_array_equal(colorize(levels, lut), turbo(levels))
