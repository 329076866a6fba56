"""The arithmetic floor of METER's exported graphs on this core: can an exact rewrite reach a speed-up?

An exact rewrite keeps the model's multiply-accumulates (folds remove a few, the optimized
graph's zero taps and ones rows add a few). This script counts each graph's MACs by op type
(:func:`meter_edge.graph_opt.graph_macs`), measures this core's best rate for the two kinds of
MAC work in them, and times the plain and the optimized export, all interleaved in one process
at 1 intra-op thread:

* the conv rate: a chain of ``--chain`` convs of the optimized graph's largest conv shape (C -> C
  channels, its kernel, its output size, each with its Relu), the shape onnxruntime's NCHWc
  kernels run best in this model;
* the Gemm rate: a chain of its largest Gemm's shape, (M, K) -> N -> K, each with its Relu.

``floor_ms`` = conv + ConvTranspose MACs / conv rate + Gemm + MatMul MACs / Gemm rate: the time
of the optimized graph's MAC work alone, if every MAC ran at the best rate measured and nothing
else (Exp, LayerNorm, reorders, memory-bound depthwise convs) cost anything. A graph with these
MACs cannot run faster on this core. A ``--target`` speed-up over the plain export needs the
plain time / target; where that is below ``floor_ms``, no rewrite that keeps the MACs reaches it.
Every time is the median over rounds of each session's best run in the round.

``--profile N`` also profiles the optimized graph (one session, N runs, median per kernel) and
splits its kernel time into the MAC kernels at the measured rates, each MAC kernel's excess
over that (the largest listed), and the other kernels by op type. Profiled kernels run 5-15 %
slower than unprofiled ones, small ones more. Usage:

    python benchmarks/mac_floor.py [--rounds 200] [--target 1.3] [--profile 300] [--output FILE | --no-write]

Writes benchmarks/mac_floor.json (the host is in it) unless ``--output`` or ``--no-write``.
"""
import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _largest(model, keep):
    """The node with the most MACs among those ``keep(node)`` accepts, and the graph's dims."""
    import onnx

    from meter_edge.graph_opt import node_macs

    node = max(((n, m) for n, m in node_macs(model) if keep(n)), key=lambda nm: nm[1])[0]
    inferred = onnx.shape_inference.infer_shapes(model)
    dims = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
            for v in list(inferred.graph.value_info) + list(inferred.graph.input) + list(inferred.graph.output)}
    dims.update({t.name: list(t.dims) for t in model.graph.initializer})
    return node, dims


