"""The equivalence gate's comparison rule, report and io files (numpy only), and the gate
failing on a deliberately perturbed graph (real onnxruntime session, real checkpoint)."""
import json
import re
from pathlib import Path

import numpy as np
import pytest

from meter_edge import gate
from meter_edge.cards import official_card
from meter_edge.errors import InputError, MeterEdgeError, ModelCardError, OutputError, UsageError

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
NYU_XXS = SHARED / "weights" / "build_model_best_nyu_xxs"
NYU_IMAGE = SHARED / "data" / "images" / "nyu_test" / "1_image.png"


def test_element_fails_only_when_it_exceeds_both_tolerances():
    ref = np.array([100.0, 100.0, 1.0, 0.0], np.float32)
    tol = gate.Tolerance(atol=0.5, rtol=0.01)
    # +0.9 at 100: beyond atol, within rtol (1.0) -> passes; +0.4 at 1: beyond rtol, within atol -> passes
    ok = gate.compare_arrays(ref + np.array([0.9, 0.0, 0.4, 0.0], np.float32), ref, tol)
    assert ok.passed and bool(ok) and ok.failed == 0
    # +2 at 100 exceeds atol 0.5 and rtol*100 = 1 -> fails; 0.6 at 0 exceeds atol and 0 -> fails
    bad = gate.compare_arrays(ref + np.array([2.0, 0.0, 0.0, 0.6], np.float32), ref, tol)
    assert not bad.passed and bad.failed == 2 and bad.total == 4
    assert bad.max_abs == pytest.approx(2.0)
    assert bad.mean_abs == pytest.approx(2.6 / 4, rel=1e-6)
    assert bad.median_abs == pytest.approx(0.3, rel=1e-6)
    assert bad.max_rel == float("inf")                       # 0.6 against a zero reference
    assert bad.median_rel == pytest.approx((0.0 + 0.02) / 2, rel=1e-6)


def test_minimum_passing_tolerances_are_exact():
    ref = np.array([10.0, 200.0, 3.0], np.float64)
    act = ref + np.array([0.5, 1.0, 0.03])
    tol = gate.Tolerance(atol=0.1, rtol=0.001)
    rep = gate.compare_arrays(act, ref, tol)
    # at rtol 1e-3 every element is beyond rtol*|b|, so atol must cover the largest error (1.0)
    assert rep.min_atol == pytest.approx(1.0)
    # at atol 0.1 the failing ones are 0.5/10 and 1/200: rtol must reach 0.05
    assert rep.min_rtol == pytest.approx(0.05)
    assert gate.compare_arrays(act, ref, gate.Tolerance(rep.min_atol, 0.001)).passed
    assert gate.compare_arrays(act, ref, gate.Tolerance(0.1, rep.min_rtol)).passed
    assert not gate.compare_arrays(act, ref, gate.Tolerance(0.99 * rep.min_atol, 0.001)).passed
    assert not gate.compare_arrays(act, ref, gate.Tolerance(0.1, 0.99 * rep.min_rtol)).passed


def test_shape_mismatch_and_nan_fail_every_element():
    ref = np.ones((1, 1, 4, 4), np.float32)
    assert gate.compare_arrays(np.ones((1, 1, 4, 5)), ref, gate.Tolerance(1, 1)).failed == 16
    act = ref.copy()
    act[0, 0, 0, 0] = np.nan
    rep = gate.compare_arrays(act, ref, gate.Tolerance(1e9, 1e9))
    assert rep.failed == 1 and rep.max_abs == float("inf")


