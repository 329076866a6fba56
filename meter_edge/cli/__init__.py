"""The `meter-edge` command: a thin Typer layer over the library.

Each command lives in its own module with a ``register(app)`` function; modules of device
commands (infer, bench, eval, check on ONNX) import no torch at module level.
"""
import importlib
import signal
import sys

import typer

from .._version import __version__

HELP = """METER monocular depth from PyTorch to Jetson: export, check, infer, bench, eval, train.

Examples:

  meter-edge weights fetch nyu-xxs

  meter-edge export --variant xxs

  meter-edge infer photo.png --model export/meter_xxs_nyu_192x256_fp32.onnx

  meter-edge bench --profile jetson-nano

Every command has --help with examples, and --json for machine-readable output.
"""

app = typer.Typer(
    name="meter-edge",
    help=HELP,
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


def _is_a(exc: BaseException, name: str) -> bool:
    # Typer vendors click in some releases and uses click itself in others: match by class name.
    return any(cls.__name__ == name for cls in type(exc).__mro__)


def _from_echo(exc: BaseException) -> bool:
    """True when ``exc`` was raised writing a line to the terminal (click's echo: stdout or
    stderr behind a full disk, /dev/full), not by meter-edge's own file writes."""
    chain = []
    tb = exc.__traceback__
    while tb is not None:
        chain.append(tb.tb_frame.f_code.co_name)
        tb = tb.tb_next
    return bool({"echo", "print_json"} & set(chain[-3:]))


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main() -> None:
    """The console script: usage errors (unknown option, bad choice, ...) become one line too.
    SIGTERM (`docker stop`, `timeout`, systemd) is handled as Ctrl-C: a video being written is
    closed and kept, temporary files are removed, the exit status is 130. Standard output that
    fails (a full disk, stdout closed) is one line and status 2; a reader that went away
    (`| head -1`) gives 141, as a shell reports SIGPIPE, not 1 (a failed gate or input)."""
    try:
        signal.signal(signal.SIGTERM, _interrupt)
    except ValueError:  # not the main thread (an embedding application's)
        pass
    if sys.stdout is None:  # started with stdout closed (`>&-`): every line would fail
        sys.stderr.write("error: standard output is closed: run with stdout open (or redirected to a file or "
                         "/dev/null)\n")
        sys.exit(2)
    try:
        rv = app(standalone_mode=False, prog_name="meter-edge")
    except KeyboardInterrupt:  # outside a command's own handler (parsing, or just after it returned)
        sys.stderr.write("error: interrupted\n")
        sys.exit(130)
    except SystemExit as exc:
        # click exits 1 when stdout's reader went away (`| head`); 1 means a failed gate or a
        # failed input here, so say it as a shell says SIGPIPE instead
        if exc.code == 1 and type(sys.stdout).__name__ == "PacifyFlushWrapper":
            sys.exit(141)
        raise
    except Exception as exc:
        if isinstance(exc, OSError) and _from_echo(exc):
            sys.stderr.write("error: cannot write to standard output (%s): is the disk full, or the pipe "
                             "closed?\n" % (exc.strerror or exc))
            sys.exit(2)
        if _is_a(exc, "NoArgsIsHelpError"):
            exc.show()  # `meter-edge` alone: the help text
            sys.exit(0)
        if _is_a(exc, "ClickException"):
            ctx = getattr(exc, "ctx", None)
            hint = " (see `%s --help`)" % ctx.command_path if ctx is not None else ""
            # One line: click puts each choice of a missing option on its own line.
            # click's enum choices word a bad value "Value error, 'x' is not one of ...".
            message = " ".join(exc.format_message().split()).replace(": Value error, ", ": ")
            sys.stderr.write("error: %s%s\n" % (message, hint))
            sys.exit(exc.exit_code)
        if _is_a(exc, "Abort"):
            sys.stderr.write("error: aborted\n")
            sys.exit(1)
        raise
    sys.exit(rv if isinstance(rv, int) else 0)
