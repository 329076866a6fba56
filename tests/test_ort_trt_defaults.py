"""onnxruntime's TensorRT EP without a GPU: when the EP is chosen (as on a Jetson) and no options
are given, infer/eval/stream/bench runners get one set of defaults (engine cache per precision,
workspace and model, fp16 only for an fp16 card, a workspace that fits the board).

The EP is faked: choose_providers says it is available and the session records the providers
it was given, then runs on the CPU."""
import hashlib
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

import meter_edge.runtime.backends as backends
import meter_edge.targets as targets
from meter_edge.errors import BackendUnavailableError, UsageError
from meter_edge.runtime import tensorrt as t
from tiny_onnx import carded_onnx

MIB = 1 << 20
TRT = "TensorrtExecutionProvider"
CPU = "CPUExecutionProvider"


@pytest.fixture
def fake_trt_ep(monkeypatch):
    """The TensorRT EP 'available'; returns the provider lists the sessions were created with."""
    calls = []
    real = ort.InferenceSession

    class Session:
        def __init__(self, path, sess_options=None, providers=None):
            calls.append(list(providers))
            self._s = real(path, sess_options=sess_options, providers=[CPU])

        def get_providers(self):
            return [p if isinstance(p, str) else p[0] for p in calls[-1]]

        def __getattr__(self, name):
            return getattr(self._s, name)

    monkeypatch.setattr(backends, "choose_providers", lambda requested=None: [TRT, "CUDAExecutionProvider", CPU])
    monkeypatch.setattr(ort, "InferenceSession", Session)
    monkeypatch.setattr(targets, "detect_jetson", lambda: None)  # a host: no board profile
    return calls


def _trt_options(calls):
    opts = [p[1] for p in calls[-1] if not isinstance(p, str) and p[0] == TRT]
    assert len(opts) == 1, calls[-1]
    return opts[0]


