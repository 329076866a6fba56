"""export_onnx end to end: real checkpoints and images from ../shared, real onnxruntime sessions.

Covers the card round-trip (metadata + sidecar), every variant at both datasets' sizes behind
the gate, FP16, dynamic batch, baked normalization, opsets, and every bad input of issue 3
(one-line error, nothing written).
"""
import json
import re
from pathlib import Path

import numpy as np
import onnx
import pytest

from meter_edge.cards import ModelCard
from meter_edge.errors import (CheckpointError, InputSizeError, OutputError, ProfileError, UsageError,
                               WeightsNotFoundError)
from meter_edge.gate import GateFailedError, check_model
from meter_edge.onnx_export import DEFAULT_OPSET, MIN_OPSET, export_onnx, sidecar_path
from meter_edge.runtime.backends import OnnxRuntimeRunner, read_card

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
NYU_XXS = SHARED / "weights" / "build_model_best_nyu_xxs"
KITTI_XXS = SHARED / "weights" / "build_model_best_kitti_xxs"
NYU_IMAGE = SHARED / "data" / "images" / "nyu_test" / "1_image.png"
STREET = SHARED / "data" / "images" / "street.jpg"
CHECKPOINTS = json.loads((SHARED / "spec" / "checkpoints.json").read_text())["checkpoints"]


def _files(folder: Path):
    return sorted(p.name for p in folder.iterdir())


@pytest.fixture(scope="module")
def test_export(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "tiny.onnx"
    return export_onnx("test", random_init=True, input_size=(64, 64), output=out, gate_images=[NYU_IMAGE])


def test_test_variant_exports_with_card_in_metadata_and_sidecar(test_export):
    r = test_export
    assert r.path.is_file() and r.sidecar == sidecar_path(r.path) == r.path.with_suffix(".json")
    assert r.gate.passed and r.optimized
    card = r.card
    assert (card.variant, card.dataset, card.input_size, card.opset, card.precision) == ("test", "nyu", (64, 64), 13, "fp32")
    assert card.checkpoint is None and card.checkpoint_sha256 is None
    assert card.normalization == "standardize" and card.output_unit == "cm"
    from meter_edge import create_model
    from meter_edge.macs import count_macs

    assert card.macs == count_macs(create_model("test"), (64, 64)).macs
    # the same card three ways: onnx metadata_props, onnxruntime's custom_metadata_map, the sidecar
    m = onnx.load(str(r.path))
    onnx.checker.check_model(m, full_check=True)
    assert [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")] == [DEFAULT_OPSET]
    from meter_edge.onnx_export import read_card_from_onnx_model

    assert read_card_from_onnx_model(m) == card
    runner = OnnxRuntimeRunner(r.path, providers=["cpu"])
    assert read_card(runner) == card
    assert ModelCard.from_dict(json.loads(r.sidecar.read_text())) == card
    assert runner.input_name == "image" and runner.input_shape == [1, 3, 64, 64]
    assert runner.output_names == ["depth"]
    y = runner.infer({"image": np.zeros((1, 3, 64, 64), np.float32)})["depth"]
    assert y.shape == (1, 1, 16, 16) and y.dtype == np.float32
    assert _files(r.path.parent) == ["tiny.json", "tiny.onnx"]          # no temporary file left


@pytest.mark.parametrize("dataset, ckpt, image, size, out_hw", [
    ("nyu", NYU_XXS, NYU_IMAGE, (192, 256), (48, 64)),
    ("kitti", KITTI_XXS, STREET, (192, 636), (48, 160)),
])
def test_official_xxs_exports_pass_the_gate_with_provenance(tmp_path, dataset, ckpt, image, size, out_hw):
    r = export_onnx("xxs", dataset=dataset, weights=str(ckpt), output=tmp_path / "m.onnx", gate_images=[image],
                    gate_seeds=(0,))
    name = "%s_xxs" % dataset
    assert r.card.checkpoint == "%s-xxs" % dataset
    assert r.card.checkpoint_sha256 == CHECKPOINTS[name]["sha256"]
    assert r.card.input_size == size and r.card.output_unit == ("cm" if dataset == "nyu" else "dm")
    # the true MAC count at the export's size, for `bench --model` without torch (info's figures)
    assert r.card.macs == {"nyu": 222_916_608, "kitti": 594_180_096}[dataset]
    assert r.gate.passed and [o.case for o in r.gate.outputs] == ["random seed=0", image.name]
    assert all(o.shape == (1, 1) + out_hw for o in r.gate.outputs)
    assert max(o.max_abs for o in r.gate.outputs) < 2e-3 and max(o.max_rel for o in r.gate.outputs) < 1e-5
    assert r.gate.tolerance.atol == 1e-2 and r.gate.tolerance.rtol == 1e-4


@pytest.mark.parametrize("variant", ["xs", "s"])
@pytest.mark.parametrize("dataset", ["nyu", "kitti"])
def test_random_init_variants_pass_the_gate_at_dataset_sizes(tmp_path, variant, dataset):
    r = export_onnx(variant, dataset=dataset, random_init=True, output=tmp_path / "m.onnx", gate_seeds=(0,))
    assert r.gate.passed and r.card.variant == variant
    h, w = r.card.input_size
    assert (h, w) == ((192, 256) if dataset == "nyu" else (192, 636))
    out = r.gate.outputs[0]
    assert out.shape == (1, 1, h // 4, -(-w // 8) * 2)
    assert out.min_atol < 5e-3                                # measured <= 1.5e-3 at rtol 1e-4


def test_random_init_is_seeded_and_of_realistic_scale(tmp_path):
    a = export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "a.onnx", gate=False)
    b = export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "b.onnx", gate=False)
    c = export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "c.onnx", gate=False, seed=1)
    x = {"image": np.random.default_rng(0).standard_normal((1, 3, 64, 64), dtype=np.float32)}
    ya, yb, yc = (OnnxRuntimeRunner(r.path, providers=["cpu"]).infer(x)["depth"] for r in (a, b, c))
    np.testing.assert_array_equal(ya, yb)
    assert not np.allclose(ya, yc)
    assert 1.0 < float(np.abs(ya).mean()) < 1e4               # not the ~1e-9 of PyTorch's default init


