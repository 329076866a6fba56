"""Multiply-accumulate counts in the two conventions of ../shared/spec/architecture.md.

paper:  the rule that reproduces the paper's MAC column (torchsummaryX's): for each leaf
        module with a ``weight``, ``weight.numel() * H_out * W_out`` for Conv2d and
        ConvTranspose2d, ``weight.numel()`` for anything else (Linear, BatchNorm, LayerNorm).
true:   conv ``weight.numel() * H_out * W_out``; transposed conv ``weight.numel() * H_in * W_in``
        (each input pixel scatters one kernel); Linear ``weight.numel() * tokens``; plus the two
        attention matmuls (q k^T and attn v), ``2 * tokens^2 * heads * head_dim`` per sequence.
        Normalization layers and element-wise ops are not MACs.
"""
from dataclasses import dataclass
from typing import List, Sequence, Tuple

import torch
from torch import nn

from .model import METER, Attention


@dataclass(frozen=True)
class LayerMACs:
    name: str
    kind: str
    output_shape: Tuple[int, ...]
    params: int
    macs_paper: int
    macs: int


@dataclass(frozen=True)
class MACReport:
    input_size: Tuple[int, int]
    output_size: Tuple[int, int]
    layers: Tuple[LayerMACs, ...]

    @property
    def macs_paper(self) -> int:
        return sum(layer.macs_paper for layer in self.layers)

    @property
    def macs(self) -> int:
        return sum(layer.macs for layer in self.layers)


def count_macs(model: METER, input_size: Sequence[int]) -> MACReport:
    """Run one (1, 3, H, W) forward with hooks and count MACs per leaf module."""
    h, w = (int(v) for v in input_size)
    rows: List[LayerMACs] = []
    hooks = []

    def leaf_hook(name):
        def hook(mod, inputs, output):
            x = inputs[0]
            weight = getattr(mod, "weight", None)
            if not isinstance(weight, torch.Tensor):
                return
            wn = weight.numel()
            if isinstance(mod, nn.Conv2d):
                paper = true = wn * output.shape[-2] * output.shape[-1]
            elif isinstance(mod, nn.ConvTranspose2d):
                paper = wn * output.shape[-2] * output.shape[-1]
                true = wn * x.shape[-2] * x.shape[-1]
            elif isinstance(mod, nn.Linear):
                paper, true = wn, wn * (x.numel() // x.shape[-1])
            else:  # BatchNorm, LayerNorm: counted by the paper's rule only
                paper, true = wn, 0
            rows.append(LayerMACs(name, type(mod).__name__, tuple(output.shape), wn + _bias(mod), paper, true))
        return hook

    def attention_hook(name):
        def hook(mod, inputs, output):
            b, p, n, _ = inputs[0].shape
            true = 2 * b * p * n * n * mod.heads * mod.head_dim
            rows.append(LayerMACs(name + ".matmul", "AttentionMatmul", tuple(output.shape), 0, 0, true))
        return hook

    for name, mod in model.named_modules():
        if isinstance(mod, Attention):
            hooks.append(mod.register_forward_hook(attention_hook(name)))
        elif not list(mod.children()):
            hooks.append(mod.register_forward_hook(leaf_hook(name)))
    try:
        with torch.no_grad():
            out = model(torch.zeros(1, 3, h, w))
    finally:
        for hk in hooks:
            hk.remove()
    return MACReport((h, w), (int(out.shape[-2]), int(out.shape[-1])), tuple(rows))


def _bias(mod: nn.Module) -> int:
    b = getattr(mod, "bias", None)
    return b.numel() if isinstance(b, torch.Tensor) else 0
