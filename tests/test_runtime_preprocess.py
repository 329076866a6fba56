"""The runtime's standardization is bit-identical to the reference recipe's numpy float32 stats."""
from pathlib import Path

import numpy as np
import pytest

from meter_edge.cards import official_card
from meter_edge.runtime.io import read_image
from meter_edge.runtime.preprocess import GRAYSCALE_WARNING, normalize, preprocess, resize_rgb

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


@pytest.mark.parametrize("dataset", ["nyu", "kitti"])
def test_an_8_bit_gray_image_takes_exactly_the_colour_path(tmp_path, dataset):
    import warnings

    import cv2

    gray = cv2.cvtColor(cv2.imread(str(IMAGES[0])), cv2.COLOR_BGR2GRAY)
    path = tmp_path / "gray.png"
    cv2.imwrite(str(path), gray)
    card = official_card("xxs", dataset)
    # The recipe: cv2.imread in colour, RGB, INTER_AREA on uint8, / 255, the card's normalization.
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    h, w = card.input_size
    x = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32) / np.float32(255)
    if card.normalization == "standardize":
        x = (x - x.mean(axis=(0, 1))) / x.std(axis=(0, 1))
    ref = x.transpose(2, 0, 1)[None]
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        got = [preprocess(read_image(path), card), preprocess(gray[:, :, None], card)]
    assert read_image(path).ndim == 2
    for g in got:
        np.testing.assert_array_equal(g, ref)
    assert [str(w.message) for w in seen] == [GRAYSCALE_WARNING] * 2
    assert GRAYSCALE_WARNING == "grayscale input: replicating it to 3 channels; METER was trained on colour images"


def test_imagenet_normalization_is_mean_then_std_per_channel():
    x = np.array([[[0.485, 0.456, 0.406], [1.0, 0.0, 0.5]]], np.float32)
    y = normalize(x, "imagenet")
    np.testing.assert_allclose(y[0, 0], [0.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(y[0, 1], [(1.0 - 0.485) / 0.229, (0.0 - 0.456) / 0.224, (0.5 - 0.406) / 0.225],
                               rtol=1e-6)


def test_postprocess_clamps_to_the_cards_depth_range():
    from meter_edge.runtime.postprocess import postprocess

    card = official_card("xxs", "nyu")                     # cm, min 0.001 m, cap 10 m
    raw = np.array([[-5.0, 0.0], [250.0, 5000.0]], np.float32)
    d = postprocess(raw, card, (2, 2))
    np.testing.assert_allclose(d, [[card.min_depth_m, card.min_depth_m], [2.5, card.depth_cap_m]], rtol=1e-6)
    assert card.min_depth_m > 0
