"""ONNX rewrite passes and export-only modules: each is exact (checked with real onnxruntime
sessions / PyTorch), and the exported graphs contain only ops TensorRT 8.2's parser takes."""
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from meter_edge import graph_opt
from meter_edge.onnx_export import export_onnx

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
NYU_XXS = SHARED / "weights" / "build_model_best_nyu_xxs"


def _run(model, x):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # test the graph, not ORT's fusions
    s = ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])
    return s.run(None, {"x": x})[0]


def _model(nodes, inits, out_shape, in_shape=(1, 4, 9, 11)):
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, list(in_shape))],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, list(out_shape))],
                          [numpy_helper.from_array(v.astype(np.float32), k) for k, v in inits.items()])
    return helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])


RNG = np.random.default_rng(0)
X = RNG.standard_normal((1, 4, 9, 11)).astype(np.float32)


@pytest.mark.parametrize("with_bias", [False, True])
def test_fold_conv_pairs_is_exact(with_bias):
    inits = {"w3": RNG.standard_normal((6, 4, 3, 3)), "w1": RNG.standard_normal((5, 6, 1, 1)),
             "b1": RNG.standard_normal(5), "b3": RNG.standard_normal(6)}
    first = ["x", "w3", "b3"] if with_bias else ["x", "w3"]
    m = _model([helper.make_node("Conv", first, ["t"], pads=[1, 1, 1, 1], strides=[2, 2]),
                helper.make_node("Conv", ["t", "w1", "b1"], ["y"])], inits, (1, 5, 5, 6))
    want = _run(m, X)
    assert graph_opt.fold_conv_pairs(m) == 1
    assert [n.op_type for n in m.graph.node] == ["Conv"]
    assert {t.name for t in m.graph.initializer} == {n for n in m.graph.node[0].input[1:]}  # old weights gone
    onnx.checker.check_model(m, full_check=True)
    np.testing.assert_allclose(_run(m, X), want, rtol=1e-5, atol=1e-5)


def test_fold_conv_pairs_leaves_pairs_with_activation_or_fanout():
    inits = {"w3": RNG.standard_normal((6, 4, 3, 3)), "w1": RNG.standard_normal((5, 6, 1, 1))}
    relu = _model([helper.make_node("Conv", ["x", "w3"], ["t"], pads=[1, 1, 1, 1]),
                   helper.make_node("Relu", ["t"], ["r"]),
                   helper.make_node("Conv", ["r", "w1"], ["y"])], inits, (1, 5, 9, 11))
    assert graph_opt.fold_conv_pairs(relu) == 0
    fan = _model([helper.make_node("Conv", ["x", "w3"], ["t"], pads=[1, 1, 1, 1]),
                  helper.make_node("Conv", ["t", "w1"], ["u"]),
                  helper.make_node("Add", ["t", "t"], ["v"]),
                  helper.make_node("Concat", ["u", "v"], ["y"], axis=1)], inits, (1, 11, 9, 11))
    assert graph_opt.fold_conv_pairs(fan) == 0


def test_fold_conv_pairs_leaves_strided_or_grouped_pairs():
    # a strided 1x1 samples the 3x3's output, a grouped 3x3 mixes no channels: neither composes
    # into one group-1 conv as the fold writes it, so both stay as they are (and compute the same)
    w3, w1 = RNG.standard_normal((4, 4, 3, 3)), RNG.standard_normal((5, 4, 1, 1))
    strided = _model([helper.make_node("Conv", ["x", "w3"], ["t"], pads=[1, 1, 1, 1]),
                      helper.make_node("Conv", ["t", "w1"], ["y"], strides=[2, 2])],
                     {"w3": w3, "w1": w1}, (1, 5, 5, 6))
    grouped = _model([helper.make_node("Conv", ["x", "w3"], ["t"], pads=[1, 1, 1, 1], group=4),
                      helper.make_node("Conv", ["t", "w1"], ["y"])],
                     {"w3": RNG.standard_normal((4, 1, 3, 3)), "w1": w1}, (1, 5, 9, 11))
    for m in (strided, grouped):
        want = _run(m, X)
        assert graph_opt.fold_conv_pairs(m) == 0
        assert [n.op_type for n in m.graph.node] == ["Conv", "Conv"]
        np.testing.assert_array_equal(_run(m, X), want)


def test_split_concat_convs_leaves_a_concat_that_feeds_more_than_the_conv():
    inits = {"w": RNG.standard_normal((5, 7, 3, 3)), "wa": RNG.standard_normal((3, 4, 1, 1))}
    m = _model([helper.make_node("Conv", ["x", "wa"], ["a"]),
                helper.make_node("Concat", ["a", "x"], ["c"], axis=1),
                helper.make_node("Conv", ["c", "w"], ["u"], pads=[1, 1, 1, 1]),
                helper.make_node("ReduceMean", ["c"], ["r"], axes=[1], keepdims=1),
                helper.make_node("Add", ["u", "r"], ["y"])], inits, (1, 5, 9, 11))
    assert graph_opt.split_concat_convs(m) == 0
    assert [n.op_type for n in m.graph.node] == ["Conv", "Concat", "Conv", "ReduceMean", "Add"]
    onnx.checker.check_model(m, full_check=True)


def test_conv_transpose_output_padding_becomes_asymmetric_pads_exactly():
    w = RNG.standard_normal((4, 3, 3, 3))
    m = _model([helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2, 2], pads=[1, 1, 1, 1],
                                 output_padding=[1, 1])], {"w": w}, (1, 3, 18, 22))
    want = _run(m, X)
    assert want.shape == (1, 3, 18, 22)
    assert graph_opt.rewrite_conv_transpose_output_padding(m) == 1
    assert [n.op_type for n in m.graph.node] == ["ConvTranspose"]
    attrs = {a.name: helper.get_attribute_value(a) for a in m.graph.node[0].attribute}
    assert "output_padding" not in attrs and attrs["pads"] == [1, 1, 0, 0]
    m = onnx.shape_inference.infer_shapes(m, strict_mode=True)
    onnx.checker.check_model(m, full_check=True)
    np.testing.assert_allclose(_run(m, X), want, rtol=1e-6, atol=1e-6)
    # end pads below output_padding cannot become (negative) pads: left alone
    m = _model([helper.make_node("ConvTranspose", ["x", "w"], ["y"], strides=[2, 2], output_padding=[1, 1])],
               {"w": w}, (1, 3, 20, 24))
    assert graph_opt.rewrite_conv_transpose_output_padding(m) == 0


def _pad_conv_model(pads_nodes, pads_name, value=None, mode="constant"):
    inits = {"w": RNG.standard_normal((5, 4, 2, 2))}
    pad_inputs = ["x", pads_name] + (["v"] if value is not None else [])
    if value is not None:
        inits["v"] = np.array(value)
    nodes = pads_nodes + [helper.make_node("Pad", pad_inputs, ["p"], mode=mode),
                          helper.make_node("Conv", ["p", "w"], ["y"], pads=[1, 0, 0, 0])]
    return _model(nodes, inits, (1, 5, 10, 11))


def test_fuse_pad_into_conv_is_exact_also_through_a_constant_chain():
    amounts = np.array([0, 0, 0, 0, 0, 0, 1, 1], np.int64)       # bottom/right by 1, as PhaseTail pads
    chain = [helper.make_node("Constant", [], ["c"], value=numpy_helper.from_array(amounts.astype(np.float32))),
             helper.make_node("Cast", ["c"], ["pads"], to=TensorProto.INT64)]
    for m in (_pad_conv_model(chain, "pads"), _pad_conv_model(chain, "pads", value=0.0)):
        want = _run(m, X)
        assert graph_opt.fuse_pad_into_conv(m) == 1
        assert [n.op_type for n in m.graph.node] == ["Conv"]     # the constant chain is gone too
        attrs = {a.name: helper.get_attribute_value(a) for a in m.graph.node[0].attribute}
        assert attrs["pads"] == [1, 0, 1, 1]
        onnx.checker.check_model(onnx.shape_inference.infer_shapes(m, strict_mode=True), full_check=True)
        np.testing.assert_allclose(_run(m, X), want, rtol=1e-6, atol=1e-6)


def test_fold_static_shapes_folds_pad_amounts_of_a_dynamic_batch_graph():
    # x [N, 4, 9, 11]; y = Reshape(x, [N, 4, 99]); the width pad is Shape(y)[2] - 98 = 1, computed
    # the way torch computes F.pad's amounts; onnx's own inference cannot see through the Reshape
    i64 = lambda name, v: numpy_helper.from_array(np.array(v, np.int64), name)  # noqa: E731
    nodes = [helper.make_node("Shape", ["x"], ["sx"]), helper.make_node("Gather", ["sx", "zero"], ["n"], axis=0),
             helper.make_node("Unsqueeze", ["n", "axes"], ["n1"]),
             helper.make_node("Concat", ["n1", "rest"], ["target"], axis=0),
             helper.make_node("Reshape", ["x", "target"], ["y"]),
             helper.make_node("Shape", ["y"], ["sy"]), helper.make_node("Gather", ["sy", "two"], ["wy"], axis=0),
             helper.make_node("Sub", ["wy", "c98"], ["dw"]), helper.make_node("Unsqueeze", ["dw", "axes"], ["dw1"]),
             helper.make_node("ConstantOfShape", ["seven"], ["zeros"], value=i64("v", [0])),
             helper.make_node("Concat", ["zeros", "dw1"], ["pads"], axis=0),
             helper.make_node("Pad", ["x", "pads"], ["p"]), helper.make_node("Relu", ["p"], ["out"])]
    inits = [i64("zero", 0), i64("two", 2), i64("axes", [0]), i64("rest", [4, 99]), i64("c98", 98), i64("seven", [7])]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["N", 4, 9, 11])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    xs = [RNG.standard_normal((b, 4, 9, 11)).astype(np.float32) for b in (1, 3)]
    want = [_run(m, x) for x in xs]
    assert graph_opt.fold_export_constants(m) > 0
    assert [n.op_type for n in m.graph.node] == ["Pad", "Relu"]       # Shape, Reshape and the chain are gone
    pads = next(t for t in m.graph.initializer if t.name == m.graph.node[0].input[1])
    assert numpy_helper.to_array(pads).tolist() == [0, 0, 0, 0, 0, 0, 0, 1]
    assert not m.graph.value_info                                      # the Reshape's annotation is not kept
    onnx.checker.check_model(onnx.shape_inference.infer_shapes(m, strict_mode=True), full_check=True)
    for x, w in zip(xs, want):
        assert w.shape == (x.shape[0], 4, 9, 12)
        np.testing.assert_array_equal(_run(m, x), w)


@pytest.mark.parametrize("case", ["nonzero_value", "reflect", "channel_pad"])
def test_fuse_pad_into_conv_leaves_pads_a_conv_cannot_express(case):
    amounts = np.array([0, 0, 0, 0, 0, 0, 1, 1], np.int64)
    kw = {"nonzero_value": dict(value=1.0), "reflect": dict(mode="reflect"), "channel_pad": {}}[case]
    if case == "channel_pad":
        amounts = np.array([0, 1, 0, 0, 0, 0, 1, 1], np.int64)
    m = _pad_conv_model([helper.make_node("Constant", [], ["pads"], value=numpy_helper.from_array(amounts))], "pads", **kw)
    assert graph_opt.fuse_pad_into_conv(m) == 0
    assert "Pad" in [n.op_type for n in m.graph.node]


