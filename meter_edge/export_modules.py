"""Export-only rewrites of METER into an equivalent form that ONNX Runtime runs faster.

``meter_edge.model`` stays the reference (it matches the authors' checkpoints); this module
builds, from a loaded METER, modules that compute the same function with a graph layout that
needs fewer Transpose nodes around the transformer:

* The 2x2 unfold + conv2 (1x1 conv, BN, ReLU) becomes ONE 2x2 stride-2 conv whose 4*dim output
  channels are the four patch offsets: (B, C, 2h, 2w) -> (B, 4*dim, h, w) == (B, 4, dim, N).
  A Transpose of the last two axes gives (B, 4, N, dim); onnxruntime's 6-D unfold permute
  with an inner axis of 2 is its slowest Transpose.
* conv3 (1x1 conv, BN, ReLU) runs as a Linear on the tokens (C < dim: fewer values to move),
  then (B, 4, N, C) -> (B, C, 4, N) and DepthToSpace (CRD) fold the patches back.
* ``attention="tokens"`` (the default) replaces both bullets above: conv2 stays a 1x1 conv
  (a quarter of the 2x2 conv's MACs) and the unfold to token-major (B, N*4, dim) tokens is two
  cheap Transposes (a per-image 2-D one, then one moving whole 2*dim rows) instead of the
  6-D one; the fold is the same two in reverse (no DepthToSpace). LayerNorm stays fusable
  (onnxruntime pushed the (B, 4, N, dim) form's Transpose into norm1 and un-fused it), q, k, v
  are three MatMuls (no Split/Squeeze, k comes out transposed), the scale is in the q weights.
  Fastest measured form.
* ``attention="reference"`` (the previous default): (B, 4, N, dim) tokens with the reference
  Attention; ``"per_head"``: q, k, v from one broadcast MatMul with per-head weights (no
  head-split permutes; measured no faster, its broadcast MatMuls cost what the permutes saved).

Measured alternatives that lost (benchmarks/export_speed.md): a fully channel-first
transformer (W @ x MatMuls, LayerNorm over axis 2: no Gemm/LayerNorm fusion in onnxruntime)
and a 2x2 stride-2 ConvTranspose for the fold (4x the MACs of conv3).

Everything is exact in real arithmetic; in float32 the sums run in another order, so results
differ by rounding only (the gate measures it). Torch side (host only).
"""
import torch
import torch.nn.functional as F
from torch import nn

from .model import METER, METERBlock, Transformer

NORMALIZATIONS_IN_GRAPH = ("standardize", "unit", "imagenet")


