"""`meter-edge export` and `meter-edge check` through CliRunner and a real subprocess."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from typer.testing import CliRunner

from meter_edge.cli import app
from conftest import cardless_copy

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
NYU_XXS = SHARED / "weights" / "build_model_best_nyu_xxs"
NYU_IMAGE = SHARED / "data" / "images" / "nyu_test" / "1_image.png"

runner = CliRunner()
SMALL = ["--variant", "xxs", "--random-init", "--input-size", "64x64"]


def _cli(*args):
    return runner.invoke(app, [str(a) for a in args])


def _stderr(res):
    return res.stderr if hasattr(res, "stderr") else res.output


def test_export_prints_card_and_gate_table(tmp_path):
    out = tmp_path / "m.onnx"
    res = _cli("export", *SMALL, "-o", out, "--image", NYU_IMAGE)
    assert res.exit_code == 0, res.output
    assert "METER-xxs (nyu) 64x64 fp32, opset 13 -> %s" % out in res.output
    assert "atol=0.01 rtol=0.0001" in res.output and "1_image.png" in res.output and "gate PASSED" in res.output
    assert out.is_file() and out.with_suffix(".json").is_file()


def test_export_json_is_machine_readable(tmp_path):
    out = tmp_path / "m.onnx"
    res = _cli("export", *SMALL, "-o", out, "--json", "--fp16", "--profile", "jetson-nano")
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["path"] == str(out) and d["card"]["precision"] == "fp16" and d["card"]["opset"] == 13
    assert d["gate"]["passed"] is True and d["gate"]["atol"] == 3.0 and d["gate"]["rtol"] == 0.01
    assert d["gate"]["outputs"][0]["shape"] == [1, 1, 16, 16]
    assert d["card"]["checkpoint"] is None


@pytest.mark.parametrize("args, message", [
    (["--variant", "xxxl", "--random-init"], "error: unknown variant 'xxxl': choose one of xxs, xs, s"),
    (["--variant", "test", "--random-init"], "error: unknown variant 'test'"),
    (SMALL + ["--profile", "jetson-moon"], "jetson-moon"),
    (["--variant", "xxs", "--random-init", "--input-size", "100x100"], "error: input size 100x100 does not fit"),
    (SMALL + ["--opset", "9"], "error: opset 9 is below 11, the lowest this graph needs"),
    (SMALL + ["--fp16", "--profile", "host"], "error: target host cannot run fp16"),
    (SMALL + ["--opset", "14", "--profile", "jetson-tx1"], "error: target jetson-tx1 parses ONNX opsets up to 13"),
    (SMALL + ["--weights", str(NYU_XXS)], "error: --random-init and --weights contradict each other"),
    (SMALL + ["--fp16-keep-fp32", "none"], "error: --fp16-keep-fp32 only applies with --fp16"),
    (SMALL + ["--fp16-keep-fp32", "softmax,layernorm"], "error: --fp16-keep-fp32 only applies with --fp16"),
    (["--variant", "xxs"], "error: official checkpoint nyu-xxs is not cached: run `meter-edge weights fetch nyu-xxs`"),
])
def test_bad_export_arguments_are_one_line_errors(tmp_path, args, message):
    res = _cli("export", *args, "-o", tmp_path / "m.onnx")
    assert res.exit_code == 2, res.output
    err = _stderr(res).strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in res.output
    assert list(tmp_path.iterdir()) == []


def test_bad_output_paths_are_one_line_errors(tmp_path):
    res = _cli("export", *SMALL, "-o", tmp_path / "nope" / "m.onnx")
    assert res.exit_code == 2 and "does not exist: create it or choose another --output" in _stderr(res)
    res = _cli("export", *SMALL, "-o", "/sys/m.onnx")
    assert res.exit_code == 2 and "error: folder /sys is not writable" in _stderr(res)
    res = _cli("export", *SMALL, "-o", "/proc/m.onnx")   # ENOENT there, for a folder that exists
    assert res.exit_code == 2 and _stderr(res) == ("error: folder /proc is not writable (it takes no new files): "
                                                   "choose another --output\n")
    existing = tmp_path / "m.onnx"
    existing.write_text("keep")
    res = _cli("export", *SMALL, "-o", existing)
    assert res.exit_code == 2 and "exists: pass --overwrite" in _stderr(res) and existing.read_text() == "keep"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]
    res = _cli("export", *SMALL, "-o", existing / "m.onnx")  # a file where the folder should be
    assert res.exit_code == 2 and _stderr(res) == "error: %s is a file, not a folder: choose another --output\n" % existing
    res = _cli("export", *SMALL, "-o", tmp_path, "--overwrite")
    assert res.exit_code == 2 and "error: %s is a folder: give a file path such as %s/model.onnx" % (
        tmp_path, tmp_path) in _stderr(res)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_the_default_output_folder_is_refused_like_an_explicit_one(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "export").write_text("")            # `touch export`, then export without -o
    res = _cli("export", *SMALL)
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert _stderr(res) == ("error: export is a file, not a folder: exports go to export/ without --output; move it "
                            "away or pass --output FILE.onnx\n")
    sidecar = tmp_path / "x.json"                   # the card's path is a folder: x.onnx is not written either
    (tmp_path / "export").unlink()
    sidecar.mkdir()
    res = _cli("export", *SMALL, "-o", "x.onnx", "--overwrite")
    assert res.exit_code == 2 and _stderr(res) == ("error: x.json (the model card written beside x.onnx) is a "
                                                   "folder: move it away or choose another --output\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.json"]
    sidecar.rmdir()
    res = _cli("export", *SMALL, "--atol", "0", "--rtol", "0")   # a failed gate leaves no empty export/
    assert res.exit_code == 1 and list(tmp_path.iterdir()) == []


def test_an_output_name_without_the_onnx_suffix_is_refused(tmp_path):
    # m.txt would be an ONNX file under another name, its card m.txt.json: refused before any work
    for name in ("m.txt", "m.json", "m"):
        res = _cli("export", *SMALL, "-o", tmp_path / name)
        assert res.exit_code == 2 and _stderr(res) == ("error: --output %s must end in .onnx: e.g. --output "
                                                       "%s.onnx\n" % (tmp_path / name, name.split(".")[0]))
    assert list(tmp_path.iterdir()) == []
    res = _cli("export", *SMALL, "-o", tmp_path / "M.ONNX")                   # the suffix in any case
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["M.ONNX", "M.json"]


def test_a_gate_image_that_does_not_decode_is_refused_before_the_export(tmp_path):
    junk = tmp_path / "junk.png"
    junk.write_text("not a png")
    res = _cli("export", *SMALL, "-o", tmp_path / "m.onnx", "--image", junk)
    assert res.exit_code != 0 and _stderr(res).startswith("error: ") and _stderr(res).count("\n") == 1
    assert str(junk) in _stderr(res) and "Traceback" not in res.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.png"]


def test_exported_files_are_readable_by_others(tmp_path):
    # Written through a temporary file (mkstemp: 0600), then given a plain file's permissions, so
    # that another user (a Docker container with another uid) can read the model.
    umask = os.umask(0)
    os.umask(umask)
    res = _cli("export", *SMALL, "-o", tmp_path / "m.onnx")
    assert res.exit_code == 0, res.output
    assert oct((tmp_path / "m.onnx").stat().st_mode & 0o777) == oct(0o666 & ~umask)
    assert oct((tmp_path / "m.json").stat().st_mode & 0o777) == oct(0o666 & ~umask)


def test_failed_gate_exits_1_prints_the_table_and_writes_nothing(tmp_path):
    res = _cli("export", *SMALL, "-o", tmp_path / "m.onnx", "--atol", "0", "--rtol", "0")
    assert res.exit_code == 1
    assert "gate FAILED" in res.stdout and "FAIL" in res.stdout
    assert "error: equivalence gate failed" in _stderr(res) and "nothing written" in _stderr(res)
    assert list(tmp_path.iterdir()) == []


def _subprocess(*args, env_extra=None, code=None):
    env = dict(os.environ)
    env.update(env_extra or {})
    cmd = [sys.executable, "-c", code, *map(str, args)] if code else [sys.executable, "-m", "meter_edge", *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)


@pytest.fixture(scope="module")
def exported_xxs(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_xxs")
    out = d / "xxs.onnx"
    res = _subprocess("export", "--variant", "xxs", "--weights", NYU_XXS, "--input-size", "128x128", "-o", out)
    assert res.returncode == 0, res.stderr
    assert "gate PASSED" in res.stdout
    return out


def test_check_passes_saves_io_and_loads_it_back(exported_xxs, tmp_path):
    io = tmp_path / "host.npz"
    res = _subprocess("check", exported_xxs, "--weights", NYU_XXS, "--image", NYU_IMAGE, "--save-io", io)
    assert res.returncode == 0, res.stderr
    assert "METER-xxs (nyu) 128x128 fp32, opset 13, weights nyu-xxs" in res.stdout and "gate PASSED" in res.stdout
    assert io.is_file()
    res = runner.invoke(app, ["check", str(exported_xxs), "--load-io", str(io), "--weights", str(NYU_XXS), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["passed"] and len(d["reports"]) == 2
    assert d["reports"][0]["label"].startswith("stored (CPUExecutionProvider) vs onnxruntime here")
    assert [o["case"] for o in d["reports"][0]["outputs"]] == ["random seed=0", "random seed=1", "1_image.png"]


def test_check_fails_on_a_perturbed_graph_and_on_tampered_io(exported_xxs, tmp_path):
    m = onnx.load(str(exported_xxs))
    conv = next(n for n in m.graph.node if n.op_type == "Conv")
    init = next(t for t in m.graph.initializer if t.name == conv.input[1])
    w = onnx.numpy_helper.to_array(init).copy()
    w *= 1.05                                                  # a whole first conv 5 % off
    init.CopyFrom(onnx.numpy_helper.from_array(w, init.name))
    bad = tmp_path / "bad.onnx"
    onnx.save(m, str(bad))
    res = _subprocess("check", bad, "--weights", NYU_XXS)
    assert res.returncode == 1
    assert "gate FAILED" in res.stdout and "error: check failed" in res.stderr
    io = tmp_path / "io.npz"
    assert _cli("check", exported_xxs, "--weights", NYU_XXS, "--save-io", io).exit_code == 0
    with np.load(str(io)) as z:
        arrays = dict(z)
    arrays["output_000"] = arrays["output_000"] + 1.0       # a "device" that is 1 cm off everywhere
    np.savez(str(io), **arrays)
    res = _cli("check", exported_xxs, "--load-io", io, "--weights", NYU_XXS)
    assert res.exit_code == 1 and "stored (CPUExecutionProvider) vs onnxruntime here" in res.stdout
    arrays["output_001"][0, 0, :2, :] = np.nan                 # a device whose output has NaNs
    np.savez(str(io), **arrays)
    res = _cli("check", exported_xxs, "--load-io", io, "--weights", NYU_XXS)
    assert res.exit_code == 1
    assert _stderr(res) == ("error: check failed: %s: stored (CPUExecutionProvider) gives %d NaN/inf value(s) "
                            "(random seed=1)\n" % (exported_xxs, 2 * 32))


def test_check_refuses_io_saved_for_another_model(exported_xxs, tmp_path):
    io = tmp_path / "io.npz"
    assert _cli("check", exported_xxs, "--weights", NYU_XXS, "--save-io", io).exit_code == 0
    other = tmp_path / "other.onnx"  # same variant, dataset and size; other weights
    assert _cli("export", "--variant", "xxs", "--random-init", "--input-size", "128x128", "-o", other).exit_code == 0
    res = _cli("check", other, "--load-io", io)
    err = _stderr(res)
    assert res.exit_code == 2 and err.count("\n") == 1, res.output
    assert err.startswith("error: io file %s was saved for another model than %s (its card has checkpoint_sha256 "
                          % (io, other)) and err.endswith(": use the io file saved with this model\n")
    assert "gate" not in res.stdout


# The device side: a Python where `import torch` fails (sys.modules["torch"] = None makes it raise).
NO_TORCH = ("import sys; sys.modules['torch'] = None\n"
            "from meter_edge.cli import app\n"
            "try:\n    app(sys.argv[1:])\n"
            "finally:\n    assert not [m for m in sys.modules if m.startswith('torch.')], 'torch imported'\n")


def test_check_save_and_load_io_work_without_torch(exported_xxs, tmp_path):
    io = tmp_path / "device.npz"
    res = _subprocess("check", exported_xxs, "--save-io", io, code=NO_TORCH)
    assert res.returncode == 0, res.stderr
    assert "saved inputs and outputs to %s" % io in res.stdout
    assert "note: PyTorch comparison skipped: the PyTorch comparison needs torch, which is not installed" in res.stdout
    res = _subprocess("check", exported_xxs, "--load-io", io, code=NO_TORCH)
    assert res.returncode == 0, res.stderr
    assert "stored (CPUExecutionProvider) vs onnxruntime here" in res.stdout and "gate PASSED" in res.stdout
    res = _subprocess("check", exported_xxs, code=NO_TORCH)
    assert res.returncode == 2 and "needs torch, which is not installed" in res.stderr and "--load-io" in res.stderr


def test_check_bad_inputs(tmp_path, exported_xxs):
    res = _cli("check", tmp_path / "missing.onnx")
    assert res.exit_code == 2 and "does not exist" in _stderr(res)
    res = _cli("check", exported_xxs, "--image", tmp_path)
    assert res.exit_code == 2 and _stderr(res) == ("error: image %s is a folder, not an image file: pass an image "
                                                   "file to --image (repeat it for several)\n" % tmp_path)
    bare = cardless_copy(exported_xxs, tmp_path / "bare.onnx")
    res = _cli("check", bare)
    assert res.exit_code == 2 and "has no meter-edge model card" in _stderr(res)
    res = _cli("check", exported_xxs, "--load-io", tmp_path / "none.npz")
    assert res.exit_code == 2 and "io file" in _stderr(res) and "does not exist" in _stderr(res)
    # the card names nyu-xxs, which is not in this test's (empty) cache
    res = _cli("check", exported_xxs)
    assert res.exit_code == 2 and "official checkpoint nyu-xxs is not cached" in _stderr(res)
    assert len(_stderr(res).strip().splitlines()) == 1


def test_a_grayscale_gate_image_is_one_note_not_a_python_warning(exported_xxs, tmp_path):
    import cv2

    gray = tmp_path / "gray.png"
    bgr = cv2.imread(str(NYU_IMAGE))
    assert cv2.imwrite(str(gray), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    note = "note: %s: grayscale input: replicating it to 3 channels; METER was trained on colour images" % gray
    res = _subprocess("export", *SMALL, "-o", tmp_path / "m.onnx", "--image", gray)
    assert res.returncode == 0, res.stderr
    assert res.stderr == "" and res.stdout.count(note) == 1 and res.stdout.rstrip().endswith(note)
    res = _subprocess("export", *SMALL, "-o", tmp_path / "j.onnx", "--image", gray, "--json")
    assert res.returncode == 0 and res.stderr == ""
    assert json.loads(res.stdout)["gate"]["notes"] == [note[len("note: "):]]
    res = _subprocess("check", exported_xxs, "--weights", NYU_XXS, "--image", gray)
    assert res.returncode == 0 and res.stderr == "" and res.stdout.count(note) == 1


def test_help_gives_atol_in_the_output_unit():
    res = runner.invoke(app, ["export", "--help"], terminal_width=200)
    text = " ".join(res.output.replace("│", " ").split())
    assert "Gate absolute tolerance in the output unit, cm NYU, dm KITTI (default fp32 0.01, fp16 3: 3 cm NYU, " \
           "30 cm KITTI)." in text
    res = runner.invoke(app, ["check", "--help"], terminal_width=200)
    text = " ".join(res.output.replace("│", " ").split())
    assert "Absolute tolerance in the model's output unit, cm NYU, dm KITTI (default fp32 0.01, fp16 3: 3 cm NYU, " \
           "30 cm KITTI)." in text


def test_check_refuses_io_saved_for_another_random_init_seed(tmp_path):
    # two --random-init exports differ only in their seed (no checkpoint sha256 to tell them apart)
    a, b, io = tmp_path / "a.onnx", tmp_path / "b.onnx", tmp_path / "io.npz"
    from meter_edge.onnx_export import export_onnx

    assert _cli("export", *SMALL, "-o", a).exit_code == 0
    export_onnx("xxs", random_init=True, input_size=(64, 64), seed=1, output=b, gate=False)   # the library's seed
    assert _cli("check", a, "--save-io", io).exit_code == 0
    res = _cli("check", b, "--load-io", io)
    assert res.exit_code == 2 and _stderr(res) == (
        "error: io file %s was saved for another model than %s (its card has random_init_seed 0, not 1): use the io "
        "file saved with this model\n" % (io, b))
