"""The METER variants: one table, as the authors' released checkpoints define them.

Source: ../shared/spec/architecture.md (channel tables) and checkpoints.json (keys, shapes).
Torch-free, so the device runtime and ``info`` can read it.
"""
from dataclasses import dataclass
from typing import Dict, Tuple

from .errors import UsageError


@dataclass(frozen=True)
class VariantConfig:
    """Widths of one METER variant.

    channels: ch[0..10] of the encoder (paper Table I's C1..C6 are ch[0,1,2,6,8,10]).
    dims:     transformer width of the three METER blocks.
    expansion: MobileNetV2 expansion factor.
    decoder:  D7..D10, widths of the decoder's input conv and three up blocks.
    mlp_ratios: feed-forward width / dim per METER block.
    params:   trainable parameters of the official checkpoint (a test recounts them).
    """

    name: str
    channels: Tuple[int, ...]
    dims: Tuple[int, int, int]
    expansion: int
    decoder: Tuple[int, int, int, int]
    params: int
    mlp_ratios: Tuple[int, int, int] = (2, 4, 4)
    heads: int = 4
    head_dim: int = 8


VARIANTS = {
    # 0.7M: the paper's Jetson headline model (25.8 fps on TX1 at NYU size)
    "xxs": VariantConfig("xxs", (16, 16, 24, 24, 48, 48, 64, 64, 80, 80, 160),
                         (64, 80, 96), 2, (64, 32, 16, 8), 713_464),
    # 1.4M
    "xs": VariantConfig("xs", (16, 32, 48, 48, 64, 64, 80, 80, 96, 96, 192),
                        (96, 120, 144), 4, (128, 64, 32, 16), 1_449_760),
    # 3.3M
    "s": VariantConfig("s", (16, 32, 64, 64, 96, 96, 128, 128, 160, 160, 320),
                       (144, 192, 240), 4, (128, 64, 32, 16), 3_295_168),
}  # type: Dict[str, VariantConfig]

# A tiny variant with the same code path, so tests run the real model in milliseconds
# (timm's test_vit idea). Not an official model: no checkpoint, not offered by the CLI.
TEST_VARIANT = VariantConfig("test", (8, 8, 8, 8, 8, 8, 8, 8, 8, 8, 16),
                             (16, 16, 16), 2, (16, 8, 8, 8), 0)

VARIANT_NAMES = tuple(VARIANTS)


def get_variant(name: str) -> VariantConfig:
    """Return the variant called ``name`` (case-insensitive); raise UsageError listing valid ones."""
    key = str(name).strip().lower()
    if key == TEST_VARIANT.name:
        return TEST_VARIANT
    try:
        return VARIANTS[key]
    except KeyError:
        raise UsageError("unknown variant %r: choose one of %s" % (name, ", ".join(VARIANT_NAMES))) from None
