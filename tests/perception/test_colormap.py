import cv2
import numpy as np

from singer.perception.colormap import to_uint8, turbo


def test_turbo_is_rgb_of_opencv_turbo():
    ramp = np.linspace(0, 1, 256, dtype=np.float32)[None, :]
    rgb = turbo(ramp)
    bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None, :], cv2.COLORMAP_TURBO)
    assert rgb.shape == (1, 256, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb, bgr[..., ::-1])
    # Turbo's low end is dark blue-purple, its high end dark red: check the channel order.
    assert rgb[0, 0, 2] > rgb[0, 0, 0]
    assert rgb[0, -1, 0] > rgb[0, -1, 2]


def test_batched_and_uint8_input_agree():
    rng = np.random.default_rng(0)
    maps = rng.random((3, 2, 5, 7)).astype(np.float32)
    out = turbo(maps)
    assert out.shape == (3, 2, 5, 7, 3)
    np.testing.assert_array_equal(out, turbo(to_uint8(maps)))
    np.testing.assert_array_equal(out[1, 0], turbo(maps[1, 0]))


def test_to_uint8_rounds_and_clips():
    np.testing.assert_array_equal(to_uint8(np.array([-1.0, 0.0, 0.5, 1.0, 2.0])), [0, 0, 128, 255, 255])
