"""Training: a short real run lowers the loss and keeps the best checkpoint in the official
layout; resume reproduces the uninterrupted run; DDP with 2 gloo CPU processes; bad input."""
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from meter_edge.cli import app
from meter_edge.datasets import open_dataset
from meter_edge.evaluate import TorchPredictor, evaluate
from meter_edge.model import METER, create_model
from meter_edge.errors import OutputError, UsageError
from meter_edge.train import TrainConfig, load_resume_state, masked_area_resize, resolve_config, train
from meter_edge.variants import TEST_VARIANT

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REDWOOD = SHARED / "data" / "rgbd" / "redwood"          # 5 real RGB-D frames
IMAGE = SHARED / "data" / "images" / "nyu_test" / "1_image.png"
runner = CliRunner()


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(out, **kw):
    base = dict(data=str(REDWOOD), format="redwood", variant="test", output=str(out), epochs=12, batch_size=2,
                lr=2e-2, input_size=(64, 64), val_fraction=0.0, augment=False, seed=0)
    base.update(kw)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "best.pt"
    steps = []
    result = train(_cfg(out), on_step=steps.append)
    return result, steps


def test_short_run_lowers_the_loss(short_run):
    result, steps = short_run
    hist = result.history
    assert [r["epoch"] for r in hist] == list(range(1, 13))
    first, last = hist[0]["train"], hist[-1]["train"]
    assert last["loss"] < 0.6 * first["loss"], (first, last)
    assert last["depth"] < first["depth"]                  # L1 in cm goes down
    assert hist[-1]["val"]["rmse_m"] < 0.8 * hist[0]["val"]["rmse_m"]
    for r in hist:
        assert r["samples"] == 5 and r["steps"] == 3 and r["world_size"] == 1
        assert r["train"]["loss"] == pytest.approx(sum(r["train"][k] for k in ("depth", "grad", "norm", "ssim")),
                                                   rel=1e-6)
    assert len(steps) == 12 * 3 and set(steps[0]) >= {"loss", "depth", "grad", "norm", "ssim", "epoch", "step"}


def test_best_checkpoint_is_official_layout_and_the_best_epoch(short_run):
    result, _ = short_run
    sd = torch.load(str(result.output), map_location="cpu", weights_only=True)
    assert isinstance(sd, dict) and set(sd) == set(METER(TEST_VARIANT).state_dict())
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    model = create_model("test", weights=result.output)     # what every other command does
    rmses = [r["val"]["rmse_m"] for r in result.history]
    assert result.best_metric == pytest.approx(min(rmses)) and result.best_epoch == 1 + int(np.argmin(rmses))
    # never overwritten by a worse epoch: the file scores exactly the best epoch's RMSE
    assert result.card.variant == "test" and result.card.input_size == (64, 64) and result.card.output_unit == "cm"
    pred = TorchPredictor(result.card, model=model)
    rep = evaluate(open_dataset(REDWOOD, "redwood"), pred, cap_m=10.0)
    assert rep.mean["rmse_m"] == pytest.approx(result.best_metric, rel=1e-5)
    # the log: one JSON object per line, start / epochs / end
    lines = [json.loads(l) for l in result.log_path.read_text().splitlines()]
    assert lines[0]["event"] == "start" and lines[-1]["event"] == "end"
    assert [l["epoch"] for l in lines if l["event"] == "epoch"] == list(range(1, 13))
    assert lines[0]["loss_weights"] == {"lambda1": 0.5, "lambda2": 100.0, "lambda3": 100.0}   # cm defaults
    assert lines[-1]["best_epoch"] == result.best_epoch


def test_lr_steps_down_every_20_epochs_by_default(tmp_path):
    r = train(_cfg(tmp_path / "lr.pt", epochs=3, lr_step_epochs=2, lr=1e-3))
    assert [h["lr"] for h in r.history] == pytest.approx([1e-3, 1e-3, 1e-4])
    recipe = resolve_config(TrainConfig("d", "icl", "xxs", "o"))      # None fields: the paper's recipe
    assert (recipe.lr_step_epochs, recipe.lr_gamma, recipe.lr, recipe.batch_size) == (20, 0.1, 1e-3, 128)
    assert recipe.betas == (0.9, 0.999) and recipe.weight_decay == 0.01
    assert recipe.seed == 0 and recipe.augment is True and recipe.val_fraction == 0.1


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    full = train(_cfg(tmp_path / "full.pt", epochs=3, augment=True, lr=5e-3))
    train(_cfg(tmp_path / "part.pt", epochs=2, augment=True, lr=5e-3))
    resumed = train(_cfg(tmp_path / "part.pt", epochs=3, augment=True, lr=5e-3, resume=True))
    assert [r["epoch"] for r in resumed.history] == [3]
    a = load_resume_state(full.resume_path, "test")
    b = load_resume_state(resumed.resume_path, "test")
    assert a["epoch"] == b["epoch"] == 3
    for k in a["model"]:
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-4, atol=1e-5)
    assert a["scheduler"]["last_epoch"] == b["scheduler"]["last_epoch"] == 3
    log = [json.loads(l) for l in (tmp_path / "part.pt.log.jsonl").read_text().splitlines()]
    assert [l["epoch"] for l in log if l["event"] == "epoch"] == [1, 2, 3]     # appended on resume


def test_a_truncated_resume_file_says_to_start_over(tmp_path):
    from meter_edge.errors import CheckpointError

    broken = tmp_path / "r.pt.resume"
    torch.save({"model": create_model("test").state_dict()}, str(broken))
    broken.write_bytes(broken.read_bytes()[:20000])                 # cut short, as by a full disk
    with pytest.raises(CheckpointError, match=r"^resume file %s is empty or truncated: start the run again with "
                                              r"--overwrite" % re.escape(str(broken))):
        load_resume_state(broken, "test")
    with pytest.raises(CheckpointError, match="download it again"):    # a checkpoint keeps its own advice
        create_model("test", weights=broken)


def test_resume_file_of_an_older_version_is_checked_for_what_it_holds(tmp_path):
    # A resume file written before the run's settings were stored (no "run"): its dataset, input
    # size and the optimizer/scheduler state are still checked; the rest is taken as given.
    first = train(_cfg(tmp_path / "old.pt", epochs=1, lr_step_epochs=1))
    state = torch.load(str(first.resume_path), map_location="cpu", weights_only=True)
    del state["run"]
    torch.save(state, str(first.resume_path))
    before = first.resume_path.read_bytes()
    for kw, msg in ((dict(lr=1e-3), "--lr 0.001 differs from the run being resumed (0.02): drop --lr"),
                    (dict(lr_step_epochs=5), "--lr-step 5 differs from the run being resumed (1)"),
                    (dict(dataset="kitti"), "--dataset kitti differs from the run being resumed (nyu)"),
                    (dict(input_size=(128, 128)), "--input-size 128x128 differs from the run being resumed (64x64)")):
        with pytest.raises(UsageError, match=re.escape(msg)):
            train(_cfg(tmp_path / "old.pt", epochs=2, resume=True, **kw))
    assert first.resume_path.read_bytes() == before
    r = train(_cfg(tmp_path / "old.pt", epochs=2, resume=True, lr=None))        # lr from the optimizer state
    assert [h["epoch"] for h in r.history] == [2] and r.history[0]["lr"] == pytest.approx(2e-3)
    assert load_resume_state(r.resume_path, "test")["run"]["lr_step_epochs"] == 1   # now stored


def test_divergence_stops_with_a_message_and_no_file(tmp_path):
    with pytest.raises(UsageError, match="training diverged at epoch 1, step .* lower --lr"):
        train(_cfg(tmp_path / "div.pt", epochs=2, lr=1e6))
    assert not (tmp_path / "div.pt").exists()
    assert list(tmp_path.iterdir()) == []          # nor a log of a run that saved nothing


def test_masked_area_resize_ignores_holes():
    d = np.array([[2.0, 0.0, 5.0, 5.0], [4.0, 0.0, 5.0, 5.0]], np.float32)
    t, m = masked_area_resize(d, (1, 2))
    np.testing.assert_allclose(t, [[3.0, 5.0]])                  # (2 + 4) / 2, holes not counted
    assert m.all()
    t, m = masked_area_resize(np.zeros((2, 2), np.float32), (1, 1))
    assert t[0, 0] == 0 and not m[0, 0]