def test_nan_or_inf_on_either_side_fails_whatever_the_tolerances():
    tol = gate.Tolerance(1e-2, 1e-4)
    # a NaN reference used to pass: inf > rtol * NaN is False
    rep = gate.compare_arrays(np.array([1.0, 2.0]), np.array([1.0, np.nan]), tol)
    assert not rep.passed and rep.failed == 1 and rep.nonfinite_expected == 1 and rep.nonfinite_actual == 0
    # the same inf on both sides, and an inf reference with a finite output, fail as well
    rep = gate.compare_arrays(np.array([np.inf, 5.0, 1.0]), np.array([np.inf, np.inf, 1.0]), gate.Tolerance(1e9, 1e9))
    assert rep.failed == 2 and rep.nonfinite_expected == 2 and rep.nonfinite_actual == 1
    assert rep.max_abs == float("inf") and rep.min_atol == float("inf")
    report = gate.GateReport(tol, "fp32", [gate.compare_arrays(np.array([np.nan] * 3), np.array([np.nan] * 3), tol,
                                                                case="random seed=0")])
    assert report.nonfinite_summary() == (
        "the PyTorch reference itself has 3 NaN/inf value(s) (random seed=0): the weights are broken, check the "
        "checkpoint; onnxruntime gives 3 NaN/inf value(s) (random seed=0)")
    assert str(gate.GateFailedError(report, "m.onnx")) == (
        "equivalence gate failed: " + report.nonfinite_summary() + " (nothing written to m.onnx)")
    assert report.format_table().splitlines()[-2:] == [report.nonfinite_summary(), "gate FAILED"]
    stored = gate.GateReport(tol, "fp32", [gate.compare_arrays(np.array([np.nan, 1.0]), np.ones(2), tol)],
                             label="stored (TensorrtExecutionProvider) vs onnxruntime here")
    assert stored.nonfinite_summary() == "stored (TensorrtExecutionProvider) gives 1 NaN/inf value(s) (input)"
    assert gate.GateReport(tol, "fp32", [gate.compare_arrays(np.ones(2), np.ones(2), tol)]).nonfinite_summary() is None


def test_default_tolerances_and_overrides():
    assert not gate.GateReport(gate.Tolerance(1e-2, 1e-4), "fp32", []).passed     # nothing compared: no pass
    assert gate.resolve_tolerance("fp32") == gate.Tolerance(1e-2, 1e-4)
    assert gate.resolve_tolerance("fp16") == gate.Tolerance(3.0, 1e-2)
    assert gate.resolve_tolerance("fp32", atol=0.5) == gate.Tolerance(0.5, 1e-4)
    with pytest.raises(UsageError, match=r"^--rtol -1: tolerances must be >= 0 \(0 demands equality\): leave --rtol "
                                         r"out for the fp32 default 0\.0001$"):
        gate.resolve_tolerance("fp32", rtol=-1)
    with pytest.raises(UsageError, match=r"^--atol -1: tolerances must be >= 0 .* for the fp16 default 3$"):
        gate.resolve_tolerance("fp16", atol="-1")


def test_report_table_json_and_failure_message():
    card = official_card("xxs", "nyu")
    ref = np.full((1, 1, 2, 2), 300.0, np.float32)
    cases = [("random seed=0", np.zeros((1, 3, 192, 256), np.float32), False),
             ("room.png", np.zeros((1, 3, 192, 256), np.float32), True)]
    rep = gate.compare_cases(cases, [ref, ref + 5.0], [ref, ref], gate.Tolerance(0.01, 0.001), precision="fp32",
                             card=card)
    assert not rep.passed
    table = rep.format_table()
    assert "atol=0.01 rtol=0.001" in table and "FAIL" in table and "gate FAILED" in table
    d = json.loads(json.dumps(rep.to_dict()))
    assert d["passed"] is False and d["outputs"][1]["failed"] == 4 and d["outputs"][0]["passed"] is True
    err = gate.GateFailedError(rep, "out.onnx")
    assert "room.png/depth max abs error 5" in str(err) and "nothing written to out.onnx" in str(err)
    assert "\n" not in str(err) and err.exit_code == 1


def test_fp16_report_has_depth_metrics_on_real_images_only():
    card = official_card("xxs", "nyu")
    ref = np.full((1, 1, 4, 4), 200.0, np.float32)            # 2 m
    cases = [("random seed=0", None, False), ("a.png", None, True)]
    rep = gate.compare_cases(cases, [ref * 2, ref * 1.1], [ref, ref], gate.Tolerance(1.0, 0.5), precision="fp16",
                             card=card)
    assert rep.depth_metrics_images == 1
    assert rep.depth_metrics["rel"] == pytest.approx(0.1, rel=1e-5)
    assert rep.depth_metrics["rmse_m"] == pytest.approx(0.2, rel=1e-5)
    assert rep.depth_metrics["delta1"] == 1.0


