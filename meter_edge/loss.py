"""METER's balanced loss (paper section III-B, as the authors released it). Torch.

    L = L_depth + L_grad + L_norm + L_SSIM
    L_depth = mean |p - g|
    L_grad  = (mean |dx_p - dx_g| + mean |dy_p - dy_g|) / lambda1          (3x3 Sobel)
    L_norm  = lambda2 * mean(1 - cos(n_p, n_g)),   n = (-dx, -dy, 1)
    L_SSIM  = lambda3 * (1 - SSIM(p, g)), 11x11 Gaussian window (sigma 1.5), no padding,
              value range L = the depth cap in the training unit (1000 for NYU in cm)

Every mean is over all pixels of the batch (SSIM's over its windows). Defaults
(:func:`default_loss_weights`, torch-free in :mod:`meter_edge.loss_weights`): lambda1 = 0.5;
lambda2 = lambda3 = 1, 10, 100 for a training unit of metres, decimetres, centimetres (1000 for
millimetres, by the same rule). The paper's equation 1 writes lambda1 as a factor; the release
divides by it, and so do we. The paper's equation 3 writes
L_grad as the gradient of the error, nabla_x|y - y_hat| + nabla_y|y - y_hat|; the release computes
the error of the gradients, |nabla y_hat - nabla y| per axis, and so do we (the formula above).

Two deliberate differences from the release, both only at the borders or holes:
  - Sobel gradients use replicate padding. The release pads with zeros, which makes the image
    frame an "edge" as high as the depth itself, so a constant offset would give non-zero
    gradient and normal terms; with replicate padding it gives exactly zero, as it should.
  - ``mask`` (optional; the release has none) excludes invalid ground truth: the ground truth's
    holes are filled with the (detached) prediction and every term is the release's formula on
    that target. A hole pixel thus has no error of its own, and every term is still a mean over
    all pixels, as in the release, so the balance between the four terms does not shift with
    the density of the ground truth (sparse KITTI): each term shrinks with it alike. (A mean of
    L_depth over the valid pixels alone would weight it 1/density against the others.) Holes do
    not go without gradient, though: the terms computed on windows see across a hole's edge.
    L_grad and L_norm (3x3 Sobel) compare the prediction's gradient with that of a target made
    of valid depth and the filled prediction at the hole pixels next to valid ones, which pulls
    the prediction there toward continuity with the valid depth: the hole pixels within 2 pixels
    of a valid one get gradient. L_SSIM's 11x11 windows reach 10 pixels into a hole, with small
    Gaussian weights. Deeper inside a hole no term gives gradient. Without a mask the loss is
    the release's formula.
"""
from typing import Dict, Optional

import torch
import torch.nn.functional as F
from torch import nn

from .errors import UsageError
from .loss_weights import STRUCTURE_WEIGHT_PER_UNIT, LossWeights, default_loss_weights  # noqa: F401 (re-exported)


def gaussian_window(size: int = 11, sigma: float = 1.5, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(1, 1, size, size) normalized 2-D Gaussian (outer product of the 1-D one), built in float64."""
    x = torch.arange(size, dtype=torch.float64) - size // 2
    g = torch.exp(-x ** 2 / (2.0 * sigma ** 2))
    g = g / g.sum()
    return (g[:, None] @ g[None, :]).to(dtype)[None, None]


def ssim(a: torch.Tensor, b: torch.Tensor, value_range: float, window_size: int = 11,
         sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of (B, 1, H, W) maps, Gaussian window, no padding (the window shrinks to the
    map when the map is smaller than 11 pixels), C1 = (0.01 L)^2, C2 = (0.03 L)^2."""
    size = min(window_size, a.shape[-2], a.shape[-1])
    win = gaussian_window(size, sigma, a.dtype).to(a.device)
    mu_a = F.conv2d(a, win)
    mu_b = F.conv2d(b, win)
    mu_aa, mu_bb, mu_ab = mu_a * mu_a, mu_b * mu_b, mu_a * mu_b
    var_a = F.conv2d(a * a, win) - mu_aa
    var_b = F.conv2d(b * b, win) - mu_bb
    cov = F.conv2d(a * b, win) - mu_ab
    c1 = (0.01 * value_range) ** 2
    c2 = (0.03 * value_range) ** 2
    ssim_map = ((2 * mu_ab + c1) * (2 * cov + c2)) / ((mu_aa + mu_bb + c1) * (var_a + var_b + c2))
    return ssim_map.mean()


def sobel(x: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) -> (B, 2, H, W): dx with kx = [[1,0,-1],[2,0,-2],[1,0,-1]], dy with kx^T.

    Replicate padding keeps the size and gives a constant map zero gradient everywhere.
    """
    kx = torch.tensor([[1.0, 0.0, -1.0], [2.0, 0.0, -2.0], [1.0, 0.0, -1.0]], dtype=x.dtype, device=x.device)
    k = torch.stack([kx, kx.t()])[:, None]                                   # (2, 1, 3, 3)
    return F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), k)


class BalancedLoss(nn.Module):
    """The balanced loss. ``forward(pred, gt, mask=None)`` -> dict of 0-d tensors:
    "loss" (the total to back-propagate) and "depth", "grad", "norm", "ssim" (each weighted).

    pred and gt: (B, 1, H, W) depth in the training unit. value_range: the SSIM L, the depth
    cap in that unit (1000 for 10 m in cm). Raises UsageError for mismatched shapes.
    """

    def __init__(self, value_range: float = 1000.0, weights: Optional[LossWeights] = None):
        super().__init__()
        if not value_range > 0:
            raise UsageError("SSIM value range must be positive (the depth cap in the training unit)")
        self.value_range = float(value_range)
        self.weights = weights or LossWeights()

    def forward(self, pred: torch.Tensor, gt: torch.Tensor,
                mask: Optional[torch.Tensor] = None) -> Dict[str, torch.Tensor]:
        if pred.shape != gt.shape or pred.dim() != 4 or pred.shape[1] != 1:
            raise UsageError("balanced loss needs prediction and target of the same (B, 1, H, W) shape, got %s and %s"
                             % (tuple(pred.shape), tuple(gt.shape)))
        w = self.weights
        if mask is not None:  # holes: the prediction itself, so no error of their own (module docstring)
            gt = torch.where(mask.bool(), gt, pred.detach())
        l_depth = torch.abs(pred - gt).mean()
        gp, gg = sobel(pred), sobel(gt)
        l_grad = (torch.abs(gp[:, 0] - gg[:, 0]).mean() + torch.abs(gp[:, 1] - gg[:, 1]).mean()) / w.lambda1
        ones = torch.ones_like(pred)
        n_p = torch.cat([-gp[:, :1], -gp[:, 1:], ones], dim=1)
        n_g = torch.cat([-gg[:, :1], -gg[:, 1:], ones], dim=1)
        # The z component is 1, so the norms never vanish: eps=0 as in the release is safe.
        l_norm = w.lambda2 * torch.abs(1 - F.cosine_similarity(n_p, n_g, dim=1, eps=0.0)).mean()
        l_ssim = w.lambda3 * (1 - ssim(pred, gt, self.value_range))
        total = l_depth + l_grad + l_norm + l_ssim
        return {"loss": total, "depth": l_depth, "grad": l_grad, "norm": l_norm, "ssim": l_ssim}
