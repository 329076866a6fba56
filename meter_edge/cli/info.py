"""`meter-edge info`: parameters, output size and MACs in both conventions."""
from typing import Optional

import typer

from ..info import model_info
from . import _common as c

HELP = """Show a variant's parameters, output size and MACs (paper convention and true count).

Examples:

  meter-edge info --variant xxs

  meter-edge info --variant s --dataset kitti --json

  meter-edge info --variant xs --input-size 256x320 --layers
"""


def register(app: typer.Typer) -> None:
    @c.command(app, "info", help=HELP)
    def info(
        variant: c.Variant = typer.Option(..., "--variant", "-v", help="Model size."),
        dataset: c.Dataset = typer.Option("nyu", "--dataset", "-d", help="Sets the default input size."),
        input_size: Optional[str] = typer.Option(None, "--input-size", help="HxW, e.g. 192x256."),
        layers: bool = typer.Option(False, "--layers", help="Add a per-layer breakdown."),
        as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    ) -> None:
        report = model_info(c.enum_value(variant), c.enum_value(dataset), input_size, layers=layers)
        if as_json:
            c.print_json(report)
            return
        h, w = report["input_size"]
        oh, ow = report["output_size"]
        typer.echo("METER-%s  (%s card)" % (report["variant"], report["dataset"]))
        typer.echo("  input            %d x %d (HxW)" % (h, w))
        typer.echo("  output           %d x %d, 1 channel, %s" % (oh, ow, report["output_unit"]))
        typer.echo("  parameters       %s trainable" % format(report["params"], ","))
        typer.echo("  MACs (paper)     %.3f G   (paper's table: %s)" % (
            report["macs_paper_g"], "%.3f G" % report["paper_table_macs_g"] if report["paper_table_macs_g"] else "n/a"))
        typer.echo("  MACs (true)      %.3f G   (conv + linear x tokens + attention matmuls)" % report["macs_g"])
        if layers:
            typer.echo("")
            typer.echo("%-60s %-16s %10s %12s %12s" % ("layer", "kind", "params", "MACs paper", "MACs true"))
            for row in report["layers"]:
                typer.echo("%-60s %-16s %10d %12d %12d" % (row["name"], row["kind"], row["params"],
                                                          row["macs_paper"], row["macs"]))
