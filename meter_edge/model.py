"""METER in PyTorch, with module names equal to the official checkpoints' keys.

``load_state_dict(strict=True)`` of the authors' files works as is, and a state dict this
module saves is in their layout. Shapes follow ../shared/spec/architecture.md; comments give
tensor shapes at each step for B images of H x W.
"""
from typing import Optional, Union

import torch
import torch.nn.functional as F
from torch import nn

from .errors import InputSizeError
from .sizes import check_input_size
from .variants import VariantConfig, get_variant


class SeparableConv(nn.Module):
    """A 3x3 full conv (named ``depthwise`` in the checkpoints, yet groups=1) then a 1x1 conv."""

    def __init__(self, cin: int, cout: int, stride: int = 1):
        super().__init__()
        self.depthwise = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.pointwise = nn.Conv2d(cout, cout, 1, bias=False)

    def forward(self, x):
        return self.pointwise(self.depthwise(x))


def conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """``X.0.depthwise``, ``X.0.pointwise``, ``X.1`` BN, ReLU."""
    return nn.Sequential(SeparableConv(cin, cout, stride), nn.BatchNorm2d(cout), nn.ReLU())


def conv1x1_block(cin: int, cout: int) -> nn.Sequential:
    """``X.0`` 1x1 conv, ``X.1`` BN, ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())


class MV2Block(nn.Module):
    """MobileNetV2 inverted residual: ``conv.{0,1,3,4,6,7}``."""

    def __init__(self, cin: int, cout: int, stride: int, expansion: int):
        super().__init__()
        hidden = cin * expansion
        self.use_residual = stride == 1 and cin == cout
        self.conv = nn.Sequential(
            nn.Conv2d(cin, hidden, 1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, stride, 1, groups=hidden, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(),
            nn.Conv2d(hidden, cout, 1, bias=False), nn.BatchNorm2d(cout),
        )

    def forward(self, x):
        y = self.conv(x)
        return x + y if self.use_residual else y


class PreNorm(nn.Module):
    def __init__(self, dim: int, fn: nn.Module):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fn = fn

    def forward(self, x):
        return self.fn(self.norm(x))


class Attention(nn.Module):
    """Multi-head self-attention over each of the 4 patch-offset sequences."""

    def __init__(self, dim: int, heads: int, head_dim: int):
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.head_dim = head_dim
        self.scale = head_dim ** -0.5
        self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim), nn.Dropout(0.0))

    def forward(self, x):
        b, p, n, _ = x.shape                                           # (B, 4, N, dim)
        qkv = self.to_qkv(x).reshape(b, p, n, 3, self.heads, self.head_dim)
        q, k, v = qkv.permute(3, 0, 1, 4, 2, 5).unbind(0)            # each (B, 4, heads, N, hd)
        attn = torch.softmax((q @ k.transpose(-1, -2)) * self.scale, dim=-1)  # (B, 4, heads, N, N)
        out = (attn @ v).permute(0, 1, 3, 2, 4).reshape(b, p, n, -1)  # (B, 4, N, heads*hd)
        return self.to_out(out)


class FeedForward(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        # net.0 Linear, net.1 ReLU, net.2 Dropout, net.3 Linear, net.4 Dropout (checkpoint indices)
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Dropout(0.0),
                                 nn.Linear(hidden, dim), nn.Dropout(0.0))

    def forward(self, x):
        return self.net(x)


class Transformer(nn.Module):
    """One pre-norm layer: ``layers.0.0`` attention, ``layers.0.1`` feed-forward."""

    def __init__(self, dim: int, mlp: int, heads: int, head_dim: int):
        super().__init__()
        self.layers = nn.ModuleList([nn.ModuleList([
            PreNorm(dim, Attention(dim, heads, head_dim)),
            PreNorm(dim, FeedForward(dim, mlp)),
        ])])

    def forward(self, x):
        for attn, ff in self.layers:
            x = attn(x) + x
            x = ff(x) + x
        return x


def unfold_patches(x):
    """(B, dim, 2h, 2w) -> (B, 4, h*w, dim): each of the 4 offsets of a 2x2 patch is a sequence."""
    b, d, hh, ww = x.shape
    h, w = hh // 2, ww // 2
    x = x.reshape(b, d, h, 2, w, 2)                                    # (B, dim, h, ph, w, pw)
    return x.permute(0, 3, 5, 2, 4, 1).reshape(b, 4, h * w, d)


def fold_patches(x, h: int, w: int):
    """Inverse of :func:`unfold_patches`: (B, 4, h*w, dim) -> (B, dim, 2h, 2w)."""
    b, _, _, d = x.shape
    x = x.reshape(b, 2, 2, h, w, d)                                    # (B, ph, pw, h, w, dim)
    return x.permute(0, 5, 3, 1, 4, 2).reshape(b, d, h * 2, w * 2)


class METERBlock(nn.Module):
    """conv1 (3x3 block), conv2 (1x1 -> dim), transformer on 2x2 patches, conv3 (1x1 -> C),
    concat with the input, conv4 (3x3 block 2C -> C)."""

    def __init__(self, channels: int, dim: int, mlp: int, heads: int, head_dim: int):
        super().__init__()
        self.conv1 = conv_block(channels, channels)
        self.conv2 = conv1x1_block(channels, dim)
        self.transformer = Transformer(dim, mlp, heads, head_dim)
        self.conv3 = conv1x1_block(dim, channels)
        self.conv4 = conv_block(2 * channels, channels)

    def forward(self, x):
        y = self.conv2(self.conv1(x))                                  # (B, dim, H, W)
        h, w = y.shape[-2] // 2, y.shape[-1] // 2
        y = self.transformer(unfold_patches(y))                        # (B, 4, h*w, dim)
        y = self.conv3(fold_patches(y, h, w))                          # (B, C, H, W)
        return self.conv4(torch.cat([y, x], dim=1))                    # (B, C, H, W)


class Encoder(nn.Module):
    def __init__(self, cfg: VariantConfig):
        super().__init__()
        ch, e = cfg.channels, cfg.expansion
        self.conv1 = conv_block(3, ch[0], stride=2)
        self.mv2 = nn.ModuleList([
            MV2Block(ch[0], ch[1], 1, e),
            MV2Block(ch[1], ch[2], 2, e),
            MV2Block(ch[2], ch[3], 1, e),
            MV2Block(ch[2], ch[3], 1, e),
            MV2Block(ch[3], ch[4], 2, e),
            MV2Block(ch[5], ch[6], 2, e),
            MV2Block(ch[7], ch[8], 2, e),
        ])
        self.mvit = nn.ModuleList([
            METERBlock(ch[5], cfg.dims[0], cfg.dims[0] * cfg.mlp_ratios[0], cfg.heads, cfg.head_dim),
            METERBlock(ch[7], cfg.dims[1], cfg.dims[1] * cfg.mlp_ratios[1], cfg.heads, cfg.head_dim),
            METERBlock(ch[9], cfg.dims[2], cfg.dims[2] * cfg.mlp_ratios[2], cfg.heads, cfg.head_dim),
        ])
        self.conv2 = conv1x1_block(ch[9], ch[10])

    def forward(self, x):
        y0 = self.conv1(x)                                             # (B, ch0, H/2, W/2)
        y1 = self.mv2[1](self.mv2[0](y0))                              # (B, ch2, H/4, W/4)
        y2 = self.mv2[4](self.mv2[3](self.mv2[2](y1)))                 # (B, ch4, H/8, W/8)
        y3 = self.mv2[5](self.mvit[0](y2))                             # (B, ch6, H/16, W/16)
        t = self.mv2[6](self.mvit[1](y3))                              # (B, ch8, H/32, W/32)
        t = self.conv2(self.mvit[2](t))                                # (B, ch10, H/32, W/32)
        return t, y1, y2, y3


def pad_skip(skip, h: int, w: int):
    """Zero-pad a decoder skip (B, C, h', w') to (B, C, h, w) as the official code does: its
    width gets one zero column on the left, then the rest on the right. Height is padded the
    same way (top, then bottom): it never differs at the official sizes, and it lets every size
    that passes the unfold run."""
    dh, dw = h - skip.shape[-2], w - skip.shape[-1]
    if dw or dh:
        skip = F.pad(skip, (min(dw, 1), dw - min(dw, 1), min(dh, 1), dh - min(dh, 1)))
    return skip


class UpBlock(nn.Module):
    """Transposed conv x2, zero-pad the skip to match, concat, 3x3+1x1 conv, ReLU."""

    def __init__(self, cin: int, cout: int, skip: int):
        super().__init__()
        self.conv2d_transpose = nn.ConvTranspose2d(cin, cout, 3, 2, 1, output_padding=1, bias=False)
        self.end_up_layer = nn.Sequential(SeparableConv(cout + skip, cout), nn.ReLU())

    def forward(self, x, skip):
        x = self.conv2d_transpose(x)                                   # (B, cout, 2h, 2w)
        skip = pad_skip(skip, x.shape[-2], x.shape[-1])
        return self.end_up_layer(torch.cat([x, skip], dim=1))


class Decoder(nn.Module):
    def __init__(self, cfg: VariantConfig):
        super().__init__()
        ch, d = cfg.channels, cfg.decoder
        self.conv2d_in = nn.Conv2d(ch[10], d[0], 1, bias=False)
        self.ups_block_1 = UpBlock(d[0], d[1], ch[6])
        self.ups_block_2 = UpBlock(d[1], d[2], ch[4])
        self.ups_block_3 = UpBlock(d[2], d[3], ch[2])
        self.conv2d_out = nn.Conv2d(d[3], 1, 3, 1, 1, bias=False)

    def forward(self, t, y1, y2, y3):
        d = self.conv2d_in(t)                                          # (B, D7, H/32, W/32)
        d = self.ups_block_1(d, y3)                                    # (B, D8, H/16, W/16)
        d = self.ups_block_2(d, y2)                                    # (B, D9, H/8, W/8)
        d = self.ups_block_3(d, y1)                                    # (B, D10, H/4, W/4)
        return self.conv2d_out(d)                                      # (B, 1, H/4, W/4)


class METER(nn.Module):
    """METER: RGB (B, 3, H, W) normalized as the model card says -> depth (B, 1, h, w) in the
    checkpoint's unit, h = 2 * ceil(H / 8). No final activation."""

    def __init__(self, cfg: VariantConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    @property
    def variant(self) -> str:
        return self.cfg.name

    def forward(self, x):
        if not torch.jit.is_tracing() and not torch.compiler.is_compiling():
            if x.dim() != 4 or x.shape[1] != 3:
                raise InputSizeError("METER takes (B, 3, H, W) input, got %s" % (tuple(x.shape),))
            check_input_size(x.shape[-2:])
        return self.decoder(*self.encoder(x))


def count_trainable_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def create_model(variant: str, *, weights: Optional[Union[str, "object"]] = None) -> METER:
    """Build METER ``variant`` ("s", "xs", "xxs") in eval mode.

    weights: None (random init), a checkpoint path, or an official name such as "nyu-xxs"
    (resolved through the cache, see :mod:`meter_edge.weights`). Raises UsageError for an
    unknown variant, CheckpointError for a file that does not fit, WeightsNotFoundError for an
    official name that is not cached.
    """
    cfg = get_variant(variant)
    model = METER(cfg)
    if weights is not None:
        from .checkpoints import load_weights_into

        load_weights_into(model, weights)
    return model.eval()