def fold_bn(weight: torch.Tensor, bias, bn: nn.BatchNorm2d):
    """(W, b) of a conv followed by eval-mode BN, as one conv: W * s, (b - mean) * s + beta."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    b = bias if bias is not None else torch.zeros_like(bn.running_mean)
    shape = (-1,) + (1,) * (weight.dim() - 1)
    return weight * s.reshape(shape), (b - bn.running_mean) * s + bn.bias


class FastAttention(nn.Module):
    """:class:`meter_edge.model.Attention` without the head-split permute: q, k and v of every
    head come out of ONE broadcast MatMul with per-head weights (3*heads, dim, hd), already in
    (B, 4, heads, N, hd) layout; the 1/sqrt(hd) scale is folded into the query weights."""

    def __init__(self, attn):
        super().__init__()
        self.heads, self.head_dim = attn.heads, attn.head_dim
        inner = attn.heads * attn.head_dim
        w = attn.to_qkv.weight.detach().clone()                       # (3*inner, dim), rows t*inner + h*hd + e
        w[:inner] *= attn.scale
        dim = w.shape[1]
        w = w.reshape(3 * attn.heads, attn.head_dim, dim).transpose(1, 2)  # (3*heads, dim, hd)
        self.w_qkv = nn.Parameter(w.contiguous(), requires_grad=False)
        out = attn.to_out[0]
        wo = out.weight.detach().t().reshape(attn.heads, attn.head_dim, -1)         # (heads, hd, dim)
        self.w_out = nn.Parameter(wo.contiguous(), requires_grad=False)
        self.b_out = nn.Parameter(out.bias.detach().clone(), requires_grad=False)

    def forward(self, x):
        b, p, n, d = x.shape                                          # (B, 4, N, dim)
        qkv = torch.matmul(x.unsqueeze(2), self.w_qkv)                # (B, 4, 3*heads, N, hd)
        q, k, v = torch.split(qkv, self.heads, dim=2)                 # each (B, 4, heads, N, hd)
        attn = torch.softmax(torch.matmul(q, k.transpose(-1, -2)), dim=-1)  # (B, 4, heads, N, N)
        o = torch.matmul(attn, v)                                     # (B, 4, heads, N, hd)
        return torch.matmul(o, self.w_out).sum(dim=2) + self.b_out    # (B, 4, N, dim)


class FastTransformer(nn.Module):
    """:class:`meter_edge.model.Transformer` with :class:`FastAttention` (same LayerNorms and MLP)."""

    def __init__(self, t: Transformer, attention: str = "reference"):
        super().__init__()
        (attn_pre, ff_pre), = t.layers
        self.norm1 = attn_pre.norm
        self.attn = attn_pre.fn if attention == "reference" else FastAttention(attn_pre.fn)
        self.norm2, self.ff = ff_pre.norm, ff_pre.fn

    def forward(self, x):                                             # (B, 4, N, dim)
        x = self.attn(self.norm1(x)) + x
        return self.ff(self.norm2(x)) + x


class TokenAttention(nn.Module):
    """:class:`meter_edge.model.Attention` on tokens in token-major layout: (B, N*4, dim), token
    n*4 + p is patch offset p of position n. q, k and v come from three Linears on row slices
    of to_qkv (no Split/Squeeze), k is produced already transposed (B, 4, heads, hd, N), and
    the 1/sqrt(hd) scale is folded into the q weights."""

    def __init__(self, attn):
        super().__init__()
        self.heads, self.head_dim = attn.heads, attn.head_dim
        inner = attn.heads * attn.head_dim
        w = attn.to_qkv.weight.detach()                                   # (3*inner, dim)
        self.to_q = nn.Linear(w.shape[1], inner, bias=False)
        self.to_k = nn.Linear(w.shape[1], inner, bias=False)
        self.to_v = nn.Linear(w.shape[1], inner, bias=False)
        self.to_q.weight.data.copy_(w[:inner] * attn.scale)
        self.to_k.weight.data.copy_(w[inner:2 * inner])
        self.to_v.weight.data.copy_(w[2 * inner:])
        self.to_out = attn.to_out[0]

    def forward(self, x, b: int):
        p = 4                                                             # x: (B, N*4, dim)
        n = x.shape[1] // p
        hs, hd = self.heads, self.head_dim
        q = self.to_q(x).reshape(b, n, p, hs, hd).permute(0, 2, 3, 1, 4)  # (B, 4, heads, N, hd)
        k = self.to_k(x).reshape(b, n, p, hs, hd).permute(0, 2, 3, 4, 1)  # (B, 4, heads, hd, N)
        v = self.to_v(x).reshape(b, n, p, hs, hd).permute(0, 2, 3, 1, 4)  # (B, 4, heads, N, hd)
        attn = torch.softmax(torch.matmul(q, k), dim=-1)                  # (B, 4, heads, N, N)
        o = torch.matmul(attn, v).permute(0, 3, 1, 2, 4).reshape(b, n * p, hs * hd)  # (B, N*4, inner)
        return self.to_out(o)


class TokenTransformer(nn.Module):
    """:class:`meter_edge.model.Transformer` on (B, N*4, dim) tokens (LayerNorm and MLP act per
    token, so only the attention needs the layout). 3-D on purpose: the exported graph keeps
    MatMul+Add (onnxruntime fuses them to Gemm; a 2-D form would export ONNX Gemm)."""

    def __init__(self, t: Transformer):
        super().__init__()
        (attn_pre, ff_pre), = t.layers
        self.norm1, self.attn = attn_pre.norm, TokenAttention(attn_pre.fn)
        self.norm2, self.ff = ff_pre.norm, ff_pre.fn

    def forward(self, x, b: int):                                     # (B, N*4, dim)
        x = self.attn(self.norm1(x), b) + x
        return self.ff(self.norm2(x)) + x


class FastMETERBlock(nn.Module):
    """:class:`meter_edge.model.METERBlock` with cheaper unfold/fold (``attention="tokens"``:
    see the module docstring; the other forms as follows).

    unfold + conv2 (1x1, BN, ReLU): one 2x2 stride-2 conv to 4*dim channels (offset p = ph*2+pw
    in channel block p), then a last-two-axes Transpose to (B, 4, N, dim).
    conv3 (1x1, BN, ReLU) + fold: a Linear dim -> C on the tokens (fewer channels to move), a
    Transpose to (B, C, 4, N) and DepthToSpace (CRD, torch's pixel_shuffle) to (B, C, 2h, 2w).
    """

    def __init__(self, blk: METERBlock, attention: str = "reference"):
        super().__init__()
        self.tokens = attention == "tokens"
        self.conv1 = blk.conv1
        self.conv4 = blk.conv4
        c2, bn2 = blk.conv2[0], blk.conv2[1]
        w2, b2 = fold_bn(c2.weight.detach()[:, :, 0, 0], None, bn2)    # (dim, C), (dim,)
        dim, cin = w2.shape
        if self.tokens:
            self.unfold_1x1 = nn.Conv2d(cin, dim, 1, bias=True)             # conv2 with BN folded
            self.unfold_1x1.weight.data.copy_(w2[:, :, None, None])
            self.unfold_1x1.bias.data.copy_(b2)
        else:
            wu = torch.zeros(4 * dim, cin, 2, 2)
            for ph in range(2):
                for pw in range(2):
                    p = ph * 2 + pw
                    wu[p * dim:(p + 1) * dim, :, ph, pw] = w2
            self.unfold_conv = nn.Conv2d(cin, 4 * dim, 2, 2, bias=True)
            self.unfold_conv.weight.data.copy_(wu)
            self.unfold_conv.bias.data.copy_(b2.repeat(4))
        self.dim = dim
        self.transformer = TokenTransformer(blk.transformer) if self.tokens \
            else FastTransformer(blk.transformer, attention)
        c3, bn3 = blk.conv3[0], blk.conv3[1]
        w3, b3 = fold_bn(c3.weight.detach()[:, :, 0, 0], None, bn3)    # (C, dim), (C,)
        self.fold_linear = nn.Linear(dim, w3.shape[0])
        self.fold_linear.weight.data.copy_(w3)
        self.fold_linear.bias.data.copy_(b3)

    def forward(self, x):
        y = self.conv1(x)                                             # (B, C, 2h, 2w)
        b, _, hh, ww = y.shape
        h, w = hh // 2, ww // 2
        if self.tokens:
            # Token-major unfold with two cheap Transposes instead of the 6-D one: (B, dim, 2h*2w)
            # -> (B, 2h*2w, dim) is a plain 2-D transpose per image, and (h, ph, w, pw*dim) ->
            # (h, w, ph, pw*dim) moves whole 2*dim rows. Token n*4 + p = position n, offset p.
            d = self.dim
            t = torch.relu(self.unfold_1x1(y)).reshape(b, d, hh * ww).transpose(1, 2)  # (B, 2h*2w, dim)
            t = t.reshape(b, h, 2, w, 2 * d).transpose(2, 3).reshape(b, h * w * 4, d)  # (B, N*4, dim)
            t = torch.relu(self.fold_linear(self.transformer(t, b)))  # (B, N*4, C)
            c = t.shape[-1]
            t = t.reshape(b, h, w, 2, 2 * c).transpose(2, 3).reshape(b, hh * ww, c)  # (B, 2h*2w, C)
            y = t.transpose(1, 2).reshape(b, c, hh, ww)               # (B, C, 2h, 2w)
            return self.conv4(torch.cat([y, x], dim=1))
        t = torch.relu(self.unfold_conv(y))                           # (B, 4*dim, h, w)
        t = t.reshape(b, 4, self.dim, h * w).transpose(2, 3)          # (B, 4, N, dim)
        t = torch.relu(self.fold_linear(self.transformer(t)))         # (B, 4, N, C)
        c = t.shape[-1]
        y = t.permute(0, 3, 1, 2).reshape(b, c * 4, h, w)             # (B, C*4, h, w), channel c*4 + p
        y = F.pixel_shuffle(y, 2)                                     # (B, C, 2h, 2w)
        return self.conv4(torch.cat([y, x], dim=1))                   # (B, C, 2h, 2w)


# "tokens" (TokenTransformer, the default) measured fastest; "reference" was the default before
# (FastTransformer with the reference Attention), "per_head" the FastAttention form.
ATTENTION_FORMS = ("reference", "per_head", "tokens")


def to_export_form(model: nn.Module, attention: str = "tokens") -> nn.Module:
    """A copy of ``model`` (METER, or :class:`NormalizedModel` around one) whose METER blocks are
    :class:`FastMETERBlock` (transformer in the ``attention`` form, see ATTENTION_FORMS). The
    input is not modified. Eval mode only (BN statistics are folded). Raises ValueError for an unknown ``attention`` form (see ATTENTION_FORMS)."""
    if attention not in ATTENTION_FORMS:
        raise ValueError("unknown attention form %r: choose one of %s" % (attention, ATTENTION_FORMS))
    import copy

    m = copy.deepcopy(model).eval()
    meter = m.model if isinstance(m, NormalizedModel) else m
    if not isinstance(meter, METER):
        raise TypeError("to_export_form needs a METER model, got %s" % type(meter).__name__)
    with torch.no_grad():
        meter.encoder.mvit = nn.ModuleList([FastMETERBlock(b, attention) for b in meter.encoder.mvit])
    return m


class NormalizedModel(nn.Module):
    """``model`` behind the card's input normalization, so the graph takes RGB in [0, 1].

    "standardize" is the runtime's per-image, per-channel (x - mean) / max(std, 1e-6) with the
    population std; "imagenet" the fixed ImageNet mean/std; "unit" nothing.
    """

    def __init__(self, model: nn.Module, normalization: str):
        super().__init__()
        if normalization not in NORMALIZATIONS_IN_GRAPH:
            raise ValueError("unknown normalization %r" % normalization)
        self.model = model
        self.normalization = normalization
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).reshape(1, 3, 1, 1))

    def forward(self, x):
        if self.normalization == "standardize":
            mean = x.mean(dim=(2, 3), keepdim=True)
            std = torch.sqrt((x - mean).pow(2).mean(dim=(2, 3), keepdim=True))
            x = (x - mean) / torch.clamp(std, min=1e-6)
        elif self.normalization == "imagenet":
            x = (x - self.mean) / self.std
        return self.model(x)
