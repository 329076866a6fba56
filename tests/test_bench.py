"""run_benchmark for real: a tiny exported model on onnxruntime CPU (host emulation), the torch
backend, budgets that hold and budgets that do not, backend selection, statistics."""
import dataclasses
import json
from pathlib import Path

import pytest

from meter_edge.bench import (BenchReport, choose_backend, emulation_threads, latency_stats,
                              run_benchmark, write_report)
from meter_edge.errors import BackendUnavailableError, BudgetExceededError, InputError, OutputError, UsageError
from meter_edge.runtime.models import exporter_fingerprint
from meter_edge.targets import available_cores

REPO = Path(__file__).resolve().parents[1]
NANO_TOML = (REPO / "profiles" / "jetson-nano.toml").read_text()
ALL_EPS = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """The "test" variant exported at 64x64 with random weights (speed does not depend on them)."""
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("bench_model") / "tiny.onnx"
    return export_onnx("test", dataset="nyu", random_init=True, input_size=(64, 64), output=out, gate=False).path


def test_host_emulation_report(tiny_model):
    r = run_benchmark("jetson-nano", model=tiny_model, runs=7, warmup=2)
    assert isinstance(r, BenchReport)
    assert r.threads == min(4, available_cores())
    assert r.backend == "onnxruntime" and r.providers == ["CPUExecutionProvider"] and r.precision == "fp32"
    assert r.emulated is True and "host figures, not device fps" in r.note and "jetson-nano" in r.note
    assert (r.runs, r.warmup, r.input_shape) == (7, 2, [1, 3, 64, 64])
    assert len(r.latencies_ms) == 7
    lat = r.latency_ms
    assert 0 < lat["min"] <= lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert r.fps == pytest.approx(1000.0 / lat["mean"], rel=1e-3)
    assert r.memory_budget_mb == 2100 and r.within_budget and 20 < r.peak_rss_mb < 2100
    assert r.torch_in_process is False  # the measured process is the device runtime
    assert r.paper_fps is None  # no paper figure for the test variant at 64x64
    m = r.model
    assert m["variant"] == "test" and m["bytes"] == Path(tiny_model).stat().st_size
    # an ONNX file is benched without torch: the test variant at 64x64 is in no table, so its
    # parameters are unknown; the MACs are the count the export wrote into the card
    from meter_edge import create_model
    from meter_edge.macs import count_macs

    assert m["params"] is None and m["macs_paper_g"] is None
    assert m["macs_g"] == count_macs(create_model("test"), (64, 64)).macs / 1e9
    assert m["macs_source"] == "model card (counted at export)"
    assert m["precision"] == "fp32" and m["dataset"] == "nyu"
    assert r.trtexec.startswith("/usr/src/tensorrt/bin/trtexec --onnx=") and "--workspace=525" in r.trtexec
    # The trtexec line is the board's run: fp16 (the profile's default), though this emulation runs fp32.
    assert "--fp16" in r.trtexec and r.precision == "fp32"
    assert "--iterations=7 --duration=0" in r.trtexec and "--warmUp=500" in r.trtexec
    d = r.to_dict()
    for key in ("profile", "backend", "threads", "latency_ms", "fps", "peak_rss_mb", "memory_budget_mb",
                "within_budget", "paper_fps", "emulated"):
        assert key in d
    assert set(d["latency_ms"]) >= {"mean", "p50", "p90", "p99"} and "latencies_ms" not in d
    assert d["fps_vs_paper"] is None
    assert d["paper_power"] is None and d["profile_kind"] == "jetson"  # no paper figure, so no paper power
    assert d["budget_used_mb"] == d["peak_rss_mb"] and d["nvmap_mb"] is None  # no nvmap on a host
    assert d["engine_built"] is None and d["engine"] is None and "engine" not in r.note   # no TensorRT here
    assert r.tag == "EMULATED: host figures, not device fps"
    assert dataclasses.replace(r, emulated=False).tag is None  # on the board itself
    json.dumps(d)


def test_threads_follow_the_profile_cores(tiny_model, tmp_path):
    one = tmp_path / "one-core.toml"
    one.write_text(NANO_TOML.replace("cores = 4 ", "cores = 1 "))
    assert run_benchmark(one, model=tiny_model, runs=2, warmup=0).threads == 1
    assert emulation_threads(4, 2) == 2 and emulation_threads(4, 16) == 4 and emulation_threads(6, 6) == 6
    with pytest.raises(UsageError, match=r"--threads 99 is not in 1\.\."):
        run_benchmark("host", model=tiny_model, runs=1, threads=99)


def test_a_graph_above_the_boards_opset_gets_a_note(tmp_path):
    from meter_edge.onnx_export import export_onnx

    opset17 = export_onnx("test", dataset="nyu", random_init=True, input_size=(64, 64), opset=17,
                          output=tmp_path / "o17.onnx", gate=False).path
    said = []
    run_benchmark("jetson-nano", model=opset17, runs=1, warmup=0, notify=said.append)
    assert said == ["o17.onnx is an opset 17 graph; jetson-nano's TensorRT 8.2.1 parses opsets up to 13, so the "
                    "board cannot load it: re-export it with `meter-edge export --profile jetson-nano`"]
    said.clear()
    run_benchmark("jetson-orin-nano", model=opset17, runs=1, warmup=0, notify=said.append)   # parses 17
    assert said == []