def test_gate_inputs_are_seeded_and_follow_the_card(tmp_path):
    nyu = official_card("xxs", "nyu").with_overrides(input_size=(64, 64))
    a = gate.make_gate_inputs(nyu, seeds=(0, 1), images=[NYU_IMAGE])
    b = gate.make_gate_inputs(nyu, seeds=(0, 1), images=[NYU_IMAGE])
    assert [c[0] for c in a] == ["random seed=0", "random seed=1", "1_image.png"]
    assert [c[2] for c in a] == [False, False, True]
    np.testing.assert_array_equal(a[0][1], b[0][1])
    assert not np.array_equal(a[0][1], a[1][1])
    assert a[0][1].shape == (1, 3, 64, 64) and a[0][1].dtype == np.float32
    assert abs(float(a[0][1].std()) - 1.0) < 0.05               # N(0, 1) for standardized input
    assert abs(float(a[2][1].mean())) < 1e-3                     # a standardized real image
    kitti = official_card("xxs", "kitti").with_overrides(input_size=(64, 64))
    k = gate.make_gate_inputs(kitti, seeds=(3,), batch=2, use_bundled=False)
    assert k[0][1].shape == (2, 3, 64, 64) and 0.0 <= k[0][1].min() and k[0][1].max() < 1.0


def test_io_file_round_trip_and_bad_files(tmp_path):
    card = official_card("xxs", "nyu")
    cases = [("random seed=0", np.arange(6, dtype=np.float32).reshape(1, 1, 2, 3), False)]
    outs = [np.ones((1, 1, 2, 2), np.float32)]
    p = gate.save_io(tmp_path / "io.npz", cases, outs, card, ["CPUExecutionProvider"])
    got_cases, got_outs, meta = gate.load_io(p)
    assert got_cases[0][0] == "random seed=0" and got_cases[0][2] is False
    np.testing.assert_array_equal(got_cases[0][1], cases[0][1])
    np.testing.assert_array_equal(got_outs[0], outs[0])
    assert meta["card"]["variant"] == "xxs" and meta["providers"] == ["CPUExecutionProvider"]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["io.npz"]      # no temp file left
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(InputError) as err:                              # numpy would advise unpickling
        gate.load_io(junk)
    assert str(err.value) == ("%s is not a meter-edge io file (not an .npz archive): write one with `meter-edge "
                              "check MODEL --save-io FILE`" % junk)
    other = tmp_path / "other.npz"
    np.savez(str(other), a=np.zeros(2))
    with pytest.raises(InputError, match=r"other\.npz is not a meter-edge io file \(meta is not a file in the "
                                         r"archive\)"):
        gate.load_io(other)
    with pytest.raises(InputError, match="does not exist"):
        gate.load_io(tmp_path / "missing.npz")
    with pytest.raises(InputError, match=r"io file %s is a folder, not an \.npz file: write one with"
                                         % re.escape(str(tmp_path))):
        gate.load_io(tmp_path)
    with pytest.raises(OutputError, match="does not exist: create it or choose another --save-io"):
        gate.save_io(tmp_path / "nope" / "io.npz", cases, outs, card)


