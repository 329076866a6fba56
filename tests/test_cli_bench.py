"""`meter-edge bench` and `meter-edge profiles` through CliRunner and, as a user types them, a subprocess."""
import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from meter_edge.cli import app

REPO = Path(__file__).resolve().parents[1]
NANO_TOML = (REPO / "profiles" / "jetson-nano.toml").read_text()
runner = CliRunner()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """The "test" variant exported at 64x64 with random weights (speed does not depend on them)."""
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("cli_bench_model") / "tiny.onnx"
    return export_onnx("test", dataset="nyu", random_init=True, input_size=(64, 64), output=out, gate=False).path


def _err(result) -> str:
    return getattr(result, "stderr", "") or result.output


def test_bench_subprocess_as_a_user_runs_it(tiny_model):
    out = subprocess.run([sys.executable, "-m", "meter_edge", "bench", "--profile", "jetson-nano", "--model",
                          str(tiny_model), "--runs", "5", "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["profile"] == "jetson-nano" and d["backend"] == "onnxruntime" and d["emulated"] is True
    assert d["runs"] == 5 and d["memory_budget_mb"] == 2100 and d["within_budget"] is True
    assert set(d["latency_ms"]) >= {"mean", "p50", "p90", "p99"}
    assert d["fps"] == pytest.approx(1000.0 / d["latency_ms"]["mean"], rel=1e-3)
    assert d["threads"] >= 1 and d["peak_rss_mb"] > 0 and d["paper_fps"] is None


def test_bench_human_output_and_report_file(tiny_model, tmp_path):
    report = tmp_path / "bench.json"
    res = runner.invoke(app, ["bench", "--profile", "jetson-tx1", "--model", str(tiny_model), "--runs", "3",
                              "--warmup", "1", "--output", str(report)])
    assert res.exit_code == 0, res.output
    assert "[EMULATED: host figures, not device fps]" in res.output
    assert "latency (ms)     mean" in res.output and "of 2100 MB budget: within budget" in res.output
    assert "trtexec" in res.output and "--fp16" in res.output   # what TensorRT would run on the TX1 (fp16 default)
    assert res.output.count(", weights random init") == 1    # its card names no checkpoint: untrained weights
    saved = json.loads(report.read_text())
    assert saved["profile"] == "jetson-tx1" and len(saved["latencies_ms"]) == 3


def test_bench_on_the_host_profile_is_labelled_host_not_emulated(tiny_model):
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tiny_model), "--runs", "2"])
    assert res.exit_code == 0, res.output
    first = res.output.splitlines()[0]
    assert first.endswith("on profile host  [HOST: host figures, not device fps]") and "EMULATED" not in res.output


def test_bench_profile_path(tiny_model, tmp_path):
    f = tmp_path / "two-core.toml"
    f.write_text(NANO_TOML.replace('name = "jetson-nano"', 'name = "two-core"').replace("cores = 4 ", "cores = 1 "))
    res = runner.invoke(app, ["bench", "--profile", str(f), "--model", str(tiny_model), "--runs", "2", "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["profile"] == "two-core" and d["threads"] == 1


@pytest.mark.parametrize("args,message", [
    (["--runs", "0"], "error: --runs must be at least 1, got 0"),
    (["--memory-budget-mb", "10"], "error: peak memory"),
    (["--profile", "jetson-xavier"], "error: unknown profile 'jetson-xavier'"),
    (["--backend", "tensorrt"], "error: --backend tensorrt needs TensorRT's Python bindings"),
    (["--precision", "fp16"], "error: --precision fp16 needs TensorRT"),
])
def test_bench_bad_input_is_one_line(tiny_model, args, message):
    if "tensorrt" in args and __import__("importlib").util.find_spec("tensorrt") is not None:
        pytest.skip("TensorRT is installed here")
    base = ["bench", "--profile", "jetson-nano", "--model", str(tiny_model), "--runs", "2"]
    res = runner.invoke(app, base + args)
    assert res.exit_code == 2
    err = _err(res)
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bench_bad_profile_file_and_missing_model(tmp_path, tiny_model):
    f = tmp_path / "neg.toml"
    f.write_text(NANO_TOML.replace("cores = 4 ", "cores = -2 "))
    res = runner.invoke(app, ["bench", "--profile", str(f), "--model", str(tiny_model)])
    assert res.exit_code == 2 and "neg.toml: cpu.cores = -2 must be a positive integer" in _err(res)
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tmp_path / "x.onnx")])
    assert res.exit_code == 2 and "x.onnx does not exist" in _err(res)
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tiny_model),
                              "--output", str(tmp_path / "no" / "r.json")])
    assert res.exit_code == 2 and "does not exist: create it" in _err(res)
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tiny_model),
                              "--output", str(tmp_path / "r.txt")])
    assert res.exit_code == 2 and _err(res).strip() == (
        "error: --output %s must end in .json: e.g. --output r.json" % (tmp_path / "r.txt"))
    assert not (tmp_path / "r.txt").exists()


