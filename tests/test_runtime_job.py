"""run_infer: `meter-edge infer` as one library call, for Python users."""
from pathlib import Path

import numpy as np
import pytest

from meter_edge.errors import InputError
from meter_edge.runtime import batch, job

REPO = Path(__file__).resolve().parents[1]
IMG = REPO.parent / "shared" / "data" / "images" / "nyu_test" / "1_image.png"


def test_run_infer_writes_reports_and_says_what_it_did(nyu_xxs_onnx, tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    lines, bars = [], []

    class Bar:
        def __init__(self, total, what, hide):
            bars.append((total, what, hide))

        def __enter__(self):
            return self

        def advance(self):
            bars.append("step")

        def __exit__(self, *exc):
            pass

    req = job.InferRequest(inputs=[str(IMG), str(bad)], model=nyu_xxs_onnx, output_dir=tmp_path / "out",
                           options=batch.OutputOptions(side_by_side=True), threads=1)
    out = job.run_infer(req, notify=lines.append, bar=Bar)
    assert out.exit_code == 1 and out.count == 2 and out.failure() is None       # one of two written
    assert [it.ok for it in out.report.items] == [True, False]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "1_image.npy", "1_image_color.png", "1_image_depth.png", "1_image_side.png"]
    depth = np.load(tmp_path / "out" / "1_image.npy")
    assert depth.shape == (480, 640) and 0.001 <= depth.min() and depth.max() <= 10.0
    assert bars == [(2, "images", False), "step", "step"]
    assert lines[0].startswith("model: %s (METER-xxs, nyu card, 192x256" % nyu_xxs_onnx)
    assert lines[1] == "output: %s" % (tmp_path / "out") and lines[-1].startswith("skipped: ")
    d = out.to_dict()
    assert d["exit_code"] == 1 and d["card"]["dataset"] == "nyu" and d["ok"] == 1 and d["failed"] == 1


def test_a_lone_path_and_a_lone_provider_are_taken_as_one(nyu_xxs_onnx, tmp_path):
    out = job.run_infer(job.InferRequest(inputs=str(IMG), model=nyu_xxs_onnx, providers="cpu",
                                         output_dir=tmp_path / "out"))
    assert out.exit_code == 0 and [it.input for it in out.report.items] == [str(IMG)]


def test_library_calls_take_a_lone_provider_or_image_as_one(nyu_xxs_onnx):
    # a string where a list is expected is one name (or a comma list, as --provider takes it),
    # never a sequence of one-letter names
    from meter_edge import gate
    from meter_edge.runtime.backends import provider_list
    from meter_edge.runtime.estimator import DepthEstimator

    assert provider_list("cpu") == ["cpu"] and provider_list("tensorrt, cuda") == ["tensorrt", "cuda"]
    assert provider_list(None) is None and provider_list([]) is None and provider_list(("cpu",)) == ["cpu"]
    assert DepthEstimator(nyu_xxs_onnx, providers="cpu").providers == ["CPUExecutionProvider"]
    assert gate.image_paths(str(IMG)) == [IMG] and gate.image_paths(IMG) == [IMG]
    assert gate.image_paths([str(IMG), IMG]) == [IMG, IMG] and gate.image_paths(()) == []


def test_options_that_write_nothing_are_refused(nyu_xxs_onnx, tmp_path):
    from meter_edge.errors import UsageError

    off = batch.OutputOptions(npy=False, depth_png=False, color=False)
    req = job.InferRequest(inputs=[str(IMG)], model=nyu_xxs_onnx, output_dir=tmp_path / "out", options=off)
    with pytest.raises(UsageError, match="nothing to write per image: OutputOptions has npy, depth_png, color, "
                                         "side_by_side and pointcloud all off; turn one on"):
        job.run_infer(req)
    assert not (tmp_path / "out").exists()


