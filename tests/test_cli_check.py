"""`meter-edge check` through CliRunner: output paths checked before any work, --overwrite, a
file without a model card checked against --weights, and failure messages that fit the mode.
Real onnxruntime sessions on an exported XXS, PyTorch with the official checkpoint."""
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from conftest import DATA, NYU_XXS, cardless_copy
from meter_edge.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def xxs_model(tmp_path_factory):
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("cli_check") / "xxs.onnx"
    return Path(export_onnx("xxs", weights=str(NYU_XXS), output=out, gate=False).path)


@pytest.fixture(scope="module")
def bare_model(xxs_model, tmp_path_factory):
    return cardless_copy(xxs_model, tmp_path_factory.mktemp("cli_check_bare") / "bare.onnx")


def _one_error_line(res, *words):
    err = res.stderr
    assert "Traceback" not in res.output and len(err.strip().splitlines()) == 1, err
    assert err.startswith("error: "), err
    for w in words:
        assert w in err, err
    return err


def test_save_io_folder_is_refused_before_any_work(xxs_model, tmp_path, monkeypatch):
    import meter_edge.gate as gate

    monkeypatch.setattr(gate, "make_gate_inputs", lambda *a, **k: pytest.fail("ran before refusing --save-io"))
    res = runner.invoke(app, ["check", str(xxs_model), "--save-io", str(tmp_path)])
    assert res.exit_code == 2
    _one_error_line(res, "%s is a folder: give a file path such as %s" % (tmp_path, tmp_path / "io.npz"))
    res = runner.invoke(app, ["check", str(xxs_model), "--save-io", str(tmp_path / "no" / "io.npz")])
    assert res.exit_code == 2
    _one_error_line(res, "does not exist: create it or choose another --save-io")
    assert list(tmp_path.iterdir()) == []


