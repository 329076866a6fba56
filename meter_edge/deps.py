"""Optional heavy dependencies, imported only where needed, with install hints. Torch-free."""
import importlib

from .errors import BackendUnavailableError

INSTALL_HINTS = {
    "torch": "pip install torch==2.13.0 (the CPU build; see README), then pip install 'meter-edge[torch]'",
    "onnx": "pip install 'meter-edge[torch]'",
    "onnxruntime": "pip install onnxruntime (or onnxruntime-gpu on a CUDA/Jetson machine)",
    "tensorrt": "install TensorRT's Python bindings (on JetPack: the python3-libnvinfer package)",
    "pycuda": "pip install pycuda (on JetPack with /usr/local/cuda/bin on PATH)",
    "h5py": "pip install h5py",
    "matplotlib": "pip install matplotlib",
}


def require(module: str, what: str = "this command"):
    """Import ``module`` or raise BackendUnavailableError that says what to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        top = module.split(".")[0]
        raise BackendUnavailableError("%s needs %s, which is not installed: %s"
                                      % (what, top, INSTALL_HINTS.get(top, "pip install %s" % top))) from None
