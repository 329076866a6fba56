"""`meter-edge eval` and meter_edge.evaluate: the real checkpoint, ONNX runtime and torch paths."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meter_edge.cli import app
from meter_edge.errors import UsageError
from meter_edge.evaluate import evaluate_model
from meter_edge.paper import PAPER_ACCURACY, paper_accuracy

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
ICL = SHARED / "data" / "rgbd" / "icl_livingroom1"
NYU_XXS = SHARED / "weights" / "build_model_best_nyu_xxs"
KITTI_XXS = SHARED / "weights" / "build_model_best_kitti_xxs"
RECORDED = REPO / "benchmarks" / "eval_icl.json"
runner = CliRunner()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def nyu_onnx(tmp_path_factory):
    onnx_export = pytest.importorskip("meter_edge.onnx_export")
    out = tmp_path_factory.mktemp("onnx") / "nyu_xxs.onnx"
    onnx_export.export_onnx("xxs", dataset="nyu", weights=str(NYU_XXS), output=out, gate=False)
    return out


def test_paper_table_is_the_spec():
    results = json.loads((SHARED / "spec" / "paper_results.json").read_text())
    assert PAPER_ACCURACY == results["accuracy"]
    from meter_edge.paper import PAPER_MACS_G, PAPER_PARAMS_M

    assert PAPER_MACS_G == results["macs_G_paper_convention"]
    assert PAPER_PARAMS_M == results["trainable_params_M"]
    assert paper_accuracy("xxs", "nyu") == {"rmse_m": 0.580, "rel": 0.174, "delta1": 0.744}
    assert paper_accuracy("test", "nyu") is None


@pytest.mark.parametrize("median", [False, True])
def test_onnx_eval_on_icl_reproduces_the_recorded_figures(nyu_onnx, median):
    args = ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--threads", "1", "--json"]
    r = runner.invoke(app, args + (["--median-scaling"] if median else []))
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["evaluated"] == 43 and rep["skipped"] == 0 and len(rep["per_image"]) == 43
    assert rep["protocol"]["cap_m"] == 10.0 and rep["protocol"]["crop"] == "none"
    assert rep["protocol"]["median_scaling"] is median
    assert rep["model"]["runtime"] == "onnxruntime" and rep["model"]["variant"] == "xxs"
    assert rep["paper"] == {"rmse_m": 0.580, "rel": 0.174, "delta1": 0.744}
    recorded = json.loads(RECORDED.read_text())["runs"][1 if median else 0]
    assert recorded["protocol"]["median_scaling"] is median and recorded["evaluated"] == 43
    for k, v in recorded["mean"].items():
        assert rep["mean"][k] == pytest.approx(v, abs=1e-4), k
    # the mean is the mean of the per-image rows; pooled weighs them by their valid pixels
    assert rep["mean"]["rmse_m"] == pytest.approx(np.mean([row["rmse_m"] for row in rep["per_image"]]))
    px = np.array([row["valid_pixels"] for row in rep["per_image"]], float)
    assert rep["pooled"]["rmse_m"] == pytest.approx(
        np.sqrt(np.dot(px, [row["rmse_m"] ** 2 for row in rep["per_image"]]) / px.sum()))
    assert rep["pooled"]["rmse_m"] == pytest.approx(0.3037 if median else 2.1140, abs=1e-4)
    if median:
        assert rep["mean"]["delta1"] > 0.75 and rep["mean"]["rel"] < 0.2
        assert all(0.1 < row["scale"] < 1.0 for row in rep["per_image"])   # the model overestimates ICL
    else:
        assert rep["mean"]["rel"] > 0.5


def test_torch_and_onnx_paths_agree(nyu_onnx):
    a = evaluate_model(ICL, "icl", model=nyu_onnx, limit=4)
    b = evaluate_model(ICL, "icl", variant="xxs", weights=NYU_XXS, limit=4)
    assert b.model["runtime"] == "torch" and b.model["checkpoint"] == "nyu-xxs"   # identified by hash
    for ra, rb in zip(a.per_image, b.per_image):
        assert ra["name"] == rb["name"]
        assert ra["rmse_m"] == pytest.approx(rb["rmse_m"], abs=1e-4)
        assert ra["delta1"] == pytest.approx(rb["delta1"], abs=1e-3)


def test_eval_with_an_onnx_model_never_imports_torch(nyu_onnx):
    code = ("import sys\nfrom meter_edge.cli import main\n"
            "sys.argv = ['meter-edge', 'eval', '--data', %r, '--format', 'icl', '--model', %r, '--limit', '2']\n"
            "try:\n    main()\nexcept SystemExit as e:\n    code = e.code\n"
            "sys.stderr.write('TORCH=%%s CODE=%%s\\n' %% ('torch' in sys.modules, code))\n" % (str(ICL), str(nyu_onnx)))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO))
    assert "TORCH=False CODE=0" in r.stderr, r.stderr
    assert "RMSE (m)" in r.stdout


def test_eval_weights_without_torch_says_to_use_an_exported_file():
    # a device install (no torch): the one line says what --weights needs and what runs instead
    code = ("import sys\nsys.modules['torch'] = None\nfrom meter_edge.cli import main\n"
            "sys.argv = ['meter-edge', 'eval', '--data', %r, '--format', 'icl', '--weights', %r, '--limit', '1']\n"
            "main()\n" % (str(ICL), str(NYU_XXS)))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(REPO))
    assert r.returncode == 2 and r.stderr.splitlines() == [
        "error: eval --weights (PyTorch; an exported file is evaluated torch-free with --model FILE.onnx) needs "
        "torch, which is not installed: pip install torch==2.13.0 (the CPU build; see README), then pip install "
        "'meter-edge[torch]'"], r.stderr


def test_human_output_and_the_command_as_a_user_types_it():
    r = subprocess.run([sys.executable, "-m", "meter_edge", "eval", "--data", "../shared/data/rgbd/icl_livingroom1",
                        "--format", "icl", "--variant", "xxs",
                        "--weights", "../shared/weights/build_model_best_nyu_xxs",
                        "--limit", "2"], capture_output=True, text=True, cwd=str(REPO),
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "METER-xxs (nyu card, torch" in out and "2 images evaluated" in out
    assert "protocol: cap 10 m, min 0.001 m, crop none, no median scaling" in out
    assert "paper (NYU Depth v2 test (654 images, cap 10 m))" in out
    assert "metric       this run     pooled   paper" in out
    row = next(l for l in out.splitlines() if l.startswith("RMSE (m)"))
    assert row.split()[-1] == "0.580" and float(row.split()[2]) > 1.0 and float(row.split()[3]) > 1.0


def test_per_image_files(nyu_onnx, tmp_path):
    csv_path = tmp_path / "rows.csv"
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--limit", "3",
                            "--median-scaling", "--per-image", str(csv_path)])
    assert r.exit_code == 0, r.output
    lines = csv_path.read_text().splitlines()
    assert lines[0].split(",")[:4] == ["name", "skipped", "valid_pixels", "rmse_m"] and lines[0].endswith("scale")
    assert [l.split(",")[0] for l in lines[1:]] == ["00000", "00005", "00010"]
    assert int(lines[1].split(",")[2]) == int((cv2.imread(str(ICL / "depth" / "00000.png"), -1) > 1).sum())
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--limit", "1",
                            "--per-image", str(csv_path)])
    assert r.exit_code == 2
    assert r.stderr.strip() == "error: %s exists: pass --overwrite to replace it, or choose another --per-image" % csv_path
    js = tmp_path / "rows.json"
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--limit", "1",
                            "--per-image", str(js)])
    assert r.exit_code == 0 and json.loads(js.read_text())["per_image"][0]["name"] == "00000"


def test_kitti_defaults_crop_cap_and_paper_row(tmp_path):
    # one synthetic KITTI-shaped pair (375x1242, sparse LiDAR-like ground truth) in the BTS list layout
    rgb = np.random.default_rng(0).integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    (tmp_path / "img").mkdir()
    (tmp_path / "gt").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "0.png"), rgb)
    gt = np.zeros((375, 1242), np.uint16)
    gt[120:, ::4] = 256 * 15                                   # 15 m, also above the Garg crop (row 153)
    cv2.imwrite(str(tmp_path / "gt" / "0.png"), gt)
    (tmp_path / "list.txt").write_text("img/0.png gt/0.png 721.5377\n")
    rep = evaluate_model(tmp_path / "list.txt", "kitti", weights=KITTI_XXS)
    assert rep.model["dataset"] == "kitti" and rep.model["checkpoint"] == "kitti-xxs"
    assert rep.protocol["crop"] == "garg" and rep.protocol["cap_m"] == 80.0
    assert rep.paper == {"rmse_m": 5.157, "rel": 0.156, "delta1": 0.782}
    inside = (371 - 153) * len(range(0, 1242, 4)[11:300])   # Garg rows x the sampled columns in 44..1196
    assert rep.per_image[0]["valid_pixels"] == inside
    full = evaluate_model(tmp_path / "list.txt", "kitti", weights=KITTI_XXS, crop="none")
    assert full.per_image[0]["valid_pixels"] == (375 - 120) * len(range(0, 1242, 4))


@pytest.mark.parametrize("kwargs,msg", [
    (dict(), "give either --model FILE.onnx or --variant V --weights CHECKPOINT"),
    (dict(model="a.onnx", weights="nyu-xxs"), "exactly one"),
    (dict(model="missing.onnx"), "model missing.onnx does not exist"),
    (dict(model="m.onnx", variant="xxs"), "--variant goes with --weights"),
    (dict(weights=str(NYU_XXS), dataset="kitti"), "official nyu-xxs checkpoint (dataset nyu): pass --dataset nyu, or leave --dataset out"),
    (dict(weights=str(NYU_XXS), variant="s"), "official nyu-xxs checkpoint (variant xxs): pass --variant xxs"),
    (dict(weights=str(NYU_XXS), crop="middle"), "unknown crop 'middle'"),
])
def test_bad_arguments(kwargs, msg):
    with pytest.raises(UsageError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        evaluate_model(ICL, "icl", limit=1, **kwargs)


def test_non_official_checkpoint_needs_a_variant(tmp_path):
    torch = pytest.importorskip("torch")
    from meter_edge.model import create_model

    path = tmp_path / "mine.pt"
    torch.save(create_model("xxs").state_dict(), str(path))
    with pytest.raises(UsageError, match="mine.pt is not an official checkpoint and has no mine.pt.card.json beside "
                                         "it: pass --variant"):
        evaluate_model(ICL, "icl", weights=path, limit=1)
    rep = evaluate_model(ICL, "icl", weights=path, variant="xxs", limit=1)
    assert rep.model["dataset"] == "nyu" and rep.evaluated == 1 and rep.model["input_size"] == [192, 256]
    rep = evaluate_model(ICL, "icl", weights=path, variant="xxs", limit=1, input_size="64x64")
    assert rep.model["input_size"] == [64, 64]
    with pytest.raises(UsageError, match="--input-size goes with --weights"):
        evaluate_model(ICL, "icl", model=path, input_size="64x64", limit=1)


def test_cli_errors_are_one_line():
    r = runner.invoke(app, ["eval", "--data", "/nonexistent/icl", "--format", "icl", "--weights", "nyu-xxs"])
    assert r.exit_code == 2 and r.stderr.strip() == "error: data path /nonexistent/icl does not exist: check the --data path"
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", "--weights", "nyu-xxs", "--limit", "1"])
    assert r.exit_code == 2 and "official checkpoint nyu-xxs is not cached" in r.stderr   # isolated empty cache
    assert len(r.stderr.strip().splitlines()) == 1
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "pgm"])
    assert r.exit_code == 2 and "Invalid value for '--format'" in r.output


def _eval(*args):
    return runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", *[str(a) for a in args]])


def _one_line(r, text):
    assert r.exit_code == 2, r.output
    lines = r.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], r.stderr
    return lines[0][len("error: "):]


def test_cli_refuses_options_of_the_other_runtime(tmp_path):
    from meter_edge.runtime.backends import default_threads

    model = tmp_path / "m.onnx"  # never opened: every one of these is refused first
    model.write_bytes(b"x")
    cores = default_threads()
    cases = [
        (["--model", model, "--device", "cuda"], "--device is for --weights (PyTorch); an ONNX model runs on "
                                                 "--provider: drop --device and pass --provider cuda"),
        (["--model", model, "--device", "cpu"], "--device is for --weights (PyTorch)"),
        (["--weights", "nyu-xxs", "--provider", "cpu"], "--provider is for --model (ONNX Runtime); --weights runs "
                                                        "PyTorch: drop --provider"),
        (["--weights", "nyu-xxs", "--threads", "1"], "--threads is for --model (ONNX Runtime)"),
        (["--weights", "nyu-xxs", "--device", "gpu"], "--device 'gpu' is not a device: use cpu, cuda or cuda:N"),
        (["--model", model, "--threads", cores + 1], "--threads %d is not in 1..%d (the cores available here)"
                                                     % (cores + 1, cores)),
        (["--model", model, "--threads", "0"], "--threads 0 is not in 1..%d" % cores),
        (["--model", model, "--provider", "bogus"], "unknown onnxruntime provider 'bogus': choose from cpu, cuda, "
                                                    "tensorrt"),
        (["--model", tmp_path], "model %s is a folder, not a model file: pass the .onnx file inside it" % tmp_path),
        (["--model", model, "--cap", "-1"], "--cap -1 is not a depth cap: pass metres"),
        (["--model", model, "--cap", "1", "--min-depth", "2"], "--cap 1 must be above --min-depth 2 (metres)"),
        (["--model", model, "--min-depth", "0"], "--min-depth 0 makes the log metrics (RMSE log, log10) infinite "
                                                 "(predictions are clamped to it): pass a positive floor"),
        (["--model", model, "--min-depth", "-1"], "--min-depth -1 is not a depth: pass metres above 0"),
        (["--model", model, "--limit", "0"], "--limit 0 evaluates nothing: pass at least 1"),
        (["--model", model, "--overwrite"], "--overwrite replaces an existing --per-image file: add --per-image"),
        (["--model", model, "--per-image", tmp_path / "rows.txt"], "must end in .csv or .json"),
        (["--model", model, "--per-image", tmp_path], "%s is a folder: give a file path such as %s"
                                                      % (tmp_path, tmp_path / "rows.csv")),
        (["--model", model, "--per-image", tmp_path / "no" / "rows.csv"], "folder %s does not exist"
                                                                          % (tmp_path / "no")),
    ]
    for args, text in cases:
        _one_line(_eval(*args), text)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]


def test_dataset_with_an_onnx_model_must_match_its_card(nyu_onnx, tmp_path):
    line = _one_line(_eval("--model", nyu_onnx, "--dataset", "kitti", "--limit", "1"), "--dataset kitti is for")
    assert line == "--dataset kitti is for --variant or card-less models: %s's card says nyu; drop --dataset" % nyu_onnx
    rep = evaluate_model(ICL, "icl", model=nyu_onnx, dataset="nyu", limit=1, threads=1)
    assert rep.evaluated == 1 and rep.model["dataset"] == "nyu"


def test_a_cardless_onnx_model_is_evaluated_with_the_dataset_it_names(nyu_onnx, tmp_path):
    from conftest import cardless_copy

    bare = cardless_copy(nyu_onnx, tmp_path / "bare.onnx")
    line = _one_line(_eval("--model", bare, "--limit", "1"), "has no meter-edge model card")
    assert line == ("%s has no meter-edge model card: pass --dataset nyu|kitti to evaluate it with that dataset's "
                    "preprocessing, unit and depth cap, or re-export it with `meter-edge export`" % bare)
    carded = evaluate_model(ICL, "icl", model=nyu_onnx, limit=2, threads=1)
    bare_rep = evaluate_model(ICL, "icl", model=bare, dataset="nyu", limit=2, threads=1)
    assert bare_rep.evaluated == carded.evaluated == 2 and bare_rep.protocol["cap_m"] == 10.0
    assert set(carded.mean) >= {"rmse_m", "rel", "delta1"}
    for k, v in carded.mean.items():
        assert bare_rep.mean[k] == pytest.approx(v, rel=1e-6, abs=1e-9), k


def test_per_image_path_is_checked_before_the_evaluation(nyu_onnx, tmp_path, monkeypatch):
    import meter_edge.evaluate as ev

    calls = []
    monkeypatch.setattr(ev, "evaluate", lambda *a, **k: calls.append(1))
    (tmp_path / "rows.csv").write_text("old\n")
    _one_line(_eval("--model", nyu_onnx, "--per-image", tmp_path / "rows.csv"), "rows.csv exists")
    _one_line(_eval("--model", nyu_onnx, "--per-image", tmp_path / "rows.tsv"), "rows.tsv must end in .csv or .json")
    assert calls == [] and (tmp_path / "rows.csv").read_text() == "old\n"


# --- round 4 ----------------------------------------------------------------------------------

def _kitti_list(root, frames, with_gt):
    """A monodepth2-style list over tiny KITTI-layout frames; ground truth (20 m) only for ``with_gt``."""
    drive = "2011_09_26/2011_09_26_drive_0002_sync"
    gt = np.zeros((12, 40), np.uint16)
    gt[6:, ::3] = 256 * 20
    for f in frames:
        p = root / drive / "image_02" / "data" / ("%010d.png" % f)
        p.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(p), np.random.default_rng(f).integers(0, 256, (12, 40, 3), dtype=np.uint8))
        if f in with_gt:
            g = root / "gt" / "train" / "2011_09_26_drive_0002_sync" / "proj_depth" / "groundtruth" / "image_02"
            g.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(g / ("%010d.png" % f)), gt)
    (root / "gt").mkdir(exist_ok=True)
    lst = root / "eigen_test_files.txt"
    lst.write_text("".join("%s %d l\n" % (drive, f) for f in frames))
    return lst


def test_kitti_frames_without_ground_truth_are_counted_not_fatal(tmp_path, monkeypatch):
    lst = _kitti_list(tmp_path, (69, 70, 71), with_gt=(69, 71))
    args = ["eval", "--data", str(tmp_path), "--format", "kitti", "--list", str(lst), "--depth-root",
            str(tmp_path / "gt"), "--weights", str(KITTI_XXS)]
    r = runner.invoke(app, args + ["--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["evaluated"] == 2 and rep["without_ground_truth"] == 1 and len(rep["per_image"]) == 2
    note = ("1 of the 3 listed frames have no ground truth (None in the list, or no ground-truth file) and are not "
            "evaluated (KITTI's annotated depth covers 652 of the 697 Eigen test frames)")
    assert rep["notes"] == [note]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "2 images evaluated, 1 listed frames without ground truth left out" in r.stdout
    assert "note: %s" % note in r.stdout.splitlines()
    # no frame with ground truth: one line, before the model is built
    import meter_edge.evaluate as ev

    built = []
    monkeypatch.setattr(ev, "TorchPredictor", lambda *a, **k: built.append(1))
    empty = tmp_path / "none"
    lst = _kitti_list(empty, (69, 70), with_gt=())
    r = runner.invoke(app, ["eval", "--data", str(empty), "--format", "kitti", "--list", str(lst), "--depth-root",
                            str(empty / "gt"), "--weights", str(KITTI_XXS)])
    assert built == []
    _one_line(r, "none of the 2 frames in %s has a ground-truth file: looked for %s/[train/|val/]<drive>/proj_depth/"
                 % (lst, (empty / "gt").as_posix()))


def _nyu_mat(path, n=3):
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(1)
    with h5py.File(str(path), "w") as f:
        f["images"] = rng.integers(0, 256, (n, 3, 64, 48), dtype=np.uint8)     # MATLAB layout (N, 3, W, H)
        f["depths"] = np.full((n, 64, 48), 2.0, np.float32)
    return path


def test_nyu_mat_indices_and_the_nyu_crop_by_default(nyu_onnx, tmp_path):
    mat = _nyu_mat(tmp_path / "nyu_depth_v2_labeled.mat")
    idx = tmp_path / "nyu_test_indices.txt"
    idx.write_text("1\n3\n")
    base = ["eval", "--data", str(mat), "--format", "nyu-mat", "--model", str(nyu_onnx), "--threads", "1", "--json"]
    r = runner.invoke(app, base + ["--indices", str(idx)])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert [row["name"] for row in rep["per_image"]] == ["00001", "00003"] and rep["evaluated"] == 2
    assert rep["protocol"]["crop"] == "nyu"
    rows, cols = range(int(45 / 480 * 48), int(471 / 480 * 48)), range(int(41 / 640 * 64), int(601 / 640 * 64))
    assert rep["per_image"][0]["valid_pixels"] == len(rows) * len(cols) == 43 * 56
    r = runner.invoke(app, base + ["--indices", str(idx), "--crop", "none"])
    assert r.exit_code == 0 and json.loads(r.stdout)["per_image"][0]["valid_pixels"] == 48 * 64
    r = runner.invoke(app, base)
    assert r.exit_code == 0 and json.loads(r.stdout)["evaluated"] == 3          # no --indices: every image
    idx.write_text("1\n1450\n")
    _one_line(runner.invoke(app, base + ["--indices", str(idx)]),
              "%s lists index 1450, outside %s's 3 images (1-based: 1..3)" % (idx, mat))
    _one_line(_eval("--model", nyu_onnx, "--indices", idx),
              "format icl does not take --indices (it takes: --depth-scale)")


def _test_model(scale, seed=0):
    """The tiny "test" variant, seeded, its output layer multiplied by ``scale`` (1e6: about -15..34 m)."""
    torch = pytest.importorskip("torch")
    from meter_edge.model import create_model

    torch.manual_seed(seed)
    m = create_model("test")
    with torch.no_grad():
        m.decoder.conv2d_out.weight.mul_(scale)
    return m


def test_predictions_are_clamped_once_to_the_evaluation_cap(tmp_path):
    import torch

    from meter_edge.cards import official_card
    from meter_edge.datasets import open_dataset
    from meter_edge.evaluate import OnnxPredictor, TorchPredictor, evaluate
    from meter_edge.metrics import image_metrics
    from meter_edge.onnx_export import export_onnx

    model = _test_model(1e6)
    card = official_card("test", "nyu").with_overrides(input_size=(64, 64))     # card cap 10 m
    ds = open_dataset(ICL, "icl")
    sample = ds[0]
    pred = TorchPredictor(card, model=model)(sample.rgb)
    assert pred.max() > 20 and pred.min() < 0                                   # raw metres, not the card's clamp
    for median in (False, True):
        rep = evaluate(ds, TorchPredictor(card, model=model), cap_m=20.0, limit=1, median_scaling=median)
        want = image_metrics(pred, sample.depth_m, cap_m=20.0, median_scaling=median)
        card_clamped = image_metrics(np.clip(pred, 0.001, 10.0), sample.depth_m, cap_m=20.0, median_scaling=median)
        assert rep.per_image[0]["rmse_m"] == pytest.approx(want["rmse_m"], rel=1e-6)
        assert abs(want["rmse_m"] - card_clamped["rmse_m"]) > 0.05
        assert "clamped once to [min, cap]" in rep.protocol["prediction"]
    with pytest.raises(UsageError, match=r"^evaluation needs cap > min >= 0 \(metres\), got cap 10\.0, min -1\.0$"):
        evaluate(ds, TorchPredictor(card, model=model), cap_m=10.0, min_m=-1.0, limit=1)
    with pytest.raises(UsageError, match=r"^evaluation needs a minimum depth above 0 m: at 0 the log metrics"):
        evaluate(ds, TorchPredictor(card, model=model), cap_m=10.0, min_m=0.0, limit=1)
    # the ONNX path hands the same raw metres to the evaluator
    torch.save(model.state_dict(), str(tmp_path / "big.pt"))
    onnx_path = export_onnx("test", dataset="nyu", weights=str(tmp_path / "big.pt"), input_size=(64, 64),
                            output=tmp_path / "big.onnx", gate=False).path
    onnx_pred = OnnxPredictor(onnx_path, threads=1)(sample.rgb)
    np.testing.assert_allclose(onnx_pred, pred, atol=1e-3)
    r = runner.invoke(app, ["eval", "--data", str(ICL), "--format", "icl", "--model", str(onnx_path), "--threads",
                            "1", "--limit", "1", "--cap", "20", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["per_image"][0]["rmse_m"] == pytest.approx(
        image_metrics(onnx_pred, sample.depth_m, cap_m=20.0)["rmse_m"], rel=1e-6)


def test_nan_predictions_are_counted_and_reported(capsys):
    from meter_edge.cards import official_card
    from meter_edge.cli.eval import print_report
    from meter_edge.datasets import open_dataset
    from meter_edge.evaluate import TorchPredictor, evaluate

    model = _test_model(float("nan"))                                           # every prediction NaN
    card = official_card("test", "nyu").with_overrides(input_size=(64, 64))
    rep = evaluate(open_dataset(ICL, "icl"), TorchPredictor(card, model=model), cap_m=10.0, limit=2)
    valid = [row["valid_pixels"] for row in rep.per_image]
    assert [row["nonfinite_pixels"] for row in rep.per_image] == valid
    assert rep.nonfinite_pixels == sum(valid) and rep.to_dict()["nonfinite_pixels"] == sum(valid)
    note = ("the model predicted NaN or inf at %d valid pixels in 2 of 2 images; they count as the cap (10 m): check "
            "the model (an fp16 overflow?) before trusting these figures" % sum(valid))
    assert rep.notes == [note]
    rep.model = {"variant": "test", "dataset": "nyu", "runtime": "torch", "source": "torch module"}
    rep.protocol.update({"data": str(ICL), "format": "icl"})
    print_report(rep)
    assert "note: %s" % note in capsys.readouterr().out.splitlines()


def test_a_crop_of_the_other_dataset_is_noted(nyu_onnx):
    # --crop eigen is Eigen et al.'s KITTI crop; on an NYU-card model that is most likely a slip.
    args = ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--threads", "1", "--json",
            "--limit", "2"]
    rep = json.loads(runner.invoke(app, args + ["--crop", "eigen"]).stdout)
    assert rep["protocol"]["crop"] == "eigen" and rep["notes"] == [
        "--crop eigen is a KITTI crop, and this model has the nyu card: is that the crop you meant?"]
    assert json.loads(runner.invoke(app, args + ["--crop", "nyu"]).stdout)["notes"] == []


def test_the_crop_note_is_for_a_crop_given_not_the_formats_default(kitti_xxs_onnx, tmp_path):
    # nyu-mat's default crop is Eigen's NYU crop: no note for a KITTI-card model unless --crop says so.
    mat = _nyu_mat(tmp_path / "nyu_depth_v2_labeled.mat")
    args = ["eval", "--data", str(mat), "--format", "nyu-mat", "--model", str(kitti_xxs_onnx), "--threads", "1",
            "--json", "--limit", "1"]
    rep = json.loads(runner.invoke(app, args).stdout)
    assert rep["protocol"]["crop"] == "nyu" and not any("--crop" in n for n in rep["notes"])
    rep = json.loads(runner.invoke(app, args + ["--crop", "nyu"]).stdout)
    assert "--crop nyu is an NYU crop, and this model has the kitti card: is that the crop you meant?" in rep["notes"]


def test_ground_truth_in_the_wrong_unit_is_noted(nyu_onnx):
    # ICL's millimetre PNGs read at 1e6 per metre: a median of about 2.5 mm, closer than any scene.
    args = ["eval", "--data", str(ICL), "--format", "icl", "--model", str(nyu_onnx), "--threads", "1", "--json",
            "--limit", "1"]
    notes = json.loads(runner.invoke(app, args + ["--depth-scale", "1000000"]).stdout)["notes"]
    assert len(notes) == 1 and re.fullmatch(
        r"the ground truth's median depth is 0\.00\d+ m, closer than any camera scene: check --depth-scale, the "
        r"stored value per metre \(now 1e\+06; 1 for metres\): these figures compare against depth in the wrong "
        r"unit", notes[0]), notes
    assert json.loads(runner.invoke(app, args).stdout)["notes"] == []


def test_nyu_raw_figures_are_noted_as_unregistered(nyu_onnx):
    rep = json.loads(runner.invoke(app, ["eval", "--data", str(SHARED / "data" / "rgbd" / "nyu_raw"), "--format",
                                         "nyu-raw", "--model", str(nyu_onnx), "--threads", "1", "--json"]).stdout)
    assert rep["notes"] == ["nyu-raw depth is the Kinect's own frame, not registered to the colour image: pixel-wise "
                            "figures are approximate (the labelled nyu-mat data are registered)"]


def test_eval_notes_frames_squeezed_into_the_models_aspect():
    # ICL's 640x480 frames into the KITTI model's 192x636: said once, as infer says it per input
    rep = evaluate_model(ICL, "icl", weights=KITTI_XXS, limit=1)
    assert ("the first frame: a 480x640 input (HxW, aspect 1.33) is resized to the model's 192x636 (aspect 3.31), "
            "squeezed 2.5x: its depth is less reliable; crop it to the model's aspect, or export at an --input-size "
            "of this camera's aspect") in rep.notes
    assert not any("squeezed" in n for n in evaluate_model(ICL, "icl", weights=NYU_XXS, limit=1).notes)
