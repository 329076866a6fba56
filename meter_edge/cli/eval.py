"""`meter-edge eval`: the paper's metrics on an RGB-D dataset, beside the paper's row.

Torch-free at import; with ``--model x.onnx`` it never imports torch (the device runtime).
"""
import sys
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from ..cards import DATASETS
from ..datasets import FORMAT_NAMES, FORMATS
from ..metrics import CROP_NAMES, CROPS
from . import _common as c

Format = Enum("Format", {n: n for n in FORMAT_NAMES}, type=str)
Crop = Enum("Crop", {n: n for n in CROP_NAMES}, type=str)

def _defaults_text() -> str:
    """The defaults sentence of the help, from the cards' caps, the formats' crops and the crop table."""
    caps = " / ".join("%g m (%s card)" % (d.depth_cap_m, name.upper()) for name, d in DATASETS.items())
    by_crop = {}  # type: dict
    for f in FORMATS.values():
        crop = getattr(f.reader, "default_crop", None)
        if crop:
            by_crop.setdefault(crop, []).append(f.name)
    w, h = DATASETS["nyu"].intrinsics_size
    t, b, left, right = CROPS["nyu"]
    nyu = "Eigen's \"nyu\" crop (rows %d:%d, cols %d:%d of %dx%d)" % (
        round(t * h), round(b * h), round(left * w), round(right * w), h, w)
    crops = ", ".join("%s for %s" % (nyu if crop == "nyu" else "crop \"%s\"" % crop, " and ".join(names))
                      for crop, names in by_crop.items())
    return "cap %s, %s, none otherwise" % (caps, crops)


HELP = (
    "Evaluate a METER model on RGB-D data with the paper's metrics (RMSE m, REL, delta1..3, RMSE "
    "log, log10), per image over valid ground truth in (min, cap], mean over images (and pooled over "
    "all pixels at once).\n\n"
    "The model is an exported ONNX file (--model; torch-free runtime) or a checkpoint (--variant "
    "--weights; PyTorch). Defaults: " + _defaults_text() + " (--crop none turns it off), no median scaling. Predictions are clamped once, to "
    "[min, cap], after median scaling. KITTI frames without a ground-truth file are left out and counted.\n\n"
    "Examples:\n\n"
    "  meter-edge eval --data ../shared/data/rgbd/icl_livingroom1 --format icl --variant xxs --weights nyu-xxs\n\n"
    "  meter-edge eval --data ../shared/data/rgbd/icl_livingroom1 --format icl "
    "--model export/meter_xxs_nyu_192x256_fp32.onnx --median-scaling --json\n\n"
    "  meter-edge eval --data kitti_raw --format kitti --list eigen_test_files_with_gt.txt "
    "--model export/meter_xxs_kitti_192x636_fp32.onnx\n\n"
    "  meter-edge eval --data nyu_depth_v2_labeled.mat --format nyu-mat --indices nyu_test_indices.txt "
    "--model m.onnx\n\n"
    "  meter-edge eval --data scans --format folder --depth-scale 1000 --model m.onnx --per-image rows.csv\n"
)

ROWS = (("rmse_m", "RMSE (m)"), ("rel", "REL"), ("delta1", "delta1"), ("delta2", "delta2"),
        ("delta3", "delta3"), ("rmse_log", "RMSE log"), ("log10", "log10"), ("sq_rel", "Sq REL"))