def test_too_small_budget_fails(tiny_model, tmp_path):
    with pytest.raises(BudgetExceededError, match=r"went over the 10 MB budget of profile jetson-nano during "
                                                  r"model loading: choose a smaller variant"):
        run_benchmark("jetson-nano", model=tiny_model, runs=3, memory_budget_mb=10)
    small = tmp_path / "tiny-board.toml"
    small.write_text(NANO_TOML.replace('name = "jetson-nano"', 'name = "tiny-board"')
                     .replace("budget_mb = 2100", "budget_mb = 10"))
    with pytest.raises(BudgetExceededError, match="over the 10 MB budget of profile tiny-board"):
        run_benchmark(small, model=tiny_model, runs=3)


def test_default_is_xxs_exported_once_into_the_cache(meter_home):
    # No --model and no --variant: the paper's headline model, exported into $METER_EDGE_HOME/models.
    said = []
    r = run_benchmark("jetson-nano", runs=2, warmup=0, notify=said.append)
    path = Path(r.model["path"])
    assert path.parent == Path(str(meter_home)) / "models"
    # the two silent choices are said: random init for want of the checkpoint, the one-time export
    assert said == ["nyu-xxs is not cached: benchmarking random-init weights (speed and memory do not depend on "
                    "them; `meter-edge weights fetch nyu-xxs` for the official ones)",
                    "exporting METER-xxs (random init) to %s (once; later runs reuse it)" % path]
    assert path.name == "meter_xxs_nyu_192x256_fp32_random_x%s.onnx" % exporter_fingerprint()
    assert r.model["checkpoint"] is None and r.paper_fps == 23.2 and r.input_shape == [1, 3, 192, 256]
    assert r.paper_power == "5 W" and r.to_dict()["paper_power"] == "5 W"  # the Nano's power as the paper lists it
    assert "paper_power_mode" not in r.to_dict()
    assert r.within_budget and r.torch_in_process is False
    mtime = path.stat().st_mtime_ns
    said.clear()
    again = run_benchmark("jetson-nano", variant="xxs", dataset="nyu", runs=1, warmup=0, notify=said.append)
    assert again.model["path"] == str(path) and path.stat().st_mtime_ns == mtime  # reused, not re-exported
    assert len(said) == 1 and said[0].startswith("nyu-xxs is not cached")


def test_torch_backend_on_the_paper_model():
    # XXS at NYU size (no --dataset: nyu): the paper's Nano figure and counted MACs come with it.
    r = run_benchmark("jetson-nano", variant="xxs", backend="torch", runs=2, warmup=1)
    assert r.backend == "torch" and r.torch_in_process is True and r.input_shape == [1, 3, 192, 256]
    assert r.paper_fps == 23.2 and r.model["dataset"] == "nyu" and r.precision == "fp32"
    assert r.model["params"] == 713_464 and r.model["macs_paper_g"] == pytest.approx(0.186, abs=1e-3)
    assert r.model["macs_source"].startswith("counted") and r.model["macs_g"] > r.model["macs_paper_g"]
    # emulated: host CPU fps over the paper's board-GPU fps is no comparison, so null; on the board, the ratio
    assert r.emulated and r.to_dict()["fps_vs_paper"] is None and r.fps_vs_paper is None
    on_board = dataclasses.replace(r, emulated=False)
    assert on_board.to_dict()["fps_vs_paper"] == pytest.approx(r.fps / 23.2, abs=1e-4)
    assert dataclasses.replace(on_board, paper_fps=None).to_dict()["fps_vs_paper"] is None


@pytest.fixture
def weights_home(meter_home):
    """This test's METER_EDGE_HOME, its weights/ linking the real checkpoints (as runtime_home does)."""
    from conftest import KITTI_XXS, NYU_XXS

    (Path(str(meter_home)) / "weights").mkdir()
    for ckpt in (NYU_XXS, KITTI_XXS):
        (Path(str(meter_home)) / "weights" / ckpt.name).symlink_to(ckpt)
    return meter_home


def test_official_weights_bring_their_own_dataset(weights_home):
    # kitti-xxs without --dataset: KITTI's card, exported (onnxruntime) under KITTI's name; not nyu's
    # refusal "pass --dataset kitti, or leave --dataset out" (it was left out).
    r = run_benchmark("jetson-nano", variant="xxs", weights="kitti-xxs", input_size="64x64", runs=1, warmup=0)
    assert r.backend == "onnxruntime" and r.input_shape == [1, 3, 64, 64]
    assert (r.model["variant"], r.model["dataset"], r.model["checkpoint"]) == ("xxs", "kitti", "kitti-xxs")
    assert Path(r.model["path"]).name.startswith("meter_xxs_kitti_64x64_fp32_kitti-xxs_x")
    assert r.paper_fps is None  # not the paper's KITTI size
    with pytest.raises(UsageError, match=r"kitti-xxs is the official kitti-xxs checkpoint \(dataset kitti\): "
                                         r"pass --dataset kitti, or leave --dataset out"):
        run_benchmark("host", variant="xxs", dataset="nyu", weights="kitti-xxs", runs=1)
    with pytest.raises(UsageError, match=r"\(variant xxs\): pass --variant xxs$"):
        run_benchmark("host", variant="s", weights="kitti-xxs", runs=1)


