"""The TensorRT hook without a GPU: workspace arithmetic and API probing, cache keys, trtexec and
ORT TensorRT-EP options, and the one-line error where TensorRT is absent (as on this host)."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from meter_edge.errors import BackendUnavailableError, BudgetExceededError, UsageError
from meter_edge.runtime import tensorrt as t
from meter_edge.runtime.backends import create_runner

MIB = 1 << 20
NO_TRT = importlib.util.find_spec("tensorrt") is None


def test_importable_without_tensorrt():
    # Imported at the top of this file already; a fresh interpreter shows what the import pulls in.
    code = ("import sys, meter_edge.runtime.tensorrt as t; "
            "print(sorted(m for m in ('tensorrt', 'pycuda', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    assert t.tensorrt_available() is (not NO_TRT)


@pytest.mark.parametrize("budget_mb,expected", [
    (2100, 525 * MIB),     # the 4 GB boards: a quarter of the paper's 2.1 GB
    (1024, 256 * MIB),     # Nano 2GB: the 256 MB that fixes OOM builds on a Nano
    (8192, 1 << 30),       # capped at 1 GiB
    (64, 16 * MIB),        # the floor itself
])
def test_workspace_from_budget(budget_mb, expected):
    assert t.workspace_bytes(budget_mb) == expected


def test_workspace_too_small_or_bad_budget():
    with pytest.raises(BudgetExceededError, match=r"budget of 10 MB leaves a TensorRT workspace of 2 MiB"):
        t.workspace_bytes(10)
    with pytest.raises(UsageError, match="memory budget must be positive"):
        t.workspace_bytes(0)


class _MemoryPoolType:  # the TRT 8.4+ enum shape
    WORKSPACE = "WORKSPACE"


class _Trt84:
    MemoryPoolType = _MemoryPoolType


class _Config84:
    def __init__(self):
        self.limits = {}

    def set_memory_pool_limit(self, pool, n):
        self.limits[pool] = n


class _Config82:
    max_workspace_size = 0


class _Trt82:
    pass


def test_workspace_api_is_probed_not_assumed():
    # Stand-ins with the two API shapes (no TensorRT here): 8.4+ pool limit, 8.0-8.3 attribute.
    new = _Config84()
    assert t.set_workspace(new, _Trt84, 525 * MIB) == "set_memory_pool_limit"
    assert new.limits == {"WORKSPACE": 525 * MIB}
    old = _Config82()
    assert t.set_workspace(old, _Trt82, 256 * MIB) == "max_workspace_size"
    assert old.max_workspace_size == 256 * MIB
    # A config with the pool method but a TensorRT without MemoryPoolType falls back to the attribute.
    class Mixed(_Config84):
        max_workspace_size = 0
    mixed = Mixed()
    assert t.set_workspace(mixed, _Trt82, MIB) == "max_workspace_size"
    with pytest.raises(BackendUnavailableError, match="neither"):
        t.set_workspace(object(), _Trt82, MIB)


def test_engine_cache_key_depends_on_every_fact():
    base = dict(onnx_sha256="a" * 64, tensorrt_version="8.2.1.8", device_name="NVIDIA Jetson Nano Developer Kit",
                precision="fp16")
    key = t.engine_cache_key(**base)
    assert key == t.engine_cache_key(**base) and len(key) == 24
    for field, other in (("onnx_sha256", "b" * 64), ("tensorrt_version", "8.2.3"),
                         ("device_name", "NVIDIA Jetson TX1"), ("precision", "fp32")):
        assert t.engine_cache_key(**dict(base, **{field: other})) != key
    assert t.engine_cache_key(**base, workspace=256 * MIB) != key
    with pytest.raises(UsageError, match="precision 'int8'"):
        t.engine_cache_key(**dict(base, precision="int8"))


def test_engine_paths_have_a_sidecar_json(tmp_path):
    engine, side = t.engine_paths(tmp_path, "/m/meter_xxs_nyu_192x256_fp32.onnx", "abc")
    assert engine == tmp_path / "meter_xxs_nyu_192x256_fp32-abc.engine"
    assert side == tmp_path / "meter_xxs_nyu_192x256_fp32-abc.engine.json"


def test_default_cache_dir_follows_meter_edge_home(meter_home):
    assert t.default_cache_dir() == Path(str(meter_home)) / "engines"


def test_trtexec_command_for_jetpack4_and_newer():
    argv = t.trtexec_command("m.onnx", precision="fp16", workspace=525 * MIB, engine_path="m.engine",
                             tensorrt_version="8.2.1", avg_runs=100)
    assert argv == ["/usr/src/tensorrt/bin/trtexec", "--onnx=m.onnx", "--saveEngine=m.engine", "--fp16",
                    "--workspace=525", "--warmUp=500", "--avgRuns=100"]
    new = t.trtexec_command("m.onnx", precision="fp32", workspace=1 << 30, tensorrt_version="8.6.1",
                            input_name="image", input_shape=(1, 3, 192, 256))
    assert "--fp16" not in new and "--memPoolSize=workspace:1024" in new and "--shapes=image:1x3x192x256" in new
    assert not any(a.startswith("--workspace") for a in new)
    with pytest.raises(UsageError):
        t.trtexec_command("m.onnx", precision="int8")


def test_ort_tensorrt_ep_options(tmp_path):
    opts = t.ort_tensorrt_provider_options("fp16", 525 * MIB, tmp_path)
    assert opts == {"trt_fp16_enable": "True", "trt_engine_cache_enable": "True",
                    "trt_engine_cache_path": str(tmp_path), "trt_max_workspace_size": str(525 * MIB)}
    assert t.ort_tensorrt_provider_options("fp32", MIB)["trt_fp16_enable"] == "False"


@pytest.mark.skipif(not NO_TRT, reason="TensorRT is installed here")
def test_missing_tensorrt_is_one_line_with_install_hint(tmp_path):
    model = tmp_path / "m.onnx"
    model.write_bytes(b"not used")
    for call in (lambda: t.TensorRTRunner(model), lambda: create_runner("tensorrt", model),
                 lambda: t.build_engine(model, precision="fp16", workspace=MIB)):
        with pytest.raises(BackendUnavailableError) as err:
            call()
        msg = str(err.value)
        assert "\n" not in msg and "tensorrt, which is not installed" in msg and "python3-libnvinfer" in msg