def test_run_infer_refuses_before_any_output_and_leaves_no_folder(nyu_xxs_onnx, tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    req = job.InferRequest(inputs=[str(bad)], model=nyu_xxs_onnx, output_dir=tmp_path / "out")
    with pytest.raises(InputError, match="broken.png"):
        job.run_infer(req)
    assert not (tmp_path / "out").exists()


def test_report_every_input_makes_a_lone_unreadable_input_a_failed_item(nyu_xxs_onnx, tmp_path):
    # What `infer --json` asks for: the report of a run whose only input cannot be read or opened.
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"\x00junk" * 100)
    for path in (bad, junk):
        with pytest.raises(InputError) as refused:  # the default: refused before the model loads
            job.run_infer(job.InferRequest(inputs=[str(path)], model=nyu_xxs_onnx, output_dir=tmp_path / "out"))
        lines = []
        out = job.run_infer(job.InferRequest(inputs=[str(path)], model=nyu_xxs_onnx, output_dir=tmp_path / "out",
                                             threads=1, report_every_input=True), notify=lines.append)
        assert out.exit_code == 2 and out.count == 1 and out.estimator is not None
        assert [(it.input, it.ok, it.outputs) for it in out.report.items] == [(str(path), False, {})]
        assert out.report.items[0].error == out.failure() == str(refused.value)   # the same one closing line
        assert not [ln for ln in lines if ln.startswith("skipped:")]               # said once, by the caller
        d = out.to_dict()
        assert d["count"] == 1 and d["failed"] == 1 and d["exit_code"] == 2 and d["model"]["variant"] == "xxs"
        assert not (tmp_path / "out").exists()                                     # the new folder got nothing


def test_a_tiny_image_gets_a_note_that_its_depth_is_unreliable(nyu_xxs_onnx, tmp_path):
    import cv2

    small = tmp_path / "tiny.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(IMG)), (40, 30), interpolation=cv2.INTER_AREA))
    req = job.InferRequest(inputs=[str(small), str(IMG)], model=nyu_xxs_onnx, output_dir=tmp_path / "out")
    out = job.run_infer(req)
    tiny, full = out.report.items
    assert tiny.ok and tiny.notes == ["a 30x40 input (HxW) is upsampled to the model's 192x256: its depth is "
                                      "unreliable"]
    assert full.notes == []


def test_a_far_other_aspect_ratio_gets_a_note_that_it_is_squeezed(nyu_xxs_onnx, tmp_path):
    import cv2

    wide = tmp_path / "wide.png"   # a KITTI-shaped crop of the NYU frame: 3.3:1 into the 4:3 model
    cv2.imwrite(str(wide), cv2.imread(str(IMG))[150:340])
    near = tmp_path / "near.png"   # 640x400 (1.6:1) is within 1.5x of 4:3: no note
    cv2.imwrite(str(near), cv2.imread(str(IMG))[40:440])
    out = job.run_infer(job.InferRequest(inputs=[str(wide), str(near)], model=nyu_xxs_onnx,
                                         output_dir=tmp_path / "out"))
    squeezed, fine = out.report.items
    assert squeezed.ok and squeezed.notes == [
        "a 190x640 input (HxW, aspect 3.37) is resized to the model's 192x256 (aspect 1.33), squeezed 2.5x: its "
        "depth is less reliable; crop it to the model's aspect, or export at an --input-size of this camera's aspect"]
    assert fine.notes == []