def test_fp16_export_keeps_io_float32_and_reports_depth_metrics(tmp_path):
    r = export_onnx("xxs", weights=str(NYU_XXS), fp16=True, output=tmp_path / "h.onnx", gate_images=[NYU_IMAGE],
                    gate_seeds=(0,))
    assert r.card.precision == "fp16" and r.gate.precision == "fp16" and r.gate.passed
    assert (r.gate.tolerance.atol, r.gate.tolerance.rtol) == (3.0, 1e-2)
    d = r.gate.depth_metrics
    assert r.gate.depth_metrics_images == 1
    assert d["rel"] < 2e-3 and d["rmse_m"] < 0.01 and d["delta1"] > 0.999
    m = onnx.load(str(r.path))
    assert m.graph.input[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert m.graph.output[0].type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    halves = [t for t in m.graph.initializer if t.data_type == onnx.TensorProto.FLOAT16]
    assert len(halves) > 30
    # the runtime loads it unchanged and answers in metres
    from meter_edge.runtime.estimator import DepthEstimator
    from meter_edge.runtime.io import read_image

    res = DepthEstimator(r.path, providers=["cpu"]).predict(read_image(NYU_IMAGE))
    assert res.depth_m.shape == (480, 640) and 0.3 < float(np.median(res.depth_m)) < 6.0


@pytest.mark.parametrize("optimize", [True, False])
def test_dynamic_batch_graph_runs_batches_and_gates_at_batch_2(tmp_path, optimize):
    # 64x124 pads the 1/4 skip as KITTI's 192x636 does: the folded pad amounts pass the gate
    r = export_onnx("test", random_init=True, input_size=(64, 124), dynamic_batch=True, output=tmp_path / "d.onnx",
                    gate_images=[NYU_IMAGE], optimize=optimize)
    assert r.gate.passed and all(o.shape == (2, 1, 16, 32) for o in r.gate.outputs)
    m = onnx.load(str(r.path))
    dims = [[d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
            for v in (m.graph.input[0], m.graph.output[0])]
    assert dims == [["N", 3, 64, 124], ["N", 1, 16, 32]]   # not the exporter's ['N', 1, 'N', ...]
    onnx.checker.check_model(m, full_check=True)
    runner = OnnxRuntimeRunner(r.path, providers=["cpu"])
    assert runner.input_shape[0] == "N"
    for n in (1, 3):
        y = runner.infer({"image": np.zeros((n, 3, 64, 124), np.float32)})["depth"]
        assert y.shape == (n, 1, 16, 32)
    again = check_model(r.path, images=[NYU_IMAGE])            # `check` gates it at batch 2 too
    assert again.passed and [o.shape for o in again.reports[0].outputs] == [(2, 1, 16, 32)] * 3


def test_baked_normalization_takes_unit_rgb_and_matches_the_runtime(tmp_path):
    from meter_edge.runtime.io import read_image
    from meter_edge.runtime.estimator import DepthEstimator

    kw = dict(weights=str(NYU_XXS), input_size=(64, 64))
    plain = export_onnx("xxs", output=tmp_path / "p.onnx", gate=False, **kw)
    baked = export_onnx("xxs", bake_normalization=True, output=tmp_path / "b.onnx", gate_images=[NYU_IMAGE],
                        gate_seeds=(0,), **kw)
    assert baked.card.normalization_in_graph and baked.gate.passed
    img = read_image(NYU_IMAGE)
    a = DepthEstimator(plain.path, providers=["cpu"]).predict(img).raw
    b = DepthEstimator(baked.path, providers=["cpu"]).predict(img).raw
    # the runtime's standardize runs in float64 statistics, the graph's in float32
    np.testing.assert_allclose(b, a, atol=0.05, rtol=1e-3)


@pytest.mark.parametrize("opset", [MIN_OPSET, 17])
def test_other_opsets_export_and_pass(tmp_path, opset):
    r = export_onnx("test", random_init=True, input_size=(64, 64), opset=opset, output=tmp_path / "o.onnx",
                    gate_images=[NYU_IMAGE])
    m = onnx.load(str(r.path))
    assert r.gate.passed and r.card.opset == opset
    assert [o.version for o in m.opset_import if o.domain in ("", "ai.onnx")] == [opset]


def test_plain_export_is_the_same_function(tmp_path):
    r = export_onnx("test", random_init=True, input_size=(64, 64), optimize=False, output=tmp_path / "p.onnx")
    assert not r.optimized and r.gate.passed
    assert r.ops.get("Transpose", 0) > 0 and "DepthToSpace" not in r.ops


def test_default_output_goes_under_export(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = export_onnx("test", random_init=True, input_size=(64, 64), gate=False)
    # Untrained weights never take the official export's name (which `infer --variant` looks for).
    assert r.path == Path("export") / "meter_test_nyu_64x64_fp32_random.onnx"
    assert (tmp_path / "export" / "meter_test_nyu_64x64_fp32_random.json").is_file()
    # nor does a dynamic-batch graph (TensorRT's static engines refuse it)
    d = export_onnx("test", random_init=True, input_size=(64, 64), gate=False, dynamic_batch=True)
    assert d.path == Path("export") / "meter_test_nyu_64x64_fp32_random_dyn.onnx"
    assert (tmp_path / "export" / "meter_test_nyu_64x64_fp32_random_dyn.json").is_file()


def test_failed_gate_leaves_nothing(tmp_path):
    out = tmp_path / "m.onnx"
    with pytest.raises(GateFailedError) as info:
        # zero tolerance: the rounding differences of the optimized graph must fail it
        export_onnx("test", random_init=True, input_size=(64, 64), output=out, atol=0.0, rtol=0.0)
    assert not info.value.report.passed and info.value.exit_code == 1
    assert "nothing written to %s" % out in str(info.value)
    assert _files(tmp_path) == []
    # with --overwrite over an earlier export, that file and its card stay, and the message says so
    export_onnx("test", random_init=True, input_size=(64, 64), output=out, gate=False)
    before = out.read_bytes(), sidecar_path(out).read_bytes()
    with pytest.raises(GateFailedError) as info:
        export_onnx("test", random_init=True, input_size=(64, 64), output=out, overwrite=True, seed=1,
                    atol=0.0, rtol=0.0)
    assert "(nothing written: the existing file %s was kept)" % out in str(info.value)
    assert (out.read_bytes(), sidecar_path(out).read_bytes()) == before
    assert _files(tmp_path) == ["m.json", "m.onnx"]


def test_nan_weights_fail_the_gate_and_say_the_reference_is_broken(tmp_path):
    import torch

    sd = torch.load(str(NYU_XXS), map_location="cpu", weights_only=True)
    sd["decoder.conv2d_out.weight"].view(-1)[0] = float("nan")
    bad = tmp_path / "nan.pt"
    torch.save(sd, str(bad))
    out = tmp_path / "m.onnx"
    with pytest.raises(GateFailedError) as info:
        export_onnx("xxs", weights=str(bad), dataset="nyu", input_size=(64, 64), output=out, gate_images=[NYU_IMAGE])
    rep = info.value.report
    assert not rep.passed and all(o.failed == o.total == 16 * 16 and o.nonfinite_expected > 0 for o in rep.outputs)
    assert str(info.value).startswith("equivalence gate failed: the PyTorch reference itself has %d NaN/inf value(s) "
                                      "(random seed=0, random seed=1, 1_image.png): the weights are broken"
                                      % sum(o.nonfinite_expected for o in rep.outputs))
    assert _files(tmp_path) == ["nan.pt"]


def test_profile_caps_opset_and_precision(tmp_path):
    r = export_onnx("test", random_init=True, input_size=(64, 64), profile="jetson-nano", fp16=True,
                    output=tmp_path / "n.onnx", gate=False)
    assert r.card.opset == 13 and r.card.precision == "fp16"
    with pytest.raises(UsageError, match="target jetson-nano parses ONNX opsets up to 13, not 14"):
        export_onnx("test", random_init=True, input_size=(64, 64), profile="jetson-nano", opset=14,
                    output=tmp_path / "x.onnx")
    with pytest.raises(UsageError, match="target host cannot run fp16"):
        export_onnx("test", random_init=True, input_size=(64, 64), profile="host", fp16=True,
                    output=tmp_path / "y.onnx")
    assert _files(tmp_path) == ["n.json", "n.onnx"]


def test_the_dataset_defaults_to_the_weights_own(tmp_path):
    # --weights kitti-xxs without --dataset: KITTI's card (x/255 input, dm), not NYU's.
    res = export_onnx("xxs", weights=str(KITTI_XXS), input_size=(64, 64), gate_seeds=(0,), output=tmp_path / "k.onnx")
    assert (res.card.dataset, res.card.normalization, res.card.output_unit, res.card.checkpoint) == (
        "kitti", "unit", "dm", "kitti-xxs")
    assert res.path.name == "k.onnx" and res.gate.passed


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(variant="xxxl"), UsageError, "unknown variant 'xxxl': choose one of xxs, xs, s"),
    (dict(dataset="mars"), UsageError, "unknown dataset 'mars'"),
    (dict(profile="jetson-moon"), ProfileError, "jetson-moon"),
    (dict(input_size="100x100"), InputSizeError, "does not fit METER's 2x2 patches"),
    (dict(input_size="abc"), UsageError, "is not HxW"),
    (dict(opset=10), UsageError, "opset 10 is below 11"),
    (dict(opset=18), UsageError, "opset 18 is above 17"),
    (dict(weights=str(NYU_XXS)), UsageError, "--random-init and --weights contradict"),
    (dict(random_init=False, weights=str(KITTI_XXS), variant="xxs", dataset="nyu"), UsageError,
     "official kitti-xxs checkpoint .dataset kitti.: pass --dataset kitti, or leave --dataset out"),
    (dict(random_init=False, weights="kitti-xxs", variant="s"), UsageError,
     "kitti-xxs is the official kitti-xxs checkpoint .variant xxs.: pass --variant xxs"),
    (dict(random_init=False, weights="/nonexistent/ckpt.pt", variant="xxs"), CheckpointError, "does not exist"),
    (dict(random_init=False, variant="xxs"), WeightsNotFoundError,
     "official checkpoint nyu-xxs is not cached: run `meter-edge weights fetch nyu-xxs`.*--random-init"),
    (dict(random_init=False), UsageError, "variant test has no official checkpoint"),
    (dict(fp16=True, fp16_keep_fp32="gelu"), UsageError, "unknown --fp16-keep-fp32 value 'gelu'"),
    (dict(fp16=True, fp16_keep_fp32=""), UsageError,
     "^--fp16-keep-fp32 is empty: pass none for no fp32 ops, or a comma list of layernorm, softmax$"),
    (dict(fp16=True, fp16_keep_fp32=" , "), UsageError, "^--fp16-keep-fp32 is empty"),
    (dict(fp16=True, fp16_keep_fp32="none,layernorm"), UsageError,
     "^--fp16-keep-fp32 none,layernorm: none cannot be combined with other values; pass none alone"),
    (dict(fp16_keep_fp32="softmax,layernorm"), UsageError, "--fp16-keep-fp32 only applies with --fp16"),
    (dict(atol=-1.0), UsageError, "--atol -1: tolerances must be >= 0"),
    (dict(gate_images=["/nonexistent.png"]), UsageError, "gate image /nonexistent.png does not exist"),
    (dict(gate_images=["/tmp"]), UsageError, "^gate image /tmp is a folder, not an image file: pass an image file to "
                                             "--image"),
])
def test_bad_arguments_fail_before_any_work(tmp_path, kwargs, error, message):
    args = dict(variant="test", random_init=True, input_size=(64, 64), output=tmp_path / "m.onnx")
    args.update(kwargs)
    if args.get("variant") == "xxs" and "input_size" not in kwargs:
        args.pop("input_size")
    if not args.get("random_init", True):
        args.pop("random_init")
    with pytest.raises(error, match=message) as info:
        export_onnx(args.pop("variant"), **args)
    assert "\n" not in str(info.value)
    assert _files(tmp_path) == []


