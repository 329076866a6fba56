"""`meter-edge infer`: images, folders, videos or a camera -> metric depth maps. Device command:
torch-free at import (a host without a cached export imports the exporter lazily)."""
import sys
from enum import Enum
from pathlib import Path
from typing import Any, List, Optional

import typer

from ..cards import NORMALIZATIONS, UNITS
from . import _common as c

HELP = """Run a METER model on images, folders, a video or a camera and write depth maps.

Per image, in the output folder: STEM.npy (float32 metres at the input's size),
STEM_depth.png (uint16 millimetres; 0 = invalid or beyond 65.5 m), STEM_color.png (plasma reversed: near is
bright), and on request STEM_side.png (--side-by-side) and STEM.ply (--pointcloud; a video's
point clouds are per frame, with --frames). The output folder must not be an input folder.
A video (or --camera N) gives STEM_color.avi (and STEM_side.avi), with --frames also every
frame's files in STEM_frames/. Without --output-dir a new folder depth-YYYYmmdd-HHMMSS is made
here and printed.

The model: --model FILE.onnx (exported by `meter-edge export`; its card says how to feed it),
or --variant/--dataset, which uses the export of the official checkpoint in
$METER_EDGE_HOME/models/ (the one `bench --variant` uses; or what `meter-edge export` wrote to
./export/), exporting it into the cache first on a host with torch. An ONNX file without a card
needs --dataset nyu|kitti (fed and read as that dataset's official models), or --normalize and
--unit (and --input-size when its graph's size is dynamic); a file with a card refuses them (and
--dataset) unless they say what its card says. --depth-cap overrides either.

Exit codes: 0 all written; 1 some inputs failed (unreadable, or their outputs could not be
written, e.g. a full disk: reported, skipped; the others written); 2 no input written
completely (bad arguments, model or output folder, or every input failed; files a failed input
did write are kept and listed in --json). --json prints the report of every run that got past
the arguments, the model and the output folder, also when its only input cannot be read.

Examples:

  meter-edge infer --sample --model export/meter_xxs_nyu_192x256_fp32.onnx

  meter-edge infer photos/ --variant xxs --dataset nyu -o depth/ --side-by-side

  meter-edge infer 'shots/*.jpg' --model export/meter_xxs_kitti_192x636_fp32.onnx --range image --json

  meter-edge infer room.png --model export/meter_xxs_nyu_192x256_fp32.onnx --pointcloud --fx 525 --fy 525

  meter-edge infer clip.mp4 --model export/meter_xxs_nyu_192x256_fp32.onnx --frames

  meter-edge infer --camera 0 --model export/meter_xxs_nyu_192x256_fp32.onnx --max-frames 300 --providers tensorrt,cuda
"""

Upsampling = Enum("Upsampling", {"bilinear": "bilinear", "nearest": "nearest"}, type=str)
Range = Enum("Range", {"card": "card", "image": "image"}, type=str)
Normalize = Enum("Normalize", {n: n for n in NORMALIZATIONS}, type=str)
Unit = Enum("Unit", {n: n for n in UNITS}, type=str)


