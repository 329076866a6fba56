"""The device runtime imports no torch and keeps to Python 3.8 syntax."""
import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
RUNTIME = REPO / "meter_edge" / "runtime"
RUNTIME_MODULES = sorted("meter_edge.runtime.%s" % p.stem for p in RUNTIME.glob("*.py") if p.stem != "__init__")
# The CLI modules `infer`, `bench`, `eval` load on a device, plus what they pull in.
DEVICE_CLI = ["meter_edge.cli", "meter_edge.cli._common", "meter_edge.cli.infer"]
DEVICE_FILES = ([p for p in RUNTIME.glob("*.py")] + [REPO / "meter_edge" / "cli" / n for n in
                ("__init__.py", "_common.py", "infer.py")] + [REPO / "meter_edge" / "data" / "make_sample.py"])


def test_importing_the_runtime_and_device_cli_loads_no_torch():
    mods = ["meter_edge.runtime"] + RUNTIME_MODULES + DEVICE_CLI
    code = ("import sys, importlib\n"
            "for m in %r:\n"
            "    importlib.import_module(m)\n"
            "from meter_edge.cli import app\n"
            "from typer.testing import CliRunner\n"
            "r = CliRunner().invoke(app, ['infer', '--help'])\n"
            "assert r.exit_code == 0, r.output\n"
            "bad = sorted(k for k in sys.modules if k == 'torch' or k.startswith('torch.'))\n"
            "print('TORCH' if bad else 'CLEAN', bad[:3])\n" % (mods,))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO), timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("CLEAN"), out.stdout


def _imports(path: Path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            yield ("." * node.level) + (node.module or ""), node.lineno


# Torch-side modules of the package; a runtime module must not import them, not even lazily.
TORCH_SIDE = {"model", "checkpoints", "macs", "train", "export_modules", "graph_opt", "gate", "info"}


@pytest.mark.parametrize("path", sorted(RUNTIME.glob("*.py")), ids=lambda p: p.name)
def test_runtime_sources_never_import_torch(path):
    for name, line in _imports(path):
        top = name.lstrip(".").split(".")[0]
        assert top != "torch", "%s:%d imports %s" % (path.name, line, name)
        if name.startswith(".."):
            assert top not in TORCH_SIDE, "%s:%d imports the torch-side module %s" % (path.name, line, name)


def test_device_sources_are_python_38():
    vermin = shutil.which("vermin") or str(Path(sys.executable).parent / "vermin")
    if not Path(vermin).exists():
        pytest.skip("vermin is not installed (pip install 'meter-edge[dev]')")
    out = subprocess.run([vermin, "-t=3.8-", "--no-tips", "--violations", "--eval-annotations"]
                         + [str(p) for p in DEVICE_FILES], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
