"""Export-only rewrites of METER into an equivalent form that ONNX Runtime runs faster.

``meter_edge.model`` stays the reference (it matches the authors' checkpoints). This module
builds, from a loaded METER, modules that compute the same function with a better graph:

* **METER blocks, ``attention="tokens"`` (the default).** See :class:`FastMETERBlock` and
  :class:`TokenTransformer`.
  * conv2 stays a 1x1 conv. The unfold to 2-D token-major (B*4*N, dim) tokens is an
    NCHW -> NHWC permute, which onnxruntime folds into its NCHWc reorder, plus one Transpose
    that moves whole image rows. There is no 6-D permute. The fold is the same in reverse.
  * The Linears run on 2-D tokens, so they export as Gemm, which fuses the MLP's ReLU.
  * LayerNorm stays fusable, and absorbs the biases of the Linears after it
    (:func:`fold_layernorm_bias`): q, k, v and the MLP's first Linear have no bias.
  * q, k and v come from one MatMul (no bias; the scale in the q rows) and one 2-D Transpose to
    channel-major (B, 4, rows, N), whose pieces the attention MatMuls take as they are. The
    scores are both MatMuls' A operand (queries x keys), so only the small v gets packed.
  * Softmax becomes Exp where :func:`attention_bounds` proves every score small enough for
    float32 (all official checkpoints): a ones row in v gives the denominators, and the
    normalized ones row carries to_out's bias; the residual Add is the to_out Gemm's C
    (:class:`TokenAttention`).
  * conv3 (1x1, BN) is folded with the MLP's second Linear and its residual Add into two
    Gemms (:class:`TokenTransformer` ``then``).
  * Large attention scores are computed in L2-sized chunks.
* ``attention="reference"``: the previous default, (B, 4, N, dim) tokens with the reference
  Attention. ``"per_head"``: q, k and v from one broadcast MatMul with per-head weights. Both
  are kept for the benchmark record; both are slower.
* **The decoder's last up block and output conv run in phase layout** (:class:`PhaseTail`).
  They are the convs with 8 and 1 output channels, the worst case for NCHWc kernels.

Measured alternatives that lost are in benchmarks/export_speed.md.

Everything is exact in real arithmetic. In float32 the sums run in another order, so results
differ by rounding only; the gate measures it. The two float32-only rewrites (Exp attention,
LayerNorm bias fold) are off for fp16 exports. Torch side (host only).
"""
import copy
import math
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from .graph_opt import NCHWC_BLOCK
from .model import METER, METERBlock, Transformer, pad_skip
from .runtime.preprocess import IMAGENET_MEAN, IMAGENET_STD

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


# Attention scores larger than this (bytes per image) are computed in chunks of patch offsets
# (each with all its heads), so that a chunk's scores stay in a core's L2 cache between the
# QK^T MatMul, the Exp (or Softmax) and the attn @ V MatMul (measured: 4 chunks of
# METER-XXS's 192-token block 1 saved 1-3 % of the whole graph on a 2 MiB-L2 core, and with
# the scores as the A operand 4 chunks still beat 1 or 2 by 2-3 %; benchmarks/export_speed.md).
ATTENTION_CHUNK_BYTES = 1 << 20


def attention_chunks(sequences: int, tokens: int, limit: int = ATTENTION_CHUNK_BYTES) -> int:
    """The fewest chunks (a divisor of ``sequences``) whose float32 (tokens x tokens) scores
    each fit in ``limit`` bytes, or ``sequences`` when even one sequence does not."""
    for c in range(1, sequences + 1):
        if sequences % c == 0 and sequences // c * tokens * tokens * 4 <= limit:
            return c
    return sequences


# Softmax as Exp without the max subtraction (see :func:`attention_bounds`): allowed where, for
# every input, each score is within +-EXP_SCORE_LIMIT (each exp(s) then lies in [1.6e-28,
# 6.2e27], a normal float32 with full precision) and ln(N) + score bound + ln(1 + v bound) <=
# EXP_SUM_LIMIT (every unnormalized sum of N terms stays below 8e36; float32's max is 3.4e38).
EXP_SCORE_LIMIT = 64.0
EXP_SUM_LIMIT = 85.0