def test_torch_backend_times_the_weights_own_dataset_and_size(weights_home):
    # The checkpoint file itself, no --variant, no --dataset: KITTI XXS at KITTI's 192x636 and the
    # paper's KITTI figure (not NYU's 192x256, labelled nyu).
    from conftest import KITTI_XXS

    r = run_benchmark("jetson-nano", weights=str(KITTI_XXS), backend="torch", runs=1, warmup=0)
    assert r.backend == "torch" and r.input_shape == [1, 3, 192, 636]
    assert (r.model["variant"], r.model["dataset"], r.model["input_size"]) == ("xxs", "kitti", [192, 636])
    assert r.paper_fps == 15.1 and r.model["macs_paper_g"] == pytest.approx(0.464, abs=1e-3)


def test_a_trained_checkpoint_brings_its_card_to_bench(tmp_path):
    # A `meter-edge train` checkpoint with its card beside it (KITTI at 64x128): bench takes variant,
    # dataset and input size from the card, on torch and (exported) on onnxruntime.
    torch = pytest.importorskip("torch")
    from meter_edge.cards import checkpoint_card_path, official_card
    from meter_edge.model import create_model
    from meter_edge.weights import sha256_file

    ck = tmp_path / "k.pt"
    torch.save(create_model("test").state_dict(), str(ck))
    checkpoint_card_path(ck).write_text(official_card("test", "kitti").with_overrides(
        input_size=(64, 128), checkpoint=str(ck), checkpoint_sha256=sha256_file(ck)).to_json())
    r = run_benchmark("host", weights=str(ck), backend="torch", runs=1, warmup=0)
    assert r.input_shape == [1, 3, 64, 128] and (r.model["variant"], r.model["dataset"]) == ("test", "kitti")
    assert r.model["checkpoint"] == str(ck)
    o = run_benchmark("host", weights=str(ck), runs=1, warmup=0)
    assert o.input_shape == [1, 3, 64, 128] and (o.model["variant"], o.model["dataset"]) == ("test", "kitti")
    assert Path(o.model["path"]).name.startswith("meter_test_kitti_64x128_fp32_w%s" % sha256_file(ck)[:12])
    assert run_benchmark("host", weights=str(ck), input_size="64x64", backend="torch", runs=1,
                         warmup=0).input_shape == [1, 3, 64, 64]   # --input-size still wins
    with pytest.raises(UsageError, match=r"k.pt was trained for dataset kitti \(k.pt.card.json\): pass --dataset "
                                         r"kitti, or leave --dataset out"):
        run_benchmark("host", weights=str(ck), dataset="nyu", backend="torch", runs=1)


def test_torch_backend_reads_the_variant_from_the_card(tiny_model):
    r = run_benchmark("host", model=tiny_model, backend="torch", runs=2, warmup=1)
    assert r.backend == "torch" and r.model["variant"] == "test" and r.input_shape == [1, 3, 64, 64]
    assert not r.emulated and r.trtexec is None                  # the host profile emulates nothing
    assert r.profile_kind == "host" and r.tag == "HOST: host figures, not device fps"  # nothing emulated


def test_the_trtexec_line_and_the_board_run_share_one_precision_decision(tiny_model):
    from meter_edge.bench import tensorrt_precision
    from meter_edge.targets import load_profile

    nano = load_profile("jetson-nano")
    assert tensorrt_precision(nano, None) == "fp16" and tensorrt_precision(nano, "fp32") == "fp32"
    with pytest.raises(UsageError, match="profile jetson-nano runs fp32, fp16, not int8"):
        tensorrt_precision(nano, "int8")
    # --precision fp32 on a host: the emulation runs fp32 as before, and so would TensorRT on the board.
    r = run_benchmark("jetson-nano", model=tiny_model, precision="fp32", runs=1, warmup=0)
    assert r.precision == "fp32" and "--fp16" not in r.trtexec and "--workspace=525" in r.trtexec