def test_bad_output_paths(tmp_path):
    with pytest.raises(OutputError, match="folder .*missing does not exist: create it"):
        export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "missing" / "m.onnx")
    with pytest.raises(OutputError, match="folder /sys is not writable"):
        export_onnx("test", random_init=True, input_size=(64, 64), output="/sys/m.onnx")
    existing = tmp_path / "m.onnx"
    existing.write_bytes(b"keep me")
    with pytest.raises(OutputError, match="m.onnx exists: pass --overwrite"):
        export_onnx("test", random_init=True, input_size=(64, 64), output=existing)
    assert existing.read_bytes() == b"keep me" and _files(tmp_path) == ["m.onnx"]
    r = export_onnx("test", random_init=True, input_size=(64, 64), output=existing, overwrite=True, gate=False)
    assert r.path == existing and onnx.load(str(existing)).graph.input[0].name == "image"


def test_an_os_error_while_writing_the_output_is_one_line_naming_it(tmp_path, monkeypatch):
    import errno
    import re

    long = tmp_path / ("x" * 260 + ".onnx")         # over the 255 bytes a name can have: ENAMETOOLONG at the stat
    with pytest.raises(OutputError, match=r"^cannot write %s \(File name too long\): choose another --output$"
                       % re.escape(str(long))):
        export_onnx("test", random_init=True, input_size=(64, 64), output=long, gate=False)

    def full(model, path, *a, **k):                 # a stand-in for a disk that fills up during onnx.save
        with open(str(path), "wb") as f:
            f.write(b"\x08\x07")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(onnx, "save", full)
    out = tmp_path / "m.onnx"
    with pytest.raises(OutputError, match=r"^cannot write %s \(No space left on device\): is the disk full\? free "
                       r"space or choose another output folder$" % re.escape(str(out))):
        export_onnx("test", random_init=True, input_size=(64, 64), output=out, gate=False)
    assert _files(tmp_path) == []                   # no temporary file left


