"""`meter-edge bench`: latency, fps and peak memory on a target profile. Torch-free at import."""
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from .. import bench as b
from ..cards import DEFAULT_DATASET
from ..variants import VARIANT_NAMES
from . import _common as c

HELP = """Benchmark a METER model the way trtexec reports it: warm-up, timed single-image runs, latency mean/p50/p90/p99, fps = 1000/mean, the process's peak memory against the profile's budget, and the paper's fps for the same board, variant and dataset.

On a host this emulates the board: onnxruntime CPU with min(profile cores, cores here) threads, held to the profile's memory budget. These are host figures, not device fps. On a Jetson (detected) `--backend auto` uses TensorRT at the profile's precision.

Without --model, --variant (default xxs, the paper's headline model) is the export of its official checkpoint that `infer --variant` uses: the one in $METER_EDGE_HOME/models, else the one `meter-edge export` wrote to ./export/ (the `file` line names it); where neither is there it is exported once into $METER_EDGE_HOME/models (needs torch), with the official checkpoint when cached, else random init (speed does not depend on it).

Examples:

  meter-edge bench --profile jetson-nano

  meter-edge bench --profile jetson-nano --model export/meter_xxs_nyu_192x256_fp32.onnx

  meter-edge bench --profile jetson-nano --variant xxs --dataset nyu --json

  meter-edge bench --profile ./my-board.toml --model m.onnx --backend torch --runs 50

  meter-edge bench --profile jetson-nano --model m.onnx --memory-budget-mb 150 --output bench.json

With --model, parameters come from the variant table and MACs from the model card (counted at export; the paper-convention figure from the paper's table at the paper's input size; a file without them: `meter-edge info` counts them), so benchmarking an ONNX file never imports torch. The precision shown is what the backend computes at, plus the model card's when they differ.
"""


BackendChoice = Enum("BackendChoice", {n: n for n in b.BACKEND_CHOICES}, type=str)