@pytest.mark.parametrize("kwargs,error,match", [
    (dict(runs=0), UsageError, r"--runs must be at least 1, got 0"),
    (dict(warmup=-1), UsageError, r"--warmup must be 0 or more"),
    (dict(precision="fp16"), UsageError, r"--precision fp16 needs TensorRT"),
    (dict(precision="int8"), UsageError, r"profile jetson-nano runs fp32, fp16, not int8"),
    (dict(variant="xxs"), UsageError, r"either --model PATH or --variant"),
    (dict(backend="tensorrt"), BackendUnavailableError, r"--backend tensorrt needs TensorRT's Python bindings"),
    (dict(backend="coreml"), UsageError, r"unknown backend 'coreml'"),
    (dict(memory_budget_mb=0), UsageError, r"memory budget must be a positive"),
    (dict(memory_budget_mb=100000), UsageError,
     r"^--memory-budget-mb 100000 is more than jetson-nano's 3964 MB of memory: pass at most 3964$"),
    (dict(dataset="kitti"), UsageError, r"--dataset applies to --variant \(or --backend torch\)"),
    (dict(input_size="128x160"), UsageError, r"--input-size applies to --variant"),
    (dict(overwrite=True), UsageError, r"--overwrite replaces the --output report, but no --output is given"),
])
def test_bad_arguments(tiny_model, kwargs, error, match):
    if "tensorrt" in str(kwargs) and __import__("importlib").util.find_spec("tensorrt") is not None:
        pytest.skip("TensorRT is installed here")
    with pytest.raises(error, match=match):
        run_benchmark("jetson-nano", model=tiny_model, **kwargs)


def test_missing_model_and_nothing_to_run(tmp_path):
    with pytest.raises(InputError, match=r"nope.onnx does not exist"):
        run_benchmark("host", model=tmp_path / "nope.onnx")


def test_backend_selection():
    host = choose_backend("auto", on_jetson=False, tensorrt_importable=False, ort_providers=ALL_EPS)
    assert (host.backend, host.providers) == ("onnxruntime", ("CPUExecutionProvider",))  # emulate on the CPU
    jet = choose_backend("auto", on_jetson=True, tensorrt_importable=False, ort_providers=ALL_EPS)
    assert jet.backend == "onnxruntime" and jet.providers == tuple(ALL_EPS)  # the py3.8 container: ORT TRT EP
    native = choose_backend("auto", on_jetson=True, tensorrt_importable=True, ort_providers=["CPUExecutionProvider"])
    assert native.backend == "tensorrt"
    ort_on_jetson = choose_backend("onnxruntime", on_jetson=True, tensorrt_importable=True, ort_providers=ALL_EPS)
    assert ort_on_jetson.backend == "onnxruntime" and ort_on_jetson.providers[0] == "TensorrtExecutionProvider"
    cpu_jetson = choose_backend("auto", on_jetson=True, tensorrt_importable=False,
                                ort_providers=["CPUExecutionProvider"])
    assert cpu_jetson.providers == ("CPUExecutionProvider",) and "neither TensorRT" in cpu_jetson.reason
    assert choose_backend("torch", on_jetson=True, tensorrt_importable=True, ort_providers=ALL_EPS).backend == "torch"
    with pytest.raises(BackendUnavailableError, match="Dockerfile.jetson"):
        choose_backend("tensorrt", on_jetson=True, tensorrt_importable=False, ort_providers=ALL_EPS)


def test_latency_stats():
    s = latency_stats([1.0, 2.0, 3.0, 4.0, 10.0])
    assert s["mean"] == pytest.approx(4.0) and s["p50"] == pytest.approx(3.0)
    assert s["p90"] == pytest.approx(7.6) and s["p99"] == pytest.approx(9.76)
    assert (s["min"], s["max"]) == (1.0, 10.0)
    with pytest.raises(UsageError):
        latency_stats([])


def test_write_report_is_atomic_json(tiny_model, tmp_path):
    r = run_benchmark("host", model=tiny_model, runs=3, warmup=0)
    out = write_report(r, tmp_path / "bench.json")
    data = json.loads(out.read_text())
    assert data["profile"] == "host" and len(data["latencies_ms"]) == 3
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]
    with pytest.raises(OutputError, match=r"bench.json exists: pass --overwrite to replace it"):
        write_report(r, out)
    with pytest.raises(OutputError, match=r"is a folder: give a file path such as"):
        write_report(r, tmp_path)
    r2 = run_benchmark("host", model=tiny_model, runs=2, warmup=0, output=out, overwrite=True)
    assert json.loads(out.read_text())["latencies_ms"] == r2.latencies_ms and len(r2.latencies_ms) == 2
    assert [p.name for p in tmp_path.iterdir()] == ["bench.json"]


def test_output_is_checked_before_measuring(tiny_model, tmp_path, monkeypatch):
    import meter_edge.bench as bench_mod

    monkeypatch.setattr(bench_mod, "_run_child", lambda *a, **k: pytest.fail("measured before refusing --output"))
    (tmp_path / "old.json").write_text("{}")
    with pytest.raises(OutputError, match=r"old.json exists: pass --overwrite"):
        run_benchmark("host", model=tiny_model, runs=2, output=tmp_path / "old.json")
    with pytest.raises(OutputError, match=r"folder .*missing does not exist: create it or choose another --output"):
        run_benchmark("host", model=tiny_model, runs=2, output=tmp_path / "missing" / "b.json")
    assert (tmp_path / "old.json").read_text() == "{}" and len(list(tmp_path.iterdir())) == 1