def _sha16(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def test_runner_gives_the_trt_ep_cache_and_workspace_by_default(fake_trt_ep, tmp_path, meter_home):
    m32 = carded_onnx(tmp_path / "m32.onnx")
    r = backends.OnnxRuntimeRunner(m32)
    opts = _trt_options(fake_trt_ep)
    folder = Path(str(meter_home)) / "engines" / "ort-trt" / "fp32-ws512mb" / _sha16(m32)
    assert opts == {"trt_fp16_enable": "False", "trt_engine_cache_enable": "True",
                    "trt_engine_cache_path": str(folder), "trt_max_workspace_size": str(512 * MIB)}
    assert folder.is_dir() and r.trt_options == opts
    assert [p if isinstance(p, str) else p[0] for p in fake_trt_ep[-1]][1:] == ["CUDAExecutionProvider", CPU]
    out = r.infer({"image": np.ones((1, 3, 64, 64), np.float32)})
    assert out["depth"].shape == (1, 1, 64, 64)


def test_fp16_only_for_an_fp16_card_or_when_asked(fake_trt_ep, tmp_path, meter_home):
    m16 = carded_onnx(tmp_path / "m16.onnx", precision="fp16")
    backends.OnnxRuntimeRunner(m16)
    opts = _trt_options(fake_trt_ep)
    assert opts["trt_fp16_enable"] == "True" and "/ort-trt/fp16-ws512mb/" in opts["trt_engine_cache_path"]
    bare = carded_onnx(tmp_path / "bare.onnx", card=False)          # no card: fp32
    backends.OnnxRuntimeRunner(bare)
    assert _trt_options(fake_trt_ep)["trt_fp16_enable"] == "False"
    m32 = carded_onnx(tmp_path / "m32.onnx")
    backends.OnnxRuntimeRunner(m32, precision="fp16", workspace=256 * MIB, cache_dir=tmp_path / "eng")
    opts = _trt_options(fake_trt_ep)
    assert opts["trt_fp16_enable"] == "True" and opts["trt_max_workspace_size"] == str(256 * MIB)
    assert opts["trt_engine_cache_path"] == str(tmp_path / "eng" / "ort-trt" / "fp16-ws256mb" / _sha16(m32))


def test_given_trt_options_are_used_as_is(fake_trt_ep, tmp_path, meter_home):
    m = carded_onnx(tmp_path / "m.onnx")
    mine = {"trt_fp16_enable": "True", "trt_engine_cache_enable": "False"}
    r = backends.OnnxRuntimeRunner(m, provider_options={TRT: mine})
    assert _trt_options(fake_trt_ep) == mine and r.trt_options == mine
    assert not (Path(str(meter_home)) / "engines").exists()
    with pytest.raises(UsageError, match="either provider_options or precision/workspace/cache_dir, not both"):
        backends.OnnxRuntimeRunner(m, provider_options={TRT: mine}, precision="fp16")


def test_no_trt_ep_no_trt_options(tmp_path, meter_home):
    m = carded_onnx(tmp_path / "m.onnx")
    r = backends.OnnxRuntimeRunner(m, providers=["cpu"], precision="fp16")   # no effect without the EP
    assert r.trt_options is None and r.providers == [CPU] and r.trt_engine_cached is None
    assert not (Path(str(meter_home)) / "engines").exists()


def test_infer_and_eval_runners_get_the_defaults(fake_trt_ep, tmp_path, meter_home):
    # infer/stream (DepthEstimator, with stream's session config) and eval (OnnxPredictor) pass no
    # TensorRT options: the runner's defaults apply.
    from meter_edge.evaluate import OnnxPredictor
    from meter_edge.runtime.estimator import DepthEstimator
    from meter_edge.runtime.stream import STREAM_SESSION_CONFIG

    m16 = carded_onnx(tmp_path / "m16.onnx", size=(192, 256), precision="fp16")
    est = DepthEstimator(m16, threads=1, session_config=STREAM_SESSION_CONFIG)
    assert est.runner.trt_options["trt_fp16_enable"] == "True"
    assert est.runner.trt_options["trt_engine_cache_path"].endswith("/ort-trt/fp16-ws512mb/" + _sha16(m16))
    pred = OnnxPredictor(m16, threads=1)
    assert pred.estimator.runner.trt_options == est.runner.trt_options
    depth = pred(np.zeros((48, 64, 3), np.uint8))
    assert depth.shape == (48, 64)


def test_on_a_board_the_workspace_is_its_profiles(fake_trt_ep, tmp_path, monkeypatch):
    # Same rule as bench (a quarter of the profile's budget), so infer and bench share engines there.
    monkeypatch.setattr(targets, "detect_jetson", lambda: "NVIDIA Jetson Nano Developer Kit")
    assert t.default_workspace() == t.workspace_bytes(targets.load_profile("jetson-nano").memory_budget_mb)
    assert t.default_workspace() == 525 * MIB
    backends.OnnxRuntimeRunner(carded_onnx(tmp_path / "m.onnx"))
    assert _trt_options(fake_trt_ep)["trt_max_workspace_size"] == str(525 * MIB)
    monkeypatch.setattr(targets, "detect_jetson", lambda: "NVIDIA Jetson Nano 2GB Developer Kit")
    assert t.default_workspace() == 256 * MIB
    monkeypatch.setattr(targets, "detect_jetson", lambda: "Some Unknown Jetson")
    assert t.default_workspace() == t.DEFAULT_WORKSPACE_BYTES == 512 * MIB
    assert t.default_workspace(2100) == 525 * MIB                     # bench: the given budget


def test_bench_measures_with_the_same_options(fake_trt_ep, tmp_path, monkeypatch):
    # bench's measuring step on the ORT TRT path: its options come from the runner's one definition.
    import meter_edge.bench as bench

    m = carded_onnx(tmp_path / "m.onnx")
    spec = {"backend": "onnxruntime", "providers": [TRT, CPU], "model": str(m), "precision": "fp16",
            "threads": 1, "runs": 2, "warmup": 0, "budget_mb": 4096, "workspace": 525 * MIB,
            "cache_dir": str(tmp_path / "eng"), "profile_name": "jetson-nano"}
    result = bench._measure(spec)
    folder = tmp_path / "eng" / "ort-trt" / "fp16-ws525mb" / _sha16(m)
    # an empty engine cache: this session builds the engine, and its peak memory includes the build
    assert result["engine"] == {"path": str(folder), "cache_hit": False} and folder.is_dir()
    assert result["engine_built"] is True
    assert _trt_options(fake_trt_ep) == t.ort_tensorrt_provider_options("fp16", 525 * MIB, tmp_path / "eng",
                                                                        onnx_sha256=hashlib.sha256(m.read_bytes())
                                                                        .hexdigest())
    assert len(result["latencies_ms"]) == 2
    # what ORT's TensorRT EP leaves there (no real EP here: a stand-in file): the next run loads it
    (folder / "TensorrtExecutionProvider_TRTKernel_graph_tiny_1234_0_0.engine").write_bytes(b"engine")
    again = bench._measure(spec)
    assert again["engine"] == {"path": str(folder), "cache_hit": True} and again["engine_built"] is False


def test_the_runner_says_whether_the_trt_ep_finds_a_cached_engine(fake_trt_ep, tmp_path, meter_home):
    m = carded_onnx(tmp_path / "m.onnx")
    r = backends.OnnxRuntimeRunner(m, cache_dir=tmp_path / "eng")
    assert r.trt_engine_cached is False
    folder = Path(r.trt_options["trt_engine_cache_path"])
    (folder / "x.profile").write_bytes(b"")                        # not an engine
    assert backends.OnnxRuntimeRunner(m, cache_dir=tmp_path / "eng").trt_engine_cached is False
    (folder / "x.engine").write_bytes(b"engine")
    assert backends.OnnxRuntimeRunner(m, cache_dir=tmp_path / "eng").trt_engine_cached is True
    off = {"trt_engine_cache_enable": "False", "trt_engine_cache_path": str(folder)}   # no cache: always built
    assert backends.OnnxRuntimeRunner(m, provider_options={TRT: off}).trt_engine_cached is False
    assert t.ort_trt_engine_cached(dict(off, trt_engine_cache_enable="True")) is True


def test_bench_fails_when_onnxruntime_drops_the_trt_ep(tmp_path, meter_home, monkeypatch):
    # A real CPU session asked for the TensorRT EP: onnxruntime warns and drops it (as it does on a
    # board where it cannot create the EP), and would run on the CPU; bench refuses to report that as TensorRT.
    import meter_edge.bench as bench

    monkeypatch.setattr(backends, "choose_providers", lambda requested=None: [TRT, CPU])
    monkeypatch.setattr(targets, "detect_jetson", lambda: None)
    m = carded_onnx(tmp_path / "m.onnx")
    with pytest.warns(UserWarning, match="TensorrtExecutionProvider"):
        runner = backends.OnnxRuntimeRunner(m, providers=[TRT, CPU], cache_dir=tmp_path / "eng")
    assert runner.providers == [CPU] and runner.trt_options is not None    # asked for, not created
    spec = {"backend": "onnxruntime", "providers": [TRT, CPU], "model": str(m), "precision": "fp16",
            "threads": 1, "runs": 2, "warmup": 0, "budget_mb": 1 << 20, "workspace": 525 * MIB,
            "cache_dir": str(tmp_path / "eng"), "profile_name": "jetson-nano"}
    with pytest.warns(UserWarning), pytest.raises(BackendUnavailableError) as err:
        bench._measure(spec)
    assert str(err.value) == (
        "onnxruntime could not create its TensorrtExecutionProvider and would run on CPUExecutionProvider instead: "
        "see onnxruntime's warning above (in Docker, run with --runtime nvidia -e "
        "NVIDIA_REQUIRE_JETPACK=csv-mounts=all so TensorRT's libraries are mounted)")
