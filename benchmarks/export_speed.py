"""Plain `torch.onnx.export` vs meter-edge's optimized export, under onnxruntime's CPU provider.

All graphs come from the same model (METER-XXS, the official NYU checkpoint from
../shared/weights, 192x256) and are timed in one process on the same input, alternating: each
round runs every session ``--runs`` times, in an order reversed every other round. Each graph
gets ``--sessions`` sessions (the same file loaded again): on this shared host two sessions of
one file differ by up to 2 % (memory placement), so a single session per graph can tip a
comparison either way. Reported per graph: percentiles of all runs, and the speed-up as the
median over rounds of (plain's best run in the round / this graph's best run in the round),
which cancels load drifting across the run. Usage:

    python benchmarks/export_speed.py [--rounds 100] [--runs 5] [--sessions 6] [--threads 1]

Writes benchmarks/export_speed.json for the headline run (XXS, 192x256, 1 thread, the default
100 rounds x 5 runs x 6 sessions); a run that differs from it is named by what differs
(:func:`result_name`: ``export_speed_t2.json``, ``export_speed_r20x5x6.json``..., and the recorded
``export_speed_t2_r60x5x6.json`` and ``export_speed_192x636_r30x3x2.json``), so it never replaces
the headline file; ``--output FILE`` to write elsewhere, ``--no-write`` to skip. The forms besides
"optimized" show what each part of the rewrite contributes: every graph of a run has the same
weights (the checkpoint, or export_onnx's seeded random init) and the export's pipeline
(fold_export_constants, then optimize_graph for the optimized forms).
"""
import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED = REPO.parent / "shared"


HEADLINE_VARIANT, HEADLINE_SIZE, HEADLINE_THREADS = "xxs", (192, 256), 1
HEADLINE_COUNTS = (100, 5, 6)  # rounds, runs, sessions of the recorded headline run (the defaults)


def result_name(variant: str, size, threads: int, counts=HEADLINE_COUNTS) -> str:
    """The JSON file of a run: ``export_speed.json`` for the headline run, else with a suffix per
    setting that differs from it, in the order variant, size, threads, then (rounds, runs,
    sessions) as ``r40x5x3``: a shorter run never replaces a recorded one."""
    parts = []
    if variant != HEADLINE_VARIANT:
        parts.append(variant)
    if tuple(size) != HEADLINE_SIZE:
        parts.append("%dx%d" % tuple(size))
    if threads != HEADLINE_THREADS:
        parts.append("t%d" % threads)
    if tuple(counts) != HEADLINE_COUNTS:
        parts.append("r%dx%dx%d" % tuple(counts))
    return "export_speed%s.json" % "".join("_" + x for x in parts)


