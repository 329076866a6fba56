"""Numbers from library callers, checked once: a value of the wrong type is a UsageError naming
the option, as the CLI's own parsing would give, never a bare TypeError. Torch-free, Python 3.8."""
import math
from typing import Any

from .errors import UsageError


def whole_number(value: Any, option: str) -> int:
    """``value`` as an int: an int, an integral float (5.0) or a string of one ("5"); not a bool."""
    if isinstance(value, int) and not isinstance(value, bool):
        return value                      # exactly, also beyond float's 2**53
    if not isinstance(value, bool):
        try:
            return int(str(value).strip())  # "5", also a long one, exactly
        except ValueError:
            pass
        try:
            f = float(value)
            if f.is_integer():
                return int(f)
        except (TypeError, ValueError, OverflowError):
            pass
    raise UsageError("%s %r is not a whole number" % (option, value))


def real_number(value: Any, option: str) -> float:
    """``value`` as a finite float (an int, a float or a string of one); not a bool."""
    if not isinstance(value, bool):
        try:
            f = float(value)
        except (TypeError, ValueError, OverflowError):
            f = None
        if f is not None and math.isfinite(f):
            return f
        if f is not None and not math.isnan(f):
            raise UsageError("%s %r is infinite: give a finite number" % (option, value))
    raise UsageError("%s %r is not a number" % (option, value))
