"""Stream mode: order, per-stage timings, error handling, videos made here with OpenCV."""
from pathlib import Path

import numpy as np
import pytest

from meter_edge.errors import InputError, OutputError
from meter_edge.runtime.estimator import DepthEstimator
from meter_edge.runtime.io import read_image
from meter_edge.runtime.preprocess import cv2
from meter_edge.runtime.stream import STAGES, VideoSource, measure_bare_fps, run_stream

REPO = Path(__file__).resolve().parents[1]
NYU_TEST = REPO.parent / "shared" / "data" / "images" / "nyu_test"


@pytest.fixture(scope="module")
def est(nyu_xxs_onnx):
    return DepthEstimator(nyu_xxs_onnx, providers=["cpu"], threads=1)


@pytest.fixture(scope="module")
def images():
    return [read_image(p) for p in sorted(NYU_TEST.glob("*.png"))[:4]]


def make_video(path: Path, frames, fps: float = 10.0) -> Path:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (frames[0].shape[1], frames[0].shape[0]))
    assert w.isOpened()
    for f in frames:
        w.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    w.release()
    return path


def test_stream_keeps_order_and_equals_predict(est, images):
    seen = []
    source = [(i, img) for i, img in enumerate(images * 2)]
    report = run_stream(est, source, lambda k, img, d, t: seen.append((k, d)), queue_size=2)
    assert [k for k, _ in seen] == list(range(8))
    for k, d in seen:
        np.testing.assert_array_equal(d, est.predict(source[k][1]).depth_m)
    assert report.frames == 8 and report.failed == 0 and report.fps > 0
    assert set(report.mean_ms()) == set(STAGES)
    assert all(len(v) == 8 for v in report.stage_ms.values())
    assert report.mean_ms()["inference"] > 0


def test_unreadable_items_are_reported_in_order_and_skipped(est, images):
    bad = InputError("x.png is empty (0 bytes)")
    source = [(0, images[0]), (1, bad), (2, np.zeros((4, 4, 2), np.uint8)), (3, images[1])]
    events = []
    report = run_stream(est, source, lambda k, img, d, t: events.append(("ok", k)),
                        on_error=lambda k, e: events.append(("err", k, str(e))))
    assert [e[:2] for e in events] == [("ok", 0), ("err", 1), ("err", 2), ("ok", 3)]
    assert "0 bytes" in events[1][2] and "not HxW" in events[2][2]
    assert report.frames == 2 and report.failed == 2


def test_a_sink_error_stops_the_stream_and_is_raised(est, images):
    def sink(k, img, d, t):
        if k == 2:
            raise OutputError("disk full")

    calls = []

    def frames():
        for i in range(50):
            calls.append(i)
            yield i, images[0]

    with pytest.raises(OutputError, match="disk full"):
        run_stream(est, frames(), sink, queue_size=2)
    assert len(calls) < 50  # bounded queues: the reader stopped soon after


def test_video_source_reads_a_video_made_by_opencv(tmp_path, images):
    small = [cv2.resize(im, (320, 240), interpolation=cv2.INTER_AREA) for im in images]
    path = make_video(tmp_path / "clip.avi", small, fps=15)
    src = VideoSource(path)
    assert src.fps == pytest.approx(15) and src.frame_count == 4 and src.size_hw == (240, 320)
    frames = list(src)
    assert len(frames) == 4 and frames[0][1].shape == (240, 320, 3)
    # MJPG is lossy; the frames still look like the images (RGB order kept).
    assert np.abs(frames[2][1].astype(int) - small[2].astype(int)).mean() < 6
    assert len(list(VideoSource(path, max_frames=2))) == 2


def test_unopenable_video_and_camera(tmp_path):
    (tmp_path / "junk.avi").write_bytes(b"RIFF but not really a video" * 10)
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="cannot open .*junk.avi: not a video"):
        VideoSource(tmp_path / "junk.avi")
    with pytest.raises(InputError, match="empty.mp4 is empty"):
        VideoSource(tmp_path / "empty.mp4")
    with pytest.raises(InputError, match="does not exist"):
        VideoSource(tmp_path / "gone.avi")
    with pytest.raises(InputError, match="cannot open camera 97"):
        VideoSource(97)


