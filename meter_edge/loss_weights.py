"""The balanced loss's weights and their defaults per training unit (:mod:`meter_edge.loss`).
Torch-free, so that `train --help` can name them on a device install."""
import math
from dataclasses import dataclass

from .errors import UsageError

# lambda2 = lambda3 per training unit (the paper: 1, 10, 100 for m, dm, cm).
STRUCTURE_WEIGHT_PER_UNIT = {"m": 1.0, "dm": 10.0, "cm": 100.0, "mm": 1000.0}


@dataclass(frozen=True)
class LossWeights:
    """lambda1 divides the gradient term; lambda2, lambda3 multiply the normal and SSIM terms."""

    lambda1: float = 0.5
    lambda2: float = 100.0
    lambda3: float = 100.0

    def __post_init__(self):
        values = (self.lambda1, self.lambda2, self.lambda3)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            raise UsageError("loss weights must be finite numbers, got %r" % (values,))
        if not self.lambda1 > 0:
            raise UsageError("loss weight lambda1 divides the gradient term: it must be positive, got %r" % self.lambda1)
        if self.lambda2 < 0 or self.lambda3 < 0:
            raise UsageError("loss weights lambda2 and lambda3 scale the normal and SSIM terms: they must be 0 or "
                             "more, got %r and %r" % (self.lambda2, self.lambda3))


def default_loss_weights(unit: str) -> LossWeights:
    """The paper's weights for a training unit ("m", "dm", "cm", "mm"); UsageError otherwise."""
    if unit not in STRUCTURE_WEIGHT_PER_UNIT:
        raise UsageError("no default loss weights for unit %r: use one of %s"
                         % (unit, ", ".join(STRUCTURE_WEIGHT_PER_UNIT)))
    w = STRUCTURE_WEIGHT_PER_UNIT[unit]
    return LossWeights(LossWeights.lambda1, w, w)