def test_the_default_output_folder_is_checked_before_any_work_and_never_left_empty(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "export").write_bytes(b"")          # a file where the default folder goes
    with pytest.raises(OutputError, match=r"^export is a file, not a folder: exports go to export/ without --output; "
                                          r"move it away or pass --output FILE.onnx$"):
        export_onnx("test", random_init=True, input_size=(64, 64))
    assert _files(tmp_path) == ["export"]
    (tmp_path / "export").unlink()
    with pytest.raises(GateFailedError, match="nothing written to export/meter_test_nyu_64x64_fp32_random.onnx"):
        export_onnx("test", random_init=True, input_size=(64, 64), atol=0.0, rtol=0.0)
    assert _files(tmp_path) == []                   # the folder made for it is gone again
    monkeypatch.chdir("/sys")                       # a folder nobody (root included) can make a folder in
    with pytest.raises(OutputError, match=r"^cannot create the output folder export in /sys \(.*\): pass --output "
                                          r"FILE.onnx in a writable folder, or run in one$"):
        export_onnx("test", random_init=True, input_size=(64, 64))


def test_a_sidecar_path_that_is_a_folder_is_refused_before_any_work(tmp_path):
    out = tmp_path / "x.onnx"
    export_onnx("test", random_init=True, input_size=(64, 64), output=out, gate=False)
    before = out.read_bytes()
    sidecar_path(out).unlink()
    sidecar_path(out).mkdir()
    with pytest.raises(OutputError, match=r"^%s \(the model card written beside %s\) is a folder: move it away or "
                                          r"choose another --output$" % (sidecar_path(out), out)):
        export_onnx("test", random_init=True, input_size=(64, 64), output=out, overwrite=True, seed=1)
    assert out.read_bytes() == before and _files(tmp_path) == ["x.json", "x.onnx"]


