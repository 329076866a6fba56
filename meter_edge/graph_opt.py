"""ONNX-level rewrite passes for the exported METER graph (host side; onnx + numpy, no torch).

* :func:`fold_conv_pairs`: a KxK conv followed by a 1x1 conv with nothing in between (METER's
  "separable" conv: a full 3x3 conv then a 1x1 conv, BN already folded by the exporter) is one
  KxK conv: W'[o] = sum_m W1[o, m] W3[m], b' = W1 b3 + b1. Exact in real arithmetic.
* :func:`split_concat_convs`: Conv(Concat(a, b)) = Conv_a(a) + Conv_b(b) with the weight split
  along its input channels: no concatenated copy, and onnxruntime fuses the Add into the conv.
* :func:`rewrite_conv_transpose_output_padding`: ConvTranspose(k3, s2, pads (1, 1),
  output_padding 1) is exactly ConvTranspose(k3, s2, pads (1, 0)): the output_padding becomes
  an asymmetric end pad. Some execution providers mishandle output_padding.
* :func:`fuse_pad_into_conv`: a constant-zero spatial Pad in front of a Conv goes into its pads.
* :func:`fold_static_shapes`: Shape values (and Gathers of static dims) become initializers.
* :func:`constant_pad_amounts`: the other Pads get their computed amounts as an initializer
  (these two, :func:`fold_export_constants`, run on every export, the plain one included).
* :func:`matmul_relu_to_gemm`: a 2-D MatMul by a constant, then Relu, as Gemm (fusable Relu).
* :func:`schedule_before_inplace_adds`: node order only, so that residual Adds can run in place.
* :func:`node_macs` / :func:`graph_macs`: the multiply-accumulates of a static graph per node
  / per op type, in the "true" convention of :mod:`meter_edge.macs` (each graph's own MACs: zero taps of a rewritten kernel
  count, and the Linears and attention products appear as Gemm / MatMul).
* :func:`convert_to_fp16`: fp16 weights and activations with float32 graph inputs/outputs
  (Casts inserted), keeping LayerNorm's ReduceMean/Sub/Pow/Sqrt/Div chain and Softmax in fp32
  unless asked otherwise (fp16 LayerNorm after attention can overflow, jetson.md 6.3).
"""
from typing import Dict, Iterable, List, Optional, Sequence, Set, Tuple

import numpy as np

from .deps import require

# Ops the exported graph may contain at opset 13, all parsed by TensorRT 8.2's ONNX parser
# (onnx-tensorrt 8.2-GA docs/operators.md). A test walks every exported graph against it.
TRT82_ALLOWED_OPS = frozenset({
    "Add", "Cast", "Concat", "Constant", "Conv", "ConvTranspose", "Div", "Exp", "Gather", "Gemm", "MatMul", "Mul", "Pad",
    "Pow", "ReduceMean", "Relu", "Reshape", "Shape", "Slice", "Softmax", "Split", "Sqrt", "Squeeze", "Sub",
    "Transpose", "Unsqueeze", "Max", "Clip", "Identity", "DepthToSpace", "ReduceSum",
})
# Never acceptable for JetPack 4.6 targets (jetson.md section 6).
TRT82_FORBIDDEN_OPS = frozenset({"LayerNormalization", "NonZero", "GridSample", "Einsum", "Mod", "OneHot",
                                 "Reciprocal", "Hardmax", "MeanVarianceNormalization", "RoiAlign"})


def _consumers(graph) -> Dict[str, List]:
    out = {}  # type: Dict[str, List]
    for n in graph.node:
        for i in n.input:
            out.setdefault(i, []).append(n)
    return out


def _attrs(node) -> Dict[str, object]:
    onnx = require("onnx", "optimizing ONNX graphs")
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _initializers(graph) -> Dict[str, object]:
    return {t.name: t for t in graph.initializer}


def _graph_outputs(graph) -> Set[str]:
    return {o.name for o in graph.output}


def fold_conv_pairs(model) -> int:
    """Fold every Conv(KxK, group 1) -> Conv(1x1, group 1, stride 1, no pads) pair where the first
    conv's output feeds only the second. Returns the number of pairs folded (model edited in place)."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import numpy_helper

    g = model.graph
    inits = _initializers(g)
    outs = _graph_outputs(g)
    folded = 0
    changed = True
    while changed:
        changed = False
        cons = _consumers(g)
        for a in list(g.node):
            if a.op_type != "Conv" or a.output[0] in outs:
                continue
            users = cons.get(a.output[0], [])
            if len(users) != 1 or users[0].op_type != "Conv":
                continue
            b = users[0]
            aa, ba = _attrs(a), _attrs(b)
            if aa.get("group", 1) != 1 or ba.get("group", 1) != 1:
                continue
            if b.input[1] not in inits or a.input[1] not in inits:
                continue
            w1 = numpy_helper.to_array(inits[b.input[1]])
            if w1.shape[2:] != (1, 1) or any(s != 1 for s in ba.get("strides", [1, 1])) \
                    or any(p != 0 for p in ba.get("pads", [0, 0, 0, 0])) or ba.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
                continue
            if any(d != 1 for d in ba.get("dilations", [1, 1])):
                continue
            w3 = numpy_helper.to_array(inits[a.input[1]]).astype(np.float64)
            w1m = w1[:, :, 0, 0].astype(np.float64)                                    # (O, M)
            w = np.einsum("om,mikl->oikl", w1m, w3).astype(np.float32)                  # (O, I, K, K)
            bias = np.zeros(w1m.shape[0], np.float64)
            if len(b.input) > 2 and b.input[2]:
                if b.input[2] not in inits:
                    continue
                bias += numpy_helper.to_array(inits[b.input[2]]).astype(np.float64)
            if len(a.input) > 2 and a.input[2]:
                if a.input[2] not in inits:
                    continue
                bias += w1m @ numpy_helper.to_array(inits[a.input[2]]).astype(np.float64)
            wname, bname = b.output[0] + "__folded_w", b.output[0] + "__folded_b"
            g.initializer.extend([numpy_helper.from_array(w, wname),
                                  numpy_helper.from_array(bias.astype(np.float32), bname)])
            new = onnx.helper.make_node("Conv", [a.input[0], wname, bname], [b.output[0]],
                                        name=(b.name or b.output[0]) + "/folded", **aa)
            idx = list(g.node).index(a)
            g.node.remove(a)
            g.node.remove(b)
            g.node.insert(idx, new)
            folded += 1
            changed = True
            break
    remove_unused_initializers(model)
    return folded


def rewrite_conv_transpose_output_padding(model) -> int:
    """Replace each ConvTranspose with pads (begin, end) and output_padding op (end >= op) by one
    with pads (begin, end - op) and no output_padding: the same output (ONNX's output size is
    (in - 1) * stride + kernel - begin - end + op), without the attribute some execution
    providers mishandle. TensorRT's parser maps the pads to the deconvolution's pre/post padding
    (onnx-tensorrt's ConvTranspose importer). Returns the count (model edited in place)."""
    onnx = require("onnx", "optimizing ONNX graphs")

    count = 0
    for node in model.graph.node:
        if node.op_type != "ConvTranspose":
            continue
        at = _attrs(node)
        op = list(at.get("output_padding", []))
        if not any(op) or "output_shape" in at or at.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
            continue
        nd = len(op)
        pads = list(at.get("pads", [0] * 2 * nd))
        begin, end = pads[:nd], pads[nd:]
        if any(e - o < 0 for e, o in zip(end, op)):
            continue
        for a in [a for a in node.attribute if a.name in ("pads", "output_padding")]:
            node.attribute.remove(a)
        node.attribute.append(onnx.helper.make_attribute("pads", begin + [e - o for e, o in zip(end, op)]))
        count += 1
    return count


def _constant_value(graph, name: str, opsets, max_nodes: int = 32):
    """The value of tensor ``name`` if it is an initializer or computed from constants only (a
    short chain such as the exporter's Pad amounts), evaluated with onnx's reference
    evaluator; None otherwise."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import numpy_helper
    from onnx.reference import ReferenceEvaluator

    inits = _initializers(graph)
    producer = {o: n for n in graph.node for o in n.output}
    nodes, todo, seen = [], [name], set()
    while todo:
        t = todo.pop()
        if t in seen or t in inits or not t:
            continue
        seen.add(t)
        n = producer.get(t)
        if n is None or len(nodes) >= max_nodes:
            return None                                   # a graph input, or too long a chain
        nodes.append(n)
        todo.extend(n.input)
    if not nodes:
        return numpy_helper.to_array(inits[name]) if name in inits else None
    order = [n for n in graph.node if n in nodes]         # graph order is topological
    used = {i for n in order for i in n.input if i in inits}
    g = onnx.helper.make_graph(order, "const", [], [onnx.helper.make_value_info(name, onnx.TypeProto())],
                               [inits[i] for i in used])
    m = onnx.helper.make_model(g, opset_imports=list(opsets))
    return np.asarray(ReferenceEvaluator(m).run(None, {})[0])


def fuse_pad_into_conv(model) -> int:
    """Pad(constant 0, spatial axes only, amounts >= 0) feeding only a Conv -> the Conv's own
    (possibly asymmetric) pads. Exact. Returns the count (model edited in place)."""
    onnx = require("onnx", "optimizing ONNX graphs")

    g = model.graph
    cons = _consumers(g)
    count = 0
    for pad in list(g.node):
        if pad.op_type != "Pad" or len(pad.input) < 2 or pad.output[0] in _graph_outputs(g):
            continue
        if _attrs(pad).get("mode", b"constant") not in (b"constant", "constant"):
            continue
        users = cons.get(pad.output[0], [])
        if len(users) != 1 or users[0].op_type != "Conv":
            continue
        conv = users[0]
        ca = _attrs(conv)
        if ca.get("auto_pad", b"NOTSET") not in (b"NOTSET", "NOTSET"):
            continue
        amounts = _constant_value(g, pad.input[1], model.opset_import)
        value = (_constant_value(g, pad.input[2], model.opset_import)
                 if len(pad.input) > 2 and pad.input[2] else np.zeros(1))
        if amounts is None or value is None or np.any(value != 0):
            continue
        amounts = [int(v) for v in amounts.reshape(-1)]
        nd = len(amounts) // 2
        sp = nd - 2
        if sp < 1 or min(amounts) < 0 or any(amounts[i] for i in (0, 1, nd, nd + 1)):
            continue                                       # pads on batch/channels, or a crop
        cp = list(ca.get("pads", [0] * 2 * sp))
        new = [cp[i] + amounts[2 + i] for i in range(sp)] + [cp[sp + i] + amounts[nd + 2 + i] for i in range(sp)]
        for a in [a for a in conv.attribute if a.name == "pads"]:
            conv.attribute.remove(a)
        conv.attribute.append(onnx.helper.make_attribute("pads", new))
        conv.input[0] = pad.input[0]
        g.node.remove(pad)
        count += 1
    _remove_dead_nodes(g)
    remove_unused_initializers(model)
    return count


def constant_pad_amounts(model) -> int:
    """A Pad whose amounts the exporter computes from constants (torch's F.pad emits a
    ConstantOfShape/Concat/Slice/Transpose/Cast chain) gets them as one int64 initializer, and
    the chain goes. Returns the count (model edited in place)."""
    from onnx import numpy_helper

    g = model.graph
    count = 0
    for pad in g.node:
        if pad.op_type != "Pad" or len(pad.input) < 2 or pad.input[1] in _initializers(g):
            continue
        amounts = _constant_value(g, pad.input[1], model.opset_import)
        if amounts is None:
            continue
        name = pad.name + "_pads"
        g.initializer.append(numpy_helper.from_array(amounts.astype(np.int64).reshape(-1), name))
        pad.input[1] = name
        count += 1
    _remove_dead_nodes(g)
    remove_unused_initializers(model)
    return count


# Ops of the exporter's shape arithmetic that fold_static_shapes evaluates once their inputs are
# constant (only small integer results are folded: shapes, indices, pad amounts).
SHAPE_ARITHMETIC_OPS = frozenset({"Gather", "Unsqueeze", "Squeeze", "Concat", "Cast", "Slice", "Reshape",
                                  "Transpose", "ConstantOfShape", "Add", "Sub", "Mul", "Div", "Neg", "Abs",
                                  "Max", "Min", "Equal", "Where", "Expand", "Range"})


def _static_dims(model) -> Tuple[Dict[str, List], Dict[str, int]]:
    """(tensor name -> dims, tensor name -> elem type) from onnx shape inference: each dim an int
    when static, its symbol (a str) when symbolic, None when unknown."""
    onnx = require("onnx", "optimizing ONNX graphs")
    inferred = onnx.shape_inference.infer_shapes(model)
    dims, types = {}, {}  # type: Dict[str, List], Dict[str, int]
    for vi in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output):
        if vi.type.HasField("tensor_type"):
            types[vi.name] = vi.type.tensor_type.elem_type
            if vi.type.tensor_type.HasField("shape"):
                dims[vi.name] = [d.dim_value if d.HasField("dim_value") and d.dim_value > 0
                                 else (d.dim_param or None) for d in vi.type.tensor_type.shape.dim]
    for t in model.graph.initializer:
        dims[t.name] = list(t.dims)
    return dims, types


def node_macs(model) -> List[Tuple[object, int]]:
    """(node, multiply-accumulates) for each Conv, ConvTranspose, Gemm and MatMul of ``model``
    (static shapes), in the "true" convention of :mod:`meter_edge.macs` applied to the graph as
    it is: Conv ``weight.numel() * H_out * W_out``, ConvTranspose ``weight.numel() * H_in *
    W_in`` (times the batch), Gemm and MatMul ``M * K * N`` summed over the batch dims. So a plain
    export counts what :func:`meter_edge.macs.count_macs` counts for the model, and an optimized
    one what it runs (folded pairs fewer, zero taps and ones rows more). Raises ValueError on a
    dynamic shape."""
    dims, _ = _static_dims(model)

    def shape(name, node):
        d = dims.get(name)
        if d is None or not all(_is_static(v) for v in d):
            raise ValueError("%s: the shape of %s is not static (%s); count a graph of fixed size"
                             % (node.op_type, name, d))
        return d

    out = []  # type: List[Tuple[object, int]]
    for n in model.graph.node:
        if n.op_type == "Conv":
            w, o = shape(n.input[1], n), shape(n.output[0], n)
            macs = int(np.prod(w)) * int(np.prod(o[2:])) * o[0]
        elif n.op_type == "ConvTranspose":
            w, x = shape(n.input[1], n), shape(n.input[0], n)
            macs = int(np.prod(w)) * int(np.prod(x[2:])) * x[0]
        elif n.op_type == "Gemm":
            a = shape(n.input[0], n)
            k = a[0] if _attrs(n).get("transA", 0) else a[1]
            macs = int(np.prod(shape(n.output[0], n))) * k
        elif n.op_type == "MatMul":
            a = shape(n.input[0], n)
            macs = int(np.prod(shape(n.output[0], n))) * a[-1]
        else:
            continue
        out.append((n, macs))
    return out


def graph_macs(model) -> Dict[str, int]:
    """:func:`node_macs` summed by op type."""
    out = {}  # type: Dict[str, int]
    for n, macs in node_macs(model):
        out[n.op_type] = out.get(n.op_type, 0) + macs
    return out


def _is_static(d) -> bool:
    return isinstance(d, int) and not isinstance(d, bool)


def _shape_elements(model, name: str, dims: Dict[str, List], producer: Dict[str, object]) -> Optional[List]:
    """The elements of a 1-D shape tensor: ints where constant, the symbol of a symbolic dim
    where an element is Unsqueeze(Gather(Shape(t), k)) of one (a dynamic batch); None when an
    element is neither."""
    def const(t: str) -> Optional[np.ndarray]:
        p = producer.get(t)
        if p is not None and p.op_type != "Constant":
            return None
        return _constant_value(model.graph, t, model.opset_import)

    whole = const(name)
    if whole is not None:
        return [int(v) for v in whole.reshape(-1)]
    cat = producer.get(name)
    if cat is None or cat.op_type != "Concat" or int(_attrs(cat).get("axis", 0)) != 0:
        return None
    out = []  # type: List
    for part in cat.input:
        value = const(part)
        if value is not None:
            out.extend(int(v) for v in value.reshape(-1))
            continue
        un = producer.get(part)
        if un is None or un.op_type != "Unsqueeze":
            return None
        axes = _attrs(un).get("axes")
        if axes is None and len(un.input) > 1:
            axes = const(un.input[1])
            axes = None if axes is None else axes.reshape(-1).tolist()
        ga = producer.get(un.input[0])
        idx = const(ga.input[1]) if ga is not None and ga.op_type == "Gather" else None
        if list(axes or []) != [0] or idx is None:
            return None
        sh = producer.get(ga.input[0])
        if sh is None or sh.op_type != "Shape" or idx.ndim != 0 or _attrs(sh).get("start", 0) != 0:
            return None
        src = dims.get(sh.input[0])
        if src is None or not -len(src) <= int(idx) < len(src) or not isinstance(src[int(idx)], str):
            return None
        out.append(src[int(idx)])
    return out


def _reshape_output_dims(model, node, dims: Dict[str, List], producer: Dict[str, object]) -> Optional[List]:
    """The output dims of a Reshape to a shape made of constants and symbolic input dims (what
    onnx shape inference leaves unknown), or None."""
    src = dims.get(node.input[0])
    want = _shape_elements(model, node.input[1], dims, producer)
    if src is None or want is None or any(d is None for d in src) or _attrs(node).get("allowzero", 0):
        return None
    out = [src[i] if v == 0 and i < len(src) else v for i, v in enumerate(want)]
    if any(v == 0 for v in out) or sum(1 for v in out if v == -1) > 1:
        return None
    if -1 in out:
        syms_in = sorted(d for d in src if isinstance(d, str))
        syms_out = sorted(d for d in out if isinstance(d, str))
        n_in = int(np.prod([d for d in src if _is_static(d)]))
        n_out = int(np.prod([d for d in out if _is_static(d) and d != -1]))
        if syms_in != syms_out or n_out <= 0 or n_in % n_out:
            return None
        out = [n_in // n_out if v == -1 else v for v in out]
    return out


def _shape_values(model, node, dims: Dict[str, List]) -> Dict[str, np.ndarray]:
    """The outputs a Shape node settles: its own when its input's shape is static, else each
    Gather (axis 0, constant indices) from it that picks only static dims."""
    shape = dims.get(node.input[0])
    if shape is None:
        return {}
    shape = [d if _is_static(d) else None for d in shape]
    at = _attrs(node)
    rank = len(shape)
    start, end = int(at.get("start", 0)), at.get("end", None)
    start = max(0, start + rank if start < 0 else start)
    end = rank if end is None else int(end)
    shape = shape[start:min(rank, end + rank if end < 0 else end)]
    if all(d is not None for d in shape):
        return {node.output[0]: np.array(shape, np.int64)}
    found = {}  # type: Dict[str, np.ndarray]
    for c in model.graph.node:
        if c.op_type != "Gather" or c.input[0] != node.output[0] or int(_attrs(c).get("axis", 0)) != 0:
            continue
        idx = _constant_value(model.graph, c.input[1], model.opset_import)
        if idx is None:
            continue
        idx = np.asarray(idx, np.int64)
        sel = [shape[int(i)] if -len(shape) <= int(i) < len(shape) else None for i in idx.reshape(-1)]
        if sel and all(d is not None for d in sel):
            found[c.output[0]] = np.array(sel, np.int64).reshape(idx.shape)
    return found


def _fold_constant_node(model, node, values: Dict[str, np.ndarray]):
    """The outputs of ``node`` evaluated on the constant ``values`` of its inputs (onnx's
    reference evaluator), or None unless they are all small integer tensors."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import numpy_helper
    from onnx.reference import ReferenceEvaluator

    ins = [i for i in node.input if i]
    g = onnx.helper.make_graph([node], "fold", [], [onnx.helper.make_value_info(o, onnx.TypeProto())
                                                  for o in node.output],
                               [numpy_helper.from_array(values[i], i) for i in dict.fromkeys(ins)])
    try:
        outs = ReferenceEvaluator(onnx.helper.make_model(g, opset_imports=list(model.opset_import))).run(None, {})
    except Exception:  # an op or case the evaluator does not take: leave the node
        return None
    outs = [np.asarray(o) for o in outs]
    if not all(o.dtype.kind in "iub" and o.size <= 64 for o in outs):
        return None
    return dict(zip(node.output, outs))


def fold_static_shapes(model) -> int:
    """Shape values of static dims, and the integer arithmetic on them, become initializers.

    A dynamic-batch graph computes the height and width it reshapes to from Shape nodes even
    though they are static, and torch's F.pad computes its amounts the same way (a
    ConstantOfShape/Concat/Slice/Transpose/Cast chain, which TensorRT 8.x parsers reject:
    onnx/onnx-tensorrt#264). Each Shape whose input's shape is static, each Gather of a
    static dim from one, and then each small integer op (SHAPE_ARITHMETIC_OPS) whose inputs
    are all constant, is replaced by its value, repeated until nothing changes; only the
    batch size stays computed. Exact: a static dim is the same for every input the graph
    accepts. Returns the number of tensors folded (model edited in place)."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import numpy_helper

    g = model.graph
    outputs = _graph_outputs(g)
    total = 0
    annotated = []  # type: List[str]
    while True:
        # Reshapes whose target mixes constants with the batch symbol: onnx's inference leaves
        # them unknown (and everything after them); their dims, annotated, let it go on.
        producer = {o: n for n in g.node for o in n.output}
        more = True
        while more:
            dims, types = _static_dims(model)
            more = False
            for n in g.node:
                if n.op_type == "Reshape" and dims.get(n.output[0]) is None and n.input[0] in types:
                    out = _reshape_output_dims(model, n, dims, producer)
                    if out is not None:
                        g.value_info.append(onnx.helper.make_tensor_value_info(n.output[0], types[n.input[0]],
                                                                               out))
                        annotated.append(n.output[0])
                        more = True
        folded = {}  # type: Dict[str, np.ndarray]
        for n in g.node:
            if n.op_type == "Shape":
                folded.update(_shape_values(model, n, dims))
        values = {t.name: numpy_helper.to_array(t) for t in g.initializer}
        for n in g.node:
            if n.op_type == "Constant" and len(n.output) == 1:
                v = _constant_value(g, n.output[0], model.opset_import)
                if v is not None:
                    values[n.output[0]] = v
        values.update(folded)
        for n in g.node:
            if n.op_type not in SHAPE_ARITHMETIC_OPS or any(o in values for o in n.output):
                continue
            if not any(n.input) or not all(i in values for i in n.input if i):
                continue
            out = _fold_constant_node(model, n, values)
            if out is not None:
                folded.update(out)
                values.update(out)
        folded = {k: v for k, v in folded.items() if k not in outputs}
        if not folded:
            keep = [vi for vi in g.value_info if vi.name not in set(annotated)]
            del g.value_info[:]
            g.value_info.extend(keep)
            return total
        g.initializer.extend(numpy_helper.from_array(v, k) for k, v in folded.items())
        for n in [n for n in g.node if any(o in folded for o in n.output)]:
            g.node.remove(n)
        _remove_dead_nodes(g)
        remove_unused_initializers(model)
        total += len(folded)


def fold_export_constants(model) -> int:
    """What every export gets, the plain one included: static shapes and F.pad's computed
    amounts become initializers (:func:`fold_static_shapes`, :func:`constant_pad_amounts`), so
    that no graph keeps the exporter's ConstantOfShape pad chain, which TensorRT 8.x parsers
    reject (onnx/onnx-tensorrt#264). The function is unchanged. Returns the count."""
    return fold_static_shapes(model) + constant_pad_amounts(model)


def _remove_dead_nodes(graph) -> int:
    """Drop nodes none of whose outputs is used (the constant chains a fused Pad leaves)."""
    removed = 0
    while True:
        used = {i for n in graph.node for i in n.input} | _graph_outputs(graph)
        dead = [n for n in graph.node if not any(o in used for o in n.output)]
        if not dead:
            return removed
        for n in dead:
            graph.node.remove(n)
        removed += len(dead)


def remove_unused_initializers(model) -> int:
    g = model.graph
    used = {i for n in g.node for i in n.input} | {o.name for o in g.output}
    dead = [t for t in g.initializer if t.name not in used]
    for t in dead:
        g.initializer.remove(t)
    return len(dead)


def matmul_relu_to_gemm(model) -> int:
    """A 2-D MatMul by a constant 2-D matrix whose only consumer is a Relu becomes a Gemm without
    C: the same product, but onnxruntime fuses Gemm + Relu (FusedGemm) and not MatMul + Relu.
    In METER this is the MLP's first Linear once export_modules.fold_layernorm_bias has moved
    its bias into the LayerNorm (a bias-free Linear exports as MatMul). Returns the count."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import helper

    g = model.graph
    inferred = onnx.shape_inference.infer_shapes(model)
    rank = {vi.name: len(vi.type.tensor_type.shape.dim)
            for vi in list(inferred.graph.value_info) + list(inferred.graph.input)}
    inits = _initializers(g)
    cons = _consumers(g)
    outputs = _graph_outputs(g)
    done = 0
    for i, n in enumerate(g.node):
        if n.op_type != "MatMul" or n.input[1] not in inits or len(inits[n.input[1]].dims) != 2:
            continue
        users = cons.get(n.output[0], [])
        if rank.get(n.input[0]) == 2 and n.output[0] not in outputs and [u.op_type for u in users] == ["Relu"]:
            g.node[i].CopyFrom(helper.make_node("Gemm", list(n.input), list(n.output), name=n.name + "_gemm"))
            done += 1
    return done


def schedule_before_inplace_adds(model) -> int:
    """Reorder nodes (the function is unchanged) so that an Add's operand can be overwritten in
    place: every other reader of the operand that could already run is moved in front of the
    Add. onnxruntime runs nodes in the file's order where it may, and fuses a residual Add into
    the Conv before it, accumulating into the residual's buffer only when nothing reads that
    tensor afterwards. In METER the decoder's skip conv reads y1, which is also the residual
    of encoder.mv2.2: run first, it lets that block's last conv work in place (84 -> 66 us).
    Returns the number of nodes moved."""
    g = model.graph
    nodes = list(g.node)
    moved = 0
    i = 0
    while i < len(nodes):
        add = nodes[i]
        if add.op_type != "Add":
            i += 1
            continue
        ready = {t.name for t in g.input} | set(_initializers(g)) | {""}
        for n in nodes[:i]:
            ready.update(n.output)
        early = [n for n in nodes[i + 1:]
                 if any(t in add.input for t in n.input) and all(t in ready for t in n.input)]
        for n in early:
            nodes.remove(n)
            nodes.insert(nodes.index(add), n)
            moved += 1
        i = nodes.index(add) + 1
    del g.node[:]
    g.node.extend(nodes)
    return moved


# onnxruntime's NCHWc block on AVX-512 (channels are padded to it); see split_concat_convs.
NCHWC_BLOCK = 16

DEFAULT_PASSES = ("fold_static_shapes", "fold_conv_pairs", "split_concat_convs", "conv_transpose_output_padding",
                  "fuse_pad_into_conv", "constant_pad_amounts", "matmul_relu_to_gemm",
                  "schedule_before_inplace_adds")


def optimize_graph(model, passes: Sequence[str] = DEFAULT_PASSES):
    """Apply the rewrite passes in order and return the model (edited in place); shape info is
    re-inferred so that the result passes ``onnx.checker`` with full shape inference."""
    onnx = require("onnx", "optimizing ONNX graphs")
    table = {"fold_static_shapes": fold_static_shapes,
             "fold_conv_pairs": fold_conv_pairs,
             "split_concat_convs": lambda m: split_concat_convs(m, channel_multiple=NCHWC_BLOCK),
             "conv_transpose_output_padding": rewrite_conv_transpose_output_padding,
             "fuse_pad_into_conv": fuse_pad_into_conv,
             "constant_pad_amounts": constant_pad_amounts,
             "matmul_relu_to_gemm": matmul_relu_to_gemm,
             "schedule_before_inplace_adds": schedule_before_inplace_adds}
    for name in passes:
        table[name](model)
    del model.graph.value_info[:]
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


# ---------------------------------------------------------------------------------------------
# FP16
# ---------------------------------------------------------------------------------------------

LAYERNORM_OPS = ("ReduceMean", "Sub", "Pow", "Sqrt", "Div", "LayerNormalization")


def _layernorm_nodes(graph) -> Set[str]:
    """Output names of the nodes of decomposed LayerNorms: a ReduceMean whose input x also feeds a
    Sub(x, mean), then Pow, ReduceMean, Add(eps), Sqrt, Div (and LayerNormalization nodes)."""
    prod = {o: n for n in graph.node for o in n.output}
    keep = set()  # type: Set[str]
    for n in graph.node:
        if n.op_type == "LayerNormalization":
            keep.add(n.output[0])
            continue
        if n.op_type != "Div" or len(n.input) != 2:
            continue
        sq = prod.get(n.input[1])
        sub = prod.get(n.input[0])
        if sq is None or sub is None or sq.op_type != "Sqrt" or sub.op_type != "Sub":
            continue
        add = prod.get(sq.input[0])
        rm2 = prod.get(add.input[0]) if add is not None and add.op_type == "Add" else None
        pw = prod.get(rm2.input[0]) if rm2 is not None and rm2.op_type == "ReduceMean" else None
        rm1 = prod.get(sub.input[1])
        if pw is None or pw.op_type != "Pow" or pw.input[0] != sub.output[0] or rm1 is None \
                or rm1.op_type != "ReduceMean":
            continue
        keep.update(x.output[0] for x in (rm1, sub, pw, rm2, add, sq, n))
    return keep


def convert_to_fp16(model, keep_fp32: Iterable[str] = ("layernorm", "softmax")):
    """An fp16 copy of ``model``: float initializers/Constants become fp16 and every node runs in
    fp16, except the kinds named in ``keep_fp32`` ("layernorm", "softmax"); Casts join the two.
    The graph's inputs and outputs stay float32, so the runtime feeds and reads it unchanged."""
    onnx = require("onnx", "converting to fp16")
    from onnx import TensorProto, helper, numpy_helper

    keep_fp32 = set(keep_fp32)
    model = onnx.shape_inference.infer_shapes(model)
    g = model.graph
    ftypes = {}  # tensor name -> elem type
    for vi in list(g.value_info) + list(g.input) + list(g.output):
        ftypes[vi.name] = vi.type.tensor_type.elem_type
    for t in g.initializer:
        ftypes[t.name] = t.data_type
    for n in g.node:
        if n.op_type == "Constant":
            for a in n.attribute:
                if a.name == "value":
                    ftypes[n.output[0]] = a.t.data_type
    fp32_nodes = set()  # type: Set[str]
    if "layernorm" in keep_fp32:
        fp32_nodes |= _layernorm_nodes(g)
    if "softmax" in keep_fp32:
        fp32_nodes |= {n.output[0] for n in g.node if n.op_type == "Softmax"}

    FLOAT, HALF = TensorProto.FLOAT, TensorProto.FLOAT16
    # tensor -> precision it is produced in (for float tensors only)
    prec = {}  # type: Dict[str, int]
    for i in g.input:
        prec[i.name] = FLOAT
    # initializers and Constants: fp16 when every consumer is an fp16 node
    cons = _consumers(g)

    def node_prec(n) -> int:
        return FLOAT if n.output[0] in fp32_nodes else HALF

    for t in g.initializer:
        if t.data_type == FLOAT:
            users = cons.get(t.name, [])
            if users and all(node_prec(u) == HALF for u in users):
                arr = numpy_helper.to_array(t).astype(np.float16)
                t.CopyFrom(numpy_helper.from_array(arr, t.name))
                prec[t.name] = HALF
            else:
                prec[t.name] = FLOAT
    new_nodes = []
    cast_cache = {}  # (tensor, to) -> cast output name
    for n in g.node:
        if n.op_type == "Constant":
            users = cons.get(n.output[0], [])
            for a in n.attribute:
                if a.name == "value" and a.t.data_type == FLOAT:
                    if users and all(node_prec(u) == HALF for u in users):
                        arr = numpy_helper.to_array(a.t).astype(np.float16)
                        a.t.CopyFrom(numpy_helper.from_array(arr, a.t.name))
                        prec[n.output[0]] = HALF
                    else:
                        prec[n.output[0]] = FLOAT
            new_nodes.append(n)
            continue
        want = node_prec(n)
        for k, name in enumerate(n.input):
            if not name or ftypes.get(name) != FLOAT:
                continue
            have = prec.get(name, FLOAT)
            if have != want:
                key = (name, want)
                if key not in cast_cache:
                    cname = "%s__to_%s" % (name, "fp16" if want == HALF else "fp32")
                    new_nodes.append(helper.make_node("Cast", [name], [cname], to=want, name=cname))
                    cast_cache[key] = cname
                n.input[k] = cast_cache[key]
        new_nodes.append(n)
        for o in n.output:
            if ftypes.get(o) == FLOAT:
                prec[o] = want
    # graph outputs back to float32
    for o in g.output:
        if prec.get(o.name) == HALF:
            inner = o.name + "__fp16"
            for n in new_nodes:
                for k, x in enumerate(n.output):
                    if x == o.name:
                        n.output[k] = inner
                for k, x in enumerate(n.input):
                    if x == o.name:
                        n.input[k] = inner
            new_nodes.append(helper.make_node("Cast", [inner], [o.name], to=FLOAT, name=o.name + "__to_fp32"))
    del g.node[:]
    g.node.extend(new_nodes)
    # Cast(to=...) attributes of the original graph that produce float stay as they are; drop
    # stale value_info and re-infer
    del g.value_info[:]
    return onnx.shape_inference.infer_shapes(model, strict_mode=True)


def split_concat_convs(model, channel_multiple: int = 1) -> int:
    """Conv(Concat(a, b, axis=1)) -> Conv(a, W[:, :ca]) + Conv(b, W[:, ca:]) (group-1 convs whose
    concat feeds only them): no concatenated copy, and onnxruntime fuses the Add into the conv.

    Only where every part has a multiple of ``channel_multiple`` channels (:func:`optimize_graph`
    asks for 16): onnxruntime's NCHWc convs pad channels to 16 on AVX-512, so splitting 8 + 24
    channels (METER-XXS's last decoder block) runs two padded convs, measured slower than the
    Concat. Returns the number of convs split (model edited in place)."""
    onnx = require("onnx", "optimizing ONNX graphs")
    from onnx import numpy_helper

    g = model.graph
    inits = _initializers(g)
    shapes = {}
    inferred = onnx.shape_inference.infer_shapes(model)
    for vi in list(inferred.graph.value_info) + list(inferred.graph.input):
        dims = [d.dim_value for d in vi.type.tensor_type.shape.dim]
        shapes[vi.name] = dims
    cons = _consumers(g)
    count = 0
    for cat in list(g.node):
        if cat.op_type != "Concat" or _attrs(cat).get("axis") != 1 or len(cat.input) < 2:
            continue
        users = cons.get(cat.output[0], [])
        if len(users) != 1 or users[0].op_type != "Conv" or cat.output[0] in _graph_outputs(g):
            continue
        conv = users[0]
        at = _attrs(conv)
        if at.get("group", 1) != 1 or conv.input[1] not in inits:
            continue
        chans = [shapes.get(i, [0, 0])[1] if len(shapes.get(i, [])) > 1 else 0 for i in cat.input]
        if not all(chans) or any(c % channel_multiple for c in chans):
            continue
        w = numpy_helper.to_array(inits[conv.input[1]])
        if sum(chans) != w.shape[1]:
            continue
        parts, start, new_nodes = [], 0, []
        for k, (inp, c) in enumerate(zip(cat.input, chans)):
            wn = "%s__split%d_w" % (conv.output[0], k)
            g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w[:, start:start + c]), wn))
            start += c
            ins = [inp, wn] + ([conv.input[2]] if k == 0 and len(conv.input) > 2 and conv.input[2] else [])
            out = "%s__split%d" % (conv.output[0], k)
            new_nodes.append(onnx.helper.make_node("Conv", ins, [out], name=out, **at))
            parts.append(out)
        acc = parts[0]
        for k, part in enumerate(parts[1:], 1):
            out = conv.output[0] if k == len(parts) - 1 else "%s__sum%d" % (conv.output[0], k)
            new_nodes.append(onnx.helper.make_node("Add", [acc, part], [out], name=out + "/add"))
            acc = out
        idx = list(g.node).index(cat)
        g.node.remove(cat)
        g.node.remove(conv)
        for n in reversed(new_nodes):
            g.node.insert(idx, n)
        count += 1
    remove_unused_initializers(model)
    return count