def register(app: typer.Typer) -> None:
    @c.command(app, "bench", help=HELP)
    def bench(
        profile: Optional[str] = typer.Option(None, "--profile", "-p",
                                              help="Target: a name (see `profiles list`) or a .toml path. "
                                                   "Default: the detected Jetson's profile, else host."),
        model: Optional[Path] = typer.Option(None, "--model", "-m", help="An exported .onnx file."),
        variant: Optional[c.Variant] = typer.Option(None, "--variant", "-v",
                                                    help="Export and bench this variant (default: the --weights' "
                                                         "own, else %s)." % b.DEFAULT_VARIANT),
        dataset: Optional[c.Dataset] = typer.Option(None, "--dataset", "-d",
                                                    help="Input size and card of --variant (default: the "
                                                         "--weights' own, else %s)." % DEFAULT_DATASET),
        weights: Optional[str] = typer.Option(None, "--weights",
                                              help="Checkpoint for --variant: path, official name, or 'random'. "
                                                   "Its card (official, or the trained card beside it) sets the "
                                                   "variant, dataset and input size."),
        input_size: Optional[str] = typer.Option(None, "--input-size", help="HxW for --variant, e.g. 192x256."),
        backend: BackendChoice = typer.Option("auto", "--backend", "-b", help="Inference backend."),
        precision: Optional[str] = typer.Option(None, "--precision",
                                                help="fp32 or fp16 (TensorRT only); default: the profile's on "
                                                     "TensorRT, fp32 on CPU."),
        runs: int = typer.Option(100, "--runs", "-n", help="Timed runs (at least 1)."),
        warmup: int = typer.Option(10, "--warmup", help="Untimed warm-up runs."),
        memory_budget_mb: Optional[int] = typer.Option(None, "--memory-budget-mb",
                                                       help="Override the profile's memory budget (MB)."),
        threads: Optional[int] = typer.Option(None, "--threads",
                                              help="Override min(profile cores, cores available)."),
        as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
        output: Optional[Path] = typer.Option(None, "--output", "-o", help="Also write the JSON report here."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --output file."),
    ) -> None:
        if profile is None:
            from ..targets import default_profile_name

            profile = default_profile_name()
        report = b.run_benchmark(profile, model=model, variant=c.enum_value(variant) if variant else None,
                                 dataset=c.enum_value(dataset) if dataset else None, weights=weights,
                                 input_size=input_size, backend=c.enum_value(backend), precision=precision,
                                 runs=runs, warmup=warmup, memory_budget_mb=memory_budget_mb, threads=threads,
                                 output=output, overwrite=overwrite,
                                 notify=lambda line: typer.echo("note: %s" % line, err=True))
        if as_json:
            c.print_json(report.to_dict())
            return
        _print_human(report, output)


def _print_human(r: "b.BenchReport", output: Optional[Path]) -> None:
    m = r.model
    lat = r.latency_ms
    title = "METER-%s (%s)" % (m["variant"], m["dataset"]) if m.get("variant") else Path(m["path"] or "?").name
    typer.echo("%s on profile %s%s" % (title, r.profile, "  [%s]" % r.tag if r.tag else ""))
    typer.echo("  %s" % r.note)
    precision = r.precision if m.get("precision") in (None, r.precision) else \
        "%s (model card: %s)" % (r.precision, m["precision"])
    typer.echo("  backend          %s  providers %s  precision %s  threads %s" % (
        r.backend, ", ".join(r.providers) or "-", precision, "-" if r.threads is None else r.threads))
    typer.echo("  input            %s, warm-up %d, runs %d" % ("x".join(str(d) for d in r.input_shape),
                                                           r.warmup, r.runs))
    typer.echo("  latency (ms)     mean %.2f  p50 %.2f  p90 %.2f  p99 %.2f  (min %.2f, max %.2f)" % (
        lat["mean"], lat["p50"], lat["p90"], lat["p99"], lat["min"], lat["max"]))
    # On a host the ratio to the paper's board-GPU figure means nothing: fps_vs_paper is null then.
    paper = "" if not r.paper_fps else "   paper on %s: %.1f fps (PyTorch, board GPU%s)%s" % (
        r.profile, r.paper_fps, "; the paper lists the board at %s" % r.paper_power if r.paper_power else "",
        "; not compared: host figures" if r.emulated else
        ", this run %.2fx" % r.fps_vs_paper if r.fps_vs_paper is not None else "")
    typer.echo("  fps              %.1f (1000 / mean)%s" % (r.fps, paper))
    used = "%.1f MB" % r.peak_rss_mb if r.nvmap_mb is None else "%.1f MB + %.1f MB nvmap/GPU = %.1f MB" % (
        r.peak_rss_mb, max(0.0, r.nvmap_mb), r.budget_used_mb)
    typer.echo("  peak memory      %s of %d MB budget: %s" % (
        used, r.memory_budget_mb, "within budget" if r.within_budget else "OVER BUDGET"))
    size = "%.2f MB" % (m["bytes"] / 1e6) if m.get("bytes") else "-"
    params = format(m["params"], ",") if m.get("params") else "-"
    macs = ("%.3f G (paper convention %.3f G)" % (m["macs_g"], m["macs_paper_g"])
            if m.get("macs_g") and m.get("macs_paper_g") else
            "%.3f G" % m["macs_g"] if m.get("macs_g") else
            "%.3f G (paper)" % m["macs_paper_g"] if m.get("macs_paper_g") else
            "- (`meter-edge info --variant %s --input-size %s` counts them)" % (
                m["variant"], "x".join(str(v) for v in m["input_size"]))
            if m.get("variant") in VARIANT_NAMES and m.get("input_size") else "-")
    weights = m.get("checkpoint") or ("random init" if m.get("variant") else "-")  # a card without a checkpoint
    typer.echo("  model            %s, %s params, MACs %s, weights %s" % (size, params, macs, weights))
    if m.get("path"):
        typer.echo("  file             %s" % m["path"])
    if r.trtexec:
        typer.echo("  trtexec          %s" % r.trtexec)
    if output is not None:
        typer.echo("  report           %s" % output)
