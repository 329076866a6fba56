"""The `meter-edge` command: a thin Typer layer over the library.

Each command lives in its own module with a ``register(app)`` function; modules of device
commands (infer, bench, eval, check on ONNX) import no torch at module level.
"""
import importlib

import typer

from .._version import __version__

app = typer.Typer(
    name="meter-edge",
    help="METER monocular depth from PyTorch to Jetson: export, check, infer, bench, eval, train.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo("meter-edge %s" % __version__)
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """METER monocular depth from PyTorch to Jetson."""


# Order is the order of `meter-edge --help`.
COMMAND_MODULES = ("info", "weights", "export", "check", "infer", "bench", "profiles", "eval", "train")

for _name in COMMAND_MODULES:
    importlib.import_module("%s.%s" % (__name__, _name)).register(app)


def main() -> None:
    app()
