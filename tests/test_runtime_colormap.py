"""Plasma reversed (near = bright), fixed card range or per-image range."""
import numpy as np
import pytest

from meter_edge.cards import official_card
from meter_edge.errors import UsageError
from meter_edge.runtime.colormap import PLASMA_LUT, colorize, colorize_for, depth_range, side_by_side
from meter_edge.runtime.preprocess import cv2

CARD = official_card("xxs", "nyu")


def test_lut_is_plasma_as_opencv_has_it():
    assert PLASMA_LUT.shape == (256, 3) and PLASMA_LUT.dtype == np.uint8
    cv = cv2.applyColorMap(np.arange(256, dtype=np.uint8)[None], cv2.COLORMAP_PLASMA)[0][:, ::-1]
    np.testing.assert_array_equal(PLASMA_LUT, cv)
    assert tuple(PLASMA_LUT[0]) == (13, 8, 135) and tuple(PLASMA_LUT[255]) == (240, 249, 33)


def test_near_is_bright_far_is_dark_invalid_is_black():
    depth = np.array([[1.0, 5.5, 10.0, np.nan]], np.float32)
    rgb = colorize(depth, 1.0, 10.0)
    assert rgb.shape == (1, 4, 3) and rgb.dtype == np.uint8
    assert tuple(rgb[0, 0]) == tuple(PLASMA_LUT[255])  # nearest -> yellow
    assert tuple(rgb[0, 2]) == tuple(PLASMA_LUT[0])    # farthest -> dark violet
    assert tuple(rgb[0, 1]) == tuple(PLASMA_LUT[128])
    assert tuple(rgb[0, 3]) == (0, 0, 0)
    luminance = rgb[0, :3].astype(float) @ [0.299, 0.587, 0.114]
    assert luminance[0] > luminance[1] > luminance[2]
    with pytest.raises(UsageError, match="far > near"):
        colorize(depth, 2.0, 2.0)


def test_card_range_is_fixed_image_range_stretches():
    depth = np.linspace(2.0, 3.0, 50, dtype=np.float32).reshape(5, 10)
    assert depth_range(depth, CARD, "card") == (CARD.min_depth_m, 10.0)
    assert depth_range(depth, CARD, "image") == pytest.approx((2.0, 3.0))
    fixed = colorize_for(depth, CARD, "card")
    stretched = colorize_for(depth, CARD, "image")
    np.testing.assert_array_equal(fixed, colorize_for(depth + 0.0, CARD, "card"))
    assert tuple(stretched[0, 0]) == tuple(PLASMA_LUT[255]) and tuple(stretched[-1, -1]) == tuple(PLASMA_LUT[0])
    assert len({tuple(p) for p in fixed.reshape(-1, 3)}) < len({tuple(p) for p in stretched.reshape(-1, 3)})
    with pytest.raises(UsageError, match="unknown colour range"):
        depth_range(depth, CARD, "auto")


def test_side_by_side_matches_heights():
    img = np.full((100, 200, 3), 255, np.uint8)
    color = np.zeros((50, 80, 3), np.uint8)
    out = side_by_side(img, color)
    assert out.shape == (50, 100 + 80, 3)
    gray16 = np.full((50, 60), 65535, np.uint16)
    out16 = side_by_side(gray16, color)
    assert out16.shape == (50, 140, 3) and out16[0, 0].tolist() == [255, 255, 255]
