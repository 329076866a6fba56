"""Which exported file `infer --variant xxs` takes: only an export of the official checkpoint."""
import dataclasses
import json
import shutil

import pytest

from meter_edge.cards import CARD_METADATA_KEY, official_card
from meter_edge.errors import BackendUnavailableError
from meter_edge.runtime import models

from conftest import cardless_copy


def test_export_names_say_whose_weights():
    card = official_card("xxs", "nyu")
    assert dataclasses.replace(card, checkpoint="nyu-xxs").export_filename == "meter_xxs_nyu_192x256_fp32.onnx"
    assert dataclasses.replace(card, checkpoint=None).export_filename == "meter_xxs_nyu_192x256_fp32_random.onnx"
    assert dataclasses.replace(card, checkpoint="robot.pt").export_filename == "meter_xxs_nyu_192x256_fp32_robot.onnx"
    assert dataclasses.replace(card, checkpoint="my run (2).pth").export_filename == "meter_xxs_nyu_192x256_fp32_my-run-2.onnx"
    # The official name of another pair is not this pair's official checkpoint.
    assert dataclasses.replace(card, checkpoint="kitti-xxs").export_filename == "meter_xxs_nyu_192x256_fp32_kitti-xxs.onnx"
    # the stem is the name before its first dot, cut at 40 characters
    assert dataclasses.replace(card, checkpoint="runs/robot.v2.pt").export_filename == \
        "meter_xxs_nyu_192x256_fp32_robot.onnx"
    stem = "a" * 30 + "b" * 15
    assert dataclasses.replace(card, checkpoint=stem + ".pt").export_filename == \
        "meter_xxs_nyu_192x256_fp32_%s.onnx" % stem[:40]


def _with_card(src, dst, **changes):
    onnx = pytest.importorskip("onnx")
    m = onnx.load(str(src))
    for p in m.metadata_props:
        if p.key == CARD_METADATA_KEY:
            card = json.loads(p.value)
            card.update(changes)
            p.value = json.dumps(card)
    onnx.save(m, str(dst))
    return dst


def test_only_the_official_export_is_taken_from_export_folder(nyu_xxs_onnx, kitti_xxs_onnx, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    target = tmp_path / "export" / official_card("xxs", "nyu").export_filename
    target.parent.mkdir()
    cases = [
        (lambda: _with_card(nyu_xxs_onnx, target, checkpoint=None, checkpoint_sha256=None),
         "its card names random init (xxs, nyu), not the official nyu-xxs"),
        (lambda: shutil.copy(str(kitti_xxs_onnx), str(target)), "its card names kitti-xxs (xxs, kitti)"),
        (lambda: cardless_copy(nyu_xxs_onnx, target), "it has no meter-edge model card"),
        (lambda: target.write_bytes(nyu_xxs_onnx.read_bytes()[:5000]), "onnxruntime cannot load it"),
    ]
    for make, why in cases:
        make()
        skipped = []
        assert models.find_cached_model("xxs", "nyu", skipped) is None
        assert len(skipped) == 1 and skipped[0][0] == target.relative_to(tmp_path) and why in skipped[0][1]
    shutil.copy(str(nyu_xxs_onnx), str(target))
    assert models.find_cached_model("xxs", "nyu") == target


def test_without_torch_the_error_says_why_a_file_was_passed_over(nyu_xxs_onnx, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    target = tmp_path / "export" / official_card("xxs", "nyu").export_filename
    target.parent.mkdir()
    _with_card(nyu_xxs_onnx, target, checkpoint=None, checkpoint_sha256=None)
    monkeypatch.setattr(models, "torch_available", lambda: False)
    with pytest.raises(BackendUnavailableError) as info:
        models.ensure_model("xxs", "nyu")
    msg = str(info.value)
    assert "\n" not in msg and "export/meter_xxs_nyu_192x256_fp32.onnx is not it (its card names random init" in msg
    assert "meter-edge export --variant xxs --dataset nyu" in msg


def test_infer_and_bench_share_one_cached_export(nyu_xxs_onnx, runtime_home, monkeypatch):
    # `infer --variant xxs` exported nyu_xxs_onnx into the cache; `bench --variant xxs` takes
    # that same file instead of exporting the model a second time under its own name.
    import meter_edge.bench as bench
    import meter_edge.onnx_export as onnx_export

    monkeypatch.setenv("METER_EDGE_HOME", str(runtime_home))
    monkeypatch.setattr(onnx_export, "export_onnx", lambda *a, **k: pytest.fail("exported again"))
    expected = models.cached_export_path("xxs", "nyu", (192, 256), "nyu-xxs")
    assert nyu_xxs_onnx == expected and expected.name.startswith("meter_xxs_nyu_192x256_fp32_nyu-xxs_x")
    path, label = bench.export_for_bench("xxs", "nyu")
    assert (path, label) == (expected, "nyu-xxs")


def test_bench_takes_the_export_infer_takes_without_the_checkpoint(nyu_xxs_onnx, tmp_path, monkeypatch):
    # A board given only the .onnx (no checkpoint, no torch): `infer --variant xxs` uses
    # ./export/'s official export, and `bench --variant xxs` must benchmark that same file
    # instead of falling back to random init and then asking for torch.
    import meter_edge.bench as bench

    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("METER_EDGE_HOME", str(home))
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(models, "torch_available", lambda: False)
    target = tmp_path / "export" / official_card("xxs", "nyu").export_filename
    target.parent.mkdir()
    shutil.copy(str(nyu_xxs_onnx), str(target))
    notes = []
    path, label = bench.export_for_bench("xxs", "nyu", notify=notes.append)
    assert (path, label, notes) == (target, "nyu-xxs", [])
    assert bench.export_for_bench("xxs", "nyu", weights="nyu-xxs")[0] == target   # the official name, said
    assert models.ensure_model("xxs", "nyu") == target
    # Another size or explicit other weights are not that file.
    with pytest.raises(BackendUnavailableError):
        import importlib.util
        monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else object())
        bench.export_for_bench("xxs", "nyu", input_size=(128, 128))


def test_bench_variant_without_torch_is_one_line_not_a_note_then_an_error(tmp_path, monkeypatch):
    # xs has no cached checkpoint or export: the random-init note would precede the refusal
    import importlib.util

    import meter_edge.bench as bench

    monkeypatch.setenv("METER_EDGE_HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    notes = []
    with pytest.raises(BackendUnavailableError, match=r"^benchmarking --variant xs exports it first, which needs "
                                                      r"torch: export on a host"):
        bench.export_for_bench("xs", "nyu", notify=notes.append)
    assert notes == []
