"""meter-edge: METER monocular depth from PyTorch to Jetson-class devices.

Importing this package never imports torch; ``create_model`` loads it on first use, so the
device runtime (``meter_edge.runtime``) stays torch-free.
"""
from ._version import __version__
from .errors import MeterEdgeError

__all__ = ["__version__", "MeterEdgeError", "create_model"]


def __getattr__(name):
    # Lazy: the torch-side model is only imported when asked for.
    if name == "create_model":
        from .model import create_model

        return create_model
    raise AttributeError("module 'meter_edge' has no attribute %r" % name)
