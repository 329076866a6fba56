"""The runtime's standardization is bit-identical to the reference recipe's numpy float32 stats."""
from pathlib import Path

import numpy as np
import pytest

from meter_edge.cards import official_card
from meter_edge.runtime.io import read_image
from meter_edge.runtime.preprocess import normalize, preprocess, resize_rgb

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
IMAGES = [DATA / "images" / "nyu_test" / "1_image.png", DATA / "images" / "street.jpg",
          DATA / "rgbd" / "icl_livingroom1" / "rgb" / "00010.jpg", DATA / "rgbd" / "tum" / "rgb.png"]


@pytest.mark.parametrize("size", [(192, 256), (192, 636), (64, 64)])
def test_standardize_equals_numpy_mean_std_bit_for_bit(size):
    for path in IMAGES:
        x = resize_rgb(read_image(path), size, "area").astype(np.float32) / np.float32(255)
        ref = (x - x.mean(axis=(0, 1))) / x.std(axis=(0, 1))
        np.testing.assert_array_equal(normalize(x, "standardize"), ref)


def test_preprocess_shapes_and_layout():
    img = read_image(IMAGES[0])
    x = preprocess(img, official_card("xxs", "nyu"))
    assert x.shape == (1, 3, 192, 256) and x.dtype == np.float32 and x.flags["C_CONTIGUOUS"]
    # Zero mean, unit std up to the float32 running sums of the reference recipe (~3e-4 off).
    assert np.abs(x.mean(axis=(2, 3))).max() < 1e-3 and np.abs(x.std(axis=(2, 3)) - 1).max() < 1e-3
    k = preprocess(img, official_card("xxs", "kitti"))
    assert k.shape == (1, 3, 192, 636) and 0.0 <= k.min() and k.max() <= 1.0