def test_split_concat_convs_is_exact():
    inits = {"w": RNG.standard_normal((5, 7, 3, 3)), "b": RNG.standard_normal(5), "wa": RNG.standard_normal((3, 4, 1, 1))}
    m = _model([helper.make_node("Conv", ["x", "wa"], ["a"]),
                helper.make_node("Concat", ["a", "x"], ["c"], axis=1),
                helper.make_node("Conv", ["c", "w", "b"], ["y"], pads=[1, 1, 1, 1])], inits, (1, 5, 9, 11))
    want = _run(m, X)
    assert graph_opt.split_concat_convs(m, channel_multiple=16) == 0     # 5 channels: not NCHWc-aligned
    assert [n.op_type for n in m.graph.node] == ["Conv", "Concat", "Conv"]
    assert graph_opt.split_concat_convs(m) == 1
    assert [n.op_type for n in m.graph.node] == ["Conv", "Conv", "Conv", "Add"]
    onnx.checker.check_model(m, full_check=True)
    np.testing.assert_allclose(_run(m, X), want, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("attention", ["reference", "per_head", "tokens"])
def test_export_form_equals_the_reference_model(attention):
    from meter_edge.export_modules import to_export_form
    from meter_edge.model import create_model

    model = create_model("xxs", weights=str(NYU_XXS))
    fast = to_export_form(model, attention)
    # 64x128: the official layout; 64x60: the last up block's skip is one column short and gets
    # the official zero padding (inside PhaseTail)
    for (h, w), out in (((64, 128), (2, 1, 16, 32)), ((64, 60), (2, 1, 16, 16))):
        x = torch.randn(2, 3, h, w, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            want, got = model(x), fast(x)
        assert got.shape == want.shape == out
        torch.testing.assert_close(got, want, atol=2e-3, rtol=1e-5)
    assert model.encoder.mvit[0].__class__.__name__ == "METERBlock"    # the reference is untouched
    assert model.decoder.__class__.__name__ == "Decoder"
    with pytest.raises(ValueError, match="unknown attention form"):
        to_export_form(model, "flash")


def test_token_transformer_folds_conv3_into_the_mlp_exactly():
    # conv3 after the transformer: then(x2 + W2 h + b2) computed as W3 x2 + (W3 W2) h + ... (no Add,
    # and a hidden -> C weight instead of hidden -> dim); float64, so only the algebra is tested
    from meter_edge.export_modules import TokenTransformer, patch_tokens
    from meter_edge.model import Transformer, unfold_patches

    torch.manual_seed(0)
    t = Transformer(16, 32, 4, 8).double().eval()
    for p in t.parameters():
        p.data.normal_(0, 0.3)
    then = torch.nn.Linear(16, 12).double()
    folded = TokenTransformer(t, then=then).eval()
    assert not hasattr(folded, "ff") and folded.hidden_then.shape == (32, 12)
    x = torch.randn(2, 16, 6, 8, dtype=torch.float64)                    # (B, dim, 2h, 2w)
    seq = unfold_patches(x)                                              # (B, 4, N, dim)
    tokens = patch_tokens(seq)                                           # rows ((b*2 + ph)*N + n)*2 + pw
    with torch.no_grad():
        want = patch_tokens(then(t(seq)))
        torch.testing.assert_close(folded(tokens, 2), want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(TokenTransformer(t)(tokens, 2), patch_tokens(t(seq)),
                                   rtol=1e-12, atol=1e-12)


def _random_transformer(dim=16, hidden=32, heads=4, hd=8, std=0.3, seed=0):
    from meter_edge.model import Transformer

    torch.manual_seed(seed)
    t = Transformer(dim, hidden, heads, hd).double().eval()
    for p in t.parameters():
        p.data.normal_(0, std)
    return t


def test_attention_bounds_hold_for_any_input():
    # attention_bounds is a proof, not an estimate: no token may beat it, however large or
    # however aligned with the weights
    from meter_edge.export_modules import attention_bounds

    t = _random_transformer()
    (pre, _), = t.layers
    attn, norm = pre.fn, pre.norm
    score, value = attention_bounds(norm, attn)
    g = torch.Generator().manual_seed(0)
    w = attn.to_qkv.weight.detach()
    worst = torch.linalg.svd(w[:8] * norm.weight.detach())[2][:2]         # directions q likes most
    x = torch.cat([torch.randn(500, 16, generator=g, dtype=torch.float64) * 1e3,
                   torch.randn(500, 16, generator=g, dtype=torch.float64) + 5.0,
                   worst * 1e6, -worst, torch.zeros(1, 16, dtype=torch.float64)])
    qkv = attn.to_qkv(norm(x)).reshape(-1, 3, attn.heads, attn.head_dim)
    q, k, v = qkv.unbind(1)
    s = torch.einsum("ihd,jhd->hij", q, k) * attn.scale
    assert s.abs().max() <= score and v.abs().max() <= value
    assert s.abs().max() > 0.2 * score                       # and it is not absurdly loose here


def test_exp_attention_is_the_softmax_exactly_and_falls_back_where_unproven():
    from meter_edge.export_modules import EXP_SCORE_LIMIT, TokenTransformer, patch_tokens
    from meter_edge.model import unfold_patches

    t = _random_transformer()
    then = torch.nn.Linear(16, 12).double()
    x = torch.randn(2, 16, 6, 8, dtype=torch.float64)                    # (B, dim, 2h, 2w)
    seq = unfold_patches(x)
    tokens = patch_tokens(seq)
    with torch.no_grad():
        want = patch_tokens(then(t(seq)))
        fast = TokenTransformer(t, then=then).eval()
        assert fast.attn.exp_softmax and fast.attn.exp_form_safe(12)
        torch.testing.assert_close(fast(tokens, 2), want, rtol=1e-12, atol=1e-12)
        fast.attn.v_bound = 1e40                                          # sums no longer provably finite
        assert not fast.attn.exp_form_safe(12)
        torch.testing.assert_close(fast(tokens, 2), want, rtol=1e-12, atol=1e-12)
        big = _random_transformer(std=3.0)                                # scores may reach e^64: Softmax
        slow = TokenTransformer(big, then=then).eval()
        assert slow.attn.score_bound > EXP_SCORE_LIMIT and not slow.attn.exp_softmax
        torch.testing.assert_close(slow(tokens, 2), patch_tokens(then(big(seq))),
                                   rtol=1e-12, atol=1e-12)
        off = TokenTransformer(t, then=then, exp_softmax=False).eval()
        assert not off.attn.exp_softmax
        torch.testing.assert_close(off(tokens, 2), want, rtol=1e-12, atol=1e-12)


def test_layernorm_absorbs_the_biases_of_the_linears_after_it_exactly():
    from meter_edge.export_modules import LN_FOLD_MAX_CONDITION, fold_layernorm_bias

    g = torch.Generator().manual_seed(0)
    norm = torch.nn.LayerNorm(16).double()
    norm.weight.data = 0.5 + torch.rand(16, generator=g, dtype=torch.float64)    # gamma in [0.5, 1.5)
    norm.bias.data = torch.randn(16, generator=g, dtype=torch.float64)
    lins = [torch.nn.Linear(16, n).double() for n in (8, 24)]
    x = torch.cat([torch.randn(64, 16, generator=g, dtype=torch.float64),
                   torch.randn(64, 16, generator=g, dtype=torch.float64) * 100 + 7])
    with torch.no_grad():
        want = [lin(norm(x)) for lin in lins]
        new = fold_layernorm_bias(norm, lins)
        assert new is not None and all(lin.bias is None for lin in lins)
        for lin, w in zip(lins, want):
            torch.testing.assert_close(lin(new(x)), w, rtol=1e-10, atol=1e-10)
        # the constant it relies on: sum_i y_i / gamma_i = dim for every token
        torch.testing.assert_close((new(x) / new.weight).sum(-1), torch.full((128,), 16.0, dtype=torch.float64))
        # refused, nothing changed: a zero gamma, or a fold that would amplify rounding too much
        for weight, bias in ((torch.cat([torch.zeros(1), torch.ones(15)]), torch.zeros(16)),
                             (torch.full((16,), 0.01), torch.linspace(-1, 1, 16) * LN_FOLD_MAX_CONDITION)):
            bad = torch.nn.LayerNorm(16).double()
            bad.weight.data, bad.bias.data = weight.double(), bias.double()
            lin = torch.nn.Linear(16, 4).double()
            before = lin.weight.detach().clone()
            assert fold_layernorm_bias(bad, [lin]) is None
            assert lin.bias is not None and torch.equal(lin.weight, before)


def test_token_transformer_with_folded_layernorm_biases_is_exact():
    from meter_edge.export_modules import TokenTransformer, patch_tokens
    from meter_edge.model import unfold_patches

    t = _random_transformer()
    for norm in (t.layers[0][0].norm, t.layers[0][1].norm):                 # well conditioned gammas
        norm.weight.data = norm.weight.data.abs() + 0.5
    then = torch.nn.Linear(16, 12).double()
    seq = unfold_patches(torch.randn(2, 16, 6, 8, dtype=torch.float64))
    tokens = patch_tokens(seq)
    with torch.no_grad():
        fast = TokenTransformer(t, then=then).eval()
        assert fast.attn.to_q.bias is None and fast.attn.to_v.bias is None and fast.ff_in.bias is None
        assert fast.norm1 is not t.layers[0][0].norm and t.layers[0][1].fn.net[0].bias is not None  # t untouched
        torch.testing.assert_close(fast(tokens, 2), patch_tokens(then(t(seq))),
                                   rtol=1e-12, atol=1e-12)


def test_patch_tokens_order_and_inverse():
    # row ((b*2 + ph)*N + n)*2 + pw: what FastMETERBlock's one-Transpose unfold produces
    from meter_edge.export_modules import patch_sequences, patch_tokens
    from meter_edge.model import unfold_patches

    x = torch.arange(2 * 3 * 4 * 6, dtype=torch.float64).reshape(2, 3, 4, 6)    # (B, dim, 2h, 2w)
    tokens = patch_tokens(unfold_patches(x))                                      # (B*4*N, dim)
    b, d, hh, ww = x.shape
    want = x.permute(0, 2, 3, 1).reshape(b, hh // 2, 2, ww * d).transpose(1, 2).reshape(-1, d)
    assert torch.equal(tokens, want)
    assert torch.equal(patch_sequences(tokens, 2), unfold_patches(x))


@pytest.mark.parametrize("budget", [None, 4608, 2304, 1000])   # 1, 2 and 4 chunks (4 at 1000 too)
@pytest.mark.parametrize("well_conditioned", [True, False])     # v's ones row from the Gemm / from a Pad
def test_token_attention_is_exact_in_every_chunking_and_form(monkeypatch, budget, well_conditioned):
    from meter_edge import export_modules
    from meter_edge.export_modules import TokenTransformer, attention_chunks, patch_tokens
    from meter_edge.model import unfold_patches

    if budget is not None:
        monkeypatch.setattr(export_modules, "ATTENTION_CHUNK_BYTES", budget)
    t = _random_transformer()
    if well_conditioned:
        for norm in (t.layers[0][0].norm, t.layers[0][1].norm):
            norm.weight.data = norm.weight.data.abs() + 0.5
    then = torch.nn.Linear(16, 12).double()
    seq = unfold_patches(torch.randn(2, 16, 6, 8, dtype=torch.float64))         # 12 tokens per offset
    with torch.no_grad():
        fast = TokenTransformer(t, then=then).eval()
        a = fast.attn
        assert (a.v_ones is not None) == well_conditioned
        chunks = attention_chunks(4, 12, export_modules.ATTENTION_CHUNK_BYTES // 4)
        assert chunks == {None: 1, 4608: 2, 2304: 4, 1000: 4}[budget]
        assert a.exp_form_safe(12)
        torch.testing.assert_close(fast(patch_tokens(seq), 2), patch_tokens(then(t(seq))), rtol=1e-12, atol=1e-12)


def test_matmul_then_relu_becomes_a_fusable_gemm():
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    w = numpy_helper.from_array(rng.standard_normal((8, 6)).astype(np.float32), "w")
    w3 = numpy_helper.from_array(rng.standard_normal((6, 6)).astype(np.float32), "w3")
    nodes = [helper.make_node("MatMul", ["x", "w"], ["a"]), helper.make_node("Relu", ["a"], ["r"]),      # converted
             helper.make_node("MatMul", ["r", "w3"], ["b"]),                                              # no Relu after
             helper.make_node("Reshape", ["b", "s"], ["b3"]), helper.make_node("MatMul", ["b3", "w3"], ["c"]),
             helper.make_node("Relu", ["c"], ["y"])]                                                      # 3-D: kept
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [4, 8])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [2, 2, 6])],
                              [w, w3, numpy_helper.from_array(np.array([2, 2, 6], np.int64), "s")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    x = rng.standard_normal((4, 8)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    want = run(model)
    assert graph_opt.matmul_relu_to_gemm(model) == 1
    assert [n.op_type for n in model.graph.node] == ["Gemm", "Relu", "MatMul", "Reshape", "MatMul", "Relu"]
    assert len(model.graph.node[0].input) == 2                               # no C
    onnx.checker.check_model(model, full_check=True)
    np.testing.assert_allclose(run(model), want, rtol=1e-6, atol=1e-6)


def test_readers_of_an_add_operand_are_scheduled_before_the_add():
    import onnxruntime as ort

    rng = np.random.default_rng(0)
    w = lambda name: numpy_helper.from_array(rng.standard_normal((4, 4, 1, 1)).astype(np.float32), name)
    nodes = [helper.make_node("Conv", ["x", "w1"], ["y"], name="first"),
             helper.make_node("Conv", ["y", "w2"], ["z"], name="body"),
             helper.make_node("Add", ["z", "y"], ["r"], name="residual"),       # y is its operand...
             helper.make_node("Relu", ["r"], ["s"], name="after"),
             helper.make_node("Conv", ["y", "w3"], ["k"], name="skip"),         # ...and read again here
             helper.make_node("Conv", ["s", "w4"], ["u"], name="late"),         # needs the Add: stays
             helper.make_node("Add", ["u", "k"], ["out"], name="join")]
    vi = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 4, 3, 3])
    model = helper.make_model(helper.make_graph(nodes, "g", [vi("x")], [vi("out")], [w("w1"), w("w2"), w("w3"), w("w4")]),
                              opset_imports=[helper.make_opsetid("", 13)])
    x = rng.standard_normal((1, 4, 3, 3)).astype(np.float32)
    run = lambda m: ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    want = run(model)
    assert graph_opt.schedule_before_inplace_adds(model) == 1
    assert [n.name for n in model.graph.node] == ["first", "body", "skip", "residual", "after", "late", "join"]
    onnx.checker.check_model(model, full_check=True)
    np.testing.assert_array_equal(run(model), want)
    assert graph_opt.schedule_before_inplace_adds(model) == 0                # idempotent


def test_the_decoders_skip_conv_runs_before_the_residual_add_it_would_block(exported):
    names = [n.name for n in onnx.load(str(exported["optimized"].path)).graph.node]
    assert names.index("/decoder/tail/mix_skip/Conv") < names.index("/encoder/mv2.2/Add")


def test_official_checkpoints_get_the_exp_attention():
    from meter_edge.export_modules import EXP_SCORE_LIMIT, to_export_form
    from meter_edge.model import create_model

    for path in (NYU_XXS, NYU_XXS.parent / "build_model_best_kitti_xxs"):
        fast = to_export_form(create_model("xxs", weights=str(path)))
        bounds = [b.transformer.attn.score_bound for b in fast.encoder.mvit]
        assert all(b.transformer.attn.exp_softmax for b in fast.encoder.mvit)
        assert max(bounds) < EXP_SCORE_LIMIT                              # 31.8 .. 54.2 for these two
        # and every LayerNorm takes its Linears' biases (all gammas of these two are >= 0.12)
        assert all(b.transformer.attn.to_v.bias is None and b.transformer.ff_in.bias is None
                   for b in fast.encoder.mvit)


def test_phase_tail_only_where_it_pays_and_exact_where_forced():
    from meter_edge.export_modules import to_export_form
    from meter_edge.model import create_model

    torch.manual_seed(0)
    s = create_model("s")                                   # last up block: 16 channels, NCHWc-aligned
    assert to_export_form(s).decoder.__class__.__name__ == "Decoder"
    forced = to_export_form(s, phase_tail=True)
    assert forced.decoder.__class__.__name__ == "FastDecoder"
    x = torch.randn(1, 3, 64, 60, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(forced(x), s(x), atol=1e-3, rtol=1e-4)


def test_phase_layout_weights_are_exact_reindexings():
    import torch.nn.functional as F

    from meter_edge.export_modules import (phase_conv3x3_weight, phase_stride2_weight, phase_to_phase2_weight,
                                           subpixel_convt_weight)

    g = torch.Generator().manual_seed(0)
    d = torch.randn(2, 5, 6, 8, generator=g, dtype=torch.float64)
    wt = torch.randn(5, 3, 3, 3, generator=g, dtype=torch.float64)
    u = F.conv_transpose2d(d, wt, stride=2, padding=1, output_padding=1)          # (2, 3, 12, 16)
    got = F.conv2d(F.pad(d, (0, 1, 0, 1)), subpixel_convt_weight(wt))
    torch.testing.assert_close(F.pixel_shuffle(got, 2), u)
    w = torch.randn(4, 3, 3, 3, generator=g, dtype=torch.float64)
    full = F.conv2d(u, w, padding=1)                                              # (2, 4, 12, 16)
    torch.testing.assert_close(F.conv2d(F.pixel_unshuffle(u, 2), phase_conv3x3_weight(w), padding=1),
                               F.pixel_unshuffle(full, 2))
    torch.testing.assert_close(F.conv2d(u, phase_stride2_weight(w), stride=2, padding=1),
                               F.pixel_unshuffle(full, 2))
    torch.testing.assert_close(F.conv2d(F.pixel_unshuffle(u, 2), phase_to_phase2_weight(w), stride=2, padding=1),
                               F.pixel_unshuffle(full, 4))


def test_attention_chunks_keep_each_chunk_under_the_limit():
    from meter_edge.export_modules import ATTENTION_CHUNK_BYTES, attention_chunks

    assert attention_chunks(4, 48, ATTENTION_CHUNK_BYTES // 4) == 1     # XXS block 2 at 192x256
    assert attention_chunks(4, 192, ATTENTION_CHUNK_BYTES // 4) == 4    # XXS block 1: 4 x 590 KB scores
    assert attention_chunks(16, 192, 4 * 192 * 192 * 4) == 4
    assert attention_chunks(4, 2000, 1024) == 4                         # never more chunks than sequences
    for s, n in ((4, 100), (16, 300), (8, 64)):
        c = attention_chunks(s, n, 1 << 20)
        assert s % c == 0 and (s // c * n * n * 4 <= 1 << 20 or c == s)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("ops")
    kw = dict(weights=str(NYU_XXS), input_size=(64, 64), gate=False)
    return {"optimized": export_onnx("xxs", output=d / "o.onnx", **kw),
            "plain": export_onnx("xxs", output=d / "p.onnx", optimize=False, **kw),
            "fp16": export_onnx("xxs", output=d / "h.onnx", fp16=True, **kw),
            "fp16_all": export_onnx("xxs", output=d / "a.onnx", fp16=True, fp16_keep_fp32="none", **kw),
            "baked": export_onnx("xxs", output=d / "b.onnx", bake_normalization=True, **kw),
            # 64x124 pads the 1/4 skip (124 -> 31 at 1/4, 32 from the decoder) as KITTI's 192x636 does
            "plain_padded": export_onnx("xxs", output=d / "pp.onnx", optimize=False, **dict(kw, input_size=(64, 124))),
            "dynamic": export_onnx("xxs", output=d / "d.onnx", dynamic_batch=True, **dict(kw, input_size=(64, 124))),
            "dynamic_plain": export_onnx("xxs", output=d / "dp.onnx", dynamic_batch=True, optimize=False,
                                         **dict(kw, input_size=(64, 124)))}


GRAPH_KINDS = ["optimized", "plain", "fp16", "fp16_all", "baked", "plain_padded", "dynamic", "dynamic_plain"]


@pytest.mark.parametrize("kind", GRAPH_KINDS)
def test_opset13_graphs_use_only_ops_tensorrt_82_parses(exported, kind):
    m = onnx.load(str(exported[kind].path))
    ops = {n.op_type for n in m.graph.node}
    assert ops <= graph_opt.TRT82_ALLOWED_OPS, ops - graph_opt.TRT82_ALLOWED_OPS
    # every Pad takes its amounts from an initializer: no computed chain (ConstantOfShape ...,
    # which TensorRT 8.x parsers reject, onnx/onnx-tensorrt#264)
    inits = {t.name for t in m.graph.initializer}
    assert all(n.input[1] in inits for n in m.graph.node if n.op_type == "Pad")
    if kind == "dynamic_plain":   # only the batch size is computed from a Shape
        for n in m.graph.node:
            if n.op_type == "Gather" and any(s.op_type == "Shape" and s.output[0] == n.input[0] for s in m.graph.node):
                assert graph_opt._constant_value(m.graph, n.input[1], m.opset_import).tolist() == 0
    assert not ops & {"LayerNormalization", "NonZero", "GridSample", "Einsum"}
    assert all(n.domain in ("", "ai.onnx") for n in m.graph.node)
    assert not any(t.data_type == TensorProto.INT64 and t.dims and np.prod(t.dims) > 64 for t in m.graph.initializer)
    if "plain" not in kind:
        for n in m.graph.node:
            if n.op_type == "ConvTranspose":
                assert all(a.name != "output_padding" for a in n.attribute)


def test_optimized_graph_has_fewer_convs_and_no_unfold_fold_transposes(exported, tmp_path):
    opt, plain = exported["optimized"], exported["plain"]
    assert opt.ops["Conv"] < plain.ops["Conv"]                # 3x3 -> 1x1 pairs folded
    # every Concat -> Conv is split (NCHWc-aligned) or gone (the last up block runs in phase
    # layout): no Concat at 64x64, where no attention is chunked
    assert opt.ops.get("Concat", 0) == 0 and plain.ops["Concat"] == 6
    # the phase-layout tail: its ConvTranspose, crop and Pad are gone, one DepthToSpace at the end
    assert plain.ops["ConvTranspose"] == 3 and opt.ops["ConvTranspose"] == 2
    assert opt.ops["DepthToSpace"] == 1
    # attention as Exp (scores provably bounded): no Softmax; per block one Slice (the
    # denominators) and one Split (q^T, k^T, v^T). No Pad: v's row of ones comes from the q/k/v
    # Gemm (the LayerNorm bias fold makes (1 / gamma) / dim a weight row that yields 1)
    assert "Softmax" not in opt.ops and opt.ops["Exp"] == 3 and opt.ops["Slice"] == 3 and opt.ops["Split"] == 3
    assert "Pad" not in opt.ops
    m = onnx.load(str(opt.path))
    assert m.graph.node[-1].op_type == "DepthToSpace" and m.graph.node[-1].output[0] == "depth"
    def perms(path):
        m = onnx.load(str(path))
        return [list(a.ints) for n in m.graph.node if n.op_type == "Transpose" for a in n.attribute if a.name == "perm"]

    unfold, fold = [0, 3, 5, 2, 4, 1], [0, 5, 3, 1, 4, 2]       # meter_edge.model.unfold_patches / fold_patches
    assert perms(plain.path).count(unfold) == 3 and perms(plain.path).count(fold) == 3
    assert unfold not in perms(opt.path) and fold not in perms(opt.path)
    # token-major unfold/fold (export_modules "tokens"): NCHW <-> NHWC permutes (folded into
    # onnxruntime's NCHWc reorders) and one Transpose of image rows each way; in the attention,
    # q/k/v to channel-major and back (2-D transposes of whole (N, rows) blocks), q^T and v^T
    # for the attention MatMuls, and their (N, rows) outputs back to channel-major; nothing 6-D
    assert perms(opt.path).count([0, 2, 3, 1]) == 3 and perms(opt.path).count([0, 3, 1, 2]) == 3
    assert perms(opt.path).count([0, 2, 1, 3]) == 6               # unfold and fold rows
    assert perms(opt.path).count([0, 1, 3, 2]) == 6               # q/k/v in, attention out
    assert perms(opt.path).count([0, 1, 2, 4, 3]) == 9            # q^T, v^T, attention outputs
    assert all(len(p) <= 5 for p in perms(opt.path))
    # onnxruntime folds q^T and v^T into its MatMuls (scores as A, v transposed as B), so only
    # the output Transposes stay (ahead of the Div, so its denominators broadcast along a
    # middle axis)
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.optimized_model_filepath = str(tmp_path / "ort_optimized.onnx")
    ort.InferenceSession(str(opt.path), so, providers=["CPUExecutionProvider"])
    o = onnx.load(so.optimized_model_filepath)
    fused = [{a.name: a.i for a in n.attribute if a.name in ("transA", "transB")} for n in o.graph.node
             if n.op_type == "FusedMatMul"]
    assert sorted(map(sorted, map(dict.items, fused))) == sorted([[("transA", 1), ("transB", 0)],
                                                                  [("transA", 0), ("transB", 1)]] * 3)
    perms5 = [n for n in o.graph.node if n.op_type == "Transpose" and len(n.attribute[0].ints) == 5]
    assert len(perms5) == 3
    # 2-D token Linears as Gemm, 4 per block: to_out (+ residual as C), the MLP's first Linear (no
    # C: its bias is folded into the LayerNorm; a Gemm so that onnxruntime fuses its ReLU), and
    # conv3 folded into the MLP's second (two Gemms). q, k and v (bias folded too) are one MatMul.
    gemms = [n for n in m.graph.node if n.op_type == "Gemm"]
    assert len(gemms) == 12 and sum(len(n.input) == 2 for n in gemms) == 3
    assert opt.ops["MatMul"] == 3 * 1 + 3 * 2                 # q/k/v + QK^T and AV per block (1 chunk)
    # no residual Add left in the transformers (only the decomposed LayerNorms' own Adds)
    assert not [n.name for n in m.graph.node if n.op_type == "Add" and "transformer" in n.name and "norm" not in n.name]


def test_large_attention_is_chunked_in_the_export(tmp_path):
    r = export_onnx("xxs", output=tmp_path / "c.onnx", weights=str(NYU_XXS), input_size=(192, 256), gate=False)
    # block 1 (192 tokens per offset): 4 chunks; blocks 2 and 3 fit the cache in one piece
    assert r.ops["Exp"] == 4 + 1 + 1 and r.ops["Concat"] == 1 and "Softmax" not in r.ops


def test_exp_attention_also_where_a_chunk_outgrows_the_cache(tmp_path, monkeypatch):
    # the scores are the A operand (not packed), so the Exp form pays in every chunk size (KITTI's
    # 192x636 block 1: 3.7 MB chunks); shrink the limit so that block 1 of a 64x64 export (16
    # tokens) needs 4 chunks over it
    from meter_edge import export_modules

    monkeypatch.setattr(export_modules, "ATTENTION_CHUNK_BYTES", 2048)
    r = export_onnx("xxs", output=tmp_path / "s.onnx", weights=str(NYU_XXS), input_size=(64, 64))
    assert r.gate.passed
    assert "Softmax" not in r.ops and r.ops["Exp"] == 4 + 1 + 1           # block 1 in 4 chunks


def _precision_of(model, op_type):
    """Element types feeding the first input of each ``op_type`` node (via value_info/initializers)."""
    m = onnx.shape_inference.infer_shapes(model)
    types = {vi.name: vi.type.tensor_type.elem_type for vi in list(m.graph.value_info) + list(m.graph.input)}
    return [types.get(n.input[0]) for n in m.graph.node if n.op_type == op_type]


def test_fp16_keeps_layernorm_and_softmax_in_fp32_unless_told(exported):
    h = onnx.load(str(exported["fp16"].path))
    assert set(_precision_of(h, "Softmax")) == {TensorProto.FLOAT}
    assert set(_precision_of(h, "Pow")) == {TensorProto.FLOAT} and set(_precision_of(h, "Sqrt")) == {TensorProto.FLOAT}
    assert set(_precision_of(h, "Conv")) == {TensorProto.FLOAT16}
    assert set(_precision_of(h, "MatMul")) == {TensorProto.FLOAT16}
    a = onnx.load(str(exported["fp16_all"].path))
    assert set(_precision_of(a, "Softmax")) == {TensorProto.FLOAT16}
    assert set(_precision_of(a, "Pow")) == {TensorProto.FLOAT16}
    assert exported["fp16_all"].ops["Cast"] == 2               # only at the float32 input and output
    x = np.random.default_rng(0).standard_normal((1, 3, 64, 64)).astype(np.float32)
    import onnxruntime as ort

    y32 = ort.InferenceSession(str(exported["optimized"].path), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]
    for kind in ("fp16", "fp16_all"):
        y = ort.InferenceSession(str(exported[kind].path), providers=["CPUExecutionProvider"]).run(None, {"image": x})[0]
        assert y.dtype == np.float32 and y.shape == y32.shape
        assert float(np.abs(y - y32).max()) < 3.0                  # within the fp16 default atol


def test_graph_macs_of_a_plain_export_is_the_models_true_count(exported):
    from meter_edge import create_model
    from meter_edge.macs import count_macs

    plain = graph_opt.graph_macs(onnx.load(str(exported["plain"].path)))
    assert sum(plain.values()) == count_macs(create_model("xxs"), (64, 64)).macs    # to the MAC
    assert set(plain) == {"Conv", "ConvTranspose", "MatMul"}                       # the plain Linears are MatMuls
    opt = graph_opt.graph_macs(onnx.load(str(exported["optimized"].path)))
    assert opt["Gemm"] > 0 and opt["Conv"] != plain["Conv"]


def test_node_macs_counts_each_op_by_hand():
    """A 3x3 conv (4 -> 6, 9x11) and its 1x1 (6 -> 2), a strided ConvTranspose, a transA Gemm and
    a batched MatMul, each checked against M*K*N by hand, and the fold's count after it."""
    w3, w1 = RNG.standard_normal((6, 4, 3, 3)), RNG.standard_normal((2, 6, 1, 1))
    wt = RNG.standard_normal((2, 3, 2, 2))                       # ConvTranspose: (in, out, kh, kw)
    g_b, mm_b = RNG.standard_normal((6, 5)), RNG.standard_normal((3, 11, 7))
    nodes = [helper.make_node("Conv", ["x", "w3"], ["a"], pads=[1, 1, 1, 1]),
             helper.make_node("Conv", ["a", "w1"], ["b"]),                                    # (1, 2, 9, 11)
             helper.make_node("ConvTranspose", ["b", "wt"], ["t"], strides=[2, 2]),            # (1, 3, 18, 22)
             helper.make_node("Reshape", ["t", "s1"], ["t2"]),                                 # (6, 198)
             helper.make_node("Gemm", ["t2", "gb"], ["g"], transA=1),                          # (198, 6) @ (6, 5)
             helper.make_node("Reshape", ["g", "s2"], ["g3"]),                                 # (3, 66, 5)
             helper.make_node("Transpose", ["g3"], ["g4"], perm=[0, 2, 1]),                    # (3, 5, 66)
             helper.make_node("Slice", ["g4", "st", "en", "ax"], ["g5"]),                      # (3, 5, 11)
             helper.make_node("MatMul", ["g5", "mmb"], ["y"])]                                 # (3, 5, 7)
    inits = {"w3": w3, "w1": w1, "wt": wt, "gb": g_b, "mmb": mm_b}
    m = _model(nodes, inits, (3, 5, 7))
    m.graph.initializer.extend([numpy_helper.from_array(np.array(v, np.int64), k) for k, v in
                                (("s1", [6, 198]), ("s2", [3, 66, 5]), ("st", [0]), ("en", [11]), ("ax", [2]))])
    counted = [(n.op_type, macs) for n, macs in graph_opt.node_macs(m)]
    hw = 9 * 11
    assert counted == [("Conv", 6 * 4 * 9 * hw), ("Conv", 2 * 6 * hw), ("ConvTranspose", 2 * 3 * 4 * hw),
                       ("Gemm", 198 * 6 * 5), ("MatMul", 3 * 5 * 11 * 7)]
    assert graph_opt.graph_macs(m)["Conv"] == 6 * 4 * 9 * hw + 2 * 6 * hw
    assert graph_opt.fold_conv_pairs(m) == 1
    assert graph_opt.graph_macs(m)["Conv"] == 2 * 4 * 9 * hw                   # one 3x3 conv 4 -> 2


def test_graph_macs_refuses_a_dynamic_graph(exported):
    with pytest.raises(ValueError, match="not static"):
        graph_opt.graph_macs(onnx.load(str(exported["dynamic"].path)))