def _graph(path, in_shape, out_shape):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, in_shape)
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)
    node = helper.make_node("Identity", ["x"], ["y"])
    m = helper.make_model(helper.make_graph([node], "g", [x], [y]), opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 7
    onnx.save(m, str(path))
    return path


def test_bench_refuses_what_is_no_depth_model_as_infer_does(tmp_path):
    # a vector model, an image-to-image one, a card-less graph of dynamic size, a folder: each one
    # line before anything is measured (they used to be timed at a meaningless shape)
    cases = [
        (_graph(tmp_path / "vec.onnx", [1, 10], [1, 10]), "vec.onnx takes input of shape [1, 10], not an image "
                                                          "[N, 3, H, W]: it is not a METER depth model"),
        (_graph(tmp_path / "ident.onnx", [1, 3, 8, 8], [1, 3, 8, 8]),
         "ident.onnx answers with shape [1, 3, 8, 8], not a depth map [N, 1, h, w]: it is not a METER depth model"),
        (_graph(tmp_path / "dyn.onnx", [1, 3, "H", "W"], [1, 3, "H", "W"]), "not a depth map"),
    ]
    for path, message in cases:
        res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(path), "--runs", "2"])
        err = _err(res)
        assert res.exit_code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    dyn = tmp_path / "dyn1.onnx"
    _graph(dyn, [1, 3, "H", "W"], [1, 1, "H", "W"])
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(dyn), "--runs", "2"])
    assert res.exit_code == 2 and _err(res).strip() == (
        "error: %s has no meter-edge model card and a dynamic input size [1, 3, 'H', 'W']: bench times one fixed "
        "size; re-export it with `meter-edge export` (its card gives the size)" % dyn)
    (tmp_path / "adir").mkdir()
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tmp_path / "adir")])
    assert res.exit_code == 2 and "adir is a folder, not a model file" in _err(res)


