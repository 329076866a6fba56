"""`meter-edge infer` refuses bad or contradictory arguments with one `error:` line, exit 2 and
nothing written, before any other line; and counts and notes what it really does."""
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from meter_edge.cli import app
from meter_edge.runtime.backends import default_threads
from meter_edge.runtime.io import IMAGE_EXTENSIONS
from meter_edge.runtime.preprocess import cv2
from conftest import cardless_copy

REPO = Path(__file__).resolve().parents[1]
NYU_TEST = REPO.parent / "shared" / "data" / "images" / "nyu_test"
IMG1 = NYU_TEST / "1_image.png"
IMG2 = NYU_TEST / "11_image.png"
runner = CliRunner()


def infer(*args, env=None):
    return runner.invoke(app, ["infer", *[str(a) for a in args]], env=env)


def cli(*args):
    """A real process: C-level output (FFmpeg) on stderr is seen too."""
    return subprocess.run([sys.executable, "-m", "meter_edge", "infer", *[str(a) for a in args]],
                          capture_output=True, text=True, cwd=tempfile.mkdtemp(prefix="meter_cwd_"), timeout=120)


def only_line(stderr: str) -> str:
    """stderr is exactly one `error:` line (no model:/output: line before it, no traceback)."""
    lines = stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), stderr
    return lines[0][len("error: "):]


def refused(r, *words, out=None):
    assert r.exit_code == 2, r.output
    line = only_line(r.stderr)
    for w in words:
        assert w in line, line
    if out is not None:
        assert not out.exists() or not any(out.iterdir()), sorted(out.iterdir())
    return line


def make_video(path, n=5, size=(64, 48), fourcc="MJPG"):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, size)
    if not w.isOpened():
        pytest.skip("OpenCV cannot write %s here" % fourcc)
    for p in sorted(NYU_TEST.glob("*.png"))[:n]:
        w.write(cv2.resize(cv2.imread(str(p)), size, interpolation=cv2.INTER_AREA))
    w.release()
    return path


# --- 1 and 7: options for card-less files, on a carded model -----------------------------------

@pytest.mark.parametrize("flag,value,card", [("--unit", "m", "cm"), ("--normalize", "unit", "standardize"),
                                             ("--input-size", "121x128", "192x256"), ("--dataset", "kitti", "nyu"),
                                             ("--input-size", "7x9", "192x256")])  # not "try 57x57" first
def test_card_less_options_on_a_carded_model_are_refused(nyu_xxs_onnx, tmp_path, flag, value, card):
    out = tmp_path / "out"
    line = refused(infer("--sample", "--model", nyu_xxs_onnx, flag, value, "-o", out), out=out)
    what = "--variant or card-less models" if flag == "--dataset" else "card-less models"
    assert line == "%s %s is for %s: %s's card says %s; drop %s" % (flag, value, what, nyu_xxs_onnx, card, flag)


def test_card_less_options_equal_to_the_card_are_accepted(nyu_xxs_onnx, tmp_path):
    r = infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "a", "--unit", "cm", "--normalize", "standardize",
              "--input-size", "192x256", "--dataset", "nyu")
    assert r.exit_code == 0, r.output
    assert infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "b").exit_code == 0
    np.testing.assert_array_equal(np.load(tmp_path / "a" / "1_image.npy"), np.load(tmp_path / "b" / "1_image.npy"))


def test_card_less_options_with_a_variant_are_checked_too(nyu_xxs_onnx, tmp_path):
    home = tmp_path / "home"
    (home / "models").mkdir(parents=True)
    (home / "models" / "nyu-xxs.onnx").symlink_to(nyu_xxs_onnx)
    out = tmp_path / "out"
    refused(infer(IMG1, "--variant", "xxs", "--unit", "mm", "-o", out, env={"METER_EDGE_HOME": str(home)}),
            "--unit mm is for card-less models", "card says cm; drop --unit", out=out)


