"""Image decoding with clear errors, atomic writers, the video writer and the sample image."""
import os
import re
from pathlib import Path

import numpy as np
import pytest

from meter_edge.errors import InputError, OutputError
from meter_edge.runtime import io
from meter_edge.runtime.preprocess import cv2

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / "shared" / "data"
NYU_PNG = DATA / "images" / "nyu_test" / "1_image.png"
ICL_JPG = DATA / "rgbd" / "icl_livingroom1" / "rgb" / "00000.jpg"
ICL_DEPTH = DATA / "rgbd" / "icl_livingroom1" / "depth" / "00000.png"
NYU_PPM = DATA / "rgbd" / "nyu_raw" / "NYU_color.ppm"
NYU_PGM = DATA / "rgbd" / "nyu_raw" / "NYU_depth.pgm"


def test_reads_8_and_16_bit_png_jpeg_ppm_pgm_as_rgb():
    png = io.read_image(NYU_PNG)
    assert png.shape == (480, 640, 3) and png.dtype == np.uint8
    np.testing.assert_array_equal(png, cv2.cvtColor(cv2.imread(str(NYU_PNG)), cv2.COLOR_BGR2RGB))  # RGB order
    jpg = io.read_image(ICL_JPG)
    assert jpg.shape == (480, 640, 3) and jpg.dtype == np.uint8
    ppm = io.read_image(NYU_PPM)
    assert ppm.shape == (480, 640, 3) and ppm.dtype == np.uint8
    pgm = io.read_image(NYU_PGM)
    assert pgm.ndim == 2 and pgm.dtype == np.uint16
    depth16 = io.read_image(ICL_DEPTH)
    assert depth16.ndim == 2 and depth16.dtype == np.uint16 and depth16.max() > 255


def test_reads_gray_and_rgba(tmp_path):
    rgb = io.read_image(NYU_PNG)
    rgba = np.dstack([rgb, np.full(rgb.shape[:2], 200, np.uint8)])
    io.write_image(tmp_path / "a.png", rgba)
    back = io.read_image(tmp_path / "a.png")
    assert back.shape == (480, 640, 4)
    np.testing.assert_array_equal(back, rgba)
    io.write_image(tmp_path / "g.png", rgb[:, :, 1])
    assert io.read_image(tmp_path / "g.png").shape == (480, 640)


