"""`meter-edge infer` end to end: real exported models, real images, videos made here."""
import json
import os
import shutil
import subprocess
import tempfile
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from meter_edge.cli import app
from meter_edge.runtime.io import read_depth_png, read_image
from meter_edge.runtime.pointcloud import read_ply, resolve_intrinsics
from meter_edge.runtime.preprocess import cv2
from conftest import cardless_copy

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
NYU_TEST = DATA / "images" / "nyu_test"
IMG1 = NYU_TEST / "1_image.png"
runner = CliRunner()


def infer(*args, env=None):
    return runner.invoke(app, ["infer", *[str(a) for a in args]], env=env)


def cli(*args, cwd=None, env=None, prefix=()):
    """A real `python -m meter_edge infer ...` process, as a user types it, by default in an
    empty folder (so a developer's own ./export/ never changes what the test sees)."""
    full_env = dict(os.environ, **(env or {}))
    return subprocess.run([*prefix, sys.executable, "-m", "meter_edge", "infer", *[str(a) for a in args]],
                          capture_output=True, text=True, cwd=str(cwd or tempfile.mkdtemp(prefix="meter_cwd_")),
                          env=full_env, timeout=120)


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in stderr, stderr
    return lines[0]


def no_partials(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if ".part" in p.name]


@pytest.fixture
def folder_with_bad_files(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    for name in ("1_image.png", "11_image.png"):
        (d / name).symlink_to(NYU_TEST / name)  # real images, linked (not copied into the project)
    (d / "empty.png").write_bytes(b"")
    (d / "cut.jpg").write_bytes((DATA / "rgbd" / "icl_livingroom1" / "rgb" / "00000.jpg").read_bytes()[:3000])
    (d / "readme.txt").write_text("not an image, and not listed: wrong extension")
    return d


def test_sample_image_as_a_user_types_it(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    r = cli("--sample", "--model", nyu_xxs_onnx, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "wrote 1 of 1 inputs" in r.stdout and "fps" not in r.stderr
    assert "model: %s (METER-xxs, nyu card, 192x256, output in cm, cap 10 m)" % nyu_xxs_onnx in r.stderr
    depth = np.load(out / "sample_room.npy")
    assert depth.dtype == np.float32 and depth.shape == (480, 640)
    assert 1e-3 <= depth.min() and depth.max() <= 10.0
    # npy vs 16-bit PNG: the same map within 1 mm.
    png = read_depth_png(out / "sample_room_depth.png")
    assert np.isfinite(png).all() and np.abs(png - depth).max() <= 0.001
    color = read_image(out / "sample_room_color.png")
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    # The synthetic room: the back wall (image centre, 5.6 m) is farther than the red box (1.9 m).
    assert depth[150:250, 250:400].mean() > depth[390:460, 300:380].mean()


def test_folder_run_skips_bad_files_and_exits_1(nyu_xxs_onnx, folder_with_bad_files, tmp_path):
    out = tmp_path / "out"
    r = infer(folder_with_bad_files, "--model", nyu_xxs_onnx, "-o", out)
    assert r.exit_code == 1, r.output
    assert "skipped: %s is empty (0 bytes)" % (folder_with_bad_files / "empty.png") in r.stderr
    assert "skipped: %s is truncated" % (folder_with_bad_files / "cut.jpg") in r.stderr
    assert "wrote 2 of 4 inputs (2 failed)" in r.stdout
    names = sorted(p.name for p in out.iterdir())
    assert names == ["11_image.npy", "11_image_color.png", "11_image_depth.png",
                     "1_image.npy", "1_image_color.png", "1_image_depth.png"]
    assert no_partials(out)


def test_json_report(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    r = infer(str(NYU_TEST / "1*.png"), "--model", nyu_xxs_onnx, "-o", out, "--json", "--range", "image",
              "--upsampling", "nearest", "--threads", "1", "--providers", "cpu")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["count"] == d["ok"] == 4 and d["failed"] == 0 and d["exit_code"] == 0  # 1, 11, 119, 140
    assert d["card"]["output_unit"] == "cm" and d["providers"] == ["CPUExecutionProvider"]
    assert d["fps"] > 0 and set(d["mean_ms"]) == {"decode", "preprocess", "inference", "postprocess", "write"}
    item = d["items"][0]
    assert item["size_hw"] == [480, 640] and 0 < item["depth_min_m"] < item["depth_max_m"] <= 10
    assert Path(item["outputs"]["npy"]).parent == out
    depth = np.load(item["outputs"]["npy"])
    color = read_image(item["outputs"]["color_png"])
    # --range image: the nearest pixel gets plasma's brightest colour.
    r0, c0 = np.unravel_index(np.argmin(depth), depth.shape)
    assert tuple(color[r0, c0]) == (240, 249, 33)


def test_infer_bench_and_eval_describe_the_model_alike(nyu_xxs_onnx, tmp_path):
    """Scripts read `model` the same way from every command's --json: one object whose first keys
    come from the card (ModelCard.summary), each command adding its own after them."""
    core = {"path": str(nyu_xxs_onnx), "variant": "xxs", "dataset": "nyu", "input_size": [192, 256],
            "precision": "fp32", "checkpoint": "nyu-xxs"}
    runs = {
        "infer": ["infer", str(IMG1), "--model", str(nyu_xxs_onnx), "-o", str(tmp_path / "o"), "--threads", "1"],
        "bench": ["bench", "--profile", "host", "--model", str(nyu_xxs_onnx), "--runs", "2", "--warmup", "1",
                  "--threads", "1"],
        "eval": ["eval", "--data", str(DATA / "rgbd" / "tum"), "--format", "tum", "--model", str(nyu_xxs_onnx),
                 "--threads", "1"],
    }
    for name, args in runs.items():
        r = runner.invoke(app, args + ["--json"])
        assert r.exit_code == 0, (name, r.output)
        model = json.loads(r.stdout)["model"]
        assert {k: model[k] for k in core} == core, name
        assert list(model)[:len(core)] == list(core), name


def test_side_by_side_and_pointcloud(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", out, "--side-by-side", "--pointcloud", "--ply-stride", "2")
    assert r.exit_code == 0, r.output
    assert read_image(out / "1_image_side.png").shape == (480, 1280, 3)
    xyz, rgb = read_ply(out / "1_image.ply")
    assert xyz.shape == (240 * 320, 3)
    depth = np.load(out / "1_image.npy")
    from meter_edge.cards import official_card

    cam = resolve_intrinsics(official_card("xxs", "nyu"), (640, 480))  # the NYU camera, at 640x480
    k = 100 * 320 + 150  # row 200, column 300 of the full image (stride 2)
    z = depth[200, 300]
    np.testing.assert_allclose(xyz[k], [(300 - cam.cx) * z / cam.fx, (200 - cam.cy) * z / cam.fy, z], rtol=1e-5)
    assert rgb[k].tolist() == read_image(IMG1)[200, 300].tolist()
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2", "--pointcloud", "--fx", "600", "--cx", "320",
              "--cy", "240")
    xyz2, _ = read_ply(tmp_path / "o2" / "1_image.ply")
    z0 = np.load(tmp_path / "o2" / "1_image.npy")[0, 0]
    np.testing.assert_allclose(xyz2[0], [(0 - 320) * z0 / 600, (0 - 240) * z0 / 600, z0], rtol=1e-5)


def test_kitti_model_and_16bit_gray_rgba_inputs(kitti_xxs_onnx, tmp_path):
    src = read_image(DATA / "images" / "street.jpg")
    cv2.imwrite(str(tmp_path / "gray.png"), cv2.cvtColor(src, cv2.COLOR_RGB2GRAY))
    cv2.imwrite(str(tmp_path / "rgba.png"), cv2.cvtColor(np.dstack([src, np.full(src.shape[:2], 255, np.uint8)]),
                                                         cv2.COLOR_RGBA2BGRA))
    cv2.imwrite(str(tmp_path / "deep.png"), cv2.cvtColor(src.astype(np.uint16) * 257, cv2.COLOR_RGB2BGR))
    out = tmp_path / "out"
    r = infer(DATA / "images" / "street.jpg", tmp_path / "gray.png", tmp_path / "rgba.png", tmp_path / "deep.png",
              "--model", kitti_xxs_onnx, "-o", out)
    assert r.exit_code == 0, r.output
    assert "note: %s: grayscale input replicated" % (tmp_path / "gray.png") in r.stderr
    assert "note: %s: alpha channel dropped" % (tmp_path / "rgba.png") in r.stderr
    assert "note: %s: 16-bit input" % (tmp_path / "deep.png") in r.stderr
    street = np.load(out / "street.npy")
    assert street.shape == (235, 638) and street.max() <= 80.0
    np.testing.assert_array_equal(np.load(out / "rgba.npy"), street)
    # 16 bits are resized in float, 8 bits in uint8 (the official recipe): within 2 %.
    np.testing.assert_allclose(np.load(out / "deep.npy"), street, rtol=0.02)
    # KITTI's far range does not fit a uint16 of millimetres beyond 65.535 m: 0 there, exact elsewhere.
    png = read_depth_png(out / "street_depth.png")
    ok = street <= 65.535
    assert np.isnan(png[~ok]).all() and np.abs(png[ok] - street[ok]).max() <= 0.001


def make_video(path, n=5, size=(320, 240)):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    for p in sorted(NYU_TEST.glob("*.png"))[:n]:
        w.write(cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA))
    w.release()
    return path


def count_frames(path):
    cap = cv2.VideoCapture(str(path))
    n, size = 0, None
    while True:
        ok, f = cap.read()
        if not ok:
            return n, size
        n, size = n + 1, f.shape


def test_video_gives_an_output_video_and_frames(nyu_xxs_onnx, tmp_path):
    video = make_video(tmp_path / "clip.avi")
    out = tmp_path / "out"
    r = infer(video, "--model", nyu_xxs_onnx, "-o", out, "--side-by-side", "--frames", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["frames"] == 5 and d["items"][0]["frames"] == 5
    assert count_frames(out / "clip_color.avi") == (5, (240, 320, 3))
    assert count_frames(out / "clip_side.avi") == (5, (240, 640, 3))
    frames = sorted(p.name for p in (out / "clip_frames").iterdir())
    assert frames[:4] == ["000000.npy", "000000_color.png", "000000_depth.png", "000000_side.png"]
    assert len(frames) == 5 * 4
    assert np.load(out / "clip_frames" / "000004.npy").shape == (240, 320)
    assert no_partials(out)
    r = infer(video, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2", "--max-frames", "2")
    assert r.exit_code == 0 and count_frames(tmp_path / "o2" / "clip_color.avi")[0] == 2
    assert "wrote 1 of 1 inputs, 2 frames" in r.stdout
    assert d["items"][0].get("notes", []) == []        # 4:3 into the 4:3 model


def test_a_wide_video_gets_the_squeezed_note(nyu_xxs_onnx, tmp_path):
    video = make_video(tmp_path / "wide.avi", n=2, size=(320, 96))
    r = infer(video, "--model", nyu_xxs_onnx, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["items"][0]["notes"] == [
        "a 96x320 input (HxW, aspect 3.33) is resized to the model's 192x256 (aspect 1.33), squeezed 2.5x: its "
        "depth is less reliable; crop it to the model's aspect, or export at an --input-size of this camera's aspect"]


def test_default_output_folder_is_new_and_printed(nyu_xxs_onnx, tmp_path):
    r1 = cli(IMG1, "--model", nyu_xxs_onnx, cwd=tmp_path)
    r2 = cli(IMG1, "--model", nyu_xxs_onnx, cwd=tmp_path)
    assert r1.returncode == r2.returncode == 0, r1.stderr + r2.stderr
    made = sorted(p for p in tmp_path.iterdir() if p.name.startswith("depth-"))
    assert len(made) == 2  # a second run never writes into the first one's folder
    for d in made:
        assert "output: %s" % d in (r1.stderr + r2.stderr)
        assert (d / "1_image.npy").is_file()


def test_variant_uses_the_cached_export_or_says_how(nyu_xxs_onnx, tmp_path):
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    (home / "models" / "nyu-xxs.onnx").symlink_to(nyu_xxs_onnx)
    r = infer(IMG1, "--variant", "xxs", "--dataset", "nyu", "-o", tmp_path / "out",
              env={"METER_EDGE_HOME": str(home)})
    assert r.exit_code == 0, r.output
    assert "model: %s" % (home / "models" / "nyu-xxs.onnx") in r.stderr
    # A device: no torch, nothing cached -> one line saying how to export on a host.
    code = ("import sys; sys.modules['torch'] = None; sys.argv = ['meter-edge'] + sys.argv[1:]\n"
            "from meter_edge.cli import main; main()")
    p = subprocess.run([sys.executable, "-c", code, "infer", str(IMG1), "--variant", "xxs", "--dataset", "kitti"],
                       capture_output=True, text=True, cwd=str(tmp_path), env=dict(os.environ, METER_EDGE_HOME=str(home)))
    line = one_error_line(p.stderr)
    assert p.returncode == 2
    assert "no exported kitti-xxs model" in line and "torch is not installed here" in line
    assert "meter-edge export --variant xxs --dataset kitti" in line
    r = infer(IMG1)
    assert r.exit_code == 2 and "which model? pass --model" in r.stderr


def test_cardless_onnx_needs_explicit_description(nyu_xxs_onnx, tmp_path):
    bare = cardless_copy(nyu_xxs_onnx, tmp_path / "plain.onnx")
    r = cli(IMG1, "--model", bare, "-o", tmp_path / "a")
    line = one_error_line(r.stderr)
    assert r.returncode == 2 and line.endswith(
        "has no meter-edge model card: re-export it with `meter-edge export`, pass --dataset nyu|kitti for a model "
        "fed and read as that dataset's official ones, or describe it with --normalize standardize|unit|imagenet, "
        "--unit m|dm|cm|mm")
    assert not (tmp_path / "a").exists()  # nothing created for a failed run
    r = infer(IMG1, "--model", bare, "-o", tmp_path / "d", "--dataset", "nyu")
    assert r.exit_code == 0, r.output
    r = infer(IMG1, "--model", bare, "-o", tmp_path / "b", "--input-size", "192x256", "--normalize", "standardize",
              "--unit", "cm", "--depth-cap", "10")
    assert r.exit_code == 0, r.output
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "c")
    np.testing.assert_array_equal(np.load(tmp_path / "b" / "1_image.npy"), np.load(tmp_path / "c" / "1_image.npy"))


def bad_input_cases(tmp_path, nyu_xxs_onnx):
    (tmp_path / "empty.png").write_bytes(b"")
    data = IMG1.read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 3])
    (tmp_path / "text.png").write_text("hello")
    (tmp_path / "noimages").mkdir()
    (tmp_path / "noimages" / "a.txt").write_text("x")
    (tmp_path / "junk.avi").write_bytes(b"\x00junk" * 100)
    make_video(tmp_path / "clip.avi", n=2)
    (tmp_path / "fake.onnx").write_bytes(b"\x08\x07 not onnx")
    m = ["--model", nyu_xxs_onnx]
    return [
        ([tmp_path / "missing.png", *m], "missing.png does not exist"),
        ([tmp_path / "empty.png", *m], "empty.png is empty (0 bytes)"),
        ([tmp_path / "cut.png", *m], "cut.png is truncated"),
        ([tmp_path / "text.png", *m], "text.png is not an image OpenCV can decode"),
        ([tmp_path / "noimages", *m], "noimages has no images"),
        ([str(tmp_path / "*.jpeg"), *m], "no file matches"),
        ([tmp_path / "junk.avi", *m], "cannot open %s: not a video" % (tmp_path / "junk.avi")),
        (["--camera", "99", *m], "cannot open camera 99"),
        ([IMG1, "--model", tmp_path / "fake.onnx"], "failed:Protobuf parsing failed.)"
                                                    ": re-export it with `meter-edge export`"),
        ([IMG1, "--model", tmp_path / "nope.onnx"], "nope.onnx does not exist"),
        ([IMG1, "--model", nyu_xxs_onnx, "--variant", "xxs"], "give --model or --variant, not both"),
        ([IMG1, *m, "--max-frames", "3"], "--max-frames applies to a video"),
        ([IMG1, *m, "--frames"], "--frames applies to a video"),
        ([tmp_path / "clip.avi", *m, "--pointcloud"], "one PLY per frame: add --frames"),
        ([IMG1, *m, "-o", IMG1], "exists and is not a folder"),
    ]


def test_every_bad_input_is_one_line_and_exit_2(nyu_xxs_onnx, tmp_path):
    for args, message in bad_input_cases(tmp_path, nyu_xxs_onnx):
        r = infer(*args, "-o", tmp_path / "out") if "-o" not in args else infer(*args)
        assert r.exit_code == 2, (args, r.output)
        assert "Traceback" not in r.output
        err = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        assert len(err) == 1 and message in err[0], (args, r.stderr)
        assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_bad_input_through_a_real_process(nyu_xxs_onnx, tmp_path):
    (tmp_path / "empty.jpg").write_bytes(b"")
    r = cli(tmp_path / "empty.jpg", "--model", nyu_xxs_onnx, "-o", tmp_path / "out")
    assert r.returncode == 2 and one_error_line(r.stderr).endswith("empty.jpg is empty (0 bytes): re-copy or "
                                                                  "re-save the image")
    r = cli("--camera", "99", "--model", nyu_xxs_onnx, "-o", tmp_path / "out")
    assert r.returncode == 2 and "cannot open camera 99" in one_error_line(r.stderr)
    r = cli("--camera", "-1", "--model", nyu_xxs_onnx, "-o", tmp_path / "out")  # OpenCV crashed on -1
    assert r.returncode == 2 and r.stderr.splitlines() == [
        "error: --camera takes a device index, 0 or more (0 for /dev/video0; ls /dev/video* lists them), got -1"]
    assert not (tmp_path / "out").exists()


def test_existing_outputs_need_overwrite(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    assert infer(IMG1, "--model", nyu_xxs_onnx, "-o", out).exit_code == 0
    before = (out / "1_image.npy").stat().st_mtime_ns
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", out, "--pointcloud")
    assert r.exit_code == 2
    assert "1_image.npy exists (and 2 more outputs): pass --overwrite" in r.stderr
    assert not (out / "1_image.ply").exists() and (out / "1_image.npy").stat().st_mtime_ns == before
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", out, "--overwrite", "--pointcloud")
    assert r.exit_code == 0 and (out / "1_image.ply").is_file()


def test_a_folder_in_place_of_an_output_file_is_refused_even_with_overwrite(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    (out / "1_image_depth.png").mkdir(parents=True)
    for extra in ((), ("--overwrite",)):
        r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", out, *extra)
        assert r.exit_code == 2 and r.stderr.strip().splitlines() == [
            "error: %s is a folder where an output file goes: move it away or choose another --output-dir"
            % (out / "1_image_depth.png")]
        assert [p.name for p in out.iterdir()] == ["1_image_depth.png"]
    video = make_video(tmp_path / "clip.avi", size=(64, 48))
    (out / "clip_frames").write_bytes(b"")
    r = infer(video, "--model", nyu_xxs_onnx, "-o", out, "--frames", "--overwrite")
    assert r.exit_code == 2 and r.stderr.strip().splitlines() == [
        "error: %s is a file where the per-frame folder goes: move it away or choose another --output-dir"
        % (out / "clip_frames")]


def test_an_output_that_is_an_input_is_refused_even_with_overwrite(nyu_xxs_onnx, tmp_path):
    # a.png's colour map is a_color.png, which is the other input here: --overwrite would destroy it
    import shutil

    shutil.copy(IMG1, tmp_path / "a.png")
    shutil.copy(IMG1, tmp_path / "a_color.png")
    before = (tmp_path / "a_color.png").read_bytes()
    for extra in ((), ("--overwrite",)):
        r = infer(tmp_path / "a.png", tmp_path / "a_color.png", "--model", nyu_xxs_onnx, "-o", tmp_path, *extra)
        assert r.exit_code == 2 and r.stderr.strip().splitlines() == [
            "error: %s is an input, and the output a_color.png of %s would replace it: choose another --output-dir"
            % (tmp_path / "a_color.png", tmp_path / "a.png")]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "a_color.png"]
        assert (tmp_path / "a_color.png").read_bytes() == before


def test_overwrite_removes_the_frames_of_a_longer_run_and_nothing_else(nyu_xxs_onnx, tmp_path):
    video = make_video(tmp_path / "clip.avi", size=(64, 48))
    out = tmp_path / "out"
    assert infer(video, "--model", nyu_xxs_onnx, "-o", out, "--frames").exit_code == 0
    frames = out / "clip_frames"
    assert len(list(frames.iterdir())) == 5 * 3
    mine = ["notes.txt", "1234.npy", "000001.npy.bak", "keep_000002.npy"]
    for name in mine:
        (frames / name).write_bytes(b"mine")
    r = infer(video, "--model", nyu_xxs_onnx, "-o", out, "--frames", "--overwrite", "--max-frames", "2", "--json")
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in frames.iterdir()) == sorted(
        mine + ["%06d%s" % (k, s) for k in range(2) for s in (".npy", "_depth.png", "_color.png")])
    assert all((frames / name).read_bytes() == b"mine" for name in mine)
    assert json.loads(r.stdout)["files"] == 1 + 2 * 3


def _drop_root_privileges():
    """A prefix that makes root obey file permissions (no CAP_DAC_*), or None when not possible."""
    if os.geteuid() != 0:
        return ()
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    caps = "-dac_override,-dac_read_search"
    return (setpriv, "--inh-caps=" + caps, "--bounding-set=" + caps)


def test_unreadable_folder_and_unwritable_output(nyu_xxs_onnx, tmp_path):
    prefix = _drop_root_privileges()
    if prefix is None:
        pytest.skip("running as root without setpriv: permissions cannot be enforced")
    locked = tmp_path / "locked"
    locked.mkdir()
    os.symlink(IMG1, str(locked / "a.png"))
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    try:
        locked.chmod(0o000)
        readonly.chmod(0o555)
        r = cli(locked, "--model", nyu_xxs_onnx, "-o", tmp_path / "out", prefix=prefix)
        assert r.returncode == 2 and "cannot read folder %s (Permission denied)" % locked in one_error_line(r.stderr)
        r = cli(IMG1, "--model", nyu_xxs_onnx, "-o", readonly, prefix=prefix)
        assert r.returncode == 2 and "folder %s is not writable" % readonly in one_error_line(r.stderr)
        r = cli(IMG1, "--model", nyu_xxs_onnx, "-o", readonly / "sub", prefix=prefix)
        assert r.returncode == 2 and "cannot create folder %s" % (readonly / "sub") in one_error_line(r.stderr)
        r = cli(IMG1, "--model", nyu_xxs_onnx, cwd=readonly, prefix=prefix)  # default folder in the cwd
        assert r.returncode == 2 and "is not writable" in one_error_line(r.stderr)
        assert list(readonly.iterdir()) == []
    finally:
        locked.chmod(0o755)
        readonly.chmod(0o755)