def test_a_wrong_input_size_on_a_cardless_model_is_named_as_the_flag(nyu_xxs_onnx, tmp_path):
    bare = cardless_copy(nyu_xxs_onnx, tmp_path / "plain.onnx")
    out = tmp_path / "out"
    line = refused(infer(IMG1, "--model", bare, "--input-size", "121x128", "--normalize", "standardize", "--unit",
                         "cm", "-o", out), out=out)
    assert line == ("%s takes 192x256 images, not the 121x128 --input-size gives: pass --input-size 192x256, or "
                    "leave it out (the graph's size is used)" % bare)


def test_a_cardless_graph_that_is_no_depth_model_is_named_so(tmp_path):
    # an image-to-image graph at 8x8: "not a METER depth model" (as bench says), not a complaint
    # about a model card it does not have
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Relu", ["x"], ["y"])], "g",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8, 8])])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 13)])
    m.ir_version = 7
    onnx.save(m, str(tmp_path / "relu.onnx"))
    out = tmp_path / "out"
    line = refused(infer(IMG1, "--model", tmp_path / "relu.onnx", "--normalize", "unit", "--unit", "m", "-o", out),
                   out=out)
    assert line == ("%s answers with shape [1, 3, 8, 8], not a depth map [N, 1, h, w]: it is not a METER depth "
                    "model" % (tmp_path / "relu.onnx"))


# --- 2 and 7: intrinsics ---------------------------------------------------------------------

@pytest.mark.parametrize("args,words", [
    (["--fx", "-5"], "--fx -5 is not a focal length: pass a positive number of pixels"),
    (["--fy", "0"], "--fy 0 is not a focal length"),
    (["--fx", "inf"], "--fx inf is not a focal length"),
    (["--cx", "nan"], "--cx nan is not a principal point: pass a finite pixel position"),
])
def test_bad_intrinsics_write_nothing(nyu_xxs_onnx, tmp_path, args, words):
    out = tmp_path / "out"
    refused(infer(IMG1, "--model", nyu_xxs_onnx, "--pointcloud", *args, "-o", out), words, out=out)
    assert not out.exists()


@pytest.mark.parametrize("flag,value", [("--fx", "500"), ("--fy", "500"), ("--cx", "320"), ("--cy", "240"),
                                        ("--ply-stride", "2")])
def test_point_cloud_options_need_pointcloud(nyu_xxs_onnx, tmp_path, flag, value):
    out = tmp_path / "out"
    line = refused(infer(IMG1, "--model", nyu_xxs_onnx, flag, value, "-o", out), out=out)
    assert line == "%s is a point cloud option: add --pointcloud, or drop %s" % (flag, flag)


def test_a_cardless_model_without_a_focal_writes_nothing(nyu_xxs_onnx, tmp_path):
    bare = cardless_copy(nyu_xxs_onnx, tmp_path / "plain.onnx")
    out = tmp_path / "out"
    refused(infer(IMG1, "--model", bare, "--normalize", "standardize", "--unit", "cm", "--pointcloud", "-o", out),
            "has no default camera: pass --fx", out=out)


# --- 3: threads, 6: providers, depth cap, model folder -----------------------------------------

@pytest.mark.parametrize("n", [0, default_threads() + 1])
def test_threads_outside_the_cores_are_refused(nyu_xxs_onnx, tmp_path, n):
    out = tmp_path / "out"
    line = refused(infer(IMG1, "--model", nyu_xxs_onnx, "--threads", n, "-o", out), out=out)
    assert line == "--threads %d is not in 1..%d (the cores available here)" % (n, default_threads())


@pytest.mark.parametrize("args,line", [
    (["--providers", "bogus"], "unknown onnxruntime provider 'bogus': choose from cpu, cuda, tensorrt (available here:"),
    (["--providers", "cpu,gpu"], "unknown onnxruntime provider 'gpu': choose from cpu, cuda, tensorrt"),
    (["--depth-cap", "-1"], "--depth-cap -1 is not a depth cap: pass a positive number of metres, e.g. --depth-cap 10"),
    (["--depth-cap", "0.0001"], "--depth-cap 0.0001 must be above the card's minimum depth 0.001 m"),
])
def test_bad_backend_and_cap_values_name_the_fix(nyu_xxs_onnx, tmp_path, args, line):
    out = tmp_path / "out"
    assert refused(infer(IMG1, "--model", nyu_xxs_onnx, *args, "-o", out), out=out).startswith(line)