def test_the_onnx_file_and_its_sidecar_are_written_all_or_nothing(tmp_path, monkeypatch):
    import errno
    import os

    out = tmp_path / "x.onnx"
    export_onnx("test", random_init=True, input_size=(64, 64), output=out, gate=False)
    before = out.read_bytes(), sidecar_path(out).read_bytes()
    real_replace = os.replace

    def sidecar_fails(src, dst):                    # a disk that fails at the sidecar's rename
        if str(dst).endswith(".json"):
            raise OSError(errno.EIO, "Input/output error")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", sidecar_fails)
    with pytest.raises(OutputError, match=r"^cannot write %s \(Input/output error\)" % out):
        export_onnx("test", random_init=True, input_size=(64, 64), output=out, overwrite=True, seed=1, gate=False)
    assert (out.read_bytes(), sidecar_path(out).read_bytes()) == before   # the old pair, as it was
    assert _files(tmp_path) == ["x.json", "x.onnx"]                       # no temporary or backup file
    with pytest.raises(OutputError, match="Input/output error"):
        export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "y.onnx", gate=False)
    assert _files(tmp_path) == ["x.json", "x.onnx"]                       # no y.onnx without its card


def test_install_pair_never_replaces_another_writers_file_or_lands_a_placeholder(tmp_path, monkeypatch):
    import os

    from meter_edge.onnx_export import install_pair

    def pair(name, data):
        tmp = tmp_path / (".%s.part.onnx" % name)
        tmp.write_bytes(data)
        return tmp

    # Without --overwrite: a file another export put at the path after the checks is kept.
    out = tmp_path / "m.onnx"
    out.write_bytes(b"the other export")
    with pytest.raises(OutputError, match=r"m\.onnx appeared while this export ran \(another export\?\): pass "
                                          r"--overwrite"):
        install_pair(pair("a", b"ours"), out, sidecar_path(out), b"{}", overwrite=False)
    assert out.read_bytes() == b"the other export" and _files(tmp_path) == ["m.onnx"]
    out.unlink()
    install_pair(pair("b", b"ours"), out, sidecar_path(out), b"{}", overwrite=False)
    assert out.read_bytes() == b"ours" and _files(tmp_path) == ["m.json", "m.onnx"]
    # With --overwrite: another writer moves the old file away between our check and our move.
    # Its empty placeholder must not land at the path.
    real_replace = os.replace

    def moved_meanwhile(src, dst):
        if str(src) == str(out) and ".old" in str(dst):
            os.unlink(str(out))                      # the other writer took it first
            raise FileNotFoundError(2, "No such file or directory")
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", moved_meanwhile)
    install_pair(pair("c", b"new"), out, sidecar_path(out), b"{}", overwrite=True)
    assert out.read_bytes() == b"new" and _files(tmp_path) == ["m.json", "m.onnx"]


