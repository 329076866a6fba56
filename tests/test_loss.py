"""The balanced loss: each term on cases with known values."""
import math

import numpy as np
import pytest
import torch

from meter_edge.errors import UsageError
from meter_edge.loss import BalancedLoss, LossWeights, default_loss_weights, gaussian_window, sobel, ssim


def _map(h=16, w=20, seed=0, scale=300.0):
    g = torch.Generator().manual_seed(seed)
    return 100.0 + scale * torch.rand(2, 1, h, w, generator=g, dtype=torch.float64)


def test_identical_maps_give_zero():
    gt = _map()
    t = BalancedLoss(1000.0)(gt.clone(), gt)
    assert float(t["depth"]) == 0.0 and float(t["grad"]) == 0.0
    assert float(t["norm"]) == pytest.approx(0.0, abs=1e-12)         # cos = 1 up to rounding
    assert float(t["ssim"]) == pytest.approx(0.0, abs=1e-9)        # SSIM(x, x) = 1
    assert float(t["loss"]) == pytest.approx(0.0, abs=1e-9)


def test_constant_offset_gives_l_depth_offset_and_zero_gradient_terms():
    gt = _map()
    t = BalancedLoss(1000.0)(gt + 10.0, gt)
    assert float(t["depth"]) == pytest.approx(10.0)
    assert float(t["grad"]) == pytest.approx(0.0, abs=1e-9)
    assert float(t["norm"]) == pytest.approx(0.0, abs=1e-12)
    assert float(t["ssim"]) > 0


def test_ssim_of_constant_maps_by_hand():
    # constant maps a and a + c: variances and covariance vanish, SSIM = (2a(a+c) + C1) / (a^2 + (a+c)^2 + C1)
    a, c, L = 100.0, 10.0, 1000.0
    c1 = (0.01 * L) ** 2
    expected = (2 * a * (a + c) + c1) / (a ** 2 + (a + c) ** 2 + c1)       # 22100 / 22200
    gt = torch.full((1, 1, 16, 16), a, dtype=torch.float64)
    assert float(ssim(gt + c, gt, L)) == pytest.approx(expected, rel=1e-12)
    t = BalancedLoss(L)(gt + c, gt)
    assert float(t["ssim"]) == pytest.approx(100 * (1 - expected), rel=1e-9)   # lambda3 = 100 (cm)
    assert float(t["loss"]) == pytest.approx(10.0 + 100 * (1 - expected), rel=1e-9)


def test_gradient_and_normal_terms_on_a_ramp():
    # pred = x (a ramp of slope 1 along the width), gt = 0. Sobel dx of the ramp: -8 inside,
    # -4 on the two border columns (replicate padding); dy = 0.
    w = 8
    pred = torch.arange(w, dtype=torch.float64).repeat(1, 1, 6, 1)
    gt = torch.zeros_like(pred)
    d = sobel(pred)
    assert torch.equal(d[0, 0, :, 1:-1], torch.full((6, w - 2), -8.0, dtype=torch.float64))
    assert torch.equal(d[0, 0, :, 0], torch.full((6,), -4.0, dtype=torch.float64))
    assert torch.count_nonzero(d[0, 1]) == 0
    t = BalancedLoss(1000.0, LossWeights(0.5, 100.0, 100.0))(pred, gt)
    mean_abs_dx = ((w - 2) * 8 + 2 * 4) / w                                     # 7
    assert float(t["grad"]) == pytest.approx(mean_abs_dx / 0.5)                 # divided by lambda1
    # normals (8, 0, 1) or (4, 0, 1) against (0, 0, 1): cos = 1/sqrt(65), 1/sqrt(17)
    mean_1mcos = ((w - 2) * (1 - 1 / math.sqrt(65)) + 2 * (1 - 1 / math.sqrt(17))) / w
    assert float(t["norm"]) == pytest.approx(100.0 * mean_1mcos)
    assert float(t["depth"]) == pytest.approx((w - 1) / 2)
    assert float(t["loss"]) == pytest.approx(float(t["depth"] + t["grad"] + t["norm"] + t["ssim"]))


def test_weights_are_configurable_and_defaults_follow_the_unit():
    assert default_loss_weights("cm") == LossWeights(0.5, 100.0, 100.0)
    assert default_loss_weights("dm") == LossWeights(0.5, 10.0, 10.0)
    assert default_loss_weights("m") == LossWeights(0.5, 1.0, 1.0)
    with pytest.raises(UsageError, match="no default loss weights for unit 'furlong'"):
        default_loss_weights("furlong")
    pred, gt = _map(seed=1), _map(seed=2)
    base = BalancedLoss(1000.0, LossWeights(0.5, 100.0, 100.0))(pred, gt)
    other = BalancedLoss(1000.0, LossWeights(1.0, 10.0, 1.0))(pred, gt)
    assert float(other["grad"]) == pytest.approx(float(base["grad"]) / 2)
    assert float(other["norm"]) == pytest.approx(float(base["norm"]) / 10)
    assert float(other["ssim"]) == pytest.approx(float(base["ssim"]) / 100)
    assert float(other["depth"]) == pytest.approx(float(base["depth"]))