def test_bench_budget_failure_in_subprocess(tiny_model, tmp_path):
    f = tmp_path / "ten-mb.toml"
    f.write_text(NANO_TOML.replace("budget_mb = 2100", "budget_mb = 10"))
    out = subprocess.run([sys.executable, "-m", "meter_edge", "bench", "--profile", str(f), "--model",
                          str(tiny_model), "--runs", "2"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.startswith("error: peak memory") and "over the 10 MB budget" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_profiles_list_and_show():
    res = runner.invoke(app, ["profiles", "list", "--json"])
    assert res.exit_code == 0
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["jetson-nano"]["memory_budget_mb"] == 2100 and rows["jetson-tx1"]["max_opset"] == 13
    res = runner.invoke(app, ["profiles", "show", "jetson-nano", "--json"])
    d = json.loads(res.stdout)
    assert d["gpu"]["compute_capability"] == "5.3" and d["paper_fps"]["nyu"]["xxs"] == 23.2
    res = runner.invoke(app, ["profiles", "show", "jetson-tx1"])
    assert res.exit_code == 0 and "256 CUDA cores" in res.output and "paper fps nyu" in res.output
    # The paper's 10 W is the board's power as it lists it, not the setting of its fps; the profile is MAXN.
    assert "  paper power      the paper lists the board at 10 W (it does not say which power mode its fps were " \
           "measured in)\n" in res.output
    assert "  power            MAXN: sudo nvpmodel -m 0" in res.output and "(at 10 W)" not in res.output
    res = runner.invoke(app, ["profiles", "show", "jetson-nano", "--json"])
    assert json.loads(res.stdout)["power"]["paper_power"] == "5 W"
    res = runner.invoke(app, ["profiles", "show", "jetson-nano-2gb"])
    assert res.exit_code == 0 and "paper power" not in res.output
    res = runner.invoke(app, ["profiles", "list"])
    assert "jetson-nano-2gb" in res.output


def test_profiles_show_errors(tmp_path):
    res = runner.invoke(app, ["profiles", "show", "nano"])
    assert res.exit_code == 2 and "unknown profile 'nano'" in _err(res)
    f = tmp_path / "extra.toml"
    f.write_text("foo = 1\n" + NANO_TOML)
    res = runner.invoke(app, ["profiles", "show", str(f)])
    assert res.exit_code == 2 and "extra.toml: unknown key 'foo' = 1" in _err(res)


# --- output paths, precision, contradictions, a torch-free ONNX path ----------------------------------

def _one_error_line(res, *words):
    err = _err(res)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("error: "), err
    for w in words:
        assert w in err, err
    return err


@pytest.fixture(scope="module")
def tiny_fp16_model(tmp_path_factory):
    """The "test" variant exported in fp16 (its card says precision fp16)."""
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("cli_bench_fp16") / "tiny16.onnx"
    return export_onnx("test", dataset="nyu", random_init=True, input_size=(64, 64), fp16=True, output=out,
                       gate=False).path


def test_bench_refuses_an_output_folder_or_existing_file_before_measuring(tiny_model, tmp_path, monkeypatch):
    from meter_edge import bench as bench_mod

    measured = []
    real_child = bench_mod._run_child
    monkeypatch.setattr(bench_mod, "_run_child", lambda *a, **k: measured.append(1) or real_child(*a, **k))
    base = ["bench", "--profile", "host", "--model", str(tiny_model), "--runs", "2", "--warmup", "0"]
    folder = tmp_path / "reports"
    folder.mkdir()
    res = runner.invoke(app, base + ["--output", str(folder)])
    assert res.exit_code == 2
    _one_error_line(res, "%s is a folder: give a file path such as %s" % (folder, folder / "bench.json"))
    assert list(folder.iterdir()) == [] and measured == []
    old = tmp_path / "b.json"
    old.write_text("keep me\n")
    res = runner.invoke(app, base + ["--output", str(old)])
    assert res.exit_code == 2
    _one_error_line(res, "b.json exists: pass --overwrite to replace it")
    assert old.read_text() == "keep me\n" and measured == []
    res = runner.invoke(app, base + ["--overwrite"])
    assert res.exit_code == 2
    _one_error_line(res, "--overwrite replaces the --output report, but no --output is given")
    long = tmp_path / ("b" * 260 + ".json")     # a name over the filesystem's 255 bytes: ENAMETOOLONG at the stat
    res = runner.invoke(app, base + ["--output", str(long)])
    assert res.exit_code == 2
    _one_error_line(res, "cannot write %s (File name too long): choose another --output" % long)
    assert measured == []
    assert measured == []
    res = runner.invoke(app, base + ["--output", str(old), "--overwrite", "--json"])
    assert res.exit_code == 0, res.output
    saved = json.loads(old.read_text())
    assert saved["runs"] == 2 and len(saved["latencies_ms"]) == 2 and measured == [1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.json", "reports"]   # no temp file left


@pytest.mark.parametrize("flag,value", [("--dataset", "kitti"), ("--weights", "nyu-xxs"),
                                        ("--input-size", "128x160")])
def test_bench_model_refuses_variant_only_options(tiny_model, flag, value):
    res = runner.invoke(app, ["bench", "--profile", "host", "--model", str(tiny_model), "--runs", "2", flag, value])
    assert res.exit_code == 2
    _one_error_line(res, "%s applies to --variant (or --backend torch)" % flag, "leave out %s" % flag)


def test_bench_weights_label_the_run_with_their_own_dataset(meter_home):
    # No --dataset: kitti-xxs is benched as KITTI (its card), labelled so, and a contradicting
    # --dataset gets advice that can be followed.
    from conftest import KITTI_XXS

    (Path(str(meter_home)) / "weights").mkdir()
    (Path(str(meter_home)) / "weights" / KITTI_XXS.name).symlink_to(KITTI_XXS)
    base = ["bench", "--profile", "host", "--variant", "xxs", "--weights", "kitti-xxs", "--runs", "1", "--warmup", "0"]
    res = runner.invoke(app, base + ["--backend", "torch", "--input-size", "64x64"])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("METER-xxs (kitti) on profile host")
    assert "input            1x3x64x64, warm-up 0, runs 1" in res.output and "weights kitti-xxs" in res.output
    res = runner.invoke(app, base + ["--dataset", "nyu"])
    assert res.exit_code == 2
    _one_error_line(res, "kitti-xxs is the official kitti-xxs checkpoint (dataset kitti): pass --dataset kitti, "
                         "or leave --dataset out")


def test_bench_reports_the_precision_of_the_model_card(tiny_fp16_model, tiny_model):
    base = ["bench", "--profile", "host", "--runs", "2", "--warmup", "0"]
    res = runner.invoke(app, base + ["--model", str(tiny_fp16_model), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["precision"] == "fp16" and d["model"]["precision"] == "fp16"    # onnxruntime runs it as stored
    res = runner.invoke(app, base + ["--model", str(tiny_fp16_model)])
    assert res.exit_code == 0 and "precision fp16  threads" in res.output
    res = runner.invoke(app, base + ["--model", str(tiny_fp16_model), "--backend", "torch"])
    assert res.exit_code == 0, res.output
    assert "METER-test (nyu)" in res.output and "precision fp32 (model card: fp16)" in res.output
    res = runner.invoke(app, base + ["--model", str(tiny_fp16_model), "--precision", "fp32"])
    assert res.exit_code == 2
    _one_error_line(res, "--precision fp32, but the model is fp16", "leave out --precision")
    res = runner.invoke(app, base + ["--model", str(tiny_model), "--json"])
    d = json.loads(res.stdout)
    assert d["precision"] == "fp32" and d["model"]["precision"] == "fp32"


def test_bench_of_an_onnx_file_imports_no_torch(tiny_model):
    code = ("import json, sys\n"
            "from typer.testing import CliRunner\n"
            "from meter_edge.cli import app\n"
            "r = CliRunner().invoke(app, ['bench', '--profile', 'jetson-nano', '--model', %r, '--runs', '2',\n"
            "                             '--warmup', '0', '--json'])\n"
            "assert r.exit_code == 0, r.output\n"
            "d = json.loads(r.stdout)\n"
            "print(json.dumps({'torch': sorted(k for k in sys.modules if k.split('.')[0] == 'torch')[:3],\n"
            "                  'model': d['model'], 'torch_in_process': d['torch_in_process']}))\n" % str(tiny_model))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO), timeout=120)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout.strip().splitlines()[-1])
    assert d["torch"] == [] and d["torch_in_process"] is False
    # the test variant at 64x64: in no table, so its parameters are not guessed; its MACs are
    # the count the export wrote into the card (read without torch)
    assert d["model"]["variant"] == "test" and d["model"]["params"] is None
    assert d["model"]["macs_g"] == pytest.approx(2_172_736 / 1e9) and d["model"]["macs_source"].startswith("model card")


def test_bench_does_not_compare_host_fps_with_the_papers(tmp_path, monkeypatch):
    # A paper-size XXS card: the paper's Nano figure is shown, but the ratio is null on a host.
    import dataclasses

    from meter_edge import bench as bench_mod
    from meter_edge.cli.bench import _print_human
    from tiny_onnx import carded_onnx

    m = carded_onnx(tmp_path / "xxs.onnx", size=(192, 256))
    base = ["bench", "--profile", "jetson-nano", "--model", str(m), "--runs", "2", "--warmup", "0"]
    res = runner.invoke(app, base + ["--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["paper_fps"] == 23.2 and d["emulated"] is True and d["fps_vs_paper"] is None
    res = runner.invoke(app, base)
    assert res.exit_code == 0, res.output
    assert ("paper on jetson-nano: 23.2 fps (PyTorch, board GPU; the paper lists the board at 5 W); not compared: "
            "host figures") in res.output
    assert d["paper_power"] == "5 W" and "paper_power_mode" not in d
    r = bench_mod.run_benchmark("jetson-nano", model=m, runs=2, warmup=0)
    board = dataclasses.replace(r, emulated=False, fps=46.4)   # the same report, measured on the board
    import typer

    lines = []
    monkeypatch.setattr(typer, "echo", lambda text="", **k: lines.append(text))
    _print_human(board, None)
    assert any("paper on jetson-nano: 23.2 fps (PyTorch, board GPU; the paper lists the board at 5 W), this run 2.00x"
               in line for line in lines)
    assert lines[0] == "METER-xxs (nyu) on profile jetson-nano"   # on the board: no [EMULATED] label
    lines.clear()
    _print_human(dataclasses.replace(board, nvmap_mb=250.0), None)
    assert any(line.startswith("  peak memory      %.1f MB + 250.0 MB nvmap/GPU = %.1f MB of 2100 MB budget: "
                               % (r.peak_rss_mb, r.peak_rss_mb + 250.0)) for line in lines), lines


def test_bench_tensorrt_shows_threads_as_not_applicable(tiny_model, monkeypatch):
    from meter_edge import bench as bench_mod
    import meter_edge.runtime.tensorrt as trt_mod

    monkeypatch.setattr(trt_mod, "tensorrt_available", lambda: True)
    monkeypatch.setattr(bench_mod, "_run_child", lambda spec, timeout_s: {
        "latencies_ms": [2.0, 2.0], "peak_rss_mb": 300.0, "input_shape": [1, 3, 64, 64], "providers": ["TensorRT"],
        "engine": {"path": "e.engine", "cache_hit": True}, "versions": {}})
    base = ["bench", "--profile", "jetson-nano", "--model", str(tiny_model), "--backend", "tensorrt", "--runs", "2"]
    res = runner.invoke(app, base)
    assert res.exit_code == 0, res.output
    assert "precision fp16 (model card: fp32)  threads -\n" in res.output and "--fp16" in res.output
    res = runner.invoke(app, base + ["--json"])
    assert json.loads(res.stdout)["threads"] is None
    res = runner.invoke(app, base + ["--threads", "2"])
    assert res.exit_code == 2
    _one_error_line(res, "--threads sets the CPU threads of onnxruntime or torch", "leave out --threads")


def test_a_cache_that_cannot_be_made_is_one_line(tmp_path, monkeypatch):
    # METER_EDGE_HOME names a file (or a read-only folder): the export cache cannot be created
    home = tmp_path / "home"
    home.write_text("not a folder")
    monkeypatch.setenv("METER_EDGE_HOME", str(home))
    r = runner.invoke(app, ["bench", "--profile", "host", "--runs", "1"])
    assert r.exit_code == 2, r.output
    assert r.stderr.strip().splitlines()[-1] == ("error: cannot create the cache folder %s (Not a directory): set "
                                                 "METER_EDGE_HOME to a writable folder" % (home / "models"))