def test_model_facts_of_an_onnx_file_come_from_the_tables():
    from meter_edge.bench import model_facts
    from meter_edge.cards import official_card

    card = official_card("xxs", "kitti").with_overrides(precision="fp16")
    f = model_facts(card, None, None, None, (192, 636), None)       # count=False: never imports torch
    assert (f["variant"], f["dataset"], f["precision"], f["checkpoint"]) == ("xxs", "kitti", "fp16", "kitti-xxs")
    assert f["params"] == 713_464 and f["macs_paper_g"] == 0.464 and f["macs_g"] is None
    assert f["macs_source"].startswith("paper table")
    off = model_facts(card, None, None, None, (128, 160), None)      # off the paper's size: no MAC figure
    assert off["params"] == 713_464 and off["macs_paper_g"] is None and off["macs_source"] is None


def test_model_facts_take_the_macs_an_export_wrote_into_the_card():
    from meter_edge.bench import model_facts
    from meter_edge.cards import official_card

    card = official_card("xxs", "kitti").with_overrides(macs=463_000_000, opset=13)
    f = model_facts(card, None, None, None, (192, 636), None)       # count=False: still no torch
    assert f["macs_g"] == 0.463 and f["macs_paper_g"] == 0.464
    assert f["macs_source"] == "model card (counted at export); paper convention: paper table"
    small = card.with_overrides(input_size=(128, 192), macs=200_000_000)
    f = model_facts(small, None, None, None, (128, 192), None)      # off the paper's size: the card's count alone
    assert f["macs_g"] == 0.2 and f["macs_paper_g"] is None and f["macs_source"] == "model card (counted at export)"
    f = model_facts(card, None, None, None, (128, 192), None)       # a card counted at another size is not used
    assert f["macs_g"] is None and f["macs_source"] is None


def test_model_facts_start_from_the_cards_summary_and_random_init_is_no_checkpoint(tmp_path):
    import dataclasses

    from meter_edge.bench import RANDOM_INIT, model_facts
    from meter_edge.cards import official_card

    card = official_card("xxs", "kitti")
    onnx_file = tmp_path / "m.onnx"
    onnx_file.write_bytes(b"12345")
    extra = ["bytes", "params", "macs_g", "macs_paper_g", "macs_source"]
    f = model_facts(card, onnx_file, None, None, (192, 636), None)
    assert list(f) == list(card.summary(onnx_file)) + extra                 # the keys infer and eval give, in order
    assert {k: f[k] for k in card.summary()} == card.summary(onnx_file) and f["bytes"] == 5
    random = dataclasses.replace(card, checkpoint=None, random_init_seed=0)  # as a --random-init export's card
    for c in (random, None):                                               # a random-init card, and no card
        r = model_facts(c, None, "xxs", "nyu", (192, 256), RANDOM_INIT, precision="fp16")
        assert r["checkpoint"] is None and (r["variant"], r["dataset"], r["input_size"], r["precision"]) == (
            "xxs", "nyu", [192, 256], "fp16")
        assert list(r) == list(card.summary()) + extra
    bare = model_facts(None, None, None, None, None, None)
    assert bare == dict.fromkeys(list(card.summary()) + extra)


def test_torch_backend_on_a_cardless_file_says_to_pass_the_variant(tiny_model, tmp_path):
    from conftest import cardless_copy

    bare = cardless_copy(tiny_model, tmp_path / "bare.onnx")
    with pytest.raises(UsageError, match=r"no model card to read it from: pass --variant \(and --dataset\) instead "
                                         r"of --model"):
        run_benchmark("host", model=bare, backend="torch", runs=1)


def test_exporter_fingerprint_follows_the_exporter_sources(tmp_path):
    import meter_edge.bench as bench_mod
    import meter_edge.runtime.models as models_mod

    src = Path(bench_mod.__file__).resolve().parent
    files = []
    for name in models_mod.EXPORTER_SOURCES:
        (tmp_path / name).write_bytes((src / name).read_bytes())
        files.append(tmp_path / name)
    fp = exporter_fingerprint()
    assert len(fp) == 12 and int(fp, 16) >= 0
    assert exporter_fingerprint(files) == fp                      # the package's own files by default
    assert exporter_fingerprint(files, version="0.0.0") != fp     # another meter-edge version
    data = bytearray((tmp_path / "graph_opt.py").read_bytes())
    data[-1:] = b" " if data[-1:] != b" " else b"\n"
    (tmp_path / "graph_opt.py").write_bytes(bytes(data))          # one byte of one graph rewrite
    changed = exporter_fingerprint(files)
    assert changed != fp and exporter_fingerprint(files) == changed
    (tmp_path / "model.py").unlink()
    assert exporter_fingerprint(files) not in (fp, changed)