def attention_bounds(norm: nn.LayerNorm, attn) -> Tuple[float, float]:
    """Bounds that hold for ANY input on (the largest |score| of any head, the largest |v| entry)
    of ``attn`` (:class:`meter_edge.model.Attention`) applied to ``norm``'s output.

    LayerNorm's output is y = gamma * u + beta, where u = (x - mean) / sqrt(var + eps) has zero
    mean and |u| <= sqrt(dim). So for a head's projection W: |W y| <= ||W diag(gamma) P||_2
    sqrt(dim) + |W beta|, with P the projection onto zero-mean vectors. A score is
    scale * q.k <= scale |q| |k|, and a v entry is at most |v|. Computed in float64."""
    d = norm.normalized_shape[-1]
    g = norm.weight.detach().double() if norm.weight is not None else torch.ones(d, dtype=torch.float64)
    beta = norm.bias.detach().double() if norm.bias is not None else torch.zeros(d, dtype=torch.float64)
    proj = torch.eye(d, dtype=torch.float64) - 1.0 / d
    inner = attn.heads * attn.head_dim
    w = attn.to_qkv.weight.detach().double()                             # (3*inner, dim)

    def norm_bound(wh):                                                 # bound on |wh @ y|
        return float(torch.linalg.matrix_norm(wh * g @ proj, 2)) * d ** 0.5 + float((wh @ beta).norm())

    score, value = 0.0, 0.0
    for h in range(attn.heads):
        rows = slice(h * attn.head_dim, (h + 1) * attn.head_dim)
        q, k, v = (norm_bound(w[t * inner:(t + 1) * inner][rows]) for t in range(3))
        score, value = max(score, attn.scale * q * k), max(value, v)
    return score, value


# fold_layernorm_bias is used only where the folded weights stay well conditioned: float32
# rounding of the LayerNorm output is amplified by at most this factor in the folded constant.
LN_FOLD_MAX_CONDITION = 16.0


def fold_layernorm_bias(norm: nn.LayerNorm, linears) -> Optional[nn.LayerNorm]:
    """Move the biases of the Linears that read ``norm``'s output into their weights.

    LayerNorm's output y = gamma * u + beta has sum_i y_i / gamma_i = sum_i beta_i / gamma_i
    for every input (u has zero mean). With beta' = beta + t * gamma, t chosen so that this
    constant becomes dim, a Linear's W y + b = W y' + k (k = b - t W gamma) and k = k (1 /
    gamma)^T y' / dim, so the Linear is y' -> (W + k (1 / gamma)^T / dim) y', with no bias
    (onnxruntime's Gemm spends about 15 % of its time on a bias broadcast). Exact in real
    arithmetic; the ``linears`` (nn.Linear, edited in place, their bias removed) must be
    ``norm``'s only readers. Returns the new LayerNorm, or None (nothing changed) where some
    gamma is 0 or the condition 1 + mean_i |beta'_i / gamma_i| exceeds LN_FOLD_MAX_CONDITION."""
    if norm.weight is None or norm.bias is None:
        return None
    g, beta = norm.weight.detach().double(), norm.bias.detach().double()
    d = g.numel()
    if bool((g == 0).any()):
        return None
    t = 1.0 - float((beta / g).sum()) / d
    shifted = beta + t * g
    if 1.0 + float((shifted / g).abs().mean()) > LN_FOLD_MAX_CONDITION:
        return None
    new = nn.LayerNorm(d, eps=norm.eps, dtype=norm.weight.dtype)
    new.weight.data.copy_(norm.weight.detach())
    new.bias.data.copy_(shifted)
    for lin in linears:
        w = lin.weight.detach().double()
        b = lin.bias.detach().double() if lin.bias is not None else torch.zeros(w.shape[0], dtype=torch.float64)
        k = b - t * (w @ g)
        lin.weight.data.copy_(w + torch.outer(k, 1.0 / g) / d)
        lin.bias = None
    return new


def patch_tokens(seq):
    """(B, 4, N, dim) patch-offset sequences (offset p = ph*2 + pw, as unfold_patches) -> the
    2-D tokens :class:`TokenTransformer` works on, (B*4*N, dim) with row ((b*2 + ph)*N + n)*2
    + pw. That order is what FastMETERBlock's unfold gives with one Transpose of whole rows."""
    b, p, n, d = seq.shape
    return seq.reshape(b, 2, 2, n, d).transpose(2, 3).reshape(b * p * n, d)