def conv_chain(model, length: int):
    """(ONNX bytes, input shape, MACs) of ``length`` Conv + Relu of the largest group-1 conv's
    shape in ``model``, C -> C with C its input channels."""
    import onnx
    from onnx import helper, numpy_helper

    def group1_conv(n):
        return n.op_type == "Conv" and all(a.i == 1 for a in n.attribute if a.name == "group")

    node, dims = _largest(model, group1_conv)
    w, o = dims[node.input[1]], dims[node.output[0]]
    c, k, (h, wd) = w[1], w[2], o[2:]
    rng = np.random.default_rng(0)
    nodes, inits, cur = [], [], "x"
    for i in range(length):
        inits.append(numpy_helper.from_array((rng.standard_normal((c, c, k, k)) * (1.0 / (c * k * k)) ** 0.5)
                                             .astype(np.float32), "w%d" % i))
        nodes.append(helper.make_node("Conv", [cur, "w%d" % i], ["c%d" % i], pads=[k // 2] * 4))
        nodes.append(helper.make_node("Relu", ["c%d" % i], ["r%d" % i]))
        cur = "r%d" % i
    g = helper.make_graph(nodes, "conv_chain", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [1, c, h, wd])],
                          [helper.make_tensor_value_info(cur, onnx.TensorProto.FLOAT, None)], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    return m.SerializeToString(), (1, c, h, wd), length * c * c * k * k * h * wd


def gemm_chain(model, length: int):
    """(ONNX bytes, input shape, MACs) of ``length`` Gemm + Relu alternating K -> N -> K, with
    (M, K, N) the largest Gemm of ``model``."""
    import onnx
    from onnx import helper, numpy_helper

    node, dims = _largest(model, lambda n: n.op_type == "Gemm")
    a, out = dims[node.input[0]], dims[node.output[0]]
    m_rows, n_cols = out
    k = a[0] if any(x.name == "transA" and x.i for x in node.attribute) else a[1]
    rng = np.random.default_rng(0)
    nodes, inits, cur, width, macs = [], [], "x", k, 0
    for i in range(length):
        nxt = n_cols if i % 2 == 0 else k
        inits.append(numpy_helper.from_array((rng.standard_normal((width, nxt)) * (1.0 / width) ** 0.5)
                                             .astype(np.float32), "w%d" % i))
        nodes.append(helper.make_node("Gemm", [cur, "w%d" % i], ["g%d" % i]))
        nodes.append(helper.make_node("Relu", ["g%d" % i], ["r%d" % i]))
        macs += m_rows * width * nxt
        cur, width = "r%d" % i, nxt
    g = helper.make_graph(nodes, "gemm_chain", [helper.make_tensor_value_info("x", onnx.TensorProto.FLOAT, [m_rows, k])],
                          [helper.make_tensor_value_info(cur, onnx.TensorProto.FLOAT, None)], inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    return m.SerializeToString(), (m_rows, k), macs


MAC_KERNELS = {"Conv", "FusedConv", "ConvTranspose", "Gemm", "FusedGemm", "MatMul", "FusedMatMul"}


def profile_split(path, feeds, macs_by_name, conv_rate, gemm_rate, runs: int, top: int = 12):
    """onnxruntime's profile of ``path`` (1 thread, ``runs`` runs, median per kernel) split into
    MAC kernels at the rates, their excess, and the other kernels by op type (microseconds)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.enable_profiling = True
    so.profile_file_prefix = str(Path(tempfile.mkdtemp(prefix="meter_floor_prof_")) / "p")
    s = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    for _ in range(runs):
        s.run(None, feeds)
    trace = Path(s.end_profiling())
    per, ops = {}, {}
    for e in json.loads(trace.read_text()):
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            k = e["name"][:-len("_kernel_time")]
            per.setdefault(k, []).append(e["dur"])
            ops[k] = e["args"].get("op_name", "?")
    trace.unlink()
    at_rates, excess, other, unmatched = 0.0, [], {}, []
    for k, v in per.items():
        t = float(statistics.median(v))
        if ops[k] not in MAC_KERNELS:
            other[ops[k]] = other.get(ops[k], 0.0) + t
            continue
        key = k[len("fused "):] if k.startswith("fused ") else k
        hit = macs_by_name.get(key)
        for suffix in ("/MatmulTransposeFusion/", "_gemm", "_nchwc"):     # onnxruntime's fused names
            if hit is None and key.endswith(suffix):
                key = key[:-len(suffix)]
                hit = macs_by_name.get(key)
        if hit is None:
            unmatched.append(k)
            other["unmatched " + ops[k]] = other.get("unmatched " + ops[k], 0.0) + t
            continue
        macs, is_conv = hit
        ideal = macs / (conv_rate if is_conv else gemm_rate) / 1e3
        at_rates += ideal
        excess.append((t - ideal, t, ideal, macs, ops[k], k))
    excess.sort(reverse=True)
    return {
        "kernel_us": round(sum(float(statistics.median(v)) for v in per.values())),
        "mac_kernels_at_rates_us": round(at_rates),
        "mac_kernels_excess_us": round(sum(e[0] for e in excess)),
        "largest_excess": [{"node": e[5], "op": e[4], "us": round(e[1]), "at_rates_us": round(e[2]),
                            "macs": e[3]} for e in excess[:top]],
        "other_kernels_us": {k: round(v) for k, v in sorted(other.items(), key=lambda kv: -kv[1])},
        "unmatched": unmatched,
    }


def macs_by_kernel_name(model):
    """node name, output name and (for a Conv / Gemm whose only consumer is a Relu or Add that
    onnxruntime fuses into it) the fused output's name -> (MACs, is a conv)."""
    from meter_edge.graph_opt import node_macs

    readers = {}
    for n in model.graph.node:
        for i in n.input:
            readers.setdefault(i, []).append(n)
    out = {}
    for n, macs in node_macs(model):
        v = (macs, n.op_type in ("Conv", "ConvTranspose"))
        out[n.name] = out[n.output[0]] = v
        r = readers.get(n.output[0], [])
        if len(r) == 1 and r[0].op_type in ("Relu", "Add"):
            out[r[0].output[0]] = v
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="xxs")
    ap.add_argument("--input-size", default="192x256")
    ap.add_argument("--rounds", type=int, default=200, help="alternations")
    ap.add_argument("--runs", type=int, default=3, help="inferences per session per round")
    ap.add_argument("--chain", type=int, default=6, help="ops per rate-measuring chain")
    ap.add_argument("--target", type=float, default=1.3, help="the speed-up over the plain export to test")
    ap.add_argument("--profile", type=int, default=0, metavar="N",
                    help="also profile the optimized graph for N runs and split its kernel time (0: skip)")
    ap.add_argument("--output", type=Path, default=None, help="JSON file (default: benchmarks/mac_floor.json)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)

    import onnx
    import onnxruntime as ort

    from meter_edge.graph_opt import graph_macs
    from meter_edge.sizes import parse_input_size
    from meter_edge.targets import available_cores, host_cpu

    sys.path.insert(0, str(HERE))                     # the sibling benchmark, also when loaded by a test
    from export_speed import export_both

    load_before = round(os.getloadavg()[0], 2)
    size = parse_input_size(args.input_size)
    plain, fast, weights = export_both(args.variant, size, prefix="meter_floor_")
    paths = {"plain": plain.path, "optimized": fast.path}
    models = {k: onnx.load(str(p)) for k, p in paths.items()}
    macs = {k: graph_macs(m) for k, m in models.items()}
    conv_bytes, conv_shape, conv_macs = conv_chain(models["optimized"], args.chain)
    gemm_bytes, gemm_shape, gemm_macs = gemm_chain(models["optimized"], args.chain)

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    rng = np.random.default_rng(0)
    jobs = {  # name -> (session, feeds)
        "plain": (ort.InferenceSession(str(paths["plain"]), so, providers=["CPUExecutionProvider"]),
                  {"image": rng.standard_normal((1, 3) + tuple(size)).astype(np.float32)}),
        "optimized": (ort.InferenceSession(str(paths["optimized"]), so, providers=["CPUExecutionProvider"]),
                      None),
        "conv_chain": (ort.InferenceSession(conv_bytes, so, providers=["CPUExecutionProvider"]),
                       {"x": rng.standard_normal(conv_shape).astype(np.float32)}),
        "gemm_chain": (ort.InferenceSession(gemm_bytes, so, providers=["CPUExecutionProvider"]),
                       {"x": rng.standard_normal(gemm_shape).astype(np.float32)}),
    }
    jobs["optimized"] = (jobs["optimized"][0], jobs["plain"][1])
    for s, f in jobs.values():
        for _ in range(10):
            s.run(None, f)
    best = {k: [] for k in jobs}
    names = list(jobs)
    for r in range(args.rounds):
        for k in (names if r % 2 == 0 else names[::-1]):
            s, f = jobs[k]
            ts = []
            for _ in range(args.runs):
                t0 = time.perf_counter()
                s.run(None, f)
                ts.append(time.perf_counter() - t0)
            best[k].append(min(ts))
    ms = {k: statistics.median(v) * 1e3 for k, v in best.items()}
    conv_rate = conv_macs / ms["conv_chain"] / 1e6          # GMAC/s
    gemm_rate = gemm_macs / ms["gemm_chain"] / 1e6
    opt = macs["optimized"]
    conv_part = (opt.get("Conv", 0) + opt.get("ConvTranspose", 0)) / conv_rate / 1e6
    gemm_part = (opt.get("Gemm", 0) + opt.get("MatMul", 0)) / gemm_rate / 1e6
    floor_ms = conv_part + gemm_part
    required_ms = ms["plain"] / args.target
    out = {
        "what": "METER-%s %dx%d: MACs of the plain and optimized exports, this core's best conv and Gemm rates, "
                "and the time of the MAC work alone at those rates" % (args.variant, size[0], size[1]),
        "weights": weights.name if weights else "random init",
        "rounds": args.rounds, "runs_per_round": args.runs,
        "macs": {k: dict(v, total=sum(v.values())) for k, v in macs.items()},
        "conv_chain": {"input": list(conv_shape), "length": args.chain, "macs": conv_macs,
                       "ms": round(ms["conv_chain"], 6), "gmac_per_s": round(conv_rate, 3)},
        "gemm_chain": {"input": list(gemm_shape), "length": args.chain, "macs": gemm_macs,
                       "ms": round(ms["gemm_chain"], 6), "gmac_per_s": round(gemm_rate, 3)},
        "plain_ms": round(ms["plain"], 3), "optimized_ms": round(ms["optimized"], 3),
        "speedup": round(ms["plain"] / ms["optimized"], 3),
        "floor_ms": round(floor_ms, 3), "floor_conv_ms": round(conv_part, 3), "floor_gemm_ms": round(gemm_part, 3),
        "target": args.target, "required_ms": round(required_ms, 3),
        "required_minus_floor_ms": round(required_ms - floor_ms, 3),
        "optimized_minus_floor_ms": round(ms["optimized"] - floor_ms, 3),
        "load_average_1m_before": load_before,
        "onnxruntime": ort.__version__, "python": platform.python_version(),
        "machine": "%s, %s, %d cores visible" % (platform.machine(), host_cpu(), available_cores()),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    if args.profile:
        out["profile_optimized"] = profile_split(paths["optimized"], jobs["plain"][1],
                                                 macs_by_kernel_name(models["optimized"]),
                                                 conv_rate, gemm_rate, args.profile)
    print(json.dumps(out, indent=2))
    if not args.no_write:
        dest = args.output or HERE / "mac_floor.json"
        dest.write_text(json.dumps(out, indent=2) + "\n")
        print("wrote %s" % dest, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