def test_bench_variant_never_reuses_an_export_of_other_exporter_code(meter_home, monkeypatch):
    # A file under the old name (no fingerprint) or another fingerprint is not the export of this code.
    import meter_edge.bench as bench_mod
    import meter_edge.onnx_export as onnx_export

    exported = []

    def fake_export(variant, *, output, **kw):
        Path(output).write_bytes(b"new export")
        exported.append(Path(output))
        return type("Result", (), {"path": Path(output)})()

    monkeypatch.setattr(onnx_export, "export_onnx", fake_export)
    models = Path(str(meter_home)) / "models"
    models.mkdir()
    old = models / "meter_test_nyu_64x64_fp32_random.onnx"       # the name before the fingerprint
    old.write_bytes(b"old 272-node export")
    other = models / "meter_test_nyu_64x64_fp32_random_x000000000000.onnx"
    other.write_bytes(b"export of another exporter")
    path, label = bench_mod.export_for_bench("test", "nyu", weights="random", input_size=(64, 64))
    assert label == "random init" and exported == [path] and path.read_bytes() == b"new export"
    assert path.name == "meter_test_nyu_64x64_fp32_random_x%s.onnx" % exporter_fingerprint()
    assert old.read_bytes() == b"old 272-node export" and other.read_bytes() == b"export of another exporter"
    again, _ = bench_mod.export_for_bench("test", "nyu", weights="random", input_size=(64, 64))
    assert again == path and len(exported) == 1                   # the same exporter: reused
    import meter_edge.runtime.models as models_mod

    monkeypatch.setattr(models_mod, "exporter_fingerprint", lambda: "ffffffffffff")   # the exporter changed
    third, _ = bench_mod.export_for_bench("test", "nyu", weights="random", input_size=(64, 64))
    assert third != path and third.name.endswith("_xffffffffffff.onnx") and len(exported) == 2


@pytest.fixture
def fake_native_trt(monkeypatch):
    """TensorRT 'importable' and a measuring step that records its spec (no GPU here)."""
    import meter_edge.bench as bench_mod
    import meter_edge.runtime.tensorrt as trt_mod

    specs = []

    def child(spec, timeout_s):
        specs.append(spec)
        return {"latencies_ms": [2.0, 2.0], "peak_rss_mb": 300.0, "input_shape": [1, 3, 64, 64],
                "providers": ["TensorRT"], "engine": {"path": "e.engine", "cache_hit": False}, "versions": {}}

    monkeypatch.setattr(trt_mod, "tensorrt_available", lambda: True)
    monkeypatch.setattr(bench_mod, "_run_child", child)
    return specs


def test_the_budget_counts_nvmap_when_it_is_measured():
    from meter_edge.bench import budget_used_mb

    assert budget_used_mb(81.0, None) == 81.0            # a host: no NvMapMemUsed
    assert budget_used_mb(81.0, 300.0) == 381.0          # a Jetson: resident + GPU allocations
    assert budget_used_mb(81.0, -12.0) == 81.0           # another process freed GPU memory: not a credit


@pytest.mark.parametrize("nvmap,within", [(None, True), (1700.0, True), (1900.0, False)])
def test_the_reports_budget_decision_uses_the_measured_nvmap(tiny_model, monkeypatch, nvmap, within):
    import meter_edge.bench as bench_mod

    monkeypatch.setattr(bench_mod, "_run_child", lambda spec, timeout_s: {
        "latencies_ms": [2.0, 2.0], "peak_rss_mb": 300.0, "input_shape": [1, 3, 64, 64],
        "providers": ["CPUExecutionProvider"], "engine": None, "versions": {}, "nvmap_mb": nvmap})
    if within:
        r = run_benchmark("jetson-nano", model=tiny_model, runs=2, warmup=0)
        assert r.within_budget and r.budget_used_mb == 300.0 + (nvmap or 0.0) and r.nvmap_mb == nvmap
        return
    with pytest.raises(BudgetExceededError) as exc:
        run_benchmark("jetson-nano", model=tiny_model, runs=2, warmup=0)
    assert str(exc.value).startswith("memory 2200.0 MB (peak resident 300.0 MB + nvmap/GPU 1900.0 MB) went over the "
                                     "2100 MB budget of profile jetson-nano during the timed runs")
    assert exc.value.report.within_budget is False and exc.value.report.budget_used_mb == 2200.0


def test_the_measuring_process_stops_when_nvmap_takes_the_budget(tiny_model, monkeypatch):
    # The child's own check (after loading, every run) counts nvmap the same way; the values are faked
    # (no Jetson here): 100 MB before the session, 2100 MB more after it.
    import meter_edge.bench as bench_mod

    readings = iter([100.0, 2200.0, 2200.0])
    monkeypatch.setattr(bench_mod, "read_nvmap_mb", lambda: next(readings))
    spec = {"backend": "onnxruntime", "providers": ["CPUExecutionProvider"], "model": str(tiny_model),
            "threads": 1, "budget_mb": 2100, "runs": 2, "warmup": 0, "profile_name": "jetson-nano"}
    with pytest.raises(BudgetExceededError, match=r"^memory \d+\.\d MB \(peak resident \d+\.\d MB \+ nvmap/GPU "
                                                  r"2100\.0 MB\) went over the 2100 MB budget of profile jetson-nano "
                                                  r"during model loading"):
        bench_mod._measure(spec)
    readings = iter([None] * 5)  # a host: resident memory only, within budget
    assert bench_mod._measure(spec)["nvmap_mb"] is None


