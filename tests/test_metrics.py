"""The paper's metrics against values worked out by hand."""
import math
from pathlib import Path

import numpy as np
import pytest

from meter_edge.errors import UsageError
from meter_edge.metrics import (CROPS, METRIC_NAMES, compute_errors, crop_mask, image_metrics, mean_metrics,
                                pooled_metrics, valid_mask)

REPO = Path(__file__).resolve().parents[1]

# gt 1, 2, 4, 8 m; pred 1, 2.5, 2, 8 m: errors 0, +0.5, -2, 0; ratios 1, 1.25, 2, 1.
GT = np.array([[1.0, 2.0], [4.0, 8.0]])
PRED = np.array([[1.0, 2.5], [2.0, 8.0]])


def test_compute_errors_by_hand():
    m = compute_errors(PRED, GT)
    assert m["rmse_m"] == pytest.approx(math.sqrt((0 + 0.25 + 4 + 0) / 4))        # 1.0308
    assert m["rel"] == pytest.approx((0 + 0.5 / 2 + 2 / 4 + 0) / 4)               # 0.1875
    assert m["sq_rel"] == pytest.approx((0 + 0.25 / 2 + 4 / 4 + 0) / 4)           # 0.28125
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.25) ** 2 + math.log(2) ** 2) / 4))
    assert m["log10"] == pytest.approx((math.log10(1.25) + math.log10(2)) / 4)
    # ratio 1.25 is not < 1.25 (strict), 2 is not < 1.25^3 = 1.953
    assert m["delta1"] == pytest.approx(0.5)
    assert m["delta2"] == pytest.approx(0.75)
    assert m["delta3"] == pytest.approx(0.75)
    assert set(m) == set(METRIC_NAMES)


def test_perfect_prediction_scores_perfectly():
    m = compute_errors(GT, GT)
    assert m["rmse_m"] == 0 and m["rel"] == 0 and m["log10"] == 0
    assert m["delta1"] == m["delta2"] == m["delta3"] == 1.0


def test_valid_pixels_and_clamping():
    gt = np.array([[0.0, 2.0], [12.0, 4.0]])        # 0 = missing, 12 > cap 10: both excluded
    pred = np.array([[5.0, 20.0], [1.0, 4.0]])      # 20 is clamped to the cap 10
    m = image_metrics(pred, gt, cap_m=10.0)
    assert m["valid_pixels"] == 2
    assert m["rmse_m"] == pytest.approx(math.sqrt(((10 - 2) ** 2 + 0) / 2))
    assert m["rel"] == pytest.approx((8 / 2 + 0) / 2)
    # a cap of 1 m leaves no valid pixel: the image is skipped (None)
    assert image_metrics(pred, gt, cap_m=1.0) is None
    # predictions below min are clamped up to it
    m = image_metrics(np.array([[-3.0]]), np.array([[1.0]]), cap_m=10.0, min_m=0.5)
    assert m["rmse_m"] == pytest.approx(0.5)


def test_valid_mask_bounds_are_open_below_closed_above():
    gt = np.array([0.001, 0.002, 10.0, 10.0001, np.nan, np.inf])
    assert valid_mask(gt, cap_m=10.0, min_m=0.001).tolist() == [False, True, True, False, False, False]


def test_median_scaling_removes_a_global_scale():
    gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    m = image_metrics(2 * gt, gt, cap_m=10.0, median_scaling=True)
    assert m["scale"] == pytest.approx(0.5)
    assert m["rmse_m"] == pytest.approx(0.0, abs=1e-12) and m["delta1"] == 1.0
    plain = image_metrics(2 * gt, gt, cap_m=10.0)
    assert plain["rel"] == pytest.approx(1.0) and plain["delta1"] == 0.0


def test_mean_is_over_images_not_pixels():
    a = image_metrics(np.full((2, 2), 3.0), np.full((2, 2), 2.0), cap_m=10.0)   # rmse 1 over 4 px
    b = image_metrics(np.array([[5.0]]), np.array([[5.0]]), cap_m=10.0)         # rmse 0 over 1 px
    mean = mean_metrics([a, b, None])                                             # None = skipped image
    assert mean["rmse_m"] == pytest.approx(0.5)          # pooled over the 5 pixels it would be 0.894
    assert a["delta1"] == 0.0                            # ratio 3/2 = 1.5 is not < 1.25
    assert mean["delta1"] == pytest.approx(0.5)
    assert mean_metrics([a, b])["rel"] == pytest.approx((0.5 + 0.0) / 2)
    with pytest.raises(UsageError, match="no image has valid ground-truth pixels"):
        mean_metrics([None, None])


