"""Stream-mode throughput vs the bare model (issue 4: stream fps >= 0.8x bare fps).

In-memory frames (the NYU test images, 640x480, cycled) go through
- ``bare``: the network alone, back to back on one prepared input (``measure_bare_fps``);
- ``sequential``: preprocess -> inference -> postprocess -> sink, one frame after another;
- ``stream``: the same stages overlapped on threads with bounded queues (``run_stream``);
each with two sinks: ``none`` (depth kept in memory) and ``video`` (colour map + MJPG .avi).
Every configuration runs ``--repeats`` times interleaved and the median is reported.

    python benchmarks/stream.py                      # exports nyu-xxs from ../shared/weights
    python benchmarks/stream.py --model nyu-xxs.onnx --frames 100 --threads 1 2

Writes benchmarks/stream.json and benchmarks/stream.md (next to this script).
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


HERE = Path(__file__).resolve().parent
REPO = HERE.parent
SHARED = REPO.parent / "shared"


def export_model(folder: Path) -> Path:
    from meter_edge.onnx_export import export_onnx

    out = folder / "nyu-xxs.onnx"
    export_onnx("xxs", dataset="nyu", weights=str(SHARED / "weights" / "build_model_best_nyu_xxs"), output=out,
                gate=False)
    return out


def load_frames(n: int):
    from meter_edge.runtime.io import read_image

    paths = sorted((SHARED / "data" / "images" / "nyu_test").glob("*.png"))
    images = [read_image(p) for p in paths]
    return [images[i % len(images)] for i in range(n)]


def make_sink(kind: str, card, folder: Path):
    from meter_edge.runtime.colormap import colorize_for
    from meter_edge.runtime.io import AtomicVideoWriter

    if kind == "none":
        kept = []
        return (lambda k, img, d, t: kept.append(d.shape)), (lambda: None)
    writer = AtomicVideoWriter(folder / ("bench-%d.avi" % time.perf_counter_ns()), fps=30)

    def sink(k, img, d, t):
        writer.write(colorize_for(d, card, "card"))

    def close():
        os.unlink(str(writer.close()))

    return sink, close


def run_sequential(est, frames, sink) -> float:
    t0 = time.perf_counter()
    for i, img in enumerate(frames):
        x = est.prepare(img)
        raw = est.infer_raw(x)
        d = est.finish(raw, img.shape[:2])
        sink(i, img, d, {})
    return len(frames) / (time.perf_counter() - t0)


def run_streamed(est, frames, sink, queue_size: int):
    from meter_edge.runtime.stream import run_stream

    cpu0 = time.process_time()
    rep = run_stream(est, list(enumerate(frames)), sink, queue_size=queue_size)
    ms = rep.mean_ms()
    ms["cpu_per_frame"] = (time.process_time() - cpu0) * 1e3 / len(frames)  # all threads of this process
    ms["wall_per_frame"] = 1e3 / rep.fps
    return rep.fps, ms


def bench(model: Path, frames, threads, repeats: int, queue_size: int, folder: Path, spin: bool = True):
    from meter_edge.runtime.estimator import DepthEstimator
    from meter_edge.runtime.stream import measure_bare_fps

    config = None if spin else {"session.intra_op.allow_spinning": "0"}
    est = DepthEstimator(model, providers=["cpu"], threads=threads, session_config=config)
    for img in frames[:5]:  # warm-up of every stage
        est.predict(img)
    results = {"bare": []}  # type: dict
    stage_ms = {}
    for _ in range(repeats):
        results["bare"].append(measure_bare_fps(est, frames[0], frames=len(frames), warmup=3))
        for sink_kind in ("none", "video"):
            sink, close = make_sink(sink_kind, est.card, folder)
            results.setdefault("sequential/" + sink_kind, []).append(run_sequential(est, frames, sink))
            close()
            sink, close = make_sink(sink_kind, est.card, folder)
            fps, ms = run_streamed(est, frames, sink, queue_size)
            close()
            results.setdefault("stream/" + sink_kind, []).append(fps)
            stage_ms[sink_kind] = ms
    med = {k: statistics.median(v) for k, v in results.items()}
    return {"threads": threads, "spin": spin, "median_fps": {k: round(v, 2) for k, v in med.items()},
            "all_fps": {k: [round(x, 2) for x in v] for k, v in results.items()},
            "ratio_to_bare": {k: round(v / med["bare"], 3) for k, v in med.items() if k != "bare"},
            # Each repeat measures bare and stream back to back, so the ratio within a repeat sees
            # (nearly) the same load from the machine's other users: the robust number here.
            "paired_ratio_median": {k: round(statistics.median([a / b for a, b in zip(v, results["bare"])]), 3)
                                    for k, v in results.items() if k != "bare"},
            "stream_stage_ms": {k: {s: round(x, 2) for s, x in v.items()} for k, v in stage_ms.items()}}


def write_report(data: dict) -> None:
    (HERE / "stream.json").write_text(json.dumps(data, indent=2) + "\n")
    lines = ["# Stream mode vs bare model (benchmarks/stream.py)", "",
             "Machine: %s, %d CPUs visible, Python %s, onnxruntime %s, CPUExecutionProvider. Date: %s. "
             "1-minute load average before/after: %s (other users of the same cores)." % (
                 data["machine"], data["cpus"], data["python"], data["onnxruntime"], data["date"],
                 " / ".join(str(v) for v in data["load_average_before_after"])),
             "Model: %s; %d in-memory frames of %s; queue size %d; median of %d interleaved repeats." % (
                 data["model"], data["frames"], data["frame_size"], data["queue_size"], data["repeats"]),
             "Command: `%s`." % data["command"],
             "Goal (issue 4): stream fps >= 0.8x bare fps.", "",
             "| ORT threads | spinning | bare fps | sequential, no sink | stream, no sink | sequential, video | stream, video "
             "| stream/bare (no sink) | stream/bare (video) | paired stream/bare (no sink) | paired stream/bare (video) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["runs"]:
        m, q, pr = r["median_fps"], r["ratio_to_bare"], r["paired_ratio_median"]
        lines.append("| %s | %s | %.1f | %.1f | %.1f | %.1f | %.1f | %.2f | %.2f | %.2f | %.2f |" % (
            r["threads"] if r["threads"] else "default", "on" if r["spin"] else "off", m["bare"], m["sequential/none"], m["stream/none"],
            m["sequential/video"], m["stream/video"], q["stream/none"], q["stream/video"], pr["stream/none"],
            pr["stream/video"]))
    lines += ["", "Per-stage mean ms inside stream mode (each stage on its own thread, so they overlap; "
              "cpu_per_frame is the CPU time of all threads, wall_per_frame the time between finished frames):", ""]
    for r in data["runs"]:
        for sink, ms in r["stream_stage_ms"].items():
            lines.append("- threads %s, spinning %s, sink %s: %s" % (r["threads"] or "default",
                                                                     "on" if r["spin"] else "off", sink,
                                                        ", ".join("%s %.2f" % kv for kv in ms.items())))
    met = [r for r in data["runs"] if r["paired_ratio_median"]["stream/none"] >= 0.8]
    lines += ["", "Verdict (paired ratio, no sink, >= 0.8): met in %d of %d configurations%s." % (
        len(met), len(data["runs"]), (" (%s)" % ", ".join("threads %s spinning %s" % (r["threads"], "on" if r["spin"]
                                                                                        else "off") for r in met))
        if met else ""), "", data["note"], ""]
    (HERE / "stream.md").write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, help="exported .onnx (default: export nyu-xxs to a temp folder)")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--queue-size", type=int, default=4)
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--no-write", action="store_true", help="print only, keep the recorded results")
    args = ap.parse_args()
    import onnxruntime
    from meter_edge.targets import available_cores, host_cpu

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        model = args.model or export_model(folder)
        frames = load_frames(args.frames)
        runs = [bench(model, frames, t, args.repeats, args.queue_size, folder, spin)
                for t in args.threads for spin in ((True, False) if t > 1 else (True,))]
    data = {"machine": "%s, %s" % (platform.machine(), host_cpu()), "cpus": available_cores(),
            "load_average_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
            "python": platform.python_version(), "onnxruntime": onnxruntime.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "model": "METER-xxs nyu 192x256 fp32",
            "frames": args.frames, "frame_size": "%dx%d" % (frames[0].shape[1], frames[0].shape[0]),
            "queue_size": args.queue_size, "repeats": args.repeats, "runs": runs,
            "command": " ".join(["python benchmarks/stream.py"] + sys.argv[1:]),
            "note": "The machine is shared (other engineers' jobs run on the same 2 cores), so absolute fps vary "
                    "between runs; the ratios of one run are measured interleaved on the same load. Stream mode "
                    "needs the bare model's CPU plus preprocess/postprocess (~4 ms/frame at 640x480) on a second "
                    "core: when the process gets about one core (cpu_per_frame close to wall_per_frame), the "
                    "ratio is bounded by inference / (inference + pre + post) whatever the overlap."}
    print(json.dumps(data, indent=2))
    if not args.no_write:
        write_report(data)


if __name__ == "__main__":
    sys.exit(main())