def test_save_io_refuses_folders_and_existing_files_and_keeps_the_name(tmp_path):
    card = official_card("xxs", "nyu")
    cases = [("random seed=0", np.zeros((1, 1, 2, 2), np.float32), False)]
    outs = [np.full((1, 1, 2, 2), 7.0, np.float32)]
    p = gate.save_io(tmp_path / "io.npz", cases, outs, card)
    before = p.read_bytes()
    with pytest.raises(OutputError, match=r"io.npz exists: pass --overwrite to replace it, or choose another --save-io"):
        gate.save_io(p, cases, [outs[0] + 1], card)
    assert p.read_bytes() == before
    gate.save_io(p, cases, [outs[0] + 1], card, overwrite=True)
    assert gate.load_io(p)[1][0][0, 0, 0, 0] == 8.0
    with pytest.raises(OutputError, match=r"is a folder: give a file path such as .*io.npz"):
        gate.save_io(tmp_path, cases, outs, card)
    # another suffix is refused (np.savez would have added one; a .txt holding an npz misleads)
    for name in ("device_io", "h.txt"):
        with pytest.raises(OutputError, match=r"^--save-io %s must end in \.npz: e.g. --save-io %s\.npz$"
                                              % (re.escape(str(tmp_path / name)), name.split(".")[0])):
            gate.save_io(tmp_path / name, cases, outs, card)
    # an .NPZ name is written exactly there, nothing else left
    upper = gate.save_io(tmp_path / "D.NPZ", cases, outs, card)
    assert upper.stat().st_size > 0 and gate.load_io(upper)[1][0][0, 0, 0, 0] == 7.0
    assert sorted(x.name for x in tmp_path.iterdir()) == ["D.NPZ", "io.npz"]


@pytest.fixture(scope="module")
def xxs_model(tmp_path_factory):
    from meter_edge.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("gate") / "xxs.onnx"
    return export_onnx("xxs", weights=str(NYU_XXS), output=out, gate=False).path


def _perturb_one_conv(src: Path, dst: Path, factor: float = 1.1) -> None:
    import onnx
    from onnx import numpy_helper

    m = onnx.load(str(src))
    conv = next(n for n in m.graph.node if n.op_type == "Conv")
    init = next(t for t in m.graph.initializer if t.name == conv.input[1])
    w = numpy_helper.to_array(init).copy()
    w.flat[0] *= factor                                      # one weight of the first conv, +10 %
    init.CopyFrom(numpy_helper.from_array(w, init.name))
    onnx.save(m, str(dst))


def test_gate_passes_on_the_export_and_fails_on_a_perturbed_graph(xxs_model, tmp_path):
    from meter_edge.model import create_model
    from meter_edge.onnx_export import torch_reference_fn

    card = official_card("xxs", "nyu")
    cases = gate.make_gate_inputs(card, seeds=(0,), images=[NYU_IMAGE])
    ref = torch_reference_fn(create_model("xxs", weights=str(NYU_XXS)))
    tol = gate.resolve_tolerance("fp32")
    good = gate.run_gate(xxs_model, ref, cases, tol, card=card)
    assert good.passed and good.providers == ["CPUExecutionProvider"]
    assert max(o.max_abs for o in good.outputs) < 2e-3         # measured ~3e-4 cm
    bad_path = tmp_path / "perturbed.onnx"
    _perturb_one_conv(xxs_model, bad_path)
    bad = gate.run_gate(bad_path, ref, cases, tol, card=card)
    assert not bad.passed
    assert bad.outputs[0].failed > 0                          # the random input catches it
    assert min(o.max_rel for o in bad.outputs) > 20 * max(o.max_rel for o in good.outputs)