def test_save_io_needs_overwrite_to_replace_a_file(xxs_model, tmp_path):
    io = tmp_path / "host.npz"
    res = runner.invoke(app, ["check", str(xxs_model), "--weights", str(NYU_XXS), "--save-io", str(io)])
    assert res.exit_code == 0, res.output
    assert "gate PASSED" in res.output and "saved inputs and outputs to %s" % io in res.output
    before = io.read_bytes()
    res = runner.invoke(app, ["check", str(xxs_model), "--weights", str(NYU_XXS), "--save-io", str(io)])
    assert res.exit_code == 2
    _one_error_line(res, "host.npz exists: pass --overwrite to replace it, or choose another --save-io")
    assert io.read_bytes() == before
    res = runner.invoke(app, ["check", str(xxs_model), "--weights", str(NYU_XXS), "--save-io", str(io), "--overwrite",
                              "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["passed"] is True and d["saved_io"] == str(io)
    with np.load(str(io)) as z:
        assert json.loads(bytes(z["meta"]).decode())["format"] == "meter-edge-io/1"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["host.npz"]        # no temp file left


def test_wrong_weights_are_refused_before_save_io_writes_anything(xxs_model, tmp_path, monkeypatch):
    import meter_edge.gate as gate

    monkeypatch.setattr(gate, "make_gate_inputs", lambda *a, **k: pytest.fail("ran before refusing --weights"))
    io = tmp_path / "k.npz"
    kitti = NYU_XXS.parent / "build_model_best_kitti_xxs"
    res = runner.invoke(app, ["check", str(xxs_model), "--weights", str(kitti), "--save-io", str(io)])
    assert res.exit_code == 2
    _one_error_line(res, "%s (sha256 " % kitti, "is not the checkpoint %s was exported from" % xxs_model,
                    "pass the right --weights")
    assert list(tmp_path.iterdir()) == []


def test_weights_of_another_variant_are_worded_for_check(tmp_path, runtime_home, monkeypatch):
    from meter_edge.onnx_export import export_onnx

    s_model = export_onnx("s", random_init=True, input_size=(64, 64), output=tmp_path / "s.onnx", gate=False).path
    monkeypatch.setenv("METER_EDGE_HOME", str(runtime_home))      # nyu-xxs is cached there
    for weights in ("nyu-xxs", str(NYU_XXS)):
        res = runner.invoke(app, ["check", str(s_model), "--weights", weights])
        assert res.exit_code == 2
        err = _one_error_line(res, "%s is a METER-xxs checkpoint, but %s is a METER-s model: pass --weights with a "
                                   "METER-s checkpoint (the one it was exported from)" % (weights, s_model))
        assert "--variant" not in err                               # check has no --variant


@pytest.mark.parametrize("extra,words", [
    (["--overwrite"], ["--overwrite replaces the --save-io file, but no --save-io is given"]),
    (["--load-io", "x.npz", "--image", str(DATA / "images" / "nyu_test" / "1_image.png")],
     ["--image adds inputs to a new comparison, but --load-io", "give only one"]),
])
def test_contradictory_options_are_one_line(xxs_model, extra, words):
    res = runner.invoke(app, ["check", str(xxs_model)] + extra)
    assert res.exit_code == 2
    _one_error_line(res, *words)


def test_a_file_without_a_card_is_checked_against_official_weights(bare_model, runtime_home, monkeypatch):
    res = runner.invoke(app, ["check", str(bare_model)])
    assert res.exit_code == 2
    _one_error_line(res, "bare.onnx has no meter-edge model card: pass --weights with the official checkpoint",
                    "--weights nyu-xxs")
    monkeypatch.setenv("METER_EDGE_HOME", str(runtime_home))      # nyu-xxs is cached there
    res = runner.invoke(app, ["check", str(bare_model), "--weights", "nyu-xxs"])
    assert res.exit_code == 0, res.output
    assert "METER-xxs (nyu) 192x256 fp32, opset 13, weights nyu-xxs" in res.output and "gate PASSED" in res.output
    assert "note: %s has no model card: compared as the official nyu-xxs model" % bare_model in res.output


def test_failure_message_fits_the_output_mode(bare_model):
    # The nyu model compared with the KITTI checkpoint (a file, identified by hash): a real failure.
    kitti = NYU_XXS.parent / "build_model_best_kitti_xxs"
    res = runner.invoke(app, ["check", str(bare_model), "--weights", str(kitti), "--json"])
    assert res.exit_code == 1
    err = _one_error_line(res, "check failed: %s differs beyond the tolerances" % bare_model)
    assert "table" not in err and '"reports" of the JSON on stdout' in err
    d = json.loads(res.stdout)
    assert d["passed"] is False and d["reports"][0]["passed"] is False and d["card"]["dataset"] == "kitti"
    res = runner.invoke(app, ["check", str(bare_model), "--weights", str(kitti)])
    assert res.exit_code == 1 and "gate FAILED" in res.stdout
    _one_error_line(res, "differs beyond the tolerances (see the table)")


def test_provider_flags_take_either_spelling_and_comma_lists():
    from meter_edge.cli import _common as c

    assert c.provider_list(None) is None and c.provider_list([]) is None
    assert c.provider_list("tensorrt, cuda,cpu") == ["tensorrt", "cuda", "cpu"]
    assert c.provider_list(["tensorrt,cuda", "cpu"]) == ["tensorrt", "cuda", "cpu"]
    import typer

    from meter_edge.cli import app

    group = typer.main.get_command(app)
    for cmd in ("check", "eval", "infer"):
        (param,) = [p for p in group.commands[cmd].params if "--provider" in p.opts]
        assert set(param.opts) == {"--provider", "--providers"} and param.multiple, cmd   # repeatable everywhere


def test_help_says_a_cardless_file_takes_a_trained_checkpoint_too():
    res = runner.invoke(app, ["check", "--help"], terminal_width=200)
    text = " ".join(res.output.split())
    assert res.exit_code == 0
    assert "an official one (a name such as nyu-xxs, or that file), or one from meter-edge train with its " \
           "CHECKPOINT.card.json beside it" in text
    assert "--atol <float> Absolute tolerance in the model's output unit, cm NYU, dm KITTI (default fp32 0.01, " \
           "fp16 3: 3 cm NYU, 30 cm KITTI)" in " ".join(text.replace("│", " ").split())


def test_a_random_init_export_is_rechecked_from_its_seed(tmp_path):
    from meter_edge.onnx_export import export_onnx

    res = export_onnx("test", random_init=True, seed=7, input_size=(64, 64), output=tmp_path / "r.onnx")
    assert res.card.checkpoint is None and res.card.random_init_seed == 7
    out = runner.invoke(app, ["check", str(res.path), "--json"])
    assert out.exit_code == 0, out.output
    d = json.loads(out.stdout)
    assert d["passed"] and d["card"]["random_init_seed"] == 7
    # --weights of the same variant on such a file contradicts its card: refused, not a failed gate
    # that reads as a bad export (weights of another variant get the variant's message first)
    xxs = export_onnx("xxs", random_init=True, seed=7, input_size=(64, 64), output=tmp_path / "x.onnx", gate=False)
    out = runner.invoke(app, ["check", str(xxs.path), "--weights", str(NYU_XXS)])
    assert out.exit_code == 2
    _one_error_line(out, "%s was exported with random weights (--random-init, seed 7), not from %s: leave out "
                    "--weights" % (xxs.path, NYU_XXS))
    # Another seed is another function: a card that says so fails the comparison.
    onnx = pytest.importorskip("onnx")
    from meter_edge.cards import CARD_METADATA_KEY

    m = onnx.load(str(res.path))
    for p in m.metadata_props:
        if p.key == CARD_METADATA_KEY:
            card = json.loads(p.value)
            card["random_init_seed"] = 8
            p.value = json.dumps(card)
    onnx.save(m, str(tmp_path / "other_seed.onnx"))
    out = runner.invoke(app, ["check", str(tmp_path / "other_seed.onnx")])
    assert out.exit_code == 1 and "FAILED" in out.output