def test_pooled_metrics_equal_the_metrics_of_all_pixels_at_once():
    rng = np.random.default_rng(3)
    gts = [rng.uniform(0.5, 9.0, (6, 7)), rng.uniform(0.5, 9.0, (3, 4)), rng.uniform(0.5, 9.0, (5, 5))]
    gts[2][:2] = 0.0                                                         # holes: fewer valid pixels
    preds = [g * rng.uniform(0.7, 1.4, g.shape) + 0.1 for g in gts]
    rows = [image_metrics(p, g, cap_m=10.0) for p, g in zip(preds, gts)]
    valid = [g > 1e-3 for g in gts]
    allp = np.concatenate([np.clip(p[v], 1e-3, 10.0) for p, v in zip(preds, valid)])
    allg = np.concatenate([g[v] for g, v in zip(gts, valid)])
    pooled = pooled_metrics(rows + [None])
    expected = compute_errors(allp, allg)                                    # one computation over 69 pixels
    assert sorted(pooled) == sorted(METRIC_NAMES)
    for k in METRIC_NAMES:
        assert pooled[k] == pytest.approx(expected[k], rel=1e-9), k
    # The small example above: pooled over its 5 pixels RMSE is sqrt(4 / 5), not the mean 0.5.
    a = image_metrics(np.full((2, 2), 3.0), np.full((2, 2), 2.0), cap_m=10.0)
    b = image_metrics(np.array([[5.0]]), np.array([[5.0]]), cap_m=10.0)
    assert pooled_metrics([a, b])["rmse_m"] == pytest.approx(math.sqrt(0.8))
    with pytest.raises(UsageError, match="no image has valid ground-truth pixels"):
        pooled_metrics([None])


def test_kitti_crops_match_the_published_fractions():
    h, w = 375, 1242
    garg = crop_mask((h, w), "garg")
    # monodepth2: rows int(0.40810811 h):int(0.99189189 h), cols int(0.03594771 w):int(0.96405229 w)
    assert garg.sum() == (371 - 153) * (1197 - 44)
    assert garg[153, 44] and not garg[152, 44] and not garg[153, 43] and garg[370, 1196] and not garg[371, 1196]
    eigen = crop_mask((h, w), "eigen")
    assert eigen.sum() == (int(0.91351351 * h) - int(0.3324324 * h)) * (int(0.96405229 * w) - int(0.0359477 * w))
    assert eigen[124, 44] and not eigen[123, 44]
    assert crop_mask((h, w), "none").all() and crop_mask((h, w), None).all()
    nyu = crop_mask((480, 640), "nyu")
    assert nyu.sum() == (471 - 45) * (601 - 41)
    assert set(CROPS) == {"garg", "eigen", "nyu"}


def test_crop_restricts_valid_pixels():
    gt = np.ones((375, 1242))
    pred = np.ones((375, 1242))
    pred[:100] = 50.0                                   # wrong only above the Garg crop (row 153)
    assert image_metrics(pred, gt, cap_m=80.0, crop="garg")["rmse_m"] == 0.0
    assert image_metrics(pred, gt, cap_m=80.0)["rmse_m"] > 10


def test_bad_inputs_are_usage_errors():
    with pytest.raises(UsageError, match="unknown crop 'middle'"):
        crop_mask((4, 4), "middle")
    with pytest.raises(UsageError, match="does not match ground truth of shape"):
        image_metrics(np.ones((2, 2)), np.ones((3, 3)), cap_m=10.0)
    with pytest.raises(UsageError, match="non-empty"):
        compute_errors(np.array([]), np.array([]))


def test_nonfinite_predictions_count_as_the_cap_and_are_counted():
    gt = np.array([[2.0, 4.0, 5.0], [0.0, 8.0, 1.0]])            # 0 = missing: its NaN does not count
    pred = np.array([[np.nan, np.inf, -np.inf], [np.nan, 8.0, 1.0]])
    m = image_metrics(pred, gt, cap_m=10.0)
    assert m["valid_pixels"] == 5 and m["nonfinite_pixels"] == 3
    capped = image_metrics(np.array([[10.0, 10.0, 10.0], [0.0, 8.0, 1.0]]), gt, cap_m=10.0)
    assert capped["nonfinite_pixels"] == 0
    for k in METRIC_NAMES:                                          # the metric itself is unchanged
        assert m[k] == pytest.approx(capped[k]), k


def test_median_scaling_runs_on_the_unclamped_prediction():
    gt = np.array([[1.0, 2.0], [3.0, 4.0]])
    m = image_metrics(4 * gt, gt, cap_m=10.0, median_scaling=True)   # 12 and 16 m are above the cap
    assert m["scale"] == pytest.approx(0.25) and m["rmse_m"] == pytest.approx(0.0, abs=1e-12)


def test_delta_thresholds_are_1_25_powers_exactly():
    g = np.ones(4)
    p = np.array([1.24, 1.5624, 1.9530, 1.9532])   # just under 1.25, 1.25^2 and 1.25^3 = 1.953125; just over
    e = compute_errors(p, g)
    assert (e["delta1"], e["delta2"], e["delta3"]) == (0.25, 0.5, 0.75)


def test_median_scaling_takes_the_median_of_the_prediction_clamped_at_min():
    # predictions at or below zero count as min_m in the scale (monodepth2 clamps before the median)
    g = np.full((1, 5), 2.0)
    p = np.array([[-3.0, -2.0, -1.0, 4.0, 4.0]])
    m = image_metrics(p, g, cap_m=10.0, min_m=0.5, median_scaling=True)
    assert m["scale"] == pytest.approx(2.0 / 0.5)


def test_eigen_crop_columns_at_other_kitti_widths():
    # KITTI frames are 1224-1242 wide; the crop's fractions decide the last column at each width
    cols = {w: np.flatnonzero(crop_mask((375, w), "eigen").any(axis=0)) for w in (1224, 1238, 1242)}
    assert [(c[0], c[-1]) for c in cols.values()] == [(43, 1179), (44, 1192), (44, 1196)]
    assert CROPS["eigen"] == (0.3324324, 0.91351351, 0.0359477, 0.96405229)