def patch_sequences(tokens, b: int):
    """Inverse of :func:`patch_tokens`: (B*4*N, dim) -> (B, 4, N, dim)."""
    d = tokens.shape[-1]
    return tokens.reshape(b, 2, -1, 2, d).transpose(2, 3).reshape(b, 4, -1, d)


class TokenAttention(nn.Module):
    """:class:`meter_edge.model.Attention` on the 2-D tokens of :func:`patch_tokens` (B*4*N,
    dim). q, k and v come from one MatMul (bias-free; the 1/sqrt(hd) scale folded into the q rows). One
    Transpose makes its output channel-major, (B, 4, rows, N). That is a 2-D transpose of each
    image's (N, 2*rows) blocks, per ph, which onnxruntime runs fast. It leaves each patch
    offset's q^T, k^T and v^T contiguous. Where the scores are large, they are computed in
    :func:`attention_chunks` chunks of patch offsets. With one offset per chunk, a single Split
    cuts all the pieces.

    Attention is exp(s) or softmax(s) @ (v^T)^T with the scores s = (q^T)^T @ k^T (queries x
    keys) as the A operand, so MLAS packs only the small v, and onnxruntime folds both
    transposes into its MatMuls. One Transpose per block takes the outputs back to
    channel-major.

    With ``norm`` (the LayerNorm in front) and ``exp_softmax``, where :func:`attention_bounds`
    proves the scores small enough (EXP_SCORE_LIMIT, EXP_SUM_LIMIT), softmax(s) @ v becomes
    num / den of exp(s) @ (v | 1). Exp replaces Softmax: no max pass, no normalizing pass. A
    row of ones under each head's v^T makes the same MatMul produce the denominators. After
    the LayerNorm bias fold (:meth:`ones_row_from`) that row comes from the Gemm itself, else
    from a Pad. Dividing all rows leaves an exact row of ones (den / den), which carries
    to_out's bias through its weight, and the residual is the to_out Gemm's C. Otherwise
    Softmax stays."""

    def __init__(self, attn, norm: Optional[nn.LayerNorm] = None, exp_softmax: bool = True):
        super().__init__()
        self.heads, self.head_dim = hs, hd = attn.heads, attn.head_dim
        inner = hs * hd
        w = attn.to_qkv.weight.detach()                                   # (3*inner, dim)
        dim = w.shape[1]
        # three Linears (fold_layernorm_bias edits each); forward concatenates their weights
        self.to_q = nn.Linear(dim, inner, bias=False, dtype=w.dtype)
        self.to_k = nn.Linear(dim, inner, bias=False, dtype=w.dtype)
        self.to_v = nn.Linear(dim, inner, bias=False, dtype=w.dtype)
        self.to_q.weight.data.copy_(w[:inner] * attn.scale)
        self.to_k.weight.data.copy_(w[inner:2 * inner])
        self.to_v.weight.data.copy_(w[2 * inner:])
        self.score_bound, self.v_bound = attention_bounds(norm, attn) if norm is not None else (math.inf, math.inf)
        self.exp_softmax = exp_softmax and self.score_bound <= EXP_SCORE_LIMIT
        self.to_out = attn.to_out[0]
        self.register_buffer("v_ones", None, persistent=False)           # see ones_row_from
        if self.exp_softmax:
            # (o_h | 1) per head -> dim: to_out's weight, and its bias on head 0's ones row
            wo, bo = self.to_out.weight.detach(), self.to_out.bias.detach()        # (dim, inner), (dim,)
            wa = torch.zeros(hs, hd + 1, wo.shape[0], dtype=wo.dtype)
            wa[:, :hd] = wo.t().reshape(hs, hd, -1)
            wa[0, hd] = bo
            self.out_ones = nn.Parameter(wa.reshape(hs * (hd + 1), -1), requires_grad=False)

    def ones_row_from(self, norm: nn.LayerNorm) -> None:
        """Call after :func:`fold_layernorm_bias` moved the q/k/v biases into ``norm``. Its every
        output y then has sum_i y_i / gamma_i = dim. So a weight row (1 / gamma) / dim under
        each head's v rows yields that head's row of ones: exact in real arithmetic, 1 + O(1e-6)
        in float32, which only scales the denominators it forms."""
        g = norm.weight.detach()
        self.v_ones = (1.0 / g) / g.numel()

    def exp_form_safe(self, tokens: int) -> bool:
        """Whether the Exp form is exact-safe for sequences of ``tokens`` tokens."""
        return self.exp_softmax and (math.log(tokens) + self.score_bound + math.log1p(self.v_bound)
                                     <= EXP_SUM_LIMIT)

    def forward(self, x, b: int, residual=None):
        """Attention of the tokens x (B*4*N, dim), plus ``residual`` (same shape) if given."""
        p = 4
        n = x.shape[0] // (b * p)
        hs, hd = self.heads, self.head_dim
        inner = hs * hd
        c = attention_chunks(p, n, ATTENTION_CHUNK_BYTES // hs)          # chunks of patch offsets
        exp_form = self.exp_form_safe(n)
        ones = exp_form and self.v_ones is not None
        vr = hd + 1 if ones else hd                                      # v rows per head
        wv = self.to_v.weight
        if ones:
            wv = torch.cat([wv.reshape(hs, hd, -1), self.v_ones.expand(hs, 1, -1)], 1).reshape(hs * vr, -1)
        w = torch.cat([self.to_q.weight, self.to_k.weight, wv])          # one initializer in the export
        rows = [inner, inner, hs * vr]                                   # Python ints: a Split, not Slices
        t = F.linear(x, w).reshape(b, 2, n, 2 * sum(rows)).transpose(2, 3)   # (B, ph, pw * rows, N)
        if c == p:                                                       # one Split: 3 pieces per offset
            pieces = t.reshape(b, p * sum(rows), n).split(rows * p, dim=1)
            chunks = [pieces[i:i + 3] for i in range(0, 3 * p, 3)]
        else:
            qkv = t.reshape(b, p, sum(rows), n).split(rows, dim=2)
            chunks = list(zip(*(u.split(p // c, 1) for u in qkv))) if c > 1 else [qkv]
        outs = []
        for qc, kc, vc in chunks:                                        # each (B, offsets, heads, rows, N)
            qc, kc = (u.reshape(b, -1, hs, hd, n) for u in (qc, kc))
            vc = vc.reshape(b, -1, hs, vr, n)
            s = torch.matmul(qc.transpose(-1, -2), kc)                   # (.., queries, keys)
            if exp_form:
                if not ones:
                    vc = F.pad(vc, (0, 0, 0, 1), value=1.0)                # + a row of ones
                a = torch.exp(s)
            else:
                a = torch.softmax(s, dim=-1)
            # the scores as the A operand: MLAS packs only the small v^T (with its ones row)
            outs.append(torch.matmul(a, vc.transpose(-1, -2)))          # (.., queries, r)
        o = torch.cat(outs, dim=1) if len(outs) > 1 else outs[0]         # (B, 4, heads, N, r)
        r = o.shape[-1]
        # back to channel-major. The Reshape after the Transpose keeps onnxruntime's transpose
        # optimizer from moving it past the Div, whose denominators would then broadcast along
        # the innermost axis (its slow case).
        o = o.transpose(-1, -2).reshape(b * p * hs, r, n)
        if exp_form:
            # rows 0..hd-1: numerators, row hd: the denominator. Dividing all rows keeps a row
            # of exact ones (den / den), which carries to_out's bias through its weight.
            o = o / o[:, hd:]
        o = o.reshape(b, 2, 2 * hs * r, n).transpose(2, 3).reshape(b * p * n, hs * r)   # tokens again
        if exp_form:
            return torch.matmul(o, self.out_ones) if residual is None else torch.addmm(residual, o, self.out_ones)
        o = self.to_out(o)
        return o if residual is None else o + residual


class TokenTransformer(nn.Module):
    """:class:`meter_edge.model.Transformer` on 2-D (B*4*N, dim) tokens in :func:`patch_tokens`
    order (LayerNorm and MLP act per token, so only the attention needs the layout). 2-D on
    purpose: the Linears export as ONNX Gemm, which onnxruntime fuses with the MLP's ReLU (a
    3-D MatMul + Add gets reshapes around its Gemm and keeps the ReLU separate).

    With ``then`` (a Linear dim -> C applied to the output; the METER block's conv3), the MLP's
    second Linear, the residual Add and ``then`` are folded: the layer's output x3 = x2 +
    W2 h + b2 feeds nothing but ``then``, so then(x3) = W3 x2 + (W3 W2) h + W3 b2 + b3, two
    Gemms (the first one's result is the second one's C input) with a hidden -> C weight
    instead of hidden -> dim (METER: C < dim) and no Add."""

    def __init__(self, t: Transformer, then: Optional[nn.Linear] = None, exp_softmax: bool = True,
                 fold_ln_bias: bool = True):
        super().__init__()
        (attn_pre, ff_pre), = t.layers
        self.norm1 = attn_pre.norm
        self.attn = TokenAttention(attn_pre.fn, norm=attn_pre.norm, exp_softmax=exp_softmax)
        self.norm2 = ff_pre.norm
        self.folded = then is not None
        if not self.folded:
            self.ff = ff_pre.fn
        else:
            ff_out = ff_pre.fn.net[3]
            self.ff_in = copy.deepcopy(ff_pre.fn.net[0])                 # dim -> hidden, then ReLU
            w3, b3 = then.weight.detach(), then.bias.detach()
            self.skip_then = nn.Linear(w3.shape[1], w3.shape[0], dtype=w3.dtype)  # W3 x2 + W3 b2 + b3
            self.skip_then.weight.data.copy_(w3)
            self.skip_then.bias.data.copy_(b3 + w3 @ ff_out.bias.detach())
            self.hidden_then = nn.Parameter((w3 @ ff_out.weight.detach()).t().contiguous(),
                                            requires_grad=False)          # (hidden, C)
        if fold_ln_bias:                                                  # bias-free q/k/v and MLP-in
            a = self.attn
            folded = fold_layernorm_bias(self.norm1, [a.to_q, a.to_k, a.to_v])
            if folded is not None:
                self.norm1 = folded
                a.ones_row_from(folded)                                   # v's ones row from the Gemm
            if self.folded:
                self.norm2 = fold_layernorm_bias(self.norm2, [self.ff_in]) or self.norm2

    def forward(self, x, b: int):                                     # (B*4*N, dim)
        x = self.attn(self.norm1(x), b, residual=x)
        if not self.folded:
            return self.ff(self.norm2(x)) + x
        h = torch.relu(self.ff_in(self.norm2(x)))                        # (B*4*N, hidden)
        return torch.addmm(self.skip_then(x), h, self.hidden_then)      # (B*4*N, C): then(x3)


class FastMETERBlock(nn.Module):
    """:class:`meter_edge.model.METERBlock` with cheaper unfold/fold (``attention="tokens"``:
    see the module docstring; the other forms as follows).

    unfold + conv2 (1x1, BN, ReLU): one 2x2 stride-2 conv to 4*dim channels (offset p = ph*2+pw
    in channel block p), then a last-two-axes Transpose to (B, 4, N, dim).
    conv3 (1x1, BN, ReLU) + fold: a Linear dim -> C on the tokens (fewer channels to move), a
    Transpose to (B, C, 4, N) and DepthToSpace (CRD, torch's pixel_shuffle) to (B, C, 2h, 2w).
    """

    def __init__(self, blk: METERBlock, attention: str = "reference", exp_softmax: bool = True,
                 fold_ln_bias: bool = True):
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
        c3, bn3 = blk.conv3[0], blk.conv3[1]
        w3, b3 = fold_bn(c3.weight.detach()[:, :, 0, 0], None, bn3)    # (C, dim), (C,)
        fold_linear = nn.Linear(dim, w3.shape[0])
        fold_linear.weight.data.copy_(w3)
        fold_linear.bias.data.copy_(b3)
        if self.tokens:                                               # conv3 folded into the MLP
            self.transformer = TokenTransformer(blk.transformer, then=fold_linear, exp_softmax=exp_softmax,
                                                fold_ln_bias=fold_ln_bias)
        else:
            self.transformer = FastTransformer(blk.transformer, attention)
            self.fold_linear = fold_linear

    def forward(self, x):
        y = self.conv1(x)                                             # (B, C, 2h, 2w)
        b, _, hh, ww = y.shape
        h, w = hh // 2, ww // 2
        if self.tokens:
            # Token-major unfold with two cheap Transposes instead of the 6-D one: the NCHW ->
            # NHWC permute is the one onnxruntime folds into its NCHWc ReorderOutput, and
            # (h, ph, 2w*dim) -> (ph, h, 2w*dim) moves whole rows of the image. The token order
            # is patch_tokens': row ((b*2 + ph)*N + n)*2 + pw. The fold is the same in reverse
            # (its NHWC -> NCHW permute folds into ReorderInput).
            d = self.dim
            t = torch.relu(self.unfold_1x1(y)).permute(0, 2, 3, 1)          # (B, 2h, 2w, dim)
            t = t.reshape(b, h, 2, 2 * w * d).transpose(1, 2).reshape(b * h * w * 4, d)
            t = torch.relu(self.transformer(t, b))                        # (B*4*N, C): conv3 included
            c = t.shape[-1]
            t = t.reshape(b, 2, h, 2 * w * c).transpose(1, 2).reshape(b, hh, ww, c)
            return self.conv4(torch.cat([t.permute(0, 3, 1, 2), x], dim=1))
        t = torch.relu(self.unfold_conv(y))                           # (B, 4*dim, h, w)
        t = t.reshape(b, 4, self.dim, h * w).transpose(2, 3)          # (B, 4, N, dim)
        t = torch.relu(self.fold_linear(self.transformer(t)))         # (B, 4, N, C)
        c = t.shape[-1]
        y = t.permute(0, 3, 1, 2).reshape(b, c * 4, h, w)             # (B, C*4, h, w), channel c*4 + p
        y = F.pixel_shuffle(y, 2)                                     # (B, C, 2h, 2w)
        return self.conv4(torch.cat([y, x], dim=1))                   # (B, C, 2h, 2w)


# ---------------------------------------------------------------------------------------------
# Decoder tail in phase layout
# ---------------------------------------------------------------------------------------------
# A full-resolution map u (B, C, 2h, 2w) in *phase layout* is (B, C*4, h, w) with channel
# c*4 + a*2 + b holding u[:, c, 2i + a, 2j + b] (DepthToSpace CRD / torch pixel_shuffle order).
# METER's last up block (8 output channels at H/4) and its 8 -> 1 output conv are the worst
# shapes for onnxruntime's NCHWc convs (channels padded to 16); in phase layout they become convs
# with 32 / 4 channels at a quarter of the pixels, and the ConvTranspose, its crop and the Concat
# disappear. Each weight below is an exact re-indexing of the original weights (zeros elsewhere).

# ConvTranspose2d(k=3, s=2, p=1, output_padding=1): u[2i + a] = sum over (phase a, input offset
# i + da) of W[tap]; this maps (a, da) to the kernel tap (a missing pair contributes nothing).
_CONVT_TAP = {(0, 0): 1, (1, 0): 2, (1, 1): 0}


def subpixel_convt_weight(wt: torch.Tensor) -> torch.Tensor:
    """ConvTranspose2d(cin, cout, 3, 2, 1, output_padding=1) weight (cin, cout, 3, 3) -> the 2x2
    conv weight (cout*4, cin, 2, 2) that computes its output in phase layout, reading input
    offsets (0, +1): pads (0, 0, 1, 1)."""
    cin, cout = wt.shape[:2]
    k = wt.new_zeros(cout, 2, 2, cin, 2, 2)
    for (a, da), th in _CONVT_TAP.items():
        for (b, db), tw in _CONVT_TAP.items():
            k[:, a, b, :, da, db] = wt[:, :, th, tw].t()
    return k.reshape(cout * 4, cin, 2, 2)


def phase_conv3x3_weight(w: torch.Tensor) -> torch.Tensor:
    """A full-resolution 3x3 conv (stride 1, pad 1) weight (cout, cin, 3, 3) -> the same conv
    from and to phase layout: a 3x3 conv (cout*4, cin*4, 3, 3), pad 1."""
    cout, cin = w.shape[:2]
    k = w.new_zeros(cout, 2, 2, cin, 2, 2, 3, 3)
    for a in range(2):
        for dh in (-1, 0, 1):
            ah, oh = (a + dh) % 2, (a + dh) // 2
            for b in range(2):
                for dw in (-1, 0, 1):
                    bw, ow = (b + dw) % 2, (b + dw) // 2
                    k[:, a, b, :, ah, bw, oh + 1, ow + 1] += w[:, :, dh + 1, dw + 1]
    return k.reshape(cout * 4, cin * 4, 3, 3)


def phase_stride2_weight(w: torch.Tensor) -> torch.Tensor:
    """A full-resolution 3x3 conv (stride 1, pad 1) weight (cout, cin, 3, 3) -> a 4x4 stride-2
    conv (pad 1) weight (cout*4, cin, 4, 4) from the full-resolution input straight to the
    output's phase layout (phase (a, b) reads input rows 2i + a - 1 .. 2i + a + 1)."""
    cout, cin = w.shape[:2]
    k = w.new_zeros(cout, 2, 2, cin, 4, 4)
    for a in range(2):
        for b in range(2):
            k[:, a, b, :, a:a + 3, b:b + 3] = w
    return k.reshape(cout * 4, cin, 4, 4)


def phase_to_phase2_weight(w: torch.Tensor) -> torch.Tensor:
    """A full-resolution 3x3 conv (stride 1, pad 1) weight (cout, cin, 3, 3) -> a 4x4 stride-2
    conv (pad 1) weight (cout*16, cin*4, 4, 4) from the input's phase layout to the output's
    4x4 phase layout (channel c*16 + A*4 + B holds output pixel (4i + A, 4j + B): DepthToSpace
    with blocksize 4). Used for METER's 1-channel output conv, whose 4 phase channels would
    fill a quarter of an NCHWc block; 16 fill it."""
    cout, cin = w.shape[:2]
    k = w.new_zeros(cout, 4, 4, cin, 2, 2, 4, 4)
    for big_a in range(4):
        for dh in (-1, 0, 1):
            ah, kh = (big_a + dh) % 2, (big_a + dh) // 2 + 1
            for big_b in range(4):
                for dw in (-1, 0, 1):
                    bw, kw = (big_b + dw) % 2, (big_b + dw) // 2 + 1
                    k[:, big_a, big_b, :, ah, bw, kh, kw] += w[:, :, dh + 1, dw + 1]
    return k.reshape(cout * 16, cin * 4, 4, 4)


def _folded_separable(sep) -> torch.Tensor:
    """SeparableConv (3x3 conv then 1x1 conv, no biases) as one 3x3 weight."""
    w1, w2 = sep.depthwise.weight.detach(), sep.pointwise.weight.detach()[:, :, 0, 0]
    return torch.einsum("om,mikl->oikl", w2, w1)


class PhaseTail(nn.Module):
    """``decoder.ups_block_3`` + ``decoder.conv2d_out`` in phase layout (exact):

    u = ConvTranspose(d) in phase layout (2x2 conv on d), z = ReLU(conv3x3(u) + conv3x3(skip))
    with the skip half as a 4x4 stride-2 conv straight from the full-resolution skip, depth =
    conv3x3(z) as a 4x4 stride-2 conv to 16 phase outputs, then DepthToSpace(4). The official
    zero padding of a skip smaller than the ConvTranspose output (top/left first) is applied as
    an explicit pad. Needs an even number of rows and columns at the input's resolution (every
    valid METER size has a multiple of 8)."""

    def __init__(self, up, out_conv: nn.Conv2d):
        super().__init__()
        wt = up.conv2d_transpose.weight.detach()                        # (cin, cout, 3, 3)
        cin, cout = wt.shape[:2]
        wf = _folded_separable(up.end_up_layer[0])                       # (cout, cout + skip, 3, 3)
        self.up = nn.Conv2d(cin, cout * 4, 2, bias=False)
        self.up.weight.data.copy_(subpixel_convt_weight(wt))
        self.mix_up = nn.Conv2d(cout * 4, cout * 4, 3, padding=1, bias=False)
        self.mix_up.weight.data.copy_(phase_conv3x3_weight(wf[:, :cout]))
        self.mix_skip = nn.Conv2d(wf.shape[1] - cout, cout * 4, 4, stride=2, padding=1, bias=False)
        self.mix_skip.weight.data.copy_(phase_stride2_weight(wf[:, cout:]))
        wo = out_conv.weight.detach()                                    # (1, cout, 3, 3)
        self.out = nn.Conv2d(cout * 4, wo.shape[0] * 16, 4, stride=2, padding=1, bias=False)
        self.out.weight.data.copy_(phase_to_phase2_weight(wo))

    def forward(self, d, skip):
        skip = pad_skip(skip, 2 * d.shape[-2], 2 * d.shape[-1])
        u = self.up(F.pad(d, (0, 1, 0, 1)))                              # (B, cout*4, h, w)
        z = torch.relu(self.mix_up(u) + self.mix_skip(skip))             # (B, cout*4, h, w)
        return F.pixel_shuffle(self.out(z), 4)                           # (B, 1, 2h, 2w)


class FastDecoder(nn.Module):
    """:class:`meter_edge.model.Decoder` with :class:`PhaseTail` for its last up block and output
    conv (the first two up blocks have 32 / 16 output channels and stay as they are)."""

    def __init__(self, dec):
        super().__init__()
        self.conv2d_in, self.ups_block_1, self.ups_block_2 = dec.conv2d_in, dec.ups_block_1, dec.ups_block_2
        self.tail = PhaseTail(dec.ups_block_3, dec.conv2d_out)

    def forward(self, t, y1, y2, y3):
        d = self.ups_block_2(self.ups_block_1(self.conv2d_in(t), y3), y2)
        return self.tail(d, y1)


# "tokens" (TokenTransformer, the default) measured fastest; "reference" was the default before
# (FastTransformer with the reference Attention), "per_head" the FastAttention form.
ATTENTION_FORMS = ("reference", "per_head", "tokens")


def to_export_form(model: nn.Module, attention: str = "tokens", phase_tail: object = "auto",
                   exp_softmax: bool = True, fold_ln_bias: bool = True) -> nn.Module:
    """A copy of ``model`` (METER, or :class:`NormalizedModel` around one) whose METER blocks are
    :class:`FastMETERBlock` (transformer in the ``attention`` form, see ATTENTION_FORMS) and,
    with ``phase_tail``, whose decoder is :class:`FastDecoder`. ``"auto"``: only where the last
    up block has fewer output channels than onnxruntime's NCHWc block (XXS: 8). S and XS have
    16, and there the phase form only adds MACs (measured 1.071x -> 1.063x for S). The input
    is not modified. Eval mode only (BN statistics are folded). ``exp_softmax``: the "tokens"
    attention's Softmax becomes Exp where the scores are provably bounded (TokenAttention);
    an fp16 export turns it off (exp overflows fp16 above 11). ``fold_ln_bias``: the "tokens"
    form's LayerNorms absorb the biases of the Linears after them (:func:`fold_layernorm_bias`);
    an fp16 export turns it off too (it relies on float32 rounding of the LayerNorm output).
    Raises ValueError for an unknown ``attention`` form."""
    if attention not in ATTENTION_FORMS:
        raise ValueError("unknown attention form %r: choose one of %s" % (attention, ATTENTION_FORMS))
    m = copy.deepcopy(model).eval()
    meter = m.model if isinstance(m, NormalizedModel) else m
    if not isinstance(meter, METER):
        raise TypeError("to_export_form needs a METER model, got %s" % type(meter).__name__)
    with torch.no_grad():
        meter.encoder.mvit = nn.ModuleList([FastMETERBlock(b, attention, exp_softmax, fold_ln_bias)
                                            for b in meter.encoder.mvit])
        if phase_tail == "auto":
            phase_tail = meter.decoder.ups_block_3.conv2d_transpose.out_channels < NCHWC_BLOCK
        if phase_tail:
            meter.decoder = FastDecoder(meter.decoder)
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
        self.register_buffer("mean", torch.from_numpy(IMAGENET_MEAN.copy()).reshape(1, 3, 1, 1))
        self.register_buffer("std", torch.from_numpy(IMAGENET_STD.copy()).reshape(1, 3, 1, 1))

    def forward(self, x):
        if self.normalization == "standardize":
            mean = x.mean(dim=(2, 3), keepdim=True)
            std = torch.sqrt((x - mean).pow(2).mean(dim=(2, 3), keepdim=True))
            x = (x - mean) / torch.clamp(std, min=1e-6)
        elif self.normalization == "imagenet":
            x = (x - self.mean) / self.std
        return self.model(x)
