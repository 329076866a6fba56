"""Shared fixtures. Tests read the real checkpoints and images from ../shared (never copied)."""
import contextlib
import functools
import http.server
import signal
import threading
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
WEIGHTS = SHARED / "weights"
DATA = SHARED / "data"
NYU_XXS = WEIGHTS / "build_model_best_nyu_xxs"
KITTI_XXS = WEIGHTS / "build_model_best_kitti_xxs"


@pytest.fixture(scope="session", autouse=True)
def _ctrl_c_raises():
    """Ctrl-C (SIGINT) raises KeyboardInterrupt, as in a terminal, also where the suite was started
    with SIGINT ignored (a background job of a non-interactive shell inherits SIG_IGN, and Python
    then installs no handler): the Ctrl-C tests send real SIGINTs, to this process and to children."""
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield


@pytest.fixture(autouse=True)
def _isolated_home(tmp_path_factory, monkeypatch):
    """Every test gets its own empty METER_EDGE_HOME and no mirror URL, so nothing touches ~/.cache."""
    home = tmp_path_factory.mktemp("meter_home")
    monkeypatch.setenv("METER_EDGE_HOME", str(home))
    monkeypatch.delenv("METER_EDGE_WEIGHTS_URL", raising=False)
    return home


@pytest.fixture(autouse=True)
def _empty_working_folder(tmp_path_factory, monkeypatch):
    """Every test runs in its own empty working folder: a developer's ./export/ (from the README's
    demo) is never picked up as the default model, and nothing is written into the checkout."""
    monkeypatch.chdir(tmp_path_factory.mktemp("cwd"))


@pytest.fixture(scope="module")
def one_torch_thread():
    """Tiny models on a shared 2-core machine: one intra-op thread is as fast alone and does not
    collapse when other processes load the cores (two spinning OpenMP threads can be 7x slower)."""
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def meter_home(_isolated_home):
    return _isolated_home


def serve_directory(directory: Path, handler=None):
    """Start a real HTTP server on 127.0.0.1 serving ``directory`` (or answering with the request
    ``handler`` class); returns (base_url, server)."""
    handler = handler or functools.partial(_QuietHandler, directory=str(directory))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    return "http://127.0.0.1:%d/" % server.server_address[1], server


@contextlib.contextmanager
def mirror_url(monkeypatch, directory: Path = None, handler=None):
    """METER_EDGE_WEIGHTS_URL pointing at a real local server of ``directory`` (or ``handler``)
    for the block; the server is shut down after it."""
    url, server = serve_directory(directory, handler)
    try:
        monkeypatch.setenv("METER_EDGE_WEIGHTS_URL", url)
        yield url
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture(scope="session")
def weights_mirror():
    """../shared/weights served as a local mirror over real HTTP on 127.0.0.1."""
    url, server = serve_directory(WEIGHTS)
    yield url
    server.shutdown()
    server.server_close()


# ---------------------------------------------------------------------------------------------
# Runtime / infer (issue 4): the official XXS checkpoints exported once per session.
# ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="session")
def runtime_home(tmp_path_factory):
    """A METER_EDGE_HOME whose weights/ links to ../shared/weights (links, never copies)."""
    home = tmp_path_factory.mktemp("runtime_home")
    (home / "weights").mkdir()
    for ckpt in (NYU_XXS, KITTI_XXS):
        (home / "weights" / ckpt.name).symlink_to(ckpt)
    return home


@pytest.fixture(scope="session")
def nyu_xxs_onnx(runtime_home, tmp_path_factory):
    """nyu-xxs exported through the runtime's own cache path (`infer --variant xxs` on a host),
    from an empty working folder so that a developer's ./export/ is not picked up."""
    from meter_edge.runtime.models import ensure_model

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("METER_EDGE_HOME", str(runtime_home))
        mp.chdir(tmp_path_factory.mktemp("nyu_model_cwd"))
        return ensure_model("xxs", "nyu")


@pytest.fixture(scope="session")
def kitti_xxs_onnx(tmp_path_factory):
    """kitti-xxs exported with the export library call (gate skipped: the runtime tests compare)."""
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("kitti_model") / "kitti-xxs.onnx"
    return export_onnx("xxs", dataset="kitti", weights=str(KITTI_XXS), output=out, gate=False).path


def cardless_copy(model_path, dst):
    """A copy of an exported ONNX file without its metadata_props (no meter-edge model card)."""
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(model_path))
    del m.metadata_props[:]
    onnx.save(m, str(dst))
    return dst


def load_benchmark(name: str):
    """benchmarks/<name>.py as a module (the scripts are not a package), for tests of their logic."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, str(REPO / "benchmarks" / ("%s.py" % name)))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod
