"""Shared CLI plumbing: error mapping, JSON output, option types. Torch-free.

Commands parse, make one library call and format. Library errors (MeterEdgeError) become one
line on stderr and a non-zero exit; no traceback.
"""
import functools
import json
import sys
from enum import Enum
from typing import Any, Callable, List, Optional

import typer

from ..cards import DATASET_NAMES
from ..deps import INSTALL_HINTS
from ..errors import MeterEdgeError
from ..variants import VARIANT_NAMES

Variant = Enum("Variant", {n: n for n in VARIANT_NAMES}, type=str)
Dataset = Enum("Dataset", {n: n for n in DATASET_NAMES}, type=str)


def fail(message: str, code: int = 2) -> "typer.Exit":
    """Print ``error: message`` on stderr and return the Exit to raise."""
    sys.stderr.write("error: %s\n" % message)
    sys.stderr.flush()
    return typer.Exit(code)


def command(app: typer.Typer, name: str = None, **kwargs: Any) -> Callable:
    """Register ``fn`` on ``app`` so that a MeterEdgeError ends in one line and its exit code (2, or 1
    for a failed gate), Ctrl-C in exit code 130."""

    def deco(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args, **kw):
            try:
                return fn(*args, **kw)
            except MeterEdgeError as exc:
                raise fail(str(exc), exc.exit_code) from None
            except KeyboardInterrupt:
                raise fail("interrupted", 130) from None
            except ImportError as exc:  # a host-side module on a runtime-only install
                top = (exc.name or "").split(".")[0]
                if top not in INSTALL_HINTS:
                    raise
                raise fail("`meter-edge %s` needs %s, which is not installed: %s"
                           % (name or fn.__name__, top, INSTALL_HINTS[top])) from None

        if "help" in kwargs and "short_help" not in kwargs:
            kwargs["short_help"] = short_help(kwargs["help"])
        app.command(name, **kwargs)(wrapper)
        return fn

    return deco


def short_help(text: str) -> str:
    """The first sentence of a help text, on one line, for the command list of ``--help``."""
    para = " ".join(text.strip().split("\n\n")[0].split())
    end = para.find(". ")
    return para if end < 0 else para[:end + 1]


def print_json(obj: Any) -> None:
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=False, default=_default) + "\n")


def _default(o: Any) -> Any:
    if isinstance(o, Enum):
        return o.value
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "__fspath__"):
        return str(o)
    raise TypeError("not JSON serializable: %r" % type(o))


def enum_value(v: Any) -> Any:
    return v.value if isinstance(v, Enum) else v


def provider_list(values) -> Optional[List[str]]:
    """--provider/--providers as typed: repeated, comma lists, or both (``tensorrt,cuda --provider
    cpu``) -> the names in order, or None for none."""
    if not values:
        return None
    if isinstance(values, str):
        values = [values]
    names = [p.strip() for v in values for p in str(v).split(",") if p.strip()]
    return names or None