def test_bare_fps_is_positive(est, images):
    assert measure_bare_fps(est, images[0], frames=3, warmup=1) > 0


def _sigint_at(step):
    """A progress callback that sends a real SIGINT (what Ctrl-C sends) to the main thread."""
    import signal
    import threading

    main = threading.main_thread().ident
    seen = [0]

    def progress(_):
        seen[0] += 1
        if seen[0] == step:
            signal.pthread_kill(main, signal.SIGINT)

    return progress


def _video_frames(path):
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            return frames
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))


def test_ctrl_c_ends_a_stream_and_keeps_a_contiguous_recording(est, images, tmp_path):
    """Ctrl-C mid-stream: the video is closed and playable, nothing partial is left, and what was
    written is frames 0..n-1 of the source, by content (the frame being inferred when the
    signal came is not dropped from the middle with the frames behind it written)."""
    from meter_edge.runtime.batch import OutputOptions, run_video
    from meter_edge.runtime.colormap import colorize_for

    small = [cv2.resize(im, (160, 120), interpolation=cv2.INTER_AREA) for im in images]
    # 60 frames, each unlike its neighbours (another image, shifted): a gap would show.
    path = make_video(tmp_path / "long.avi", [np.roll(small[k % 4], 2 * k, axis=1) for k in range(60)])
    source = [f for f in _video_frames(path)]
    out = tmp_path / "out"
    out.mkdir()
    opts = OutputOptions(frames=True, depth_png=False, color=False)
    report = run_video(est, VideoSource(path), "long", out, opts, progress=_sigint_at(4))
    assert report.stream.interrupted
    n = report.items[0].frames
    assert 4 <= n < 60 and report.stream.frames == n and report.items[0].files == n + 1
    assert sorted(p.name for p in out.iterdir()) == ["long_color.avi", "long_frames"]
    assert sorted(p.name for p in (out / "long_frames").iterdir()) == ["%06d.npy" % k for k in range(n)]
    for k in range(n):
        np.testing.assert_array_equal(np.load(str(out / "long_frames" / ("%06d.npy" % k))),
                                      est.predict(source[k]).depth_m)
    written = _video_frames(out / "long_color.avi")
    assert len(written) == n
    colours = [colorize_for(est.predict(source[k]).depth_m, est.card, "card").astype(int) for k in range(n + 1)]
    for k in range(n):  # MJPG is lossy: frame k is source frame k's colour map, not its neighbour's
        own = np.abs(written[k].astype(int) - colours[k]).mean()
        assert own < 8 and own < np.abs(written[k].astype(int) - colours[k + 1]).mean() / 2


def test_ctrl_c_in_a_batch_writes_exactly_the_first_images(est, images, tmp_path):
    from meter_edge.runtime.batch import OutputOptions, run_images

    folder = tmp_path / "in"
    folder.mkdir()
    paths = []
    for k in range(16):
        p = folder / ("img%02d.png" % k)
        cv2.imwrite(str(p), cv2.cvtColor(np.roll(cv2.resize(images[k % 4], (128, 96)), 3 * k, axis=1),
                                         cv2.COLOR_RGB2BGR))
        paths.append(p)
    out = tmp_path / "out"
    out.mkdir()
    opts = OutputOptions(depth_png=False, color=False)
    report = run_images(est, paths, out, opts, progress=_sigint_at(3))
    assert report.stream.interrupted
    n = len(report.items)
    assert 3 <= n < 16 and report.ok_count == n and report.stream.frames == n
    assert [it.input for it in report.items] == [str(p) for p in paths[:n]]
    assert sorted(p.name for p in out.iterdir()) == ["img%02d.npy" % k for k in range(n)]
    for k in range(n):
        np.testing.assert_array_equal(np.load(str(out / ("img%02d.npy" % k))),
                                      est.predict(read_image(paths[k])).depth_m)