# --- the CLI, as a user types it; export and inference of the result ------------------------------

def _cli(*args):
    env = dict(os.environ, OMP_NUM_THREADS="1")      # see _one_torch_thread
    return subprocess.run([sys.executable, "-m", "meter_edge", *args], capture_output=True, text=True,
                          cwd=str(REPO), env=env)


@pytest.fixture(scope="module")
def xxs_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli_train") / "robot_xxs.pt"
    r = _cli("train", "--data", str(REDWOOD), "--format", "redwood", "--variant", "xxs", "--input-size", "64x64",
             "--epochs", "2", "--batch-size", "2", "--val-fraction", "0.2", "--output", str(out))
    assert r.returncode == 0, r.stderr
    assert "best epoch" in r.stdout and out.is_file()
    assert "epoch 1" in r.stderr and "val RMSE" in r.stderr       # per-epoch lines when not a TTY
    return out


def test_cli_train_checkpoint_loads_exports_and_infers(xxs_checkpoint, tmp_path):
    create_model("xxs", weights=xxs_checkpoint)
    onnx_export = pytest.importorskip("meter_edge.onnx_export")
    estimator = pytest.importorskip("meter_edge.runtime.estimator")
    res = onnx_export.export_onnx("xxs", dataset="nyu", weights=str(xxs_checkpoint), input_size=(64, 64),
                                  output=tmp_path / "robot.onnx")
    est = estimator.DepthEstimator(res.path)
    rgb = cv2.cvtColor(cv2.imread(str(IMAGE)), cv2.COLOR_BGR2RGB)
    depth = est.predict(rgb).depth_m
    assert depth.shape == rgb.shape[:2] and depth.dtype == np.float32
    assert np.isfinite(depth).all() and depth.min() >= 1e-3 and depth.max() <= 10.0
    torch_depth = TorchPredictor(est.card, variant="xxs", weights=xxs_checkpoint)(rgb)
    np.testing.assert_allclose(depth, torch_depth, atol=2e-3)     # metres: same network either way