def export_both(variant: str, size, prefix: str = "meter_speed_"):
    """(plain export, optimized export, checkpoint path or None) of ``variant`` at ``size`` into a
    fresh temporary folder: the official NYU checkpoint from ../shared/weights where it is there,
    else export_onnx's seeded random init (the same weights in both)."""
    from meter_edge.onnx_export import export_onnx

    weights = SHARED / "weights" / ("build_model_best_nyu_%s" % variant)
    kw = dict(weights=str(weights)) if weights.is_file() else dict(random_init=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    plain = export_onnx(variant, input_size=size, optimize=False, output=tmp / "plain.onnx", **kw)
    fast = export_onnx(variant, input_size=size, optimize=True, output=tmp / "fast.onnx", **kw)
    return plain, fast, (weights if "weights" in kw else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="xxs")
    ap.add_argument("--input-size", default="192x256")
    ap.add_argument("--rounds", type=int, default=HEADLINE_COUNTS[0], help="alternations")
    ap.add_argument("--runs", type=int, default=HEADLINE_COUNTS[1], help="inferences per session per round")
    ap.add_argument("--sessions", type=int, default=HEADLINE_COUNTS[2], help="sessions per graph")
    ap.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads")
    ap.add_argument("--output", type=Path, default=None,
                    help="JSON file to write (default: benchmarks/<result_name>, see the module doc)")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)

    import os

    import onnxruntime as ort
    import torch

    load_before = round(os.getloadavg()[0], 2)

    from meter_edge.sizes import parse_input_size
    from meter_edge.targets import available_cores, host_cpu

    size = parse_input_size(args.input_size)
    plain, fast, weights = export_both(args.variant, size)
    tmp = fast.path.parent

    def session(path):
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = args.threads
        so.inter_op_num_threads = 1
        return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    # What the parts contribute: the same export without the phase-layout decoder tail, with
    # Softmax instead of the Exp attention, and with the older (B, 4, N, dim) reference form.
    # The same weights as the two exports (export_onnx's random init is seeded, seed 0) and the
    # same pipeline: export form, fold_export_constants, optimize_graph.
    import onnx

    from meter_edge.export_modules import to_export_form
    from meter_edge.gate import DEFAULT_TOLERANCES, compare_arrays
    from meter_edge.graph_opt import fold_export_constants, optimize_graph
    from meter_edge.model import create_model
    from meter_edge.onnx_export import random_init_weights, torch_export

    model = create_model(args.variant, weights=str(weights) if weights else None)
    if weights is None:
        random_init_weights(model, fast.card.random_init_seed)
    model.eval()
    paths = {"plain": plain.path, "optimized": fast.path}
    for name, form in (("optimized_no_phase_tail", dict(phase_tail=False)),
                       ("optimized_softmax_attention", dict(exp_softmax=False)),
                       ("optimized_reference_attention", dict(attention="reference"))):
        path = tmp / ("%s.onnx" % name)
        torch_export(to_export_form(model, **form), size, path, opset=fast.card.opset)
        graph = onnx.load(str(path))
        fold_export_constants(graph)
        onnx.save(optimize_graph(graph), str(path))
        paths[name] = path
    sessions = [(k, session(p)) for k in paths for p in [paths[k]] * args.sessions]
    x = np.random.default_rng(0).standard_normal((1, 3) + tuple(size), dtype=np.float32)
    # Every graph is the plain one's function (the gate's fp32 rule): else its time means nothing.
    first = {k: s.run(None, {"image": x})[0] for k, s in sessions}
    agree = {k: compare_arrays(v, first["plain"], DEFAULT_TOLERANCES["fp32"], case=k) for k, v in first.items()}
    differ = [k for k, rep in agree.items() if not rep.passed]
    if differ:
        raise SystemExit("graphs %s differ from the plain export beyond the fp32 gate: max abs %s"
                         % (", ".join(differ), ", ".join("%.3g" % agree[k].max_abs for k in differ)))
    for _, s in sessions:
        for _ in range(20):
            s.run(None, {"image": x})
    times = {k: [] for k in paths}
    best = {k: [] for k in paths}                 # per round: the best run of each graph
    for r in range(args.rounds):
        order = sessions if r % 2 == 0 else sessions[::-1]  # alternate, and alternate the order
        round_times = {k: [] for k in paths}
        for k, s in order:
            for _ in range(args.runs):
                t0 = time.perf_counter()
                s.run(None, {"image": x})
                round_times[k].append((time.perf_counter() - t0) * 1e3)
        for k, v in round_times.items():
            times[k].extend(v)
            best[k].append(min(v))

    def stats(v):
        q = np.percentile(v, [10, 50, 90])
        return {"min_ms": round(float(np.min(v)), 3), "p10_ms": round(float(q[0]), 3),
                "median_ms": round(float(q[1]), 3),
                "p90_ms": round(float(q[2]), 3), "mean_ms": round(statistics.fmean(v), 3), "n": len(v)}

    res = {k: stats(v) for k, v in times.items()}
    paired = {k: round(float(np.median(np.array(best["plain"]) / np.array(v))), 3) for k, v in best.items()}
    speedups = {k: round(res["plain"]["median_ms"] / v["median_ms"], 3) for k, v in res.items()}
    speedups_p10 = {k: round(res["plain"]["p10_ms"] / v["p10_ms"], 3) for k, v in res.items()}
    # The fastest run of each graph: the least disturbed by other tenants (they only add time),
    # but also the most sensitive to a lucky memory placement of one session. Secondary only.
    speedups_min = {k: round(res["plain"]["min_ms"] / v["min_ms"], 3) for k, v in res.items()}
    out = {
        "what": "METER-%s %dx%d, onnxruntime CPU provider, plain torch.onnx.export vs export_onnx(optimize=True)"
                % (args.variant, size[0], size[1]),
        "weights": weights.name if weights else "random init",
        "threads": args.threads, "rounds": args.rounds, "runs_per_round": args.runs,
        "sessions_per_graph": args.sessions,
        "results": res, "speedup": paired["optimized"], "speedups_paired_rounds": paired,
        "speedups_median": speedups, "speedups_p10": speedups_p10, "speedups_min": speedups_min,
        "load_average_1m_before": load_before,
        "ops_plain": plain.ops, "ops_optimized": fast.ops,
        "gate_max_abs_optimized": max(o.max_abs for o in fast.gate.outputs),
        "max_abs_vs_plain": {k: agree[k].max_abs for k in paths},
        "onnxruntime": ort.__version__, "torch": torch.__version__, "python": platform.python_version(),
        "machine": "%s, %s, %d cores visible" % (platform.machine(), host_cpu(), available_cores()),
        "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime()),
    }
    print(json.dumps(out, indent=2))
    if not args.no_write:
        dest = args.output or HERE / result_name(args.variant, size, args.threads,
                                                 (args.rounds, args.runs, args.sessions))
        dest.write_text(json.dumps(out, indent=2) + "\n")
        print("wrote %s" % dest, file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