def register(app: typer.Typer) -> None:
    @c.command(app, "eval", help=HELP)
    def eval_(
        data: Path = typer.Option(..., "--data", help="Dataset folder (or list file for kitti / nyu-csv / nyu-mat)."),
        format: Format = typer.Option(..., "--format", "-f", help="Dataset format."),
        model: Optional[Path] = typer.Option(None, "--model", "-m", help="Exported .onnx (torch-free runtime)."),
        variant: Optional[c.Variant] = typer.Option(None, "--variant", "-v", help="With --weights: model size."),
        weights: Optional[str] = typer.Option(None, "--weights", "-w",
                                              help="Checkpoint path or official name (nyu-xxs); uses PyTorch."),
        dataset: Optional[c.Dataset] = typer.Option(None, "--dataset", "-d",
                                                    help="Card for --weights that are not official, or for a "
                                                         "--model file without a card (nyu|kitti)."),
        input_size: Optional[str] = typer.Option(None, "--input-size", help="--weights only: network input HxW "
                                                 "(default: the card's, 192x256 NYU, 192x636 KITTI)."),
        median_scaling: bool = typer.Option(False, "--median-scaling", help="Scale each prediction by "
                                            "median(gt) / median(pred) first."),
        crop: Optional[Crop] = typer.Option(None, "--crop", help="Evaluation crop: garg or eigen (Garg's or Eigen's "
                                            "KITTI crop), nyu (Eigen's NYU crop), none (default: garg for kitti, "
                                            "nyu for nyu-mat/nyu-csv, else none)."),
        cap: Optional[float] = typer.Option(None, "--cap", help="Depth cap in metres (default: card's, 10 or 80)."),
        min_depth: Optional[float] = typer.Option(None, "--min-depth", help="Minimum depth in metres, above 0 (default 0.001)."),
        limit: Optional[int] = typer.Option(None, "--limit", help="Evaluate only the first N images."),
        depth_scale: Optional[float] = typer.Option(None, "--depth-scale",
                                                    help="Stored depth value per metre, positive "
                                                         "(formats folder, icl, redwood, tum); needed for "
                                                         "float or 8-bit depth in folder."),
        list_file: Optional[Path] = typer.Option(None, "--list", help="kitti: the Eigen split file list."),
        depth_root: Optional[Path] = typer.Option(None, "--depth-root", help="kitti: ground-truth root folder."),
        indices: Optional[Path] = typer.Option(None, "--indices", help="nyu-mat: text file of the images to use, "
                                               "1-based as splits.mat's testNdxs (the 654 test images)."),
        per_image: Optional[Path] = typer.Option(None, "--per-image", help="Write per-image rows (.csv or .json)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --per-image file."),
        providers: Optional[List[str]] = typer.Option(None, "--provider", "--providers",
                                                      help="--model only: ONNX Runtime provider, cpu, cuda or "
                                                           "tensorrt (repeat, or a comma list, in order of "
                                                           "preference: those available here are used)."),
        threads: Optional[int] = typer.Option(None, "--threads",
                                              help="--model only: ONNX Runtime intra-op threads, 1..CPUs."),
        device: Optional[str] = typer.Option(None, "--device", help="--weights only: cpu (default), cuda or cuda:N."),
        as_json: bool = typer.Option(False, "--json", help="Machine-readable output (with per-image rows)."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    ) -> None:
        from ..evaluate import check_per_image_path, evaluate_model, write_per_image

        if per_image is not None:
            check_per_image_path(per_image, overwrite)  # before any work, not after the last image
        elif overwrite:
            raise c.fail("--overwrite replaces an existing --per-image file: add --per-image FILE or drop --overwrite")
        options = {"depth_scale": depth_scale, "list_file": list_file, "depth_root": depth_root,
                   "index_file": indices}
        kwargs = dict(model=model, variant=c.enum_value(variant), weights=weights, dataset=c.enum_value(dataset),
                      median_scaling=median_scaling, crop=c.enum_value(crop), cap_m=cap, min_m=min_depth,
                      limit=limit, providers=c.provider_list(providers), threads=threads, device=device,
                      dataset_options=options, input_size=input_size)
        if quiet or as_json or not sys.stderr.isatty():
            report = evaluate_model(data, c.enum_value(format), **kwargs)
        else:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            with Progress("eval", BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                          console=Console(stderr=True), transient=True) as bar:
                task = bar.add_task("eval", total=None)
                report = evaluate_model(data, c.enum_value(format),
                                        progress=lambda done, total: bar.update(task, completed=done, total=total),
                                        **kwargs)
        if per_image is not None:
            write_per_image(report, per_image, overwrite=overwrite)
        if as_json:
            c.print_json(report.to_dict())
            return
        print_report(report)
        if per_image is not None:
            typer.echo("per-image rows: %s" % per_image)


def print_report(report) -> None:
    m, p = report.model, report.protocol
    typer.echo("METER-%s (%s card, %s: %s)" % (m["variant"], m["dataset"], m["runtime"], m["source"]))
    typer.echo("data: %s (%s), %d images evaluated%s%s" % (
        p["data"], p["format"], report.evaluated, ", %d skipped (no valid depth)" % report.skipped
        if report.skipped else "", ", %d listed frames without ground truth left out" % report.without_ground_truth
        if report.without_ground_truth else ""))
    typer.echo("protocol: cap %g m, min %g m, crop %s, %s, mean of per-image metrics (pooled: all pixels at once)"
               % (p["cap_m"], p["min_m"], p["crop"], "median scaling" if p["median_scaling"] else "no median scaling"))
    typer.echo("")
    head = "paper (%s)" % report.paper_test_set if report.paper else ""
    typer.echo("%-10s %10s %10s   %s" % ("metric", "this run", "pooled", head))
    for key, label in ROWS:
        ref = report.paper.get(key) if report.paper else None
        typer.echo("%-10s %10.4f %10.4f   %s" % (label, report.mean[key], report.pooled[key],
                                                "%.3f" % ref if ref is not None else ""))
    notes = list(report.notes) + (["the paper's row is on its own test set; compare like with like."]
                                  if report.paper else [])
    if notes:
        typer.echo("")
    for note in notes:
        typer.echo("note: %s" % note)
