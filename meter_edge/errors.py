"""Typed errors. Every message is one line that names the problem and says what to do.

The CLI maps each :class:`MeterEdgeError` to that line on stderr and a non-zero exit;
library callers catch them like any exception. Torch-free (device runtime).
"""


class MeterEdgeError(Exception):
    """Base class: ``str(err)`` is the one line shown to a user."""

    exit_code = 2


class UsageError(MeterEdgeError):
    """An argument that makes no sense (unknown variant, impossible size, bad combination)."""


class InputSizeError(UsageError):
    """An input size the network cannot take; the message names the nearest valid sizes."""


class CheckpointError(MeterEdgeError):
    """A checkpoint that cannot be loaded: truncated, not a checkpoint, unsafe, wrong variant.
    ``damaged``: the file is empty or truncated (its fix is a new copy, not another file)."""

    damaged = False


class DamagedCheckpointError(CheckpointError):
    damaged = True


class WeightsNotFoundError(MeterEdgeError):
    """An official checkpoint that is not cached; the message says how to fetch it."""


class DownloadError(MeterEdgeError):
    """A fetch that failed (offline, HTTP error, wrong checksum); nothing is left behind."""


class ModelCardError(MeterEdgeError):
    """A model card that is missing, malformed or contradicts the model."""


class ProfileError(MeterEdgeError):
    """A target profile that is unknown or invalid; the message names file, key and value."""


class BackendUnavailableError(MeterEdgeError):
    """An inference backend that is not installed here; the message says what to install."""


class InputError(MeterEdgeError):
    """An input file, folder, video or camera that cannot be read."""


class OutputError(MeterEdgeError):
    """An output path that exists (without overwrite) or cannot be written."""


class DataError(MeterEdgeError):
    """A dataset folder or file that is missing or malformed."""


class BudgetExceededError(MeterEdgeError):
    """A process that went over the memory budget of its target profile."""


class BackendError(MeterEdgeError):
    """An installed inference backend that failed on a model: an engine that did not build, a run
    that did not execute."""


class EngineBuildError(BackendError):
    """A TensorRT engine that could not be built for a reason other than memory; the message has
    the builder's first errors (an out-of-memory build is BudgetExceededError)."""


def shown(value) -> str:
    """A value as a message quotes it: numbers with %g (1e-05, 10), anything else as str."""
    return "%g" % value if isinstance(value, (int, float)) and not isinstance(value, bool) else str(value)
