"""Benchmark every METER variant at both paper input sizes on every backend available here.

Writes benchmarks/results/bench.md (table + the performance goals), bench.csv, bench.json
(every report) and bench_fps_vs_macs.png (fps against MACs, with the paper's Jetson TX1 and
Nano points). Each row is one `meter_edge.bench.run_benchmark` call, i.e. exactly what
`meter-edge bench --profile <profile> --variant V --dataset D --backend B` measures.

Weights: the official checkpoints where ../shared/weights has them (xxs), random init otherwise;
speed and memory do not depend on the weight values.

Performance goals (recorded, not timed tests):
  1. onnxruntime >= 3x the torch backend's fps for XXS at 192x256;
  2. the bench process's peak RSS <= 150 MB for XXS with the onnxruntime backend.

Usage:  python benchmarks/bench_all.py [--runs 50] [--warmup 10] [--profile jetson-nano] [--threads N]
        [--variants s,xs,xxs] [--datasets nyu,kitti] [--out benchmarks/results]
"""
import argparse
import csv
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED = REPO.parent / "shared"
sys.path.insert(0, str(REPO))

from meter_edge.bench import RANDOM_INIT, run_benchmark  # noqa: E402
from meter_edge.errors import MeterEdgeError  # noqa: E402
from meter_edge.targets import available_cores, host_cpu, load_profile  # noqa: E402

PAPER = json.loads((SHARED / "spec" / "paper_results.json").read_text())
GOAL_SPEEDUP = 3.0
GOAL_RSS_MB = 150.0


def available_backends():
    backends = ["onnxruntime"]
    if importlib.util.find_spec("torch") is not None:
        backends.append("torch")
    if importlib.util.find_spec("tensorrt") is not None:
        backends.append("tensorrt")
    return backends


def weights_for(variant, dataset):
    path = SHARED / "weights" / ("build_model_best_%s_%s" % (dataset, variant))
    return str(path) if path.is_file() else "random"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--profile", default="jetson-nano")
    ap.add_argument("--threads", type=int, default=None,
                    help="Override min(profile cores, cores available), e.g. 1 on a shared, loaded machine.")
    ap.add_argument("--variants", default="s,xs,xxs")
    ap.add_argument("--datasets", default="nyu,kitti")
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--note", default="", help="A paragraph for bench.md about the conditions of this run.")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    profile = load_profile(args.profile)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    load_before = os.getloadavg()
    rows, reports = [], []
    for dataset in args.datasets.split(","):
        for variant in args.variants.split(","):
            for backend in available_backends():
                t0 = time.perf_counter()
                try:
                    r = run_benchmark(profile, variant=variant, dataset=dataset, weights=weights_for(variant, dataset),
                                      backend=backend, runs=args.runs, warmup=args.warmup, threads=args.threads)
                except MeterEdgeError as exc:
                    print("%s %s %s: %s" % (variant, dataset, backend, exc), file=sys.stderr)
                    continue
                d = r.to_dict()
                reports.append(d)
                h, w = r.input_shape[2:]
                rows.append({
                    "variant": variant, "dataset": dataset, "input": "%dx%d" % (h, w), "backend": backend,
                    "providers": "+".join(p.replace("ExecutionProvider", "") for p in r.providers),
                    "threads": r.threads, "mean_ms": r.latency_ms["mean"], "p50_ms": r.latency_ms["p50"],
                    "p90_ms": r.latency_ms["p90"], "p99_ms": r.latency_ms["p99"], "fps": r.fps,
                    "peak_rss_mb": r.peak_rss_mb, "params": r.model["params"], "macs_g": r.model["macs_g"],
                    "macs_paper_g": r.model["macs_paper_g"], "checkpoint": r.model["checkpoint"] or RANDOM_INIT,
                    "paper_fps_nano": PAPER["fps"]["jetson-nano"][dataset].get(variant),
                    "paper_fps_tx1": PAPER["fps"]["jetson-tx1"][dataset].get(variant),
                })
                print("%-4s %-6s %-12s %8.2f ms  %8.1f fps  %6.1f MB  (%.0f s)" % (
                    variant, dataset, backend, r.latency_ms["mean"], r.fps, r.peak_rss_mb,
                    time.perf_counter() - t0), flush=True)
    if not rows:
        print("nothing was measured", file=sys.stderr)
        return 1
    meta = {"started": started, "profile": profile.name, "host": platform.node(), "machine": platform.machine(),
            "cpu": host_cpu(), "cores_available": available_cores(), "loadavg_before": [round(x, 2) for x in load_before],
            "loadavg_after": [round(x, 2) for x in os.getloadavg()], "python": platform.python_version(),
            "runs": args.runs, "warmup": args.warmup, "threads_override": args.threads, "note": args.note, "versions": reports[0].get("versions", {})}
    goals = evaluate_goals(rows)
    write_csv(out / "bench.csv", rows)
    (out / "bench.json").write_text(json.dumps({"meta": meta, "goals": goals, "reports": reports}, indent=2) + "\n")
    write_markdown(out / "bench.md", rows, meta, goals)
    plot(out / "bench_fps_vs_macs.png", rows, meta)
    print("wrote %s" % ", ".join(str(out / n) for n in ("bench.md", "bench.csv", "bench.json",
                                                         "bench_fps_vs_macs.png")))
    for g in goals:
        print("goal: %s -> %s (%s)" % (g["goal"], "PASS" if g["met"] else "FAIL", g["measured"]))
    return 0