def test_mask_ignores_invalid_ground_truth():
    gt = _map()
    pred = gt.clone()
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[:, :, 3:7, 5:9] = False
    gt_holes = gt.clone()
    gt_holes[~mask] = 0.0                    # missing measurements
    t = BalancedLoss(1000.0)(pred, gt_holes, mask)
    assert float(t["loss"]) == pytest.approx(0.0, abs=1e-9)          # holes cost nothing
    t = BalancedLoss(1000.0)(pred + 5.0, gt_holes, mask)
    assert float(t["depth"]) == pytest.approx(5.0 * 304 / 320)  # holes: no error, counted in the mean
    unmasked = BalancedLoss(1000.0)(pred, gt_holes)
    assert float(unmasked["depth"]) > 10 and float(unmasked["grad"]) > 10


def test_mask_is_the_release_formula_on_holes_filled_with_the_prediction():
    # Every term, L_depth included, is a mean over all pixels: the terms' balance does not
    # depend on how dense the ground truth is.
    gt, pred = _map(seed=5), _map(seed=6)
    mask = torch.rand(gt.shape, generator=torch.Generator().manual_seed(7), dtype=torch.float64) < 0.3  # sparse
    holes = torch.where(mask, gt, torch.zeros_like(gt))
    t = BalancedLoss(1000.0)(pred, holes, mask)
    filled = BalancedLoss(1000.0)(pred, torch.where(mask, gt, pred))
    for k in ("loss", "depth", "grad", "norm", "ssim"):
        assert float(t[k]) == pytest.approx(float(filled[k]), rel=1e-12), k
    assert float(t["depth"]) == pytest.approx(float((pred - gt).abs()[mask].sum()) / gt.numel(), rel=1e-12)


def test_hole_gradient_reaches_only_the_pixels_near_valid_ones():
    # A 24x24 hole in a 40x40 map: L_depth gives no hole pixel gradient; the Sobel terms reach 2
    # pixels into the hole, SSIM's 11x11 windows 10 (weakly); the centre gets none.
    g = torch.Generator().manual_seed(8)
    gt = 100.0 + 300.0 * torch.rand(1, 1, 40, 40, generator=g, dtype=torch.float64)
    pred0 = 100.0 + 300.0 * torch.rand(1, 1, 40, 40, generator=g, dtype=torch.float64)
    mask = torch.ones_like(gt, dtype=torch.bool)
    mask[..., 8:32, 8:32] = False

    def ring_max(grad, k):  # hole pixels k pixels (Chebyshev) from the nearest valid one
        inner = torch.zeros(40, 40, dtype=torch.bool)
        inner[7 + k:33 - k, 7 + k:33 - k] = True
        inner[8 + k:32 - k, 8 + k:32 - k] = False
        return float(grad[0, 0][inner].abs().max())

    for term, reach in (("depth", 0), ("grad", 2), ("norm", 2), ("ssim", 10)):
        pred = pred0.clone().requires_grad_(True)
        BalancedLoss(1000.0)(pred, gt * mask, mask)[term].backward()
        if reach:
            assert ring_max(pred.grad, 1) > 1e-4 and ring_max(pred.grad, reach) > 1e-9, term
        assert ring_max(pred.grad, reach + 1) < 1e-15, term
        assert ring_max(pred.grad, 12) < 1e-15, term


def test_gradients_flow_and_window():
    pred = _map(seed=3).float().requires_grad_(True)
    t = BalancedLoss(1000.0)(pred, _map(seed=4).float())
    t["loss"].backward()
    assert pred.grad is not None and torch.isfinite(pred.grad).all() and pred.grad.abs().sum() > 0
    win = gaussian_window(11, 1.5)
    assert win.shape == (1, 1, 11, 11) and float(win.sum()) == pytest.approx(1.0, rel=1e-6)
    assert float(win[0, 0, 5, 5] / win[0, 0, 5, 6]) == pytest.approx(math.exp(1 / (2 * 1.5 ** 2)), rel=1e-5)
    with pytest.raises(UsageError, match="same \\(B, 1, H, W\\) shape"):
        BalancedLoss()(pred, pred[:, :, :4])


def test_ssim_of_a_3x3_map_by_hand():
    # a 3x3 map is one window: SSIM is the formula on the Gaussian-weighted (sigma 1.5) mean,
    # variances and covariance of the nine values, with C1 = (0.01 L)^2 and C2 = (0.03 L)^2
    a = np.array([[1.0, 2.0, 0.5], [3.0, 4.0, 1.0], [2.5, 0.0, 3.5]])
    b = np.array([[2.0, 2.0, 1.0], [2.0, 6.0, 0.5], [3.0, 1.0, 2.0]])
    L = 10.0
    g = np.exp(-(np.arange(3) - 1.0) ** 2 / (2 * 1.5 ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    ma, mb = (w * a).sum(), (w * b).sum()
    va, vb, cov = (w * a * a).sum() - ma ** 2, (w * b * b).sum() - mb ** 2, (w * a * b).sum() - ma * mb
    c1, c2 = (0.01 * L) ** 2, (0.03 * L) ** 2
    expected = (2 * ma * mb + c1) * (2 * cov + c2) / ((ma ** 2 + mb ** 2 + c1) * (va + vb + c2))
    got = float(ssim(torch.tensor(a)[None, None], torch.tensor(b)[None, None], L))
    assert got == pytest.approx(expected, rel=1e-12) and 0.3 < expected < 0.9