def test_bad_image_files_name_the_file(tmp_path):
    data = NYU_PNG.read_bytes()
    cases = {
        "missing.png": (None, "does not exist"),
        "empty.png": (b"", r"is empty \(0 bytes\)"),
        "cut.png": (data[: len(data) // 2], "is truncated .*PNG without its IEND"),
        "cut.jpg": (ICL_JPG.read_bytes()[:5000], "is truncated .*JPEG without its end-of-image"),
        "cut.ppm": (NYU_PPM.read_bytes()[:4000], "not an image OpenCV can decode"),
        "notes.png": (b"these are my notes, not a picture\n", "not an image OpenCV can decode"),
    }
    for name, (content, msg) in cases.items():
        p = tmp_path / name
        if content is not None:
            p.write_bytes(content)
        with pytest.raises(InputError, match=msg) as err:
            io.read_image(p)
        assert str(p) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(InputError, match="is a folder"):
        io.read_image(tmp_path)


def test_depth_png_round_trip_within_1mm(tmp_path):
    rng = np.random.RandomState(0)
    depth = rng.uniform(0.001, 10.0, (48, 64)).astype(np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2], depth[0, 3] = np.nan, 0.0, 70.0, np.inf  # invalid / too far
    io.write_npy(tmp_path / "d.npy", depth)
    io.write_depth_png(tmp_path / "d.png", depth)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (48, 64)
    assert list(raw[0, :4]) == [0, 0, 0, 0]  # 0 = invalid: NaN, 0 m, > 65.535 m, inf
    back = io.read_depth_png(tmp_path / "d.png")
    npy = np.load(tmp_path / "d.npy")
    ok = np.isfinite(back)
    assert ok.sum() == 48 * 64 - 4
    assert np.abs(back[ok] - npy[ok]).max() <= 0.0005 + 1e-6  # rounding to the millimetre
    assert np.isnan(back[0, :4]).all()


def test_writers_leave_no_partial_file(tmp_path):
    target = tmp_path / "x.npy"
    io.write_npy(target, np.zeros(3))
    with pytest.raises(ValueError):
        io.write_npy(target, np.array([object()], dtype=object))  # pickling refused mid-write
    np.testing.assert_array_equal(np.load(target), np.zeros(3))  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.npy"]
    with pytest.raises(OutputError, match=r"^cannot write %s \(No such file or directory\): check the output folder"
                       % re.escape(str(tmp_path / "no" / "such" / "x.npy"))):
        io.write_npy(tmp_path / "no" / "such" / "x.npy", np.zeros(1))
    assert (target.stat().st_mode & 0o777) == io.FILE_MODE  # not mkstemp's 0600


def test_check_writable_dir(tmp_path):
    d = io.check_writable_dir(tmp_path / "a" / "b")
    assert d.is_dir()
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="exists and is not a folder"):
        io.check_writable_dir(f)
    with pytest.raises(OutputError, match="cannot create folder"):
        io.check_writable_dir(f / "sub")


def test_check_output_dir_refuses_without_creating_anything(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert io.check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert list(tmp_path.iterdir()) == [f]  # nothing made, no probe left
    with pytest.raises(OutputError, match="file exists and is not a folder: choose another --output-dir"):
        io.check_output_dir(f)
    with pytest.raises(OutputError, match=r"cannot create folder .*sub \(.*file is not a folder\)"):
        io.check_output_dir(f / "sub")
    with pytest.raises(OutputError, match=r"cannot create folder /proc/x \("):
        io.check_output_dir("/proc/x")


def test_float_images_are_stretched_and_say_so(tmp_path):
    ramp = np.linspace(0.5, 2.5, 48 * 64, dtype=np.float32).reshape(48, 64)
    assert cv2.imwrite(str(tmp_path / "f.tif"), np.dstack([ramp] * 3))
    notes = []
    img = io.read_image(tmp_path / "f.tif", notes=notes)
    assert img.dtype == np.uint16 and img.min() == 0 and img.max() == 65535
    assert notes == ["float32 input min-max stretched: its range 0.5..2.5 read as black..white"]
    assert cv2.imwrite(str(tmp_path / "c.tif"), np.full((8, 8), 3.0, np.float32))
    notes = []
    assert io.read_image(tmp_path / "c.tif", notes=notes).max() == 0
    assert notes == ["float32 input is constant (3): read as a black image"]
    notes = []
    io.read_image(NYU_PNG, notes=notes)
    assert notes == []


def test_quiet_opencv_silences_ffmpeg_before_the_first_video(monkeypatch):
    monkeypatch.delenv("OPENCV_FFMPEG_LOGLEVEL", raising=False)
    io.quiet_opencv()
    import os

    assert os.environ["OPENCV_FFMPEG_LOGLEVEL"] == "-8"
    monkeypatch.setenv("OPENCV_FFMPEG_LOGLEVEL", "32")  # a user debugging a video keeps their level
    io.quiet_opencv()
    assert os.environ["OPENCV_FFMPEG_LOGLEVEL"] == "32"


def test_video_writer_renames_at_close_and_abort_deletes(tmp_path):
    frames = [np.full((48, 64, 3), v, np.uint8) for v in (0, 80, 160, 240)]
    with io.AtomicVideoWriter(tmp_path / "v.avi", fps=12) as w:
        for f in frames:
            w.write(f)
        assert not (tmp_path / "v.avi").exists()  # only the temporary file until closed
    cap = cv2.VideoCapture(str(tmp_path / "v.avi"))
    n, means = 0, []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        n += 1
        means.append(f.mean())
    assert n == 4 and cap.get(cv2.CAP_PROP_FPS) == pytest.approx(12)
    assert means[0] < means[-1]
    with pytest.raises(RuntimeError):
        with io.AtomicVideoWriter(tmp_path / "w.avi", fps=12) as w:
            w.write(frames[0])
            raise RuntimeError("stream failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.avi"]


class _FullDisk:
    """A stand-in for cv2.VideoWriter on a disk that fills up: a real writer whose file is cut
    to ``keep`` of its bytes at release (cv2.VideoWriter reports no write error)."""

    real = cv2.VideoWriter

    def __init__(self, keep):
        self.keep = keep

    def __call__(self, path, *args):
        stand_in = self

        class Writer:
            def __init__(self):
                self.w = stand_in.real(path, *args)

            def isOpened(self):
                return self.w.isOpened()

            def write(self, frame):
                self.w.write(frame)

            def release(self):
                self.w.release()
                size = os.path.getsize(path)
                with open(path, "r+b") as f:
                    f.truncate(int(size * stand_in.keep))

        return Writer()


@pytest.mark.parametrize("keep, why", [(0.5, r"its last frame \(50 of 50\) cannot be read back"),
                                       (0.0, r"0 bytes after 50 frames")])
def test_video_writer_refuses_a_file_cut_short(tmp_path, monkeypatch, keep, why):
    monkeypatch.setattr(cv2, "VideoWriter", _FullDisk(keep))
    w = io.AtomicVideoWriter(tmp_path / "v.avi", fps=12)
    for v in range(50):
        w.write(np.full((48, 64, 3), v * 5, np.uint8))
    with pytest.raises(OutputError, match=r"^video %s came out incomplete \(%s\): is the disk full\? free space "
                       r"or choose another --output-dir, and run again$" % (re.escape(str(tmp_path / "v.avi")), why)):
        w.close()
    assert list(tmp_path.iterdir()) == []                      # the temporary file is deleted
    monkeypatch.setattr(cv2, "VideoWriter", _FullDisk(1.0))    # the whole file: accepted
    w = io.AtomicVideoWriter(tmp_path / "v.avi", fps=12)
    for v in range(50):
        w.write(np.full((48, 64, 3), v * 5, np.uint8))
    assert w.close() == tmp_path / "v.avi" and [p.name for p in tmp_path.iterdir()] == ["v.avi"]


def test_os_errors_while_writing_are_one_line_naming_the_file(tmp_path, monkeypatch):
    import errno

    from meter_edge.runtime.pointcloud import Intrinsics, write_pointcloud

    (tmp_path / "d.npy").mkdir()                     # a folder where the file goes: EISDIR at the rename
    with pytest.raises(OutputError, match=r"^cannot write %s \(Is a directory\): a folder has that name: move it "
                       r"away or choose another output folder$" % re.escape(str(tmp_path / "d.npy"))):
        io.write_npy(tmp_path / "d.npy", np.zeros((2, 2), np.float32))

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)           # a stand-in for a full disk
    depth = np.full((4, 4), 2.0, np.float32)
    cam = Intrinsics(5.0, 5.0, 2.0, 2.0, (4, 4))
    for path, write in ((tmp_path / "a_depth.png", lambda p: io.write_depth_png(p, depth)),
                        (tmp_path / "a.ply", lambda p: write_pointcloud(p, depth, cam))):
        with pytest.raises(OutputError, match=r"^cannot write %s \(No space left on device\): is the disk full\? free "
                           r"space or choose another output folder$" % re.escape(str(path))):
            write(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npy"]   # no temporary file left


def _with_thumbnail(jpeg: bytes, thumb: bytes) -> bytes:
    """``jpeg`` with an APP1 segment holding a whole small JPEG (as an EXIF thumbnail does)."""
    body = b"Exif\x00\x00" + thumb
    return jpeg[:2] + b"\xff\xe1" + (len(body) + 2).to_bytes(2, "big") + body + jpeg[2:]


@pytest.mark.parametrize("progressive", [0, 1])
def test_a_jpeg_with_a_long_trailer_is_read_and_a_cut_one_refused(tmp_path, progressive):
    rgb = io.read_image(ICL_JPG)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_PROGRESSIVE, progressive])
    jpeg = buf.tobytes()
    thumb = cv2.imencode(".jpg", cv2.resize(rgb, (64, 48)))[1].tobytes()
    expected = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    # A motion photo: the image, then an MP4 (here 200 KB that even hold FF D9 pairs) after its EOI.
    trailer = b"\x00\x00\x00\x18ftypmp42" + np.random.default_rng(0).integers(0, 256, 200000, np.uint8).tobytes()
    (tmp_path / "motion.jpg").write_bytes(_with_thumbnail(jpeg, thumb) + trailer)
    np.testing.assert_array_equal(io.read_image(tmp_path / "motion.jpg"), expected)
    # Really cut: within the scan data, and with an EXIF thumbnail whose own EOI comes first.
    for name, data in (("cut.jpg", jpeg[: len(jpeg) * 2 // 3]),
                       ("cut_thumb.jpg", _with_thumbnail(jpeg, thumb)[: len(jpeg) * 2 // 3])):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=r"%s is truncated \(a JPEG without its end-of-image marker\): re-copy "
                           r"or re-save the image$" % re.escape(str(tmp_path / name))):
            io.read_image(tmp_path / name)


def test_temporary_names_are_never_much_longer_than_the_name(tmp_path):
    from meter_edge.atomic import temp_path_for

    for name in ("a.npy", "1_image_depth.png", "y" * 200 + "_color.png", "x" * 251 + ".npy", "ü" * 122 + ".png"):
        tmp = temp_path_for(tmp_path / name)
        n, t = len(os.fsencode(name)), len(os.fsencode(tmp.name))
        assert t <= max(n + 3, 32) and t <= 255, (name, tmp.name)
        assert tmp.name.startswith(".") and tmp.name.endswith(".part" + Path(name).suffix)
        tmp.unlink()
    tmp = temp_path_for(tmp_path / "1_image_depth.png")   # a short name keeps its whole stem
    assert tmp.name.startswith(".1_image_depth.") and len(tmp.name) == len(".1_image_depth.") + 8 + len(".part.png")


def test_sample_image_is_shipped_and_rebuilds_identically():
    from meter_edge.data.make_sample import render_room

    p = io.sample_image_path()
    assert p.is_file() and p.parent.name == "data"
    img = io.read_image(p)
    rgb, depth = render_room()
    assert img.shape == rgb.shape == (480, 640, 3)
    assert int(np.abs(img.astype(int) - rgb.astype(int)).max()) <= 1  # same render (PNG is lossless)
    assert 1.9 < float(depth.min()) < float(depth.max()) <= 5.6
    assert "CC0" in (p.parent / "README.md").read_text()


@pytest.mark.parametrize("exc", [OSError(27, "File too large"), OSError("307200 requested and 5088 written")])
def test_an_os_error_in_an_atomic_path_block_is_a_full_disk_line_and_leaves_nothing(tmp_path, exc):
    from meter_edge.atomic import atomic_path

    with pytest.raises(OutputError, match=r"^cannot write %s \(%s\): is the disk full\? free space or choose another "
                       r"output folder$" % (re.escape(str(tmp_path / "a.npz")), exc.strerror or exc)):
        with atomic_path(tmp_path / "a.npz") as tmp:
            tmp.write_bytes(b"PK")
            raise exc
    assert list(tmp_path.iterdir()) == []