def register(app: typer.Typer) -> None:
    @c.command(app, "infer", help=HELP)
    def infer(
        inputs: Optional[List[str]] = typer.Argument(None, metavar="INPUT...",
                                                     help="Image files, quoted globs, folders or a video."),
        model: Optional[Path] = typer.Option(None, "--model", "-m", help="Exported .onnx model."),
        variant: Optional[c.Variant] = typer.Option(None, "--variant", "-v", help="Official model size (no --model)."),
        dataset: Optional[c.Dataset] = typer.Option(None, "--dataset", "-d",
                                                    help="Official training set (default nyu); with a card-less "
                                                         "--model: its preprocessing defaults."),
        output_dir: Optional[Path] = typer.Option(None, "--output-dir", "-o",
                                                  help="Output folder (created; default: a new depth-TIME/ here)."),
        camera: Optional[int] = typer.Option(None, "--camera",
                                             help="Camera device index (0 or more), e.g. 0 for /dev/video0."),
        sample: bool = typer.Option(False, "--sample", help="Add the bundled sample image to the inputs."),
        max_frames: Optional[int] = typer.Option(None, "--max-frames", min=1,
                                                 help="Stop a video/camera after N frames."),
        side: bool = typer.Option(False, "--side-by-side", help="Also write the input beside the colour map."),
        frames: bool = typer.Option(False, "--frames", help="Video: also write every frame's files."),
        pointcloud: bool = typer.Option(False, "--pointcloud", help="Also write a coloured PLY point cloud."),
        fx: Optional[float] = typer.Option(None, "--fx", help="Focal length x in pixels of the input image."),
        fy: Optional[float] = typer.Option(None, "--fy", help="Focal length y (default: fx, or the dataset's)."),
        cx: Optional[float] = typer.Option(None, "--cx", help="Principal point x (default: the dataset's, scaled)."),
        cy: Optional[float] = typer.Option(None, "--cy", help="Principal point y."),
        ply_stride: Optional[int] = typer.Option(None, "--ply-stride", min=1,
                                                 help="Point cloud: every Nth pixel per axis (default 1)."),
        upsampling: Upsampling = typer.Option("bilinear", "--upsampling", help="Depth resize to the input's size."),
        range_: Range = typer.Option("card", "--range",
                                     help="Colour range: the card's fixed min..cap, or per image min..max."),
        threads: Optional[int] = typer.Option(None, "--threads",
                                              help="onnxruntime intra-op threads, 1..CPUs (default: CPUs - 1, "
                                                   "leaving one for decoding and writing)."),
        providers: Optional[List[str]] = typer.Option(None, "--providers", "--provider",
                                                      help="In order of preference, a comma list or repeated, "
                                                           "e.g. tensorrt,cuda,cpu: those available here are used, "
                                                           "the others noted (default: best available)."),
        input_size: Optional[str] = typer.Option(None, "--input-size",
                                                 help="Card-less model: HxW, e.g. 192x256 (a carded model refuses "
                                                      "a size other than its card's)."),
        normalize: Optional[Normalize] = typer.Option(None, "--normalize",
                                                      help="Card-less model: input normalization."),
        unit: Optional[Unit] = typer.Option(None, "--unit", help="Card-less model: unit of the raw output."),
        depth_cap: Optional[float] = typer.Option(None, "--depth-cap",
                                                  help="Depth cap in metres (overrides the card)."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace existing outputs (and remove a video's "
                                       "old frame files from STEM_frames/)."),
        as_json: bool = typer.Option(False, "--json", help="Machine-readable report on stdout."),
        quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    ) -> None:
        # Imported here: `meter-edge --help` stays fast and cheap on a 4 GB board.
        from ..runtime import batch, job

        opts = batch.OutputOptions(side_by_side=side, frames=frames, pointcloud=pointcloud,
                                   range_mode=c.enum_value(range_), upsampling=c.enum_value(upsampling),
                                   fx=fx, fy=fy, cx=cx, cy=cy, ply_stride=ply_stride, overwrite=overwrite)
        req = job.InferRequest(
            inputs=list(inputs or []), model=model, variant=c.enum_value(variant), dataset=c.enum_value(dataset),
            camera=camera, sample=sample, max_frames=max_frames, output_dir=output_dir, options=opts,
            threads=threads, providers=c.provider_list(providers),
            input_size=input_size, normalize=c.enum_value(normalize), unit=c.enum_value(unit), depth_cap=depth_cap,
            report_every_input=as_json)  # --json: a single unreadable input gets its report too
        outcome = job.run_infer(req, notify=_Say(as_json),
                                bar=lambda total, what, hide: _Bar(total, what, hide or quiet or as_json))
        if as_json:
            c.print_json(outcome.to_dict())
        else:
            _print_summary(outcome.report, outcome.count)
        if outcome.failure():
            raise c.fail(outcome.failure(), outcome.exit_code)
        if outcome.exit_code:
            raise typer.Exit(outcome.exit_code)


class _Say:
    """Human lines on stderr (stdout is kept for --json)."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json

    def __call__(self, line: str) -> None:
        if not self.as_json:
            typer.echo(line, err=True)


class _Bar:
    """A rich progress bar on stderr, or nothing."""

    def __init__(self, total: Optional[int], what: str, disabled: bool) -> None:
        self.total, self.what, self.disabled = total, what, disabled
        self._progress = None

    def __enter__(self) -> "_Bar":
        if not self.disabled and sys.stderr.isatty():  # a log file gets the closing line only
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

            self._progress = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                                      TimeRemainingColumn(), console=Console(stderr=True), transient=True)
            self._progress.__enter__()
            self._task = self._progress.add_task(self.what, total=self.total)
        return self

    def advance(self) -> None:
        if self._progress is not None:
            self._progress.advance(self._task)

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)


def _print_summary(report: Any, planned: int) -> None:
    """The run's last stdout line; ``planned``: the inputs of the run (more than were started when
    it was interrupted)."""
    s = report.stream
    files = report.files
    failed = " (%d failed)" % report.failed_count if report.failed_count else ""
    what = "frames" if any(it.frames for it in report.items) else "images"
    mean = s.mean_ms()
    typer.echo("wrote %d of %d inputs%s, %d %s, %d files to %s in %.2f s: %.1f %s/s (inference %.1f ms mean)%s" % (
        report.ok_count, planned, failed, s.frames, what, files, report.output_dir, s.seconds, s.fps, what,
        mean.get("inference", 0.0), ", interrupted" if s.interrupted else ""))
    sys.stdout.flush()