def _find(rows, variant, dataset, backend):
    return next((r for r in rows if (r["variant"], r["dataset"], r["backend"]) == (variant, dataset, backend)), None)


def evaluate_goals(rows):
    goals = []
    ort = _find(rows, "xxs", "nyu", "onnxruntime")
    pt = _find(rows, "xxs", "nyu", "torch")
    if ort and pt:
        ratio = ort["fps"] / pt["fps"]
        goals.append({"goal": "onnxruntime >= %.0fx torch fps, XXS 192x256" % GOAL_SPEEDUP, "met": ratio >= GOAL_SPEEDUP,
                      "measured": "%.2fx (%.1f vs %.1f fps)" % (ratio, ort["fps"], pt["fps"])})
    if ort:
        goals.append({"goal": "bench process peak RSS <= %.0f MB, XXS onnxruntime" % GOAL_RSS_MB,
                      "met": ort["peak_rss_mb"] <= GOAL_RSS_MB, "measured": "%.1f MB" % ort["peak_rss_mb"]})
    return goals


def write_csv(path, rows):
    with open(str(path), "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _paper_power():
    """"Nano at 5 W, TX1 at 10 W": the boards' power as the paper lists it, from the profiles (one place)."""
    from meter_edge.targets import load_profile

    return ", ".join("%s at %s" % (label, load_profile(board).paper_power)
                     for board, label in (("jetson-nano", "Nano"), ("jetson-tx1", "TX1")))


def write_markdown(path, rows, meta, goals):
    lines = [
        "# METER benchmark: every variant x input size x backend",
        "",
        "**Host figures, not device fps.** Recorded with `python benchmarks/bench_all.py` on %s (%s, %d cores "
        "available to the process, load average %s before, %s after), profile `%s` emulated: onnxruntime CPU (and torch) with "
        "%s threads, %d warm-up + %d timed single-image runs, fps = 1000 / mean "
        "latency; peak RSS is the measuring process's VmHWM. The paper's fps columns are PyTorch on the boards' GPUs "
        "(the paper lists the boards' power as %s; it does not say which power mode its fps were measured in)." % (meta["started"], meta["cpu"], meta["cores_available"], meta["loadavg_before"], meta["loadavg_after"],
           meta["profile"], "%d (--threads)" % meta["threads_override"] if meta["threads_override"] else
           "min(profile cores, cores available)", meta["warmup"], meta["runs"], _paper_power()),
        "",
    ]
    if meta.get("note"):
        lines += [meta["note"], ""]
    lines += [
        "Weights: the official checkpoints for XXS (../shared/weights), random init for S and XS: speed and memory "
        "do not depend on the weight values. Versions: %s." % ", ".join(
            "%s %s" % (k, v) for k, v in sorted(meta["versions"].items()) if v),
        "",
        "## Performance goals",
        "",
        "| goal | measured | met |",
        "|---|---|---|",
    ]
    for g in goals:
        lines.append("| %s | %s | %s |" % (g["goal"], g["measured"], "yes" if g["met"] else "**no**"))
    lines += [
        "",
        "## Results",
        "",
        "| variant | dataset | input | backend | threads | mean ms | p50 | p90 | p99 | fps | peak RSS MB | params | "
        "MACs G (true / paper) | paper fps Nano / TX1 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append("| %s | %s | %s | %s | %d | %.2f | %.2f | %.2f | %.2f | %.1f | %.1f | %s | %.3f / %.3f | %s / %s |" % (
            r["variant"], r["dataset"], r["input"], r["backend"] + ("" if r["backend"] != "onnxruntime" else
                                                                  " (%s)" % r["providers"]),
            r["threads"], r["mean_ms"], r["p50_ms"], r["p90_ms"], r["p99_ms"], r["fps"], r["peak_rss_mb"],
            format(r["params"], ",") if r["params"] else "-", r["macs_g"] or 0, r["macs_paper_g"] or 0,
            r["paper_fps_nano"], r["paper_fps_tx1"]))
    threads = " --threads %d" % meta["threads_override"] if meta["threads_override"] else ""
    lines += ["", "![fps against MACs](bench_fps_vs_macs.png)", "",
              "Reproduce: `python benchmarks/bench_all.py --runs %d --warmup %d%s`; one row alone, as recorded: "
              "`meter-edge bench --profile %s --variant xxs --dataset nyu --backend onnxruntime%s --runs %d "
              "--warmup %d`." % (meta["runs"], meta["warmup"], threads, meta["profile"], threads, meta["runs"],
                                 meta["warmup"]), ""]
    Path(path).write_text("\n".join(lines))