def test_an_io_file_without_a_card_is_refused_for_inputs_of_another_size(xxs_model, tmp_path):
    # no card to compare (written by hand, or by an older tool): the inputs' own shape is checked
    io = tmp_path / "cardless.npz"
    meta = {"cases": [["random seed=0", False]], "providers": [], "format": "meter-edge-io/1"}
    np.savez(str(io), input_000=np.zeros((1, 3, 64, 64), np.float32), output_000=np.zeros((1, 1, 16, 16), np.float32),
             meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    with pytest.raises(UsageError, match=r"^io file %s holds inputs of shape \(1, 3, 64, 64\) but %s takes 192x256: "
                                         r"use the file saved for this model$" % (re.escape(str(io)),
                                                                                 re.escape(str(xxs_model)))):
        gate.check_model(xxs_model, weights=str(NYU_XXS), load_io_path=io)


def test_check_model_reruns_the_gate_and_compares_io(xxs_model, tmp_path):
    res = gate.check_model(xxs_model, weights=str(NYU_XXS), images=[NYU_IMAGE], save_io_path=tmp_path / "h.npz")
    assert res.passed and res.compared and len(res.reports) == 1 and res.saved_io == tmp_path / "h.npz"
    back = gate.check_model(xxs_model, weights=str(NYU_XXS), load_io_path=tmp_path / "h.npz")
    assert back.passed and len(back.reports) == 2
    assert all(o.max_abs == 0.0 for o in back.reports[0].outputs)   # same machine, same provider
    with pytest.raises(UsageError, match="is not the checkpoint"):
        gate.check_model(xxs_model, weights=str(SHARED / "weights" / "build_model_best_kitti_xxs"))
    # with --load-io too: a --weights the caller named that does not fit is an error, not a skipped note
    with pytest.raises(UsageError, match="is not the checkpoint"):
        gate.check_model(xxs_model, weights=str(SHARED / "weights" / "build_model_best_kitti_xxs"),
                         load_io_path=tmp_path / "h.npz")
    with pytest.raises(MeterEdgeError, match="nope.pt"):
        gate.check_model(xxs_model, weights=str(tmp_path / "nope.pt"), load_io_path=tmp_path / "h.npz")
    with pytest.raises(UsageError, match="contradict"):
        gate.check_model(xxs_model, save_io_path=tmp_path / "a.npz", load_io_path=tmp_path / "h.npz")
    with pytest.raises(UsageError, match="--image adds inputs to a new comparison, but --load-io"):
        gate.check_model(xxs_model, load_io_path=tmp_path / "h.npz", images=[NYU_IMAGE])
    with pytest.raises(UsageError, match="--overwrite replaces the --save-io file, but no --save-io is given"):
        gate.check_model(xxs_model, overwrite=True)
    with pytest.raises(OutputError, match="h.npz exists: pass --overwrite"):       # before any work
        gate.check_model(xxs_model, weights=str(NYU_XXS), save_io_path=tmp_path / "h.npz")


def test_compare_cases_needs_one_output_per_case():
    ref = np.zeros((1, 1, 2, 2), np.float32)
    cases = [("a", None, False), ("b", None, False), ("c", None, False)]
    with pytest.raises(UsageError, match="one actual and one expected output per case: got 3 cases, 1 actual, 3"):
        gate.compare_cases(cases, [ref], [ref, ref, ref], gate.Tolerance(1.0, 0.1), precision="fp32")
    assert gate.compare_cases(cases, [ref] * 3, [ref] * 3, gate.Tolerance(1.0, 0.1), precision="fp32").passed


def test_a_check_that_compared_nothing_has_not_passed(xxs_model):
    res = gate.CheckResult(Path(xxs_model), official_card("xxs", "nyu"), [])
    assert not res.compared and not res.passed and not res
    assert res.to_dict()["passed"] is False and res.to_dict()["compared"] is False


def test_check_model_without_a_card_takes_it_from_official_weights(xxs_model, tmp_path):
    from conftest import cardless_copy

    bare = cardless_copy(xxs_model, tmp_path / "bare.onnx")
    with pytest.raises(ModelCardError, match=r"bare.onnx has no meter-edge model card: pass --weights with the "
                                             r"official checkpoint"):
        gate.check_model(bare)
    res = gate.check_model(bare, weights=str(NYU_XXS))         # the file, identified by its hash
    assert res.passed and res.card.variant == "xxs" and res.card.dataset == "nyu"
    assert res.card.input_size == (192, 256) and res.card.precision == "fp32"
    assert len(res.notes) == 1 and "compared as the official nyu-xxs model" in res.notes[0]
    assert max(o.max_abs for o in res.reports[0].outputs) < 2e-3
    stray = tmp_path / "not_official.pt"
    stray.write_bytes(NYU_XXS.read_bytes()[:-1] + b"x")
    with pytest.raises(ModelCardError, match=r"not_official.pt is neither an official checkpoint nor one from `meter-edge train`.*re-export it"):
        gate.check_model(bare, weights=str(stray))
    damaged = tmp_path / "copy" / NYU_XXS.name                  # the official file's name, truncated
    damaged.parent.mkdir()
    damaged.write_bytes(NYU_XXS.read_bytes()[:100000])
    with pytest.raises(ModelCardError, match=r"^%s has the name of the official nyu-xxs checkpoint but not its "
                                             r"checksum \(truncated or changed\): fetch it again with `meter-edge "
                                             r"weights fetch nyu-xxs`" % re.escape(str(damaged))):
        gate.check_model(bare, weights=str(damaged))


def test_check_finds_the_cards_checkpoint_by_its_sha256(tmp_path, monkeypatch):
    import shutil

    import torch

    from meter_edge.onnx_export import export_onnx

    def tuned(path, factor):  # a non-official checkpoint: the official one, one weight scaled
        sd = torch.load(str(NYU_XXS), map_location="cpu", weights_only=True)
        sd["decoder.conv2d_out.weight"] *= factor
        torch.save(sd, str(path))
        return path

    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.chdir(run)
    tuned(run / "w.pt", 1.01)
    (tmp_path / "m").mkdir()
    model = export_onnx("xxs", weights="w.pt", dataset="nyu", input_size=(64, 64), output=tmp_path / "m" / "m.onnx",
                        gate=False).path
    shutil.copy(str(run / "w.pt"), str(model.parent / "w.pt"))     # the right file, beside the model
    tuned(run / "w.pt", 1.02)                                        # a wrong one of that name in the cwd
    res = gate.check_model(model)
    assert res.passed and res.card.checkpoint == str(run / "w.pt")                # absolute, as export saw it
    tuned(model.parent / "w.pt", 1.03)                                # now neither is the card's
    with pytest.raises(UsageError) as info:
        gate.check_model(model)
    msg = str(info.value)
    assert msg.startswith("%s was exported from %s (sha256 %s...), but no file of that name here is it: "
                          "%s has sha256 " % (model, run / "w.pt", res.card.checkpoint_sha256[:12], run / "w.pt"))
    assert ", %s has sha256 " % (model.parent / "w.pt") in msg
    assert msg.endswith("pass --weights PATH with that checkpoint")


def test_table_gives_max_mean_median_abs_and_rel_within_100_columns():
    ref = np.array([100.0, 200.0, 400.0, 800.0], np.float32).reshape(1, 1, 2, 2)
    act = ref + np.array([1.0, 1.0, 2.0, 8.0], np.float32).reshape(1, 1, 2, 2)   # rel 1e-2, 5e-3, 5e-3, 1e-2
    rep = gate.compare_cases([("living_room_0001.png", None, True), ("living_room_0002.png", None, True)],
                             [act, act], [ref, ref], gate.Tolerance(10.0, 0.1), precision="fp32")
    lines = rep.format_table().splitlines()
    assert lines[1].split() == ["case", "max", "abs", "mean", "abs", "med", "abs", "max", "rel", "mean", "rel", "med",
                                "rel", "min", "atol", "min", "rtol", "failed"]
    row = lines[2].split()
    # a name longer than its column keeps its end, where image names differ
    assert (row[0], lines[3].split()[0]) == ("...oom_0001.png", "...oom_0002.png")
    assert [float(v) for v in row[1:7]] == [8.0, 3.0, 1.5, 0.01, 0.0075, 0.0075]
    assert row[-2:] == ["0/4", "ok"]
    assert all(len(line) <= 100 for line in lines[1:])


def test_the_depth_metrics_line_says_what_it_compares():
    card = official_card("xxs", "nyu")
    ref = np.full((1, 1, 4, 4), 200.0, np.float32)
    cases = [("a.png", None, True)]
    vs_torch = gate.compare_cases(cases, [ref * 1.1], [ref], gate.Tolerance(30.0, 0.5), precision="fp16", card=card)
    assert "fp16 vs fp32 depth on 1 real image(s): REL 0.10000" in vs_torch.format_table()
    stored = gate.compare_cases(cases, [ref], [ref], gate.Tolerance(3.0, 0.01), precision="fp16", card=card,
                                label="stored (TensorrtExecutionProvider) vs onnxruntime here")
    table = stored.format_table()
    assert "fp16 vs fp32" not in table                                   # both sides are the fp16 graph
    assert ("depth of stored (TensorrtExecutionProvider) vs onnxruntime here (fp16 both) on 1 real image(s): "
            "REL 0.00000") in table
    assert stored.to_dict()["depth_metrics_label"] == ("depth of stored (TensorrtExecutionProvider) vs onnxruntime "
                                                       "here (fp16 both)")


def test_check_refuses_a_card_whose_input_size_is_not_the_graphs(tmp_path):
    import onnx
    from tiny_onnx import carded_onnx

    from meter_edge.cards import CARD_METADATA_KEY

    path = carded_onnx(tmp_path / "m.onnx", size=(192, 256))
    m = onnx.load(str(path))
    entry = next(p for p in m.metadata_props if p.key == CARD_METADATA_KEY)
    card = json.loads(entry.value)
    card["input_size"] = [128, 128]                                      # edited: no longer the graph's size
    entry.value = json.dumps(card)
    onnx.save(m, str(path))
    with pytest.raises(ModelCardError, match=r"^%s takes 192x256 images but its card says 128x128: the card does not "
                                             r"match the graph; re-export it with `meter-edge export`$" % path):
        gate.check_model(path)


def _plain_graph(path, op, in_shape, out_shape):
    import onnx
    from onnx import TensorProto, helper

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, in_shape)
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, out_shape)
    attrs = dict(axes=[1], keepdims=1) if op == "ReduceMean" else {}
    m = helper.make_model(helper.make_graph([helper.make_node(op, ["x"], ["y"], **attrs)], "g", [x], [y]),
                          opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 7
    onnx.save(m, str(path))
    return path


def test_check_says_a_cardless_graph_is_not_meter_without_naming_options_it_lacks(tmp_path):
    tiny = _plain_graph(tmp_path / "id.onnx", "Identity", [1, 3, 8, 8], [1, 3, 8, 8])
    with pytest.raises(ModelCardError) as info:
        gate.check_model(tiny, weights="nyu-xxs")
    assert str(info.value) == (
        "%s takes 8x8 input, a size no METER graph has (each side must fit its 2x2 patches at 1/8, 1/16 and 1/32): "
        "it is not a METER graph, so nyu-xxs cannot be checked against it; check a file written by `meter-edge "
        "export`" % tiny)
    assert "--input-size" not in str(info.value)
    rgb = _plain_graph(tmp_path / "rgb.onnx", "Identity", [1, 3, 64, 64], [1, 3, 64, 64])
    with pytest.raises(ModelCardError, match=r"rgb.onnx answers with shape \[1, 3, 64, 64\], not a depth map"):
        gate.check_model(rgb, weights="nyu-xxs")


def test_atol_help_is_built_from_the_default_tolerances(monkeypatch):
    assert gate.atol_help() == "cm NYU, dm KITTI (default fp32 0.01, fp16 3: 3 cm NYU, 30 cm KITTI)"
    monkeypatch.setitem(gate.DEFAULT_TOLERANCES, "fp16", gate.Tolerance(5.0, 1e-2))
    assert gate.atol_help().endswith("(default fp32 0.01, fp16 5: 5 cm NYU, 50 cm KITTI)")


def test_check_names_every_way_to_the_cards_official_checkpoint_when_it_is_not_cached(tmp_path):
    from tiny_onnx import carded_onnx

    from meter_edge.errors import WeightsNotFoundError

    model = carded_onnx(tmp_path / "m.onnx", size=(64, 64))      # card: the official nyu-xxs; the cache is empty
    with pytest.raises(WeightsNotFoundError) as info:
        gate.check_model(model)
    msg = str(info.value)
    assert msg.startswith("official checkpoint nyu-xxs is not cached: run `meter-edge weights fetch nyu-xxs`")
    assert msg.endswith("; or pass --weights PATH with that checkpoint, or compare outputs saved elsewhere with "
                        "--load-io FILE") and "\n" not in msg