def test_tensorrt_reports_threads_as_not_applicable(tiny_model, fake_native_trt):
    r = run_benchmark("jetson-nano", model=tiny_model, backend="tensorrt", runs=2, warmup=0)
    assert r.backend == "tensorrt" and r.threads is None and r.to_dict()["threads"] is None
    assert fake_native_trt[-1]["threads"] is None and r.precision == "fp16"
    assert "--fp16" in r.trtexec and "--iterations=2" in r.trtexec   # this run is fp16
    assert "this machine's GPU, not its own" in r.note and r.fps == 500.0
    with pytest.raises(UsageError, match=r"--threads sets the CPU threads of onnxruntime or torch; TensorRT "
                                         r"\(--backend tensorrt\) runs on the GPU: leave out --threads"):
        run_benchmark("jetson-nano", model=tiny_model, backend="tensorrt", runs=2, threads=1)
    assert len(fake_native_trt) == 1


def test_a_host_run_under_a_budget_too_small_for_tensorrt_has_no_trtexec_line(tiny_model):
    # The trtexec line is advice for the board. Where the budget leaves under TensorRT's 16 MiB
    # minimum workspace (40 MB / 4), a finished CPU run keeps its report and simply has no line,
    # instead of failing on a TensorRT limit it never used.
    from meter_edge.bench import _BenchRun, _trtexec_line, choose_backend
    from meter_edge.targets import load_profile

    nano = load_profile("jetson-nano")
    choice = choose_backend("auto", on_jetson=False, tensorrt_importable=False, ort_providers=["CPUExecutionProvider"])
    run = _BenchRun(prof=nano, device=None, on_board=False, choice=choice, threads=2, precision="fp32",
                    asked_precision=None, runs=3, warmup=0, budget=40, workspace=None)
    assert choice.backend == "onnxruntime" and _trtexec_line(run, Path(tiny_model)) is None
    line = _trtexec_line(dataclasses.replace(run, budget=2100), Path(tiny_model))
    assert "--workspace=525" in line and "--onnx=%s" % tiny_model in line


def _stub_child(monkeypatch, **result):
    """A measuring step that returns ``result`` over a plain finished run (no process, no GPU)."""
    import meter_edge.bench as bench_mod

    base = {"latencies_ms": [2.0, 2.0], "peak_rss_mb": 300.0, "input_shape": [1, 3, 64, 64],
            "providers": ["CPUExecutionProvider"], "engine": None, "versions": {}}
    monkeypatch.setattr(bench_mod, "_run_child", lambda spec, timeout_s: dict(base, **result))


BUILT = ("; this run built the TensorRT engine, so the peak memory includes the build: the next run loads the "
         "cached engine")


@pytest.mark.parametrize("built", [True, False])
def test_a_run_that_built_the_engine_says_its_peak_includes_the_build(tiny_model, fake_native_trt, monkeypatch,
                                                                      built):
    _stub_child(monkeypatch, providers=["TensorRT"], engine={"path": "e.engine", "cache_hit": not built},
                engine_built=built)
    r = run_benchmark("jetson-nano", model=tiny_model, backend="tensorrt", runs=2, warmup=0)
    assert r.engine_built is built and r.to_dict()["engine_built"] is built
    assert r.note.endswith(BUILT) is built and r.note.count(BUILT) == int(built) and "\n" not in r.note


def test_an_unknown_jetson_is_an_emulation_whose_note_names_the_variable(tiny_model, monkeypatch):
    # In Docker without METER_EDGE_JETSON_MODEL only nv_tegra_release is left: the board is not guessed.
    import meter_edge.bench as bench_mod

    _stub_child(monkeypatch)
    monkeypatch.setattr(bench_mod, "_ort_providers", lambda: ["CPUExecutionProvider"])
    monkeypatch.setattr(bench_mod, "detect_jetson", lambda: "NVIDIA Jetson (L4T R32 (release))")
    r = run_benchmark("jetson-nano", model=tiny_model, runs=2, warmup=0)
    assert r.emulated and r.tag == "EMULATED: host figures, not device fps"
    assert r.device == "NVIDIA Jetson (L4T R32 (release))"
    assert r.note.endswith("; this Jetson's board is unknown (/proc/device-tree/model is hidden, as in Docker): set "
                           "METER_EDGE_JETSON_MODEL to the board's model (docs/jetson.md)")
    assert "\n" not in r.note
    monkeypatch.setattr(bench_mod, "detect_jetson", lambda: "NVIDIA Jetson TX1")       # known, another board
    other = run_benchmark("jetson-nano", model=tiny_model, runs=2, warmup=0)
    assert other.emulated and "unknown" not in other.note and "METER_EDGE_JETSON_MODEL" not in other.note
    assert "unknown" not in run_benchmark("host", model=tiny_model, runs=2, warmup=0).note   # not a Jetson profile