def test_a_profile_below_the_lowest_meter_opset_is_refused_not_sent_in_a_circle(tmp_path):
    import dataclasses

    from meter_edge.targets import load_profile

    old = dataclasses.replace(load_profile("jetson-nano"), max_opset=10)   # made in code (a file is refused at load)
    for opset in (None, 11):
        with pytest.raises(ProfileError, match=r"^target jetson-nano parses ONNX opsets up to 10, below 11, the lowest "
                                               r"a METER export needs: it cannot take a METER export; choose another "
                                               r"--profile$"):
            export_onnx("test", random_init=True, input_size=(64, 64), profile=old, opset=opset,
                        output=tmp_path / "m.onnx")
    assert _files(tmp_path) == []


def test_a_profile_below_the_default_opset_asks_for_an_explicit_one(tmp_path):
    import dataclasses

    from meter_edge.targets import load_profile

    twelve = dataclasses.replace(load_profile("jetson-nano"), max_opset=12)
    with pytest.raises(UsageError, match=r"^target jetson-nano parses ONNX opsets up to 12, below the 13 this graph is "
                                         r"built for: pass --opset 11\.\.12 explicitly if you know it parses$"):
        export_onnx("test", random_init=True, input_size=(64, 64), profile=twelve, output=tmp_path / "m.onnx")
    assert _files(tmp_path) == []


def test_an_existing_sidecar_is_kept_without_overwrite(tmp_path):
    side = tmp_path / "m.json"
    side.write_text("a card someone keeps")
    with pytest.raises(OutputError, match=r"^%s exists: pass --overwrite to replace it, or choose another --output$"
                                          % re.escape(str(side))):
        export_onnx("test", random_init=True, input_size=(64, 64), output=tmp_path / "m.onnx", gate=False)
    assert side.read_text() == "a card someone keeps" and _files(tmp_path) == ["m.json"]