def test_ctrl_c_during_the_images_starts_no_video_after_them(nyu_xxs_onnx, tmp_path):
    import signal
    import threading

    import cv2

    main = threading.main_thread().ident
    steps = [0]

    class Bar:
        def __init__(self, total, what, hide):
            pass

        def __enter__(self):
            return self

        def advance(self):
            steps[0] += 1
            if steps[0] == 2:
                signal.pthread_kill(main, signal.SIGINT)

        def __exit__(self, *exc):
            pass

    small = cv2.resize(cv2.imread(str(IMG)), (64, 48), interpolation=cv2.INTER_AREA)
    images = []
    for k in range(12):
        p = tmp_path / ("img%02d.png" % k)
        cv2.imwrite(str(p), np.roll(small, k, axis=1))
        images.append(str(p))
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for _ in range(5):
        w.write(small)
    w.release()
    req = job.InferRequest(inputs=images + [str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "out",
                           options=batch.OutputOptions(depth_png=False, color=False), threads=1)
    out = job.run_infer(req, bar=Bar)
    n = len(out.report.items)
    assert out.exit_code == 130 and out.interrupted and 2 <= n < 12
    assert [it.input for it in out.report.items] == images[:n]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["img%02d.npy" % k for k in range(n)]
    assert out.failure() == ("interrupted after %d of 13 inputs: every file written is complete, the rest was not "
                             "started" % n)


def _small_video(path, frames=6):
    import cv2

    small = cv2.resize(cv2.imread(str(IMG)), (64, 48), interpolation=cv2.INTER_AREA)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for k in range(frames):
        w.write(np.roll(small, k, axis=1))
    w.release()
    return path


def test_a_video_cut_short_by_a_full_disk_fails_its_item(nyu_xxs_onnx, tmp_path, monkeypatch):
    import cv2

    from test_runtime_io import _FullDisk

    video = _small_video(tmp_path / "clip.avi")
    monkeypatch.setattr(cv2, "VideoWriter", _FullDisk(0.5))
    lines = []
    req = job.InferRequest(inputs=[str(IMG), str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "out", threads=1)
    out = job.run_infer(req, notify=lines.append)
    why = ("video %s came out incomplete (it cannot be opened again after 6 frames): is the disk full? free "
           "space or choose another --output-dir, and run again" % (tmp_path / "out" / "clip_color.avi"))
    assert out.exit_code == 1 and [it.ok for it in out.report.items] == [True, False]
    assert out.report.items[1].error == why and lines[-1] == "skipped: " + why
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "1_image.npy", "1_image_color.png", "1_image_depth.png"]      # no video, no temporary file
    assert out.report.files == 3
    alone = job.run_infer(job.InferRequest(inputs=[str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "o2",
                                           threads=1))
    assert alone.exit_code == 2 and alone.failure() == why.replace(str(tmp_path / "out"), str(tmp_path / "o2"))
    assert not (tmp_path / "o2").exists()


def test_ctrl_c_during_a_videos_first_frame_is_the_interrupted_path(nyu_xxs_onnx, tmp_path, monkeypatch):
    import signal
    import threading

    from meter_edge.runtime.estimator import DepthEstimator

    video = _small_video(tmp_path / "clip.avi")
    real, calls, main = DepthEstimator.infer_raw, [0], threading.main_thread().ident

    def infer_raw(self, x):
        calls[0] += 1
        if calls[0] == 2:  # the video's first frame (the image was the first call)
            signal.pthread_kill(main, signal.SIGINT)
        return real(self, x)

    monkeypatch.setattr(DepthEstimator, "infer_raw", infer_raw)
    req = job.InferRequest(inputs=[str(IMG), str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "out",
                           options=batch.OutputOptions(frames=True), threads=1)
    out = job.run_infer(req)
    assert out.exit_code == 130 and [it.input for it in out.report.items] == [str(IMG)]
    assert out.failure() == "interrupted after 1 of 2 inputs: every file written is complete, the rest was not started"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "1_image.npy", "1_image_color.png", "1_image_depth.png"]    # no video, no empty frames folder
    assert out.report.files == 3 and out.report.stream.frames == 1


def test_the_runs_write_time_is_the_items_write_time(nyu_xxs_onnx, tmp_path):
    lines = []
    req = job.InferRequest(inputs=[str(IMG)], model=nyu_xxs_onnx, output_dir=tmp_path / "out", threads=1)
    d = job.run_infer(req, notify=lines.append).to_dict()   # the progress display is not in either
    assert d["mean_ms"]["write"] == d["items"][0]["timings_ms"]["write"] > 0
    assert d["mean_ms"] == {k: d["items"][0]["timings_ms"][k] for k in d["mean_ms"]}


def test_a_frame_file_that_cannot_be_written_fails_its_video_and_the_run_goes_on(nyu_xxs_onnx, tmp_path,
                                                                                  monkeypatch):
    from meter_edge.runtime import io

    video = _small_video(tmp_path / "clip.avi")
    real, calls = io.write_bytes_atomic, [0]

    def short(path, data):  # the 3rd depth PNG meets a full disk: a short write (no errno), in the real atomic path
        calls[0] += 1
        if calls[0] < 3:
            return real(path, data)
        with io.atomic_path(path) as tmp, io.os_errors_named(path):
            tmp.write_bytes(data[:10])
            raise OSError("%d requested and 10 written" % len(data))

    monkeypatch.setattr(batch, "write_depth_png", lambda p, d: short(p, io.encode_image(io.depth_to_mm16(d))))
    req = job.InferRequest(inputs=[str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "out", threads=1,
                           options=batch.OutputOptions(frames=True))
    out = job.run_infer(req)
    frames = tmp_path / "out" / "clip_frames"
    item = out.report.items[0]
    assert out.exit_code == 2 and not item.ok and item.files == 7          # frames 0 and 1, and frame 2's .npy
    assert item.outputs == {"frames_dir": str(frames)}
    assert item.error.startswith("cannot write %s (" % (frames / "000002_depth.png"))
    assert item.error.endswith(" written): is the disk full? free space or choose another output folder")
    assert out.failure() == item.error
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["clip_frames"]    # no video, no temporary file
    assert sorted(p.name for p in frames.iterdir()) == ["%06d%s" % (k, end) for k in range(3) for end in (
        ".npy", "_color.png", "_depth.png")][:-2]


def test_a_video_whose_first_frame_file_fails_leaves_no_empty_frames_folder(nyu_xxs_onnx, tmp_path, monkeypatch):
    from meter_edge.errors import OutputError

    video = _small_video(tmp_path / "clip.avi")

    def full(path, data):
        raise OutputError("cannot write %s (No space left on device): is the disk full?" % path)

    monkeypatch.setattr(batch, "write_npy", full)
    (tmp_path / "out").mkdir()
    req = job.InferRequest(inputs=[str(video)], model=nyu_xxs_onnx, output_dir=tmp_path / "out", threads=1,
                           options=batch.OutputOptions(frames=True))
    out = job.run_infer(req)
    item = out.report.items[0]
    assert out.exit_code == 2 and not item.ok and item.files == 0 and item.outputs == {}
    assert list((tmp_path / "out").iterdir()) == []                   # no clip_frames/ left, empty


def test_the_closing_line_of_a_run_where_every_input_failed_says_why(tmp_path):
    def outcome(*items):
        report = batch.InferReport(str(tmp_path), items=list(items))
        return job.InferOutcome(report, None, len(items), report.exit_code(), False)

    unread = batch.ItemResult("a.png", False, error="cannot read a.png")
    unwritten = batch.ItemResult("b.png", False, error="cannot write b.npy", size_hw=(48, 64))
    assert outcome(unread, unread).failure() == "none of the 2 inputs could be read"
    assert outcome(unread, unwritten).failure() == "none of the 2 inputs was written completely (see the lines above)"
    assert outcome(unwritten, unwritten, unwritten).failure() == \
        "none of the 3 inputs was written completely (see the lines above)"
    assert outcome(unwritten).failure() == "cannot write b.npy"


def test_aspect_note_both_ways_and_at_its_factor():
    # 1.5x either way from the model's 192x256 (4:3): wide and tall frames alike
    assert batch.aspect_note((192, 256), (192, 256)) is None
    assert batch.aspect_note((480, 640), (192, 256)) is None                       # same aspect
    assert batch.aspect_note((192, 384), (192, 256)) is None                       # exactly 1.5x wider
    assert "squeezed 1.9x" in batch.aspect_note((192, 480), (192, 256))            # 1.875x wider
    tall = batch.aspect_note((640, 190), (192, 256))                               # a portrait frame
    assert tall.startswith("a 640x190 input (HxW, aspect 0.30) is resized to the model's 192x256 (aspect 1.33), "
                           "squeezed 4.5x")