def test_the_checkpoint_carries_its_card_to_export_check_and_eval(xxs_checkpoint, tmp_path):
    from meter_edge.cards import card_for_weights, checkpoint_card_path, read_checkpoint_card
    from meter_edge.errors import ModelCardError
    from meter_edge.weights import sha256_file

    side = checkpoint_card_path(xxs_checkpoint)
    assert side.name == "robot_xxs.pt.card.json"
    card = read_checkpoint_card(xxs_checkpoint)
    assert (card.variant, card.dataset, card.input_size, card.output_unit) == ("xxs", "nyu", (64, 64), "cm")
    assert card.checkpoint_sha256 == sha256_file(xxs_checkpoint)
    onnx_export = pytest.importorskip("meter_edge.onnx_export")
    # No --dataset, no --input-size: the trained card's, not NYU's 192x256.
    res = onnx_export.export_onnx("xxs", weights=str(xxs_checkpoint), output=tmp_path / "robot.onnx")
    assert res.card.input_size == (64, 64) and res.card.dataset == "nyu"
    assert res.card.checkpoint == str(xxs_checkpoint) and res.card.checkpoint_sha256 == card.checkpoint_sha256
    with pytest.raises(UsageError, match=r"robot_xxs.pt was trained for dataset nyu \(robot_xxs.pt.card.json\): "
                                         r"pass --dataset nyu, or leave --dataset out"):
        onnx_export.export_onnx("xxs", dataset="kitti", weights=str(xxs_checkpoint), output=tmp_path / "k.onnx")
    with pytest.raises(UsageError, match="trained for variant xxs"):
        card_for_weights(xxs_checkpoint, variant="s")
    # check finds the checkpoint the card names, without --weights.
    r = runner.invoke(app, ["check", str(res.path)])
    assert r.exit_code == 0 and "PASSED" in r.output, r.output

    # A KITTI-card run (as `train --dataset kitti` writes it): export and eval take KITTI's
    # card (x/255 input, dm) from it without being told.
    kt = tmp_path / "kitti_run.pt"
    kt.write_bytes(xxs_checkpoint.read_bytes())
    checkpoint_card_path(kt).write_text(card.with_overrides(dataset="kitti", normalization="unit", output_unit="dm",
                                                            depth_cap_m=80.0, checkpoint=str(kt)).to_json())
    res = onnx_export.export_onnx("xxs", weights=str(kt), output=tmp_path / "kt.onnx")
    assert (res.card.dataset, res.card.normalization, res.card.output_unit, res.card.input_size) == (
        "kitti", "unit", "dm", (64, 64))
    r = runner.invoke(app, ["eval", "--weights", str(kt), "--variant", "xxs", "--data", str(REDWOOD), "--format",
                            "redwood", "--limit", "1", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["model"]["dataset"] == "kitti"
    # Renamed, its card left under the old name: found by the checkpoint's sha256.
    moved = tmp_path / "moved.pt"
    kt.rename(moved)
    assert card_for_weights(moved, variant="xxs").dataset == "kitti"
    # A card beside another file is refused, not trusted.
    moved.rename(kt)
    kt.write_bytes(xxs_checkpoint.read_bytes() + b"\0")
    with pytest.raises(ModelCardError, match="kitti_run.pt.card.json describes another checkpoint"):
        card_for_weights(kt, variant="xxs")
    # No card anywhere: export needs --dataset (the units would be a guess); eval notes its guess.
    bare = tmp_path / "alone" / "bare.pt"
    bare.parent.mkdir()
    bare.write_bytes(xxs_checkpoint.read_bytes())
    with pytest.raises(UsageError, match=r"bare.pt is not an official checkpoint and has no bare.pt.card.json beside "
                                         r"it, so the dataset it was trained for is unknown: pass --dataset \(nyu, "
                                         r"kitti\)"):
        onnx_export.export_onnx("xxs", weights=str(bare), output=tmp_path / "b.onnx")
    r = runner.invoke(app, ["eval", "--weights", str(bare), "--variant", "xxs", "--data", str(REDWOOD), "--format",
                            "redwood", "--limit", "1", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["notes"] == [
        "%s has neither an official checksum nor a model card (train writes one): evaluated with the nyu card, this "
        "data format's; pass --dataset if it was trained for another" % bare]


def test_ddp_two_gloo_processes(tmp_path):
    out = tmp_path / "ddp.pt"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                        "-m", "meter_edge", "train", "--data", str(REDWOOD), "--format", "redwood",
                        "--variant", "xxs", "--input-size", "64x64", "--epochs", "1", "--batch-size", "2",
                        "--val-fraction", "0", "--output", str(out), "--quiet", "--json"],
                       capture_output=True, text=True, cwd=str(REPO), env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)                      # one report, from rank 0 only
    assert summary["output"] == str(out) and summary["best_epoch"] == 1
    log = [json.loads(l) for l in (tmp_path / "ddp.pt.log.jsonl").read_text().splitlines()]
    assert log[0]["world_size"] == 2
    epoch = [l for l in log if l["event"] == "epoch"][0]
    # DistributedSampler pads 5 pairs to 6: 3 steps of 1 image on each rank; the loss terms are
    # all-reduced, so the log counts 6 samples from both processes.
    assert epoch["samples"] == 6 and epoch["steps"] == 3 and epoch["world_size"] == 2
    create_model("xxs", weights=out)


# --- bad input: one line, exit 2, nothing written --------------------------------------------------

def test_the_recipe_is_the_papers():
    from meter_edge.recipe import EPOCHS, RECIPE

    paper = json.loads((SHARED / "spec" / "paper_results.json").read_text())["training"]
    assert paper["optimizer"] == "AdamW" and tuple(paper["betas"]) == RECIPE["betas"]
    assert (paper["lr"], paper["weight_decay"], paper["batch_size"], paper["epochs"]) == (
        RECIPE["lr"], RECIPE["weight_decay"], RECIPE["batch_size"], EPOCHS)
    assert (paper["lr_step"]["every_epochs"], paper["lr_step"]["gamma"]) == (RECIPE["lr_step_epochs"],
                                                                             RECIPE["lr_gamma"])
    assert TrainConfig("d", "folder", "xxs", "o.pt").epochs == EPOCHS


def _folder(root, rgb_hw=(8, 10), depth_hw=(8, 10), depth_dtype=np.uint16, n=1, depth_value=100):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(n):
        cv2.imwrite(str(root / "rgb" / ("%d.png" % i)), np.full(rgb_hw + (3,), 128, np.uint8))
        cv2.imwrite(str(root / "depth" / ("%d.png" % i)), np.full(depth_hw, depth_value, depth_dtype))
    return root


def _train_cli(data, out, *extra, fmt="icl", variant="xxs"):
    return runner.invoke(app, ["train", "--data", str(data), "--format", fmt, "--variant", variant, "--input-size",
                               "64x64", "--epochs", "1", "--batch-size", "1", "--output", str(out), "--quiet",
                               *extra])


@pytest.mark.parametrize("case,msg", [
    ("missing", "data path .*nowhere does not exist"),
    ("empty", "no RGB-D pairs in"),
    ("size", "0.png is 10x8 but its depth .*0.png is 5x4"),
    ("dtype", "has dtype uint8: this format stores uint16 depth"),
    ("batch", "batch size 9 is larger than the 2 training pairs"),
    ("depth-root", r"format icl does not take --depth-root \(it takes: --depth-scale\)"),
    # Depth read in the wrong unit (a median closer than any camera scene), or no valid depth
    # (beyond the card's cap): refused before any training.
    ("depth-scale", r"depth \S*data/depth/0.png: the ground truth's median depth is 0.0001 m, closer than any camera "
                    r"scene: check --depth-scale, the stored value per metre \(now 1e\+06; 1 for metres\)$"),
    ("beyond-cap", r"depth \S*data/depth/0.png has no valid pixel for the nyu card \(100 to 100 m; valid: "
                   r"above 0.001 m, up to 10 m\): check --depth-scale, the stored value per metre \(now 1\)$"),
    ("no-depth", r"depth \S*data/depth/[01].png is 0 everywhere \(no depth\): check the depth files$"),
])
def test_bad_training_data(tmp_path, case, msg):
    data = tmp_path / "data"
    extra = []
    if case == "empty":
        (data / "rgb").mkdir(parents=True)
        (data / "depth").mkdir()
    elif case == "size":
        _folder(data, depth_hw=(4, 5))
    elif case == "dtype":
        _folder(data, depth_dtype=np.uint8)
    elif case == "batch":
        _folder(data, n=2)
        extra = ["--batch-size", "9", "--val-fraction", "0"]
    elif case == "depth-root":
        _folder(data, n=2)
        extra = ["--depth-root", str(tmp_path)]
    elif case == "depth-scale":
        _folder(data, n=2)                               # 100 per pixel: 0.1 mm at 1e6 per metre
        extra = ["--depth-scale", "1000000", "--val-fraction", "0"]
    elif case == "beyond-cap":
        _folder(data, n=2)                               # 100 per pixel: 100 m at 1 per metre
        extra = ["--depth-scale", "1", "--val-fraction", "0"]
    elif case == "no-depth":
        _folder(data, n=2, depth_value=0)
    elif case == "missing":
        data = tmp_path / "nowhere"
    out = tmp_path / "out.pt"
    r = _train_cli(data, out, *extra)
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in r.output
    assert re.search(msg, err), err
    assert not out.exists() and list(tmp_path.glob("out.pt*")) == []


def test_a_malformed_file_read_by_a_loader_worker_is_one_line(tmp_path):
    # The first pair is read (and passes) before training; the truncated one is met by a worker
    # process, whose error the DataLoader re-raises with the worker's traceback in its message.
    data = _folder(tmp_path / "data", n=3)
    cv2.imwrite(str(data / "rgb" / "z.png"), np.full((8, 10, 3), 128, np.uint8))
    good = (data / "depth" / "0.png").read_bytes()
    (data / "depth" / "z.png").write_bytes(good[:len(good) // 2])
    out = tmp_path / "out.pt"
    r = _train_cli(data, out, "--val-fraction", "0", "--workers", "1")
    assert r.exit_code == 2, r.output
    assert r.stderr.strip() == "error: depth map %s cannot be read (not an image, or truncated)" % (
        data / "depth" / "z.png")
    assert not out.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")
def test_cuda_without_a_gpu(tmp_path):
    r = _train_cli(REDWOOD, tmp_path / "o.pt", "--device", "cuda", fmt="redwood")
    assert r.exit_code == 2 and "--device cuda, but this torch sees no CUDA GPU" in r.stderr


def test_unknown_format_is_rejected():
    r = runner.invoke(app, ["train", "--data", str(REDWOOD), "--format", "nyuv3", "--variant", "xxs"])
    assert r.exit_code == 2 and "Invalid value for '--format'" in r.output


def test_resume_errors_and_existing_output(xxs_checkpoint, tmp_path):
    # resume file of another variant
    r = _train_cli(REDWOOD, xxs_checkpoint, "--resume", "--epochs", "3", fmt="redwood", variant="xs")
    assert r.exit_code == 2
    assert "is for METER-xxs, not xs: pass --variant xxs" in r.stderr
    # a finished best checkpoint is never replaced by a fresh run without --overwrite
    before = xxs_checkpoint.read_bytes()
    r = _train_cli(REDWOOD, xxs_checkpoint, fmt="redwood")
    assert r.exit_code == 2 and "exists: pass --resume to continue that run, --overwrite" in r.stderr
    assert xxs_checkpoint.read_bytes() == before
    r = _train_cli(REDWOOD, tmp_path / "fresh.pt", "--resume", fmt="redwood")
    assert r.exit_code == 2 and "no resume file" in r.stderr and "start without --resume" in r.stderr
    r = _train_cli(REDWOOD, tmp_path / "fresh.pt", "--resume", "--weights", "nyu-xxs", fmt="redwood")
    assert r.exit_code == 2 and "give only one" in r.stderr
    assert list(tmp_path.iterdir()) == []


def test_resume_without_output_finds_the_run_by_its_default_name(tmp_path, monkeypatch):
    # A run started with --weights kitti-xxs --dataset kitti on redwood data is saved under
    # meter_xxs_kitti.pt; --resume (no --weights, no --output) finds it there, not under nyu's name.
    monkeypatch.chdir(tmp_path)
    resume = ["train", "--data", str(REDWOOD), "--format", "redwood", "--variant", "xxs", "--epochs", "2",
              "--resume", "--quiet"]
    r = runner.invoke(app, resume)
    assert r.exit_code == 2 and r.stderr == ("error: no resume file (looked for meter_xxs_nyu.pt.resume, "
                                             "meter_xxs_kitti.pt.resume): pass --output of the run to continue\n")
    r = runner.invoke(app, ["train", "--data", str(REDWOOD), "--format", "redwood", "--variant", "xxs", "--weights",
                            str(KITTI_XXS), "--dataset", "kitti", "--input-size", "64x64", "--epochs", "1", "-b", "5",
                            "--val-fraction", "0", "--lr", "1e-4", "--quiet"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["meter_xxs_kitti.pt", "meter_xxs_kitti.pt.card.json",
                                                          "meter_xxs_kitti.pt.log.jsonl", "meter_xxs_kitti.pt.resume"]
    r = runner.invoke(app, resume + ["--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["output"] == "meter_xxs_kitti.pt" and json.loads(r.stdout)["epochs_run"] == 1
    assert _start("meter_xxs_kitti.pt.log.jsonl")["start_epoch"] == 2
    (tmp_path / "meter_xxs_nyu.pt.resume").write_bytes(b"")         # two runs: which one is not guessed
    r = runner.invoke(app, resume)
    assert r.exit_code == 2 and r.stderr == ("error: several resume files (meter_xxs_nyu.pt.resume, "
                                             "meter_xxs_kitti.pt.resume): pass --output of the run to continue\n")
    # --dataset says which: the name of that dataset's run (as the Ctrl-C advice has it).
    r = runner.invoke(app, [a if a != "2" else "3" for a in resume] + ["--dataset", "kitti", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["output"] == "meter_xxs_kitti.pt" and json.loads(r.stdout)["epochs_run"] == 1


def test_resume_refuses_options_that_differ_from_the_run(tmp_path, monkeypatch):
    # The run: a card (nyu, 64x64), lr 5e-3 x0.1 every epoch, batch 2, a 0.2 hold-out, no augmentation.
    out = tmp_path / "run.pt"
    first = ["train", "--data", str(REDWOOD), "--format", "redwood", "--variant", "xxs", "--output", str(out),
             "--quiet"]
    r = runner.invoke(app, first + ["--input-size", "64x64", "--epochs", "2", "--batch-size", "2", "--lr", "5e-3",
                                    "--lr-step", "1", "--val-fraction", "0.2", "--no-augment"])
    assert r.exit_code == 0, r.output
    files = {p: p.read_bytes() for p in tmp_path.iterdir()}
    resume = first + ["--resume", "--epochs", "3"]
    import meter_edge.train as train_mod

    with monkeypatch.context() as m:                 # refused before the data is opened
        m.setattr(train_mod, "open_dataset", lambda *a, **k: pytest.fail("opened the data before refusing"))
        for extra, msg in (
                (["--dataset", "kitti"], "--dataset kitti differs from the run being resumed (nyu): drop --dataset, "
                                         "or start a new run with another --output"),
                (["--input-size", "128x128"], "--input-size 128x128 differs from the run being resumed (64x64): "
                                              "drop --input-size"),
                (["--lr", "1e-5"], "--lr 1e-05 differs from the run being resumed (0.005): drop --lr"),
                (["--lr-step", "20"], "--lr-step 20 differs from the run being resumed (1): drop --lr-step"),
                (["--batch-size", "4"], "--batch-size 4 differs from the run being resumed (2): drop --batch-size"),
                (["--val-fraction", "0"], "--val-fraction 0 differs from the run being resumed (0.2)"),
                (["--augment"], "--augment differs from the run being resumed (trained with --no-augment)"),
                (["--seed", "1"], "--seed 1 differs from the run being resumed (0): drop --seed"),
                (["--val-data", str(REDWOOD)], "--val-data differs from the run being resumed (it held out 0.2")):
            r = runner.invoke(app, resume + extra)
            err = r.stderr.strip()
            assert r.exit_code == 2 and len(err.splitlines()) == 1 and "Traceback" not in r.output, r.output
            assert err.startswith("error: " + msg), err
        # How the targets are read may not change either (the data's location may).
        for args, msg in (
                (resume + ["--depth-scale", "5000"], "--depth-scale 5000 differs from the run being resumed (the "
                                                     "format's default): drop --depth-scale"),
                ([("folder" if a == "redwood" else a) for a in resume],
                 "--format folder differs from the run being resumed (redwood): pass --format redwood")):
            r = runner.invoke(app, args)
            err = r.stderr.strip()
            assert r.exit_code == 2 and len(err.splitlines()) == 1 and err.startswith("error: " + msg), r.output
    assert {p: p.read_bytes() for p in tmp_path.iterdir()} == files          # nothing written
    # Left out, or repeated unchanged, an option takes the run's value: batch 2 (not 128), 64x64,
    # the 0.2 hold-out, and the lr where the schedule left it (5e-3 x 0.1 x 0.1 at epoch 3). The
    # format's default depth scale (1000 for redwood), given now, is the run's too.
    r = runner.invoke(app, resume + ["--lr", "5e-3", "--dataset", "nyu", "--depth-scale", "1000", "--json"])
    assert r.exit_code == 0, r.output
    log = [json.loads(l) for l in (tmp_path / "run.pt.log.jsonl").read_text().splitlines()]
    start = [l for l in log if l["event"] == "start"][-1]
    assert start["start_epoch"] == 3
    assert start["card"]["input_size"] == [64, 64] and start["card"]["output_unit"] == "cm"
    cfg = start["config"]
    assert (cfg["lr"], cfg["lr_step_epochs"], cfg["batch_size"], cfg["val_fraction"], cfg["augment"]) == \
        (5e-3, 1, 2, 0.2, False)
    epochs = [l for l in log if l["event"] == "epoch"]
    assert [e["epoch"] for e in epochs] == [1, 2, 3]
    assert [e["lr"] for e in epochs] == pytest.approx([5e-3, 5e-4, 5e-5])
    assert epochs[-1]["samples"] == 4 and epochs[-1]["steps"] == 2 and epochs[-1]["val_images"] == 1


# --- output paths and contradictory options: refused before any work, nothing left behind -------------

@pytest.mark.parametrize("case,words", [
    ("output-folder", ["is a folder: give a file path such as", "model.pt"]),
    ("log-folder", ["is a folder: give a file path such as", "train.log.jsonl"]),
    ("card-folder", ["out.pt.card.json (the model card of --output) is a folder: move it away"]),
    ("card-exists", ["out.pt.card.json exists: pass --resume to continue that run, --overwrite to start over"]),
    ("log-unwritable", ["folder /sys is not writable", "choose another --log"]),
    ("log-missing-folder", ["missing does not exist: create it or choose another --log"]),
    ("log-exists", ["old.jsonl exists: pass --overwrite to replace it, or choose another --log"]),
    ("log-is-output", ["is where the --output checkpoint goes: choose another --log"]),
    ("log-is-card", ["out.pt.card.json is where the model card of --output goes: choose another --log"]),
    ("val-format-alone", ["--val-format icl says the format of --val-data, but no --val-data is given"]),
    ("val-fraction-and-val-data", ["--val-fraction holds out part of --data, but --val-data", "give only one"]),
    ("resume-and-overwrite", ["--resume continues the run in", "--overwrite starts over", "give only one"]),
])
def test_outputs_and_contradictions_are_refused_before_training(tmp_path, monkeypatch, case, words):
    import meter_edge.train as train_mod

    monkeypatch.setattr(train_mod, "open_dataset", lambda *a, **k: pytest.fail("opened the data before refusing"))
    out = tmp_path / "out.pt"
    extra = []
    if case == "output-folder":
        out.mkdir()
        extra = ["--overwrite"]
    elif case == "card-folder":
        (tmp_path / "out.pt.card.json").mkdir()
    elif case == "card-exists":
        (tmp_path / "out.pt.card.json").write_text("{}")
    elif case == "log-folder":
        (tmp_path / "logs").mkdir()
        extra = ["--log", str(tmp_path / "logs")]
    elif case == "log-unwritable":
        extra = ["--log", "/sys/x.jsonl"]
    elif case == "log-missing-folder":
        extra = ["--log", str(tmp_path / "missing" / "x.jsonl")]
    elif case == "log-exists":
        (tmp_path / "old.jsonl").write_text("an earlier log\n")
        extra = ["--log", str(tmp_path / "old.jsonl")]
    elif case == "log-is-output":
        extra = ["--log", str(out)]
    elif case == "log-is-card":
        extra = ["--log", str(tmp_path / "out.pt.card.json")]
    elif case == "val-format-alone":
        extra = ["--val-format", "icl"]
    elif case == "val-fraction-and-val-data":
        extra = ["--val-data", str(REDWOOD), "--val-fraction", "0.2"]
    elif case == "resume-and-overwrite":
        extra = ["--resume", "--overwrite"]
    before = sorted(p.name for p in tmp_path.iterdir())
    r = _train_cli(REDWOOD, out, *extra, fmt="redwood")
    assert r.exit_code == 2, r.output
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in r.output, err
    for w in words:
        assert w in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before          # no log, checkpoint or temp file
    if case == "log-exists":
        assert (tmp_path / "old.jsonl").read_text() == "an earlier log\n"
    if case == "output-folder":
        assert list(out.iterdir()) == [] and not (tmp_path / "out.pt.log.jsonl").exists()


def test_val_fraction_defaults_to_a_tenth(tmp_path):
    r = train(_cfg(tmp_path / "v.pt", epochs=1, val_fraction=None))      # 5 pairs: 1 held out
    assert r.history[0]["samples"] == 4 and r.history[0]["val_images"] == 1


def test_an_unknown_validation_crop_is_refused_before_the_data_is_opened(tmp_path, monkeypatch):
    # TrainConfig.val_crop (Python API): checked with the other options, not after the data is
    # opened, the model built and the processes started.
    import meter_edge.train as train_mod

    monkeypatch.setattr(train_mod, "open_dataset", lambda *a, **k: pytest.fail("opened the data before refusing"))
    with pytest.raises(UsageError, match="unknown crop 'bogus': choose one of"):
        train(_cfg(tmp_path / "out.pt", val_crop="bogus"))
    assert list(tmp_path.iterdir()) == []


def test_the_same_weights_save_to_the_same_bytes(tmp_path):
    # A checkpoint's sha256 goes on its card: it must depend on the weights, not on the random
    # temporary name the file was written under before its rename.
    from meter_edge.train import save_atomic

    sd = METER(TEST_VARIANT).state_dict()
    save_atomic(sd, tmp_path / "a.pt")
    save_atomic(sd, tmp_path / "b.pt")
    assert (tmp_path / "a.pt").read_bytes() == (tmp_path / "b.pt").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pt", "b.pt"]        # no temporary left
    back = torch.load(str(tmp_path / "a.pt"), map_location="cpu", weights_only=True)
    assert all(torch.equal(back[k], v) for k, v in sd.items())


def test_a_full_disk_is_one_line_naming_the_file(tmp_path, monkeypatch):
    # torch.save on a full disk: a RuntimeError from its zip writer, after a whole epoch.
    import meter_edge.train as train_mod


    def full(obj, f, *a, **k):
        f.write(b"PK")
        raise RuntimeError("[enforce fail at inline_container.cc:595] . unexpected pos 64 vs 2")

    monkeypatch.setattr(train_mod.torch, "save", full)
    with pytest.raises(OutputError) as exc:
        train_mod.save_atomic({"w": torch.zeros(1)}, tmp_path / "a.pt")
    assert str(exc.value) == ("cannot write %s ([enforce fail at inline_container.cc:595] . unexpected pos 64 vs 2): "
                              "is the disk full? free space or choose another output folder" % (tmp_path / "a.pt"))
    assert list(tmp_path.iterdir()) == []                                     # no temporary left
    out = tmp_path / "run" / "o.pt"
    out.parent.mkdir()
    r = _train_cli(REDWOOD, out, "--val-fraction", "0", fmt="redwood")
    assert r.exit_code == 2 and r.stderr == ("error: cannot write %s ([enforce fail at inline_container.cc:595] . "
                                             "unexpected pos 64 vs 2): is the disk full? free space or choose another "
                                             "output folder\n" % out), r.output
    assert list(out.parent.iterdir()) == []                                   # nor a log of a run that saved nothing


# --- the card from the weights; notes --------------------------------------------------------------

KITTI_XXS = SHARED / "weights" / "build_model_best_kitti_xxs"       # the official kitti-xxs, by checksum


def _start(log_path):
    return [json.loads(l) for l in Path(log_path).read_text().splitlines() if '"event": "start"' in l][-1]


def test_weights_of_another_card_than_the_data_format_need_dataset(tmp_path, monkeypatch):
    # redwood data (an NYU-card format) and the KITTI weights: which card is meant is not guessed.
    import meter_edge.train as train_mod

    with monkeypatch.context() as m:                  # refused before the data is opened
        m.setattr(train_mod, "open_dataset", lambda *a, **k: pytest.fail("opened the data before refusing"))
        with pytest.raises(UsageError) as exc:
            train(_cfg(tmp_path / "k.pt", variant="xxs", weights=str(KITTI_XXS), epochs=1, input_size=None))
    assert str(exc.value) == ("--weights %s are for the kitti card, and --format redwood data is nyu's: pass "
                              "--dataset kitti or --dataset nyu (the card the run trains for)" % KITTI_XXS)
    assert list(tmp_path.iterdir()) == []
    r = _train_cli(REDWOOD, tmp_path / "k.pt", "--weights", "kitti-xxs", fmt="redwood")
    assert r.exit_code == 2 and r.stderr == (
        "error: --weights kitti-xxs are for the kitti card, and --format redwood data is nyu's: pass --dataset kitti "
        "or --dataset nyu (the card the run trains for)\n"), r.output
    assert list(tmp_path.iterdir()) == []


def test_official_kitti_weights_train_for_the_kitti_card_with_dataset_kitti(tmp_path):
    # redwood data (an NYU-card format), --dataset kitti: the KITTI weights keep their card, x/255
    # input and dm output, without a note.
    from meter_edge.train import default_output

    r = train(_cfg(tmp_path / "k.pt", variant="xxs", weights=str(KITTI_XXS), dataset="kitti", epochs=1, lr=1e-4))
    assert (r.card.dataset, r.card.normalization, r.card.output_unit, r.card.depth_cap_m) == ("kitti", "unit", "dm", 80)
    assert r.card.input_size == (64, 64) and r.notes == []
    start = _start(r.log_path)
    assert start["loss_weights"] == {"lambda1": 0.5, "lambda2": 10.0, "lambda3": 10.0}      # dm defaults
    assert start["notes"] == []
    assert json.loads((tmp_path / "k.pt.card.json").read_text())["output_unit"] == "dm"
    assert default_output("xxs", None, "redwood", str(KITTI_XXS)) == Path("meter_xxs_kitti.pt")
    assert default_output("xxs", "nyu", "redwood", str(KITTI_XXS)) == Path("meter_xxs_nyu.pt")


def test_a_carded_checkpoint_fine_tunes_at_its_card_and_size(tmp_path):
    first = train(_cfg(tmp_path / "a.pt", dataset="kitti", input_size=(64, 128), epochs=1))
    tuned = train(_cfg(tmp_path / "b.pt", weights=str(first.output), dataset="kitti", input_size=None, epochs=1))
    assert (tuned.card.dataset, tuned.card.input_size, tuned.card.output_unit) == ("kitti", (64, 128), "dm")
    assert tuned.history[0]["samples"] == 5 and tuned.notes == []
    # A card of the data format's dataset (redwood: nyu) needs no --dataset: its card and size are kept.
    nyu = train(_cfg(tmp_path / "c.pt", input_size=(64, 128), epochs=1))
    tuned = train(_cfg(tmp_path / "d.pt", weights=str(nyu.output), input_size=None, epochs=1))
    assert (tuned.card.dataset, tuned.card.input_size, tuned.card.output_unit) == ("nyu", (64, 128), "cm")
    assert tuned.notes == []


def test_a_dataset_other_than_the_weights_card_is_noted(tmp_path):
    out = tmp_path / "nyu_from_kitti.pt"
    r = runner.invoke(app, ["train", "--data", str(REDWOOD), "--format", "redwood", "--variant", "xxs", "--weights",
                            str(KITTI_XXS), "--dataset", "nyu", "--input-size", "64x64", "--epochs", "1", "-b", "5",
                            "--val-fraction", "0", "--output", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    note = ("--weights %s were trained for the kitti card; --dataset nyu trains them for the nyu card: input "
            "normalization unit -> standardize, output unit dm -> cm, input size 192x636 -> %%s" % KITTI_XXS)
    assert r.stderr.splitlines() == ["note: " + note % "64x64"]
    assert _start(tmp_path / "nyu_from_kitti.pt.log.jsonl")["notes"] == [note % "64x64"]
    assert json.loads((tmp_path / "nyu_from_kitti.pt.card.json").read_text())["output_unit"] == "cm"
    # Without --input-size the size is the new card's (NYU's 192x256): the whole card changes.
    from meter_edge.datasets import open_dataset as _open
    from meter_edge.train import _card_for

    card, notes = _card_for(TrainConfig(str(REDWOOD), "redwood", "xxs", str(out), dataset="nyu",
                                        weights=str(KITTI_XXS)), "xxs", _open(REDWOOD, "redwood").dataset, None, None)
    assert card.input_size == (192, 256) and card.dataset == "nyu"
    assert notes == [note % "192x256"]


def test_a_single_pair_validating_on_itself_is_noted(tmp_path):
    data = _folder(tmp_path / "one")
    r = train(_cfg(tmp_path / "o.pt", data=str(data), format="icl", val_fraction=None, batch_size=1, epochs=1))
    assert r.notes == ["%s has a single pair: it validates on that training pair (pass --val-data for a separate "
                       "validation set)" % data]
    assert r.history[0]["samples"] == 1 and r.history[0]["val_images"] == 1
    assert _start(r.log_path)["notes"] == r.notes


# --- resume: the validation set, the log, a missing best checkpoint ---------------------------------

def test_resume_keeps_the_validation_set_of_the_run(tmp_path):
    first = train(_cfg(tmp_path / "v.pt", epochs=1, val_fraction=None, val_data=str(REDWOOD)))
    run = load_resume_state(first.resume_path, "test")["run"]
    assert run["val_data"] == str(REDWOOD.resolve()) and run["val_format"] == "redwood" and run["log"] is None
    before = first.resume_path.read_bytes()
    icl = SHARED / "data" / "rgbd" / "icl_livingroom1"
    for kw, msg in (
            (dict(val_data=str(icl)), "--val-data %s differs from the run being resumed (%s): drop --val-data, or "
                                      "start a new run with another --output" % (icl.resolve(), REDWOOD.resolve())),
            (dict(val_data=str(REDWOOD), val_format="folder"),
             "--val-format folder differs from the run being resumed (redwood): drop --val-format"),
            (dict(val_fraction=0.2), "--val-fraction 0.2 differs from the run being resumed (it validated on "
                                     "--val-data %s)" % REDWOOD.resolve())):
        with pytest.raises(UsageError, match=re.escape(msg)):
            train(_cfg(tmp_path / "v.pt", epochs=2, resume=True, **dict(dict(val_fraction=None), **kw)))
    assert first.resume_path.read_bytes() == before
    # Left out, it is the run's; given again (another spelling of the same folder), accepted.
    r = train(_cfg(tmp_path / "v.pt", epochs=2, resume=True, val_fraction=None))
    assert [h["epoch"] for h in r.history] == [2] and r.history[0]["val_images"] == 5
    assert _start(r.log_path)["config"]["val_data"] == str(REDWOOD.resolve())
    r = train(_cfg(tmp_path / "v.pt", epochs=3, resume=True, val_fraction=None,
                   val_data=str(REDWOOD / ".." / "redwood")))
    assert [h["epoch"] for h in r.history] == [3]


def test_resume_continues_a_custom_log(tmp_path):
    log = tmp_path / "logs" / "mine.jsonl"
    log.parent.mkdir()
    train(_cfg(tmp_path / "c.pt", epochs=1, log=str(log)))
    r = train(_cfg(tmp_path / "c.pt", epochs=2, resume=True))               # no log: the run's
    assert r.log_path == log and not (tmp_path / "c.pt.log.jsonl").exists()
    assert [json.loads(l).get("epoch") for l in log.read_text().splitlines()
            if '"event": "epoch"' in l] == [1, 2]


def test_resume_without_the_best_checkpoint_saves_the_next_epoch(tmp_path):
    first = train(_cfg(tmp_path / "m.pt", epochs=1))
    # The stored best (an RMSE no epoch beats) would keep any later epoch from being saved.
    state = torch.load(str(first.resume_path), map_location="cpu", weights_only=True)
    state["best_metric"] = 0.0
    torch.save(state, str(first.resume_path))
    first.output.unlink()
    r = train(_cfg(tmp_path / "m.pt", epochs=2, resume=True))
    assert r.notes == ["the best checkpoint %s (epoch 1) is missing: epoch 2 is saved as the best, with its card"
                       % first.output]
    assert r.best_epoch == 2 and r.history[0]["best"] and first.output.is_file()
    from meter_edge.cards import read_checkpoint_card
    from meter_edge.weights import sha256_file

    assert read_checkpoint_card(first.output).checkpoint_sha256 == sha256_file(first.output)


# --- a failed or interrupted run: what is kept, what is said ------------------------------------------

def test_a_failed_overwrite_run_leaves_the_previous_run_intact(tmp_path):
    out = tmp_path / "o.pt"
    train(_cfg(out, epochs=1))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == ["o.pt", "o.pt.card.json", "o.pt.log.jsonl", "o.pt.resume"]
    with pytest.raises(UsageError, match="training diverged"):
        train(_cfg(out, epochs=1, lr=1e6, overwrite=True))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before      # the old log too, no temporary
    # A new run writes its log at its name from the start (tail -f follows it), the old one kept
    # under a hidden name beside it until the first checkpoint, then deleted.
    seen = {}

    def on_step(s):
        if s["epoch"] == 1 and s["step"] == 1:
            seen["names"] = sorted(p.name for p in tmp_path.iterdir())
            seen["log"] = (tmp_path / "o.pt.log.jsonl").read_text()

    r = train(_cfg(out, epochs=1, overwrite=True, seed=1), on_step=on_step)
    backups = [n for n in seen["names"] if n not in before]
    assert backups == ["o.pt.log.jsonl.previous"], seen
    assert [json.loads(l)["event"] for l in seen["log"].splitlines()] == ["start"]       # the new run's, in epoch 1
    assert (tmp_path / "o.pt.log.jsonl").read_bytes() != before["o.pt.log.jsonl"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(before)                  # no backup left
    assert [json.loads(l)["event"] for l in r.log_path.read_text().splitlines()] == ["start", "epoch", "end"]


def test_a_new_run_logs_at_the_final_name_from_its_first_epoch(tmp_path):
    out = tmp_path / "n.pt"
    seen = []

    def on_step(s):
        if s["step"] == 1:
            seen.append((s["epoch"], sorted(p.name for p in tmp_path.iterdir()),
                         [json.loads(l)["event"] for l in (tmp_path / "n.pt.log.jsonl").read_text().splitlines()]))

    train(_cfg(out, epochs=2), on_step=on_step)
    assert seen == [(1, ["n.pt.log.jsonl"], ["start"]),
                    (2, ["n.pt", "n.pt.card.json", "n.pt.log.jsonl", "n.pt.resume"], ["start", "epoch"])]


def test_divergence_names_the_stepped_lr(tmp_path, monkeypatch):
    # A loss that turns NaN at epoch 2 (3 steps per epoch): the lr there is 5e-3 x 0.1.
    import meter_edge.train as train_mod

    class NaNLater(train_mod.BalancedLoss):
        calls = 0

        def forward(self, pred, gt, mask=None):
            terms = super().forward(pred, gt, mask)
            NaNLater.calls += 1
            if NaNLater.calls > 3:
                terms["loss"] = terms["loss"] * float("nan")
            return terms

    monkeypatch.setattr(train_mod, "BalancedLoss", NaNLater)
    with pytest.raises(UsageError, match=re.escape("training diverged at epoch 2, step 1 (loss nan at lr 0.0005): "
                                                   "lower --lr (now 0.005)")):
        train(_cfg(tmp_path / "d.pt", epochs=2, lr=5e-3, lr_step_epochs=1))
    assert (tmp_path / "d.pt").is_file()                # epoch 1's checkpoint stays


def test_an_interrupted_run_says_how_to_continue(tmp_path):
    from meter_edge.train import TrainingInterrupted

    def stop_at(epoch):
        def on_step(s):
            if s["epoch"] == epoch:
                raise KeyboardInterrupt
        return on_step

    with pytest.raises(TrainingInterrupted, match=r"^interrupted before the first epoch was saved: nothing of this "
                                                  r"run was kept; run the command again$"):
        train(_cfg(tmp_path / "i.pt", epochs=3), on_step=stop_at(1))
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(TrainingInterrupted) as exc:
        train(_cfg(tmp_path / "i.pt", epochs=3), on_step=stop_at(2))
    assert str(exc.value) == ("interrupted after epoch 1 of 3 (saved in %s): continue with the same command and "
                              "--resume, from epoch 2" % (tmp_path / "i.pt.resume"))
    r = train(_cfg(tmp_path / "i.pt", epochs=3, resume=True))
    assert [h["epoch"] for h in r.history] == [2, 3]
    # --resume refuses --weights and --overwrite: the advice says to drop them.
    with pytest.raises(TrainingInterrupted) as exc:
        train(_cfg(tmp_path / "i.pt", epochs=3, overwrite=True, weights=str(r.output)), on_step=stop_at(2))
    assert str(exc.value) == ("interrupted after epoch 1 of 3 (saved in %s): continue with the same command with "
                              "--resume instead of --weights %s, without --overwrite, from epoch 2"
                              % (tmp_path / "i.pt.resume", r.output))
    with pytest.raises(TrainingInterrupted) as exc:
        train(_cfg(tmp_path / "i.pt", epochs=3, overwrite=True), on_step=stop_at(2))
    assert str(exc.value).endswith("continue with the same command with --resume, without --overwrite, from epoch 2")
    with pytest.raises(TrainingInterrupted) as exc:       # a resumed run: the same command again
        train(_cfg(tmp_path / "i.pt", epochs=4, resume=True), on_step=stop_at(3))
    assert str(exc.value).endswith("(saved in %s): continue with the same command again, from epoch 3"
                                   % (tmp_path / "i.pt.resume"))


def test_the_cli_prints_the_interruption_line(tmp_path, monkeypatch):
    import meter_edge.train as train_mod

    def interrupted(cfg, **kw):
        raise train_mod.TrainingInterrupted("interrupted after epoch 4 of 9 (saved in x.resume): continue with the "
                                            "same command and --resume, from epoch 5")

    monkeypatch.setattr(train_mod, "train", interrupted)
    r = _train_cli(REDWOOD, tmp_path / "x.pt", fmt="redwood")
    assert r.exit_code == 130 and r.stderr == ("error: interrupted after epoch 4 of 9 (saved in x.resume): continue "
                                               "with the same command and --resume, from epoch 5\n")


def test_a_rank_after_rank_0_failed_stops_with_one_line(tmp_path, monkeypatch):
    # Stand-in for a 2-process run whose rank 0 failed: this process is rank 1, and its first
    # collective op (the all_reduce of the epoch's loss sums) gets gloo's error.
    import meter_edge.train as train_mod

    def closed(*a, **k):
        raise torch.distributed.DistBackendError("[gloo/transport/tcp/pair.cc:534] Connection closed by peer")

    monkeypatch.setattr(train_mod, "_distribute", lambda model, procs: model)     # no process group to wrap in
    for rank, code in ((1, 1), (0, None)):
        monkeypatch.setattr(train_mod, "_start_processes",
                            lambda cfg, rank=rank: train_mod._Procs(2, rank, rank, torch.device("cpu")))
        monkeypatch.setattr(train_mod.dist, "all_reduce", closed)
        out = tmp_path / ("r%d.pt" % rank)
        r = _train_cli(REDWOOD, out, "--batch-size", "2", fmt="redwood", variant="xxs")
        if code is not None:
            assert r.exit_code == code, r.output
            assert r.stderr == "error: rank 1 stopped: rank 0 failed (see its error)\n"
        else:                                            # rank 0 reports the error itself
            assert isinstance(r.exception, torch.distributed.DistBackendError)
        assert not out.exists()


def test_a_rank_after_rank_0_failed_knows_a_lost_peer_from_other_errors(tmp_path, monkeypatch):
    # On rank 1: a RuntimeError that shows a lost connection is rank 0 gone (one line); any other
    # RuntimeError in forward/backward is this rank's own and propagates as it is.
    import meter_edge.train as train_mod

    monkeypatch.setattr(train_mod, "_distribute", lambda model, procs: model)
    monkeypatch.setattr(train_mod, "_start_processes", lambda cfg: train_mod._Procs(2, 1, 1, torch.device("cpu")))
    for message, lost in (("[../third_party/gloo/gloo/transport/tcp/pair.cc:598] Connection reset by peer", True),
                          ("NCCL error: unhandled system error, Broken pipe", True),
                          ("mat1 and mat2 shapes cannot be multiplied (2x3 and 4x5)", False)):
        def fails(self, *a, message=message, **k):
            raise RuntimeError(message)

        monkeypatch.setattr(train_mod.BalancedLoss, "forward", fails)
        out = tmp_path / "r.pt"
        r = _train_cli(REDWOOD, out, "--batch-size", "2", fmt="redwood")
        if lost:
            assert r.exit_code == 1 and r.stderr == "error: rank 1 stopped: rank 0 failed (see its error)\n", r.output
        else:
            assert type(r.exception) is RuntimeError and str(r.exception) == message
        assert not out.exists()


def test_train_help_names_the_loss_weights_and_validation_crops():
    r = runner.invoke(app, ["train", "--help"], terminal_width=200)
    text = " ".join(r.output.split())
    assert r.exit_code == 0
    assert "the balanced loss (lambda1 0.5, lambda2 = lambda3 = 100 for cm (nyu), 10 for dm (kitti))" in text
    assert "(crop, as eval: nyu for nyu-mat, nyu-csv; garg for kitti; none for folder, icl, redwood, tum, sun, " \
           "nyu-raw)" in text
    assert "After Ctrl-C, the same command with --resume (instead of --weights, and without --overwrite) " \
           "continues from the next epoch." in text


def test_training_counts_the_depth_evaluation_counts(tmp_path):
    # Half the image at 0.5 mm (at or below the card's 1 mm: invalid, as eval has it), half at 1 m.
    from meter_edge.train import TrainingSet, _test_card

    root = tmp_path / "d"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    cv2.imwrite(str(root / "rgb" / "0.png"), np.full((64, 64, 3), 128, np.uint8))
    depth = np.full((64, 64), 2000, np.uint16)
    depth[:, :32] = 1
    cv2.imwrite(str(root / "depth" / "0.png"), depth)
    ts = TrainingSet(open_dataset(root, "folder", depth_scale=2000), [0], _test_card("nyu"), None)
    _, target, mask = ts[0]
    assert mask.shape == (1, 16, 16)
    assert not mask[0, :, :8].any() and mask[0, :, 8:].all()
    np.testing.assert_allclose(target[0, :, 8:].numpy(), 100.0)            # 1 m in cm


def test_a_failed_first_checkpoint_changes_none_of_the_run_files(tmp_path, monkeypatch):
    # The best checkpoint and its card written, then the resume file fails (a full disk): none of
    # the three is renamed into place, so --overwrite leaves the earlier run whole and a new run
    # leaves nothing.
    import meter_edge.train as train_mod


    out = tmp_path / "o.pt"
    train(_cfg(out, epochs=1))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    real = train_mod._torch_save

    def resume_fails(obj, tmp, path):
        if str(path).endswith(".resume"):
            raise OutputError("cannot write %s (No space left on device): is the disk full?" % path)
        real(obj, tmp, path)

    monkeypatch.setattr(train_mod, "_torch_save", resume_fails)
    with pytest.raises(OutputError, match="o.pt.resume"):
        train(_cfg(out, epochs=1, overwrite=True, seed=1))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    fresh = tmp_path / "new"
    fresh.mkdir()
    with pytest.raises(OutputError):
        train(_cfg(fresh / "n.pt", epochs=1))
    assert list(fresh.iterdir()) == []


def test_a_log_set_aside_by_a_killed_run_is_not_overwritten(tmp_path):
    out = tmp_path / "o.pt"
    train(_cfg(out, epochs=1))
    (tmp_path / "o.pt.log.jsonl.previous").write_text("the earlier run's log\n")   # as a SIGKILL leaves it
    with pytest.raises(OutputError, match=r"o\.pt\.log\.jsonl\.previous exists: the log of an earlier run, set "
                                          r"aside by a run that did not finish; move it back to o\.pt\.log\.jsonl"):
        train(_cfg(out, epochs=1, overwrite=True))
    assert (tmp_path / "o.pt.log.jsonl.previous").read_text() == "the earlier run's log\n"


def test_config_numbers_of_a_library_caller_are_checked_once(tmp_path):
    from meter_edge.train import _typed_config

    cfg = _typed_config(TrainConfig("d", "folder", "xxs", "o.pt", epochs="3", batch_size=16.0, lr="1e-4"))
    assert (cfg.epochs, cfg.batch_size, cfg.lr) == (3, 16, 1e-4) and isinstance(cfg.epochs, int)
    with pytest.raises(UsageError, match=r"^--epochs 'ten' is not a whole number$"):
        train(TrainConfig(str(tmp_path), "folder", "xxs", str(tmp_path / "o.pt"), epochs="ten"))
    with pytest.raises(UsageError, match=r"^--lr 'fast' is not a number$"):
        train(TrainConfig(str(tmp_path), "folder", "xxs", str(tmp_path / "o.pt"), lr="fast"))


def _redwood_copy(dst, frames):
    for sub, ext in (("rgb", ".jpg"), ("depth", ".png")):
        (dst / sub).mkdir(parents=True)
        for f in frames:
            os.symlink(str(REDWOOD / sub / (f + ext)), str(dst / sub / (f + ext)))
    return dst


def test_resume_refuses_other_pairs_but_not_moved_data(tmp_path):
    # The held-out split is drawn from the pairs and the stored best RMSE was measured on it: a
    # resume on a folder with other pairs is refused; the same pairs elsewhere are not.
    first = train(_cfg(tmp_path / "p.pt", epochs=1, val_fraction=0.2, batch_size=4))
    run = load_resume_state(first.resume_path, "test")["run"]
    assert run["pairs"]["count"] == 5 and run["data"] == str(REDWOOD.resolve())
    before = first.resume_path.read_bytes()
    fewer = _redwood_copy(tmp_path / "fewer", ["00000", "00001", "00002", "00003"])
    other = _redwood_copy(tmp_path / "other", ["00000", "00001", "00002", "00003"])
    os.symlink(str(REDWOOD / "rgb" / "00004.jpg"), str(other / "rgb" / "00009.jpg"))
    os.symlink(str(REDWOOD / "depth" / "00004.png"), str(other / "depth" / "00009.png"))
    for data, msg in ((fewer, "--data %s holds 4 pairs, the run being resumed trained on 5 (%s): resume on that "
                              "data, or start a new run with another --output" % (fewer, REDWOOD.resolve())),
                      (other, "--data %s holds other pairs than the run being resumed (5 pairs, other names) (%s)"
                              % (other, REDWOOD.resolve()))):
        with pytest.raises(UsageError, match=re.escape(msg)):
            train(_cfg(tmp_path / "p.pt", data=str(data), epochs=2, val_fraction=None, batch_size=None,
                       resume=True))
    assert first.resume_path.read_bytes() == before
    moved = _redwood_copy(tmp_path / "moved", ["00000", "00001", "00002", "00003", "00004"])
    r = train(_cfg(tmp_path / "p.pt", data=str(moved), epochs=2, val_fraction=None, batch_size=None, resume=True))
    assert [h["epoch"] for h in r.history] == [2] and r.history[0]["samples"] == 4


def test_resume_without_stored_pairs_on_too_few_pairs_names_the_resume(tmp_path):
    # A resume file from before the pairs were stored keeps its batch size: on a folder with fewer
    # pairs the message says to resume on the run's data, not to pass a --batch-size it would refuse.
    first = train(_cfg(tmp_path / "q.pt", epochs=1, val_fraction=None, batch_size=4))
    state = torch.load(str(first.resume_path), map_location="cpu", weights_only=True)
    del state["run"]["pairs"], state["run"]["data"]
    torch.save(state, str(first.resume_path))
    few = _redwood_copy(tmp_path / "few", ["00000", "00001", "00002"])
    msg = ("batch size 4 of the run being resumed is larger than the 2 training pairs in %s: resume on the run's "
           "data, or start a new run with another --output" % few)
    with pytest.raises(UsageError, match="^" + re.escape(msg) + "$"):
        train(_cfg(tmp_path / "q.pt", data=str(few), epochs=2, val_fraction=None, batch_size=None, resume=True))


def test_resume_of_a_single_pair_run_from_a_moved_folder(tmp_path):
    # a folder holding one pair (SUN's layout) names that pair after the folder: moved and renamed,
    # it is still the run's data (only the count is compared)
    sun = SHARED / "data" / "rgbd" / "sun"
    folders = []
    for name in ("one", "elsewhere"):
        (tmp_path / name).mkdir()
        for f in ("rgb.jpg", "depth.png"):
            os.symlink(str(sun / f), str(tmp_path / name / f))
        folders.append(tmp_path / name)
    kw = dict(format="sun", val_fraction=None, dataset_options={})
    first = train(_cfg(tmp_path / "s.pt", data=str(folders[0]), epochs=1, batch_size=1, **kw))
    assert load_resume_state(first.resume_path, "test")["run"]["pairs"]["count"] == 1
    r = train(_cfg(tmp_path / "s.pt", data=str(folders[1]), epochs=2, batch_size=None, resume=True, **kw))
    assert [h["epoch"] for h in r.history] == [2]


def test_a_kitti_val_data_reads_its_own_list_not_the_training_one(tmp_path):
    """--list names --data's frames; a --val-data folder (or list file) brings its own list, and
    --depth-root (KITTI's annotated depth, train/ and val/) serves both."""
    from meter_edge.cards import official_card
    from meter_edge.train import _split_data

    drive = "2011_09_26/2011_09_26_drive_0002_sync"
    gt = tmp_path / "gt" / "train" / "2011_09_26_drive_0002_sync" / "proj_depth" / "groundtruth" / "image_02"
    for frame in (69, 70, 71):
        rgb = np.random.default_rng(frame).integers(0, 256, (12, 40, 3), dtype=np.uint8)
        (tmp_path / "raw" / drive / "image_02" / "data").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "raw" / drive / "image_02" / "data" / ("%010d.png" % frame)), rgb)
        depth = np.zeros((12, 40), np.uint16)
        depth[6:, ::3] = 256 * 20
        gt.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(gt / ("%010d.png" % frame)), depth)
    (tmp_path / "train.txt").write_text("%s 69 l\n%s 70 l\n" % (drive, drive))
    val = tmp_path / "val"
    val.mkdir()
    (val / "2011_09_26").symlink_to(tmp_path / "raw" / "2011_09_26")
    (val / "val.txt").write_text("%s 71 l\n" % drive)
    options = {"list_file": str(tmp_path / "train.txt"), "depth_root": str(tmp_path / "gt")}
    data = open_dataset(tmp_path / "raw", "kitti", **options)
    card = official_card("xxs", "kitti")
    for val_data in (val, val / "val.txt"):
        cfg = TrainConfig(data=str(tmp_path / "raw"), format="kitti", variant="xxs", output=str(tmp_path / "o.pt"),
                          batch_size=1, val_data=str(val_data), dataset_options=options)
        train_idx, held = _split_data(cfg, data, "kitti", card, [])
        assert train_idx == [0, 1] and len(held) == 1 and held.names == [data.names[0].replace("69", "71")]


@pytest.mark.parametrize("change,words", [
    (dict(seed=-1), "--seed must be in 0..4294967295, got -1"),
    (dict(seed=2 ** 64 - 1), "--seed must be in 0..4294967295, got 18446744073709551615"),
    (dict(betas=(0.9, 1.5)), "Adam's betas must be two numbers in [0, 1), got (0.9, 1.5)"),
    (dict(weight_decay=-1.0), "the weight decay must be 0 or more, got -1.0"),
    (dict(lr_gamma=0.0), "the lr gamma must be positive, got 0.0"),
])
def test_optimizer_and_seed_values_are_one_line_before_the_data(tmp_path, monkeypatch, change, words):
    import meter_edge.train as train_mod

    monkeypatch.setattr(train_mod, "open_dataset", lambda *a, **k: pytest.fail("opened the data before refusing"))
    cfg = TrainConfig(data=str(tmp_path), format="folder", variant="test", output=str(tmp_path / "o.pt"), **change)
    with pytest.raises(UsageError) as exc:
        train(cfg)
    assert str(exc.value) == words and list(tmp_path.iterdir()) == []


def test_loss_weights_that_cannot_train_are_refused():
    from meter_edge.loss_weights import LossWeights

    with pytest.raises(UsageError, match=r"^loss weight lambda1 divides the gradient term: it must be positive, got 0$"):
        LossWeights(0, 1, 1)
    with pytest.raises(UsageError, match="lambda2 and lambda3 .* must be 0 or more, got -1 and 1"):
        LossWeights(0.5, -1, 1)
    with pytest.raises(UsageError, match="finite numbers"):
        LossWeights(0.5, float("nan"), 1)
    assert LossWeights(0.5, 0, 0).lambda2 == 0                       # a term switched off is allowed


def test_train_takes_a_nyu_mat_subset_with_indices(tmp_path):
    """--indices picks the images of --data (splits.mat's 1-based trainNdxs), as eval's does."""
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(0)
    with h5py.File(str(tmp_path / "nyu_depth_v2_labeled.mat"), "w") as f:
        f["images"] = rng.integers(0, 256, (4, 64, 64, 3), dtype=np.uint8).transpose(0, 3, 2, 1)
        f["depths"] = rng.uniform(0.5, 9.0, (4, 64, 64)).astype(np.float32).transpose(0, 2, 1)
    (tmp_path / "train_idx.txt").write_text("1\n3\n4\n")
    r = _train_cli(tmp_path / "nyu_depth_v2_labeled.mat", tmp_path / "m.pt", "--indices", str(tmp_path / "train_idx.txt"),
                   "--val-fraction", "0", "--json", fmt="nyu-mat")
    assert r.exit_code == 0, r.output
    start = [json.loads(l) for l in (tmp_path / "m.pt.log.jsonl").read_text().splitlines()][0]
    assert start["train_pairs"] == 3 and start["val_pairs"] == 3
    r = _train_cli(REDWOOD, tmp_path / "x.pt", "--indices", str(tmp_path / "train_idx.txt"), fmt="redwood")
    assert r.exit_code == 2 and "does not take --indices" in r.stderr