def test_a_folder_as_model_says_so(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    line = refused(infer(IMG1, "--model", Path(nyu_xxs_onnx).parent, "-o", out), out=out)
    assert line.startswith("model %s is a folder, not a model file: pass the .onnx file inside it, e.g. --model "
                           % Path(nyu_xxs_onnx).parent)


# --- 4: the output folder is an input folder -------------------------------------------------------

def test_output_folder_that_is_an_input_folder_is_refused(nyu_xxs_onnx, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "a.png").symlink_to(IMG1)
    for args in ([photos, "-o", photos], [photos, "-o", str(photos) + "/"], [photos, "-o", photos, "--overwrite"],
                 [str(photos / "*.png"), "-o", tmp_path / "." / "photos"]):
        line = refused(infer(*args, "--model", nyu_xxs_onnx))
        assert line == ("--output-dir %s is also an input folder: the next run would read its depth maps as images; "
                        "choose another --output-dir, e.g. photos-depth" % Path(str(args[2])))
        assert sorted(p.name for p in photos.iterdir()) == ["a.png"]
    # A folder beside it, or one image of the folder named on its own, is fine.
    assert infer(photos, "-o", tmp_path / "photos-depth", "--model", nyu_xxs_onnx).exit_code == 0
    r = infer(photos / "a.png", "-o", photos, "--model", nyu_xxs_onnx)
    assert r.exit_code == 0 and (photos / "a.npy").is_file()
    # ... with a note, since a later run on the folder would read the outputs back as images.
    assert ("note: the outputs go beside a.png in %s: a later `meter-edge infer %s` would read the depth and colour "
            "PNGs as images too" % (photos, photos)) in r.stderr.splitlines()


# --- 5: no information line before an error, no FFmpeg chatter -------------------------------------

def test_errors_are_the_only_line_even_after_checks_that_need_the_model(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    assert infer(IMG1, "--model", nyu_xxs_onnx, "-o", out).exit_code == 0
    before = sorted(p.name for p in out.iterdir())
    refused(infer(IMG1, "--model", nyu_xxs_onnx, "-o", out), "1_image.npy exists (and 2 more outputs): pass --overwrite")
    assert sorted(p.name for p in out.iterdir()) == before
    refused(infer("--camera", "99", "--model", nyu_xxs_onnx, "-o", tmp_path / "cam"), "cannot open camera 99",
            out=tmp_path / "cam")
    line = refused(infer("--sample", "--camera", "0", "--model", nyu_xxs_onnx, "-o", tmp_path / "cam"),
                   "--sample and --camera", out=tmp_path / "cam")
    assert line == "--sample and --camera are two inputs and a camera runs alone: drop one of them"
    (tmp_path / "file").write_text("x")
    refused(infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "file"), "file exists and is not a folder")
    refused(infer(IMG1, "--model", nyu_xxs_onnx, "-o", tmp_path / "file" / "sub"), "cannot create folder")
    refused(infer(IMG1, "--model", nyu_xxs_onnx, "-o", "/proc/meter-edge-x"), "cannot create folder /proc/meter-edge-x")
    # A video alone is opened before the model loads (among other inputs it is a failed item:
    # test_a_video_that_cannot_be_opened_among_other_inputs_is_a_failed_item).
    (tmp_path / "junk.avi").write_bytes(b"\x00junk" * 100)
    refused(infer(tmp_path / "junk.avi", "--model", nyu_xxs_onnx, "-o", tmp_path / "v"),
            "cannot open %s: not a video" % (tmp_path / "junk.avi"), out=tmp_path / "v")
    assert not (tmp_path / "v").exists()


def test_a_truncated_mp4_is_one_line_without_ffmpeg_output(nyu_xxs_onnx, tmp_path):
    good = make_video(tmp_path / "good.mp4", n=5, size=(320, 240), fourcc="mp4v")
    data = good.read_bytes()
    (tmp_path / "bad.mp4").write_bytes(data[: len(data) // 2])  # the moov atom is at the end: cut off
    r = cli(tmp_path / "bad.mp4", "--model", nyu_xxs_onnx, "-o", tmp_path / "out")
    assert r.returncode == 2
    assert only_line(r.stderr) == "cannot open %s: not a video OpenCV can decode" % (tmp_path / "bad.mp4")
    assert not (tmp_path / "out").exists()


# --- 6: messages and notes that say what is done ------------------------------------------------

def test_an_empty_folder_lists_every_extension_a_folder_is_searched_for(nyu_xxs_onnx, tmp_path):
    (tmp_path / "empty").mkdir()
    line = refused(infer(tmp_path / "empty", "--model", nyu_xxs_onnx, "-o", tmp_path / "out"))
    assert "(%s)" % " ".join(IMAGE_EXTENSIONS) in line and ".tif" in line and ".bmp" in line
    # ... and those really are picked up from a folder
    (tmp_path / "some").mkdir()
    cv2.imwrite(str(tmp_path / "some" / "a.bmp"), cv2.imread(str(IMG1)))
    cv2.imwrite(str(tmp_path / "some" / "b.tif"), cv2.imread(str(IMG1)))
    r = infer(tmp_path / "some", "--model", nyu_xxs_onnx, "-o", tmp_path / "out", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["ok"] == 2


def test_a_float_tiff_is_noted_as_stretched(nyu_xxs_onnx, tmp_path):
    rgb = cv2.resize(cv2.imread(str(IMG1)), (64, 48)).astype(np.float32) / 255.0 * 4.0 + 1.0
    cv2.imwrite(str(tmp_path / "f.tif"), rgb)
    r = infer(tmp_path / "f.tif", "--model", nyu_xxs_onnx, "-o", tmp_path / "out")
    assert r.exit_code == 0, r.output
    lo, hi = float(rgb.min()), float(rgb.max())
    assert "note: %s: float32 input min-max stretched: its range %g..%g read as black..white" % (
        tmp_path / "f.tif", lo, hi) in r.stderr
    assert "1/65535" not in r.stderr


# --- 8: the files a video run writes, counted --------------------------------------------------

def test_a_video_run_counts_every_file_it_writes(nyu_xxs_onnx, tmp_path):
    video = make_video(tmp_path / "clip.avi", n=5)
    out = tmp_path / "out"
    r = infer(video, "--model", nyu_xxs_onnx, "--frames", "--side-by-side", "--max-frames", "3", "-o", out)
    assert r.exit_code == 0, r.output
    written = [p for p in out.rglob("*") if p.is_file()]
    assert len(written) == 2 + 3 * 4  # two videos + per frame .npy, _depth, _color, _side
    assert "wrote 1 of 1 inputs, 3 frames, 14 files to %s" % out in r.stdout
    r = infer(video, "--model", nyu_xxs_onnx, "--frames", "--max-frames", "2", "-o", tmp_path / "o2", "--json")
    d = json.loads(r.stdout)
    assert d["files"] == d["items"][0]["files"] == 1 + 2 * 3 == len([p for p in (tmp_path / "o2").rglob("*")
                                                                     if p.is_file()])


def test_two_videos_with_one_name_do_not_collide(nyu_xxs_onnx, tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    make_video(tmp_path / "a" / "clip.avi", n=2)
    make_video(tmp_path / "b" / "clip.avi", n=3)
    out = tmp_path / "out"
    r = infer(tmp_path / "a" / "clip.avi", tmp_path / "b" / "clip.avi", "--model", nyu_xxs_onnx, "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["clip-2_color.avi", "clip_color.avi"]


def test_images_whose_names_collide_after_renaming_each_keep_their_files(nyu_xxs_onnx, tmp_path):
    # a/x.png and b/x.png: the second would become x-2, which is the third input's own name.
    # (Copies: symlinks to one file are one input.)
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(IMG1, tmp_path / folder / "x.png")
    (tmp_path / "x-2.png").symlink_to(IMG2)
    out = tmp_path / "out"
    r = infer(tmp_path / "a" / "x.png", tmp_path / "b" / "x.png", tmp_path / "x-2.png", "--model", nyu_xxs_onnx,
              "-o", out, "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    written = sorted(p.name for p in out.iterdir())
    assert written == ["x-2.npy", "x-2_color.png", "x-2_depth.png", "x-3.npy", "x-3_color.png", "x-3_depth.png",
                       "x.npy", "x_color.png", "x_depth.png"]
    assert d["files"] == len(written) == 9
    assert d["notes"] == ["inputs of the same name get numbered outputs: %s writes x-3.*" % (tmp_path / "b" / "x.png")]
    # x-2 holds the third input's depth (a different image), not the second's.
    assert not np.array_equal(np.load(out / "x-2.npy"), np.load(out / "x-3.npy"))
    np.testing.assert_array_equal(np.load(out / "x.npy"), np.load(out / "x-3.npy"))


# --- 9: the README's mixed example ----------------------------------------------------------------

def test_pointcloud_with_images_and_a_video_writes_the_images_clouds_and_notes_the_video(nyu_xxs_onnx, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "room.png").symlink_to(IMG1)
    video = make_video(tmp_path / "clip.avi", n=2)
    out = tmp_path / "out"
    r = infer(photos, video, "--model", nyu_xxs_onnx, "--side-by-side", "--pointcloud", "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["clip_color.avi", "clip_side.avi", "room.npy", "room.ply",
                                                      "room_color.png", "room_depth.png", "room_side.png"]
    assert ("note: %s: no point cloud for a video without --frames (add --frames for one PLY per frame)" % video
            in r.stderr)
    # A video alone: --pointcloud would do nothing at all, so it is refused.
    refused(infer(video, "--model", nyu_xxs_onnx, "--pointcloud", "-o", tmp_path / "o2"),
            "--pointcloud on a video or camera writes one PLY per frame: add --frames", out=tmp_path / "o2")


def test_a_video_in_an_input_folder_is_noted_not_silently_skipped(nyu_xxs_onnx, tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    (photos / "a.png").write_bytes(IMG1.read_bytes())
    make_video(photos / "clip.avi")
    r = infer(photos, "--model", nyu_xxs_onnx, "-o", tmp_path / "out")
    assert r.exit_code == 0, r.output
    note = ("%s: 1 video not read (a folder gives its images; name a video to run it, e.g. %s)"
            % (photos, photos / "clip.avi"))
    assert "note: " + note in r.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.npy", "a_color.png", "a_depth.png"]
    r = infer(photos, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["notes"] == [note]     # in the report too
    (photos / "a.png").unlink()
    refused(infer(photos, "--model", nyu_xxs_onnx, "-o", tmp_path / "o4"),
            "folder %s holds 1 video and no images: a folder gives its images; pass the video as a file, e.g. %s"
            % (photos, photos / "clip.avi"), out=tmp_path / "o4")
    make_video(photos / "clip2.avi")
    refused(infer(photos, "--model", nyu_xxs_onnx, "-o", tmp_path / "o3"),
            "folder %s holds 2 videos and no images: a folder gives its images; pass the videos as files, e.g. %s"
            % (photos, photos / "clip.avi"), out=tmp_path / "o3")


def test_long_input_names_are_written_or_refused_by_the_filesystems_limit(nyu_xxs_onnx, tmp_path):
    out = tmp_path / "out"
    near = tmp_path / ("x" * 235 + ".png")           # outputs of 245 bytes: fit in 255, their temporary files too
    shutil.copy(IMG1, near)
    r = infer(near, "--model", nyu_xxs_onnx, "-o", out)
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["x" * 235 + s for s in (".npy", "_color.png", "_depth.png")]
    for stem, nbytes in (("x" * 248, 258), ("ü" * 123, 256)):   # 2 bytes a character
        long = tmp_path / (stem + ".png")
        shutil.copy(IMG1, long)
        refused(infer(long, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2"),
                "%s: its output %s...%s would have a %d-byte name, over the 255 a file name can have in %s: rename "
                "the input to a shorter name" % (long, stem[:12], (stem + "_depth.png")[-12:], nbytes, tmp_path / "o2"),
                out=tmp_path / "o2")


def test_a_video_that_cannot_be_opened_among_other_inputs_is_a_failed_item(nyu_xxs_onnx, tmp_path):
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"RIFF but not really a video" * 10)
    video = make_video(tmp_path / "clip.avi", n=2)
    out = tmp_path / "out"
    r = infer(IMG1, junk, video, "--model", nyu_xxs_onnx, "-o", out, "--json")
    assert r.exit_code == 1, r.output
    d = json.loads(r.stdout)
    assert [(it["input"], it["ok"]) for it in d["items"]] == [(str(IMG1), True), (str(junk), False), (str(video), True)]
    assert d["items"][1]["error"] == "cannot open %s: not a video OpenCV can decode" % junk
    assert sorted(p.name for p in out.iterdir()) == ["1_image.npy", "1_image_color.png", "1_image_depth.png",
                                                      "clip_color.avi"]
    r = infer(IMG1, junk, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2")
    assert r.exit_code == 1 and "skipped: cannot open %s: not a video OpenCV can decode" % junk in r.stderr
    refused(infer(junk, "--model", nyu_xxs_onnx, "-o", tmp_path / "o3"), "cannot open %s" % junk, out=tmp_path / "o3")


def test_a_truncated_video_is_run_and_noted(nyu_xxs_onnx, tmp_path):
    video = make_video(tmp_path / "clip.avi", n=10)
    out = tmp_path / "out"
    r = infer(video, "--model", nyu_xxs_onnx, "-o", out, "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["items"][0]["notes"] == []      # a whole video: no note
    data = video.read_bytes()
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: len(data) * 6 // 10])      # the header still says 10 frames
    cap = cv2.VideoCapture(str(cut))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 10
    n = 0
    while cap.read()[0]:
        n += 1
    assert 1 <= n < 10
    note = "the video ended after %d of the 10 frames its header counts: it is probably truncated (re-copy it for " \
           "the rest)" % n
    r = infer(cut, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2", "--json")
    assert r.exit_code == 0, r.output
    item = json.loads(r.stdout)["items"][0]
    assert item["frames"] == n and item["notes"] == [note]
    r = infer(cut, "--model", nyu_xxs_onnx, "-o", tmp_path / "o3")
    assert "note: %s: %s" % (cut, note) in r.stderr
    r = infer(video, "--model", nyu_xxs_onnx, "-o", tmp_path / "o4", "--max-frames", "4", "--json")
    assert json.loads(r.stdout)["items"][0]["notes"] == []                            # shortened on purpose


# A real full disk without root: a file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) makes writes past it fail,
# numpy's as a short write with no errno ("1228800 requested and 199872 written"), the others with EFBIG.
FSIZE_CLI = ("import resource, runpy, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
             "resource.setrlimit(resource.RLIMIT_FSIZE, (200000, resource.RLIM_INFINITY)); "
             "sys.argv = ['meter-edge'] + sys.argv[1:]; runpy.run_module('meter_edge', run_name='__main__')")


def test_a_full_disk_fails_the_item_being_written_and_the_run_goes_on(nyu_xxs_onnx, tmp_path):
    import re

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(IMG1)), (64, 48), interpolation=cv2.INTER_AREA))

    def run(*args):
        return subprocess.run([sys.executable, "-c", FSIZE_CLI, "infer", *[str(a) for a in args]],
                              capture_output=True, text=True, cwd=str(tmp_path), timeout=120)

    out = tmp_path / "out"
    r = run(small, IMG1, "--model", nyu_xxs_onnx, "-o", out, "--json")
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    report = json.loads(r.stdout)
    assert [it["ok"] for it in report["items"]] == [True, False] and report["exit_code"] == 1
    why = report["items"][1]["error"]
    assert re.fullmatch(r"cannot write %s \(307200 requested and \d+ written\): is the disk full\? free space or "
                        r"choose another output folder" % re.escape(str(out / "1_image.npy")), why), why
    assert report["items"][1]["files"] == 0 and report["items"][1]["outputs"] == {}
    assert sorted(p.name for p in out.iterdir()) == ["small.npy", "small_color.png", "small_depth.png"]  # no temp
    r = run(IMG1, IMG2, "--model", nyu_xxs_onnx, "-o", tmp_path / "o2")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.splitlines()
    assert lines[-1] == "error: none of the 2 inputs was written completely (see the lines above)"
    assert sum(line.startswith("skipped: cannot write ") for line in lines) == 2
    assert not (tmp_path / "o2").exists()      # a new folder that received nothing is removed


def test_json_reports_a_lone_unreadable_input_as_several_are_reported(nyu_xxs_onnx, tmp_path):
    # --json prints the report whenever the inputs were run: one corrupt PNG or video as well as
    # several, with the same one error line on stderr and exit 2; refusals before that print none.
    data = IMG1.read_bytes()
    (tmp_path / "bad.png").write_bytes(data[: len(data) // 3])
    (tmp_path / "junk.avi").write_bytes(b"\x00junk" * 100)
    (tmp_path / "text.png").write_text("hello")
    lines = {}
    for i, name in enumerate(("bad.png", "junk.avi")):
        out = tmp_path / ("o%d" % i)
        plain = infer(tmp_path / name, "--model", nyu_xxs_onnx, "-o", out)
        line = lines[name] = refused(plain, out=out)                    # without --json: refused, as before
        r = infer(tmp_path / name, "--model", nyu_xxs_onnx, "-o", out, "--json", "--threads", "1")
        assert r.exit_code == 2 and only_line(r.stderr) == line
        d = json.loads(r.stdout)
        assert (d["count"], d["ok"], d["failed"], d["files"], d["exit_code"]) == (1, 0, 1, 0, 2)
        assert [(it["input"], it["ok"], it["error"]) for it in d["items"]] == [(str(tmp_path / name), False, line)]
        assert d["model"]["variant"] == "xxs" and d["providers"] == ["CPUExecutionProvider"]
        assert not out.exists()
        assert d["notes"] == ["nothing was written, so the new output folder %s was removed again" % out]
    both = infer(tmp_path / "bad.png", tmp_path / "text.png", "--model", nyu_xxs_onnx, "-o", tmp_path / "o2",
                 "--json", "--threads", "1")
    assert both.exit_code == 2 and only_line(both.stderr) == "none of the 2 inputs could be read"
    assert [it["error"] for it in json.loads(both.stdout)["items"]][0] == lines["bad.png"]
    assert lines["bad.png"].startswith("%s is truncated" % (tmp_path / "bad.png"))
    assert lines["junk.avi"] == "cannot open %s: not a video OpenCV can decode" % (tmp_path / "junk.avi")
    missing = infer(tmp_path / "missing.png", "--model", nyu_xxs_onnx, "-o", tmp_path / "o3", "--json")
    assert missing.stdout == "" and only_line(missing.stderr).startswith("%s does not exist" % (tmp_path / "missing.png"))
    assert missing.exit_code == 2


def test_a_deleted_current_folder_is_one_line(nyu_xxs_onnx, tmp_path):
    import os

    gone = tmp_path / "gone"
    gone.mkdir()

    def into_a_deleted_folder():
        os.chdir(str(gone))
        os.rmdir(str(gone))

    script = Path(sys.executable).parent / "meter-edge"
    r = subprocess.run([str(script), "infer", str(IMG1), "--model", str(nyu_xxs_onnx)], capture_output=True,
                       text=True, preexec_fn=into_a_deleted_folder, timeout=120)
    assert r.returncode == 2
    assert only_line(r.stderr) == ("the current folder no longer exists (deleted while this shell was in it): cd "
                                   "to a folder, or pass --output-dir")