def test_the_board_variable_on_an_x86_host_is_ignored_and_the_note_says_so(tiny_model, monkeypatch):
    from meter_edge import targets

    _stub_child(monkeypatch)
    monkeypatch.setattr(targets.platform, "machine", lambda: "x86_64")
    monkeypatch.setenv("METER_EDGE_JETSON_MODEL", "NVIDIA Jetson Nano Developer Kit")
    monkeypatch.setattr(targets.os.path, "exists", lambda p, real=targets.os.path.exists:
                        False if p == "/etc/nv_tegra_release" else real(p))
    ignored = ("; METER_EDGE_JETSON_MODEL is ignored: this is not an aarch64 machine (x86_64), so not a Jetson")
    for profile in ("jetson-nano", "host"):
        r = run_benchmark(profile, model=tiny_model, runs=2, warmup=0)
        assert r.device.startswith("host ") and "Jetson" not in r.device
        assert "measured on the device" not in r.note and r.note.count(ignored) == 1, r.note
        assert r.note.startswith("host figures, not device fps") and "\n" not in r.note
    monkeypatch.delenv("METER_EDGE_JETSON_MODEL")
    assert "ignored" not in run_benchmark("jetson-nano", model=tiny_model, runs=2, warmup=0).note


def test_auto_takes_the_trt_ep_where_tensorrt_imports_without_pycuda(monkeypatch):
    # JetPack 5/6: python3-libnvinfer without pycuda. Native TensorRT cannot run, so auto does not pick it.
    import importlib.util

    import meter_edge.bench as bench_mod

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: object() if name == "tensorrt" else
                        None if name == "pycuda" else real(name, *a))
    monkeypatch.setattr(bench_mod, "_ort_providers", lambda: ALL_EPS)
    auto = bench_mod._backend_here("auto", "NVIDIA Jetson Orin Nano Developer Kit")
    assert (auto.backend, auto.providers) == ("onnxruntime", tuple(ALL_EPS))
    assert auto.reason == "Jetson detected: onnxruntime's TensorRT execution provider"
    with pytest.raises(BackendUnavailableError, match=r"^--backend tensorrt needs TensorRT's Python bindings \(module "
                                                      r"tensorrt\) and pycuda, which are not both installed here: on "
                                                      r"JetPack 5/6 install python3-libnvinfer and `pip install "
                                                      r"pycuda`"):
        bench_mod._backend_here("tensorrt", "NVIDIA Jetson Orin Nano Developer Kit")


def test_a_failed_measurement_shows_what_the_libraries_logged(monkeypatch, capsys):
    # The measuring process's stderr (onnxruntime's warning, TensorRT's build log) is what its
    # messages point to ("see ... above"): a failed run passes it on before the one-line error.
    import subprocess

    import meter_edge.bench as bench_mod

    warning = ("2024-01-01 00:00:00.0 [W:onnxruntime:Default, onnxruntime_pybind_state.cc:541] Failed to create "
               "TensorrtExecutionProvider. Please reference https://onnxruntime.ai/docs/execution-providers/"
               "TensorRT-ExecutionProvider.html#requirements to ensure all dependencies are met.\n")

    def child(argv, input, **kw):
        spec = json.loads(input.decode())
        with open(spec["result_path"], "w") as f:
            json.dump({"error": "BackendUnavailableError", "message": "onnxruntime could not create its "
                                                                     "TensorrtExecutionProvider"}, f)
        return subprocess.CompletedProcess(argv, 0, b"", warning.encode())

    monkeypatch.setattr(bench_mod.subprocess, "run", child)
    with pytest.raises(BackendUnavailableError, match=r"^onnxruntime could not create its TensorrtExecutionProvider$"):
        bench_mod._run_child({"backend": "onnxruntime"}, None)
    assert capsys.readouterr().err == warning


def test_the_measuring_process_runs_this_meter_edge_not_one_in_the_cwd(tiny_model, tmp_path, monkeypatch):
    # `python -m` would put the current folder first on sys.path: a copy there must not be measured
    (tmp_path / "meter_edge").mkdir()
    (tmp_path / "meter_edge" / "__init__.py").write_text("raise SystemExit('a shadow copy ran')\n")
    monkeypatch.chdir(tmp_path)
    r = run_benchmark("host", model=tiny_model, runs=1, warmup=0, threads=1)
    assert r.runs == 1 and r.latency_ms["mean"] > 0


def test_the_trtexec_line_pastes_into_a_shell_with_spaces_in_the_path(tiny_model, tmp_path):
    import shlex
    import shutil

    from meter_edge.onnx_export import sidecar_path

    spaced = tmp_path / "my models" / "tiny model.onnx"
    spaced.parent.mkdir()
    shutil.copy(str(tiny_model), str(spaced))
    shutil.copy(str(sidecar_path(tiny_model)), str(sidecar_path(spaced)))
    r = run_benchmark("jetson-nano", model=spaced, runs=1, warmup=0)
    words = shlex.split(r.trtexec)
    assert words[0].endswith("trtexec") and "--onnx=%s" % spaced in words      # one argument, as written
