"""`meter-edge export`: PyTorch METER -> ONNX with its model card, behind the equivalence gate.

Host side: torch is imported inside the library call, never at module level, so
`meter-edge --help` works on a device.
"""
from pathlib import Path
from typing import List, Optional

import typer

from ..cards import DEFAULT_OPSET, MAX_OPSET, MIN_OPSET
from ..errors import UsageError
from ..gate import DEFAULT_TOLERANCES, atol_help
from ..variants import VARIANT_NAMES
from . import _common as c

HELP = """Export METER to ONNX (opset %d by default: TensorRT 8.2 / JetPack 4.6) with its model
card, and gate it: PyTorch and ONNX Runtime (CPU) must agree on seeded random inputs and
real images within --atol/--rtol (an element fails when it exceeds both). A failed gate
exits 1 and writes nothing.

Default weights: the official checkpoint for --variant/--dataset, when cached
(`meter-edge weights fetch nyu-xxs`). A checkpoint from `meter-edge train` brings its card
(CHECKPOINT.card.json): the dataset and input size it was trained for; any other checkpoint
needs --dataset (the card decides normalization and units). Default output:
export/meter_VARIANT_DATASET_HxW_PRECISION[_WEIGHTS].onnx

Examples:

  meter-edge export --variant xxs

  meter-edge export --variant xxs --dataset kitti --fp16 --image meter_edge/data/sample_room.png

  meter-edge export --variant s --random-init --input-size 128x192 -o s.onnx --overwrite

  meter-edge export --variant xxs --weights my_run/best.pt --profile jetson-nano --json
""" % DEFAULT_OPSET


def register(app: typer.Typer) -> None:
    @c.command(app, "export", help=HELP)
    def export(
        variant: str = typer.Option(..., "--variant", "-v", help="Model size: %s." % ", ".join(VARIANT_NAMES)),
        dataset: Optional[str] = typer.Option(None, "--dataset", "-d",
                                              help="nyu or kitti: input size, normalization, unit (default: the "
                                                   "weights' own, else nyu)."),
        weights: Optional[str] = typer.Option(None, "--weights", "-w",
                                              help="Checkpoint path or official name (e.g. nyu-xxs)."),
        random_init: bool = typer.Option(False, "--random-init", help="Untrained weights (seeded), e.g. to benchmark."),
        input_size: Optional[str] = typer.Option(None, "--input-size",
                                                 help="HxW, e.g. 192x256 (default: the size the weights were "
                                                      "trained at, the dataset's for official weights)."),
        opset: Optional[int] = typer.Option(None, "--opset", help="ONNX opset (default %d; %d..%d)." % (
            DEFAULT_OPSET, MIN_OPSET, MAX_OPSET)),
        profile: Optional[str] = typer.Option(None, "--profile", "-p",
                                              help="Target profile name or TOML: caps the opset, allows fp16 or not."),
        dynamic_batch: bool = typer.Option(False, "--dynamic-batch", help="Symbolic batch axis N (the default name ends _dyn.onnx)."),
        fp16: bool = typer.Option(False, "--fp16", help="FP16 weights/activations; input and output stay float32."),
        fp16_keep_fp32: Optional[str] = typer.Option(None, "--fp16-keep-fp32",
                                                     help="With --fp16: ops kept in FP32, a comma list of layernorm "
                                                          "and softmax, or none (default: both)."),
        no_optimize: bool = typer.Option(False, "--no-optimize",
                                         help="Plain torch.onnx.export graph: the same function, slower; "
                                              "a fallback for a runtime that mishandles the optimized one."),
        bake_normalization: bool = typer.Option(False, "--bake-normalization",
                                                help="Normalize inside the graph: it takes RGB in [0, 1]."),
        output: Optional[Path] = typer.Option(None, "--output", "-o", help="Where to write the .onnx file."),
        overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output file."),
        image: Optional[List[Path]] = typer.Option(None, "--image", "-i", help="Real image(s) for the gate (repeat)."),
        atol: Optional[float] = typer.Option(None, "--atol", help="Gate absolute tolerance in the output unit, %s." %
                                             atol_help()),
        rtol: Optional[float] = typer.Option(None, "--rtol", help="Gate relative tolerance (fp32 %g, fp16 %g)." % (
            DEFAULT_TOLERANCES["fp32"].rtol, DEFAULT_TOLERANCES["fp16"].rtol)),
        as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    ) -> None:
        from ..gate import GateFailedError
        from ..onnx_export import export_onnx

        if str(variant).strip().lower() not in VARIANT_NAMES:  # the CLI's choices ("test" is the library's)
            raise UsageError("unknown variant %r: choose one of %s" % (variant, ", ".join(VARIANT_NAMES)))
        try:
            result = export_onnx(variant, dataset=dataset, weights=weights, random_init=random_init,
                                 input_size=input_size, opset=opset, profile=profile, dynamic_batch=dynamic_batch,
                                 fp16=fp16, fp16_keep_fp32=fp16_keep_fp32, optimize=not no_optimize,
                                 bake_normalization=bake_normalization, output=output, overwrite=overwrite,
                                 gate_images=image or (), atol=atol, rtol=rtol)
        except GateFailedError as exc:
            if as_json:
                c.print_json({"passed": False, "gate": exc.report.to_dict(), "error": str(exc)})
            else:
                typer.echo(exc.report.format_table())
                for note in exc.report.notes:
                    typer.echo("note: %s" % note)
            raise c.fail(str(exc), exc.exit_code) from None
        if as_json:
            c.print_json(result.to_dict())
            return
        card = result.card
        h, w = card.input_size
        typer.echo("METER-%s (%s) %dx%d %s, opset %d -> %s" % (card.variant, card.dataset, h, w, card.precision,
                                                            card.opset, result.path))
        typer.echo("  weights   %s%s" % (card.checkpoint or "random init",
                                         "  sha256 %s" % card.checkpoint_sha256[:16] if card.checkpoint_sha256 else ""))
        typer.echo("  input     image [%s,3,%d,%d] float32, %s%s" % (
            "N" if dynamic_batch else "1", h, w, card.normalization,
            " (in graph: feed RGB in [0, 1])" if card.normalization_in_graph else ""))
        typer.echo("  output    depth in %s (cap %g m)" % (card.output_unit, card.depth_cap_m))
        typer.echo("  graph     %s, %d nodes  card: %s" % ("optimized" if result.optimized else "plain",
                                                           sum(result.ops.values()), result.sidecar))
        typer.echo("  time      %.1f s" % result.timings.get("total_s", 0.0))
        if result.gate is not None:
            typer.echo("")
            typer.echo(result.gate.format_table())
            for note in result.gate.notes:
                typer.echo("note: %s" % note)