def plot(path, rows, meta):
    import matplotlib  # a [dev] dependency, only this script needs it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5))
    markers = {"onnxruntime": "o", "torch": "s", "tensorrt": "^"}
    for backend in sorted({r["backend"] for r in rows}):
        for dataset, fill in (("nyu", "full"), ("kitti", "none")):
            pts = [r for r in rows if r["backend"] == backend and r["dataset"] == dataset]
            if pts:
                ax.plot([r["macs_paper_g"] for r in pts], [r["fps"] for r in pts], marker=markers.get(backend, "x"),
                        linestyle="-", fillstyle=fill, label="host %s, %s (%s)" % (backend, dataset, pts[0]["input"]))
    for board, style, colour in (("jetson-tx1", "--", "black"), ("jetson-nano", ":", "dimgray")):
        for dataset, fill in (("nyu", "full"), ("kitti", "none")):
            xs = [PAPER["macs_G_paper_convention"][dataset][v] for v in ("s", "xs", "xxs")]
            ys = [PAPER["fps"][board][dataset][v] for v in ("s", "xs", "xxs")]
            ax.plot(xs, ys, linestyle=style, color=colour, marker="*", markersize=10, fillstyle=fill,
                    label="paper %s, %s (PyTorch, board GPU)" % (board.replace("jetson-", "").upper(), dataset))
    for r in rows:
        if r["backend"] == "onnxruntime":
            ax.annotate(r["variant"], (r["macs_paper_g"], r["fps"]), textcoords="offset points", xytext=(4, 4),
                        fontsize=8)
    ax.set_xlabel("MACs (G, paper convention)")
    ax.set_ylabel("fps (1000 / mean latency)")
    ax.set_yscale("log")
    ax.set_title("METER fps vs MACs: host CPU (%d threads, emulating %s) vs the paper's Jetson figures"
                 % (rows[0]["threads"], meta["profile"]), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(str(path), dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
