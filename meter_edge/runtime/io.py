"""Reading images and writing depth outputs, never half-written. Torch-free, Python 3.8.

Readers refuse what they cannot read with an InputError that names the file (missing, a folder,
zero bytes, truncated, not an image). Writers go through a temporary file in the destination
folder and ``os.replace``, so an interrupted run leaves either the old file or the new one.

Output formats:
- ``.npy``: float32 metres, the full-precision depth;
- 16-bit PNG: uint16 millimetres, 0 = invalid (non-finite, <= 0, or beyond 65.535 m, which a
  uint16 in millimetres cannot hold: KITTI's far range lives only in the .npy);
- colour PNG / JPEG: 8-bit RGB given, written as the file format wants;
- PLY: see :mod:`meter_edge.runtime.pointcloud`.
"""
import os
from pathlib import Path
from typing import Iterator, List, Optional, Tuple, Union

import numpy as np

from ..atomic import (FILE_MODE, atomic_path, os_errors_named, output_error, probe_writable,  # noqa: F401
                      temp_path_for, write_bytes_atomic)
from ..errors import InputError, OutputError
from .preprocess import cv2

PathLike = Union[str, Path]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".ppm", ".pgm", ".pnm", ".pbm", ".bmp", ".tif", ".tiff",
                    ".webp")
VIDEO_EXTENSIONS = (".avi", ".mp4", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")
MAX_DEPTH_PNG_M = 65.535  # uint16 millimetres
SAMPLE_IMAGE_NAME = "sample_room.png"



def quiet_opencv() -> None:
    """Silence OpenCV's own stderr logging: our errors are the one line a user reads.

    FFmpeg (OpenCV's video backend) logs on its own, e.g. ``[mov,mp4,...] moov atom not found``
    for a truncated mp4; OpenCV reads OPENCV_FFMPEG_LOGLEVEL once, when the backend first
    opens a file, so this must run before the first VideoCapture/VideoWriter (every video
    reader and writer here calls it first). -8 is AV_LOG_QUIET. A value already set (to debug
    a video) is kept.
    """
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is not None:
        logging.setLogLevel(logging.LOG_LEVEL_SILENT)


def is_image_path(path: PathLike) -> bool:
    return Path(path).suffix.lower() in IMAGE_EXTENSIONS


def is_video_path(path: PathLike) -> bool:
    return Path(path).suffix.lower() in VIDEO_EXTENSIONS


def sample_image_path() -> Path:
    """The bundled synthetic room (meter_edge/data/sample_room.png, CC0; see data/README.md)."""
    return Path(__file__).resolve().parents[1] / "data" / SAMPLE_IMAGE_NAME


# ---------------------------------------------------------------------------------------------
# Reading


def _truncation(data: bytes) -> Optional[str]:
    """Why ``data`` looks cut short, or None. Checked before decoding because libpng prints its
    own complaint on stderr and old libjpeg builds decode a truncated JPEG into grey rows."""
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        # The last chunk of a complete PNG is IEND: length 0, type, CRC (12 bytes).
        if data[-12:-8] != b"\x00\x00\x00\x00" or data[-8:-4] != b"IEND":
            return "a PNG without its IEND end chunk"
    elif data[:2] == b"\xff\xd8":
        # EOI (FF D9) ends a JPEG. Phones append a whole MP4 after it (motion photos) and cameras
        # padding, so it is looked for where the image's own markers lead, not at the file's end.
        ended = _jpeg_reaches_eoi(data)
        if ended is None:  # markers not as expected: the old rule, EOI near the end
            ended = b"\xff\xd9" in data[-1024:]
        if not ended:
            return "a JPEG without its end-of-image marker"
    return None


def _jpeg_reaches_eoi(data: bytes) -> Optional[bool]:
    """Walk a JPEG's markers from SOI: True when they lead to EOI after a scan's data, False when
    the file ends first (cut short), None when the bytes are not laid out as markers. The
    segments are skipped by their lengths, so an EXIF thumbnail's own SOS/EOI do not count."""
    n, i, scanned = len(data), 2, False
    while i + 1 < n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if m == 0xD9:
            return scanned
        if m == 0x01 or 0xD0 <= m <= 0xD7:  # markers without a length
            i += 2
            continue
        if i + 4 > n:
            return False
        length = (data[i + 2] << 8) | data[i + 3]
        if length < 2:
            return None
        i += 2 + length
        if m == 0xDA:  # a scan: entropy-coded bytes up to the next marker (FF 00 and RSTn are data)
            scanned = True
            while True:
                j = data.find(b"\xff", i)
                if j < 0 or j + 1 >= n:
                    return False
                nxt = data[j + 1]
                if nxt == 0xFF:
                    i = j + 1
                elif nxt == 0x00 or 0xD0 <= nxt <= 0xD7:
                    i = j + 2
                else:
                    i = j
                    break
    return False


def read_image(path: PathLike, notes: Optional[List[str]] = None) -> np.ndarray:
    """Decode an image file: (H, W) grayscale, (H, W, 3) RGB or (H, W, 4) RGBA, uint8 or uint16.

    16-bit PNG/PGM/TIFF keep their 16 bits; float and 32-bit integer images (TIFF) are
    min-max stretched to 16 bits (their own range -> 0..65535), and ``notes``, when given, gets
    a line saying so. JPEG goes through OpenCV's colour reader, which applies the EXIF
    orientation as cv2.imread (the official recipe) does.
    Raises InputError naming the file when it is missing, a folder, empty, truncated or no image.
    """
    p = Path(path)
    if not p.exists():
        raise InputError("%s does not exist: check the path" % p)
    if p.is_dir():
        raise InputError("%s is a folder, not an image file" % p)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise InputError("%s cannot be read (%s): check its permissions" % (p, exc.strerror or exc)) from None
    if not data:
        raise InputError("%s is empty (0 bytes): re-copy or re-save the image" % p)
    why = _truncation(data)
    if why is not None:
        raise InputError("%s is truncated (%s): re-copy or re-save the image" % (p, why))
    quiet_opencv()
    buf = np.frombuffer(data, np.uint8)
    flag = cv2.IMREAD_COLOR if data[:2] == b"\xff\xd8" else cv2.IMREAD_UNCHANGED
    try:
        img = cv2.imdecode(buf, flag)
    except cv2.error:
        img = None
    if img is None or img.size == 0:
        raise InputError("%s is not an image OpenCV can decode (truncated, corrupt or not an image; "
                         "use PNG, JPEG, PPM/PGM, BMP or TIFF)" % p)
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    elif img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGBA)
    if img.dtype not in (np.uint8, np.uint16):
        dtype = img.dtype
        img, lo, hi = _to_uint16(img)
        if notes is not None:
            notes.append(stretch_note(str(dtype), lo, hi))
    return img


def stretch_note(dtype: str, lo: float, hi: float) -> str:
    """The note for an image :func:`read_image` min-max stretched."""
    if not hi > lo:
        return "%s input is constant (%g): read as a black image" % (dtype, lo)
    return "%s input min-max stretched: its range %g..%g read as black..white" % (dtype, lo, hi)


def _to_uint16(img: np.ndarray) -> Tuple[np.ndarray, float, float]:
    # float TIFF/EXR and 32-bit integer images: scale their own range to 16 bits, not clip.
    a = img.astype(np.float64)
    finite = a[np.isfinite(a)]
    lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)
    if hi <= lo:
        return np.zeros(img.shape, np.uint16), lo, hi
    out = np.round(np.clip((np.nan_to_num(a, nan=lo, posinf=hi, neginf=lo) - lo) / (hi - lo), 0.0, 1.0) * 65535.0)
    return out.astype(np.uint16), lo, hi


def read_depth_png(path: PathLike) -> np.ndarray:
    """A uint16-millimetre depth PNG -> float32 metres with NaN where it holds 0 (invalid)."""
    d = read_image(path)
    if d.dtype != np.uint16 or d.ndim != 2:
        raise InputError("%s is not a 16-bit single-channel depth PNG" % path)
    m = d.astype(np.float32) / np.float32(1000.0)
    m[d == 0] = np.nan
    return m


# ---------------------------------------------------------------------------------------------
# Writing


def check_output_dir(folder: PathLike) -> Path:
    """Refuse, before any work and without creating anything, an output folder that cannot be
    used: a file, or a folder that is missing and cannot be created (the nearest existing
    parent is a file or not writable), or an existing folder that is not writable.
    Raises OutputError naming the folder; returns ``folder`` as a Path."""
    d = Path(folder).expanduser()
    if d.exists() and not d.is_dir():
        raise OutputError("%s exists and is not a folder: choose another --output-dir" % d)
    if d.is_dir():
        why = probe_writable(d)
        if why is not None:
            raise OutputError("folder %s is not writable (%s): choose another --output-dir" % (d, why))
        return d
    parent = d.parent
    while not parent.exists() and not parent.is_symlink() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError("cannot create folder %s (%s is not a folder): choose another --output-dir" % (d, parent))
    why = probe_writable(parent)
    if why is not None:
        raise OutputError("cannot create folder %s (%s): choose another --output-dir" % (d, why))
    return d


def check_writable_dir(folder: PathLike, create: bool = True) -> Path:
    """``folder`` as an existing writable directory (created when missing and ``create``).

    Raises OutputError naming the folder when it cannot be created or written.
    """
    d = Path(folder)
    if d.exists() and not d.is_dir():
        raise OutputError("%s exists and is not a folder: choose another --output-dir" % d)
    if not d.exists():
        if not create:
            raise OutputError("folder %s does not exist: create it or choose another --output-dir" % d)
        try:
            d.mkdir(parents=True)
        except OSError as exc:
            raise OutputError("cannot create folder %s (%s): choose another --output-dir"
                              % (d, exc.strerror or exc)) from None
    why = probe_writable(d)
    if why is not None:
        raise OutputError("folder %s is not writable (%s): choose another --output-dir" % (d, why))
    return d


def write_npy(path: PathLike, array: np.ndarray) -> Path:
    """Save ``array`` as .npy atomically (np.save on an open file keeps the exact name)."""
    with atomic_path(path) as tmp, os_errors_named(path):
        with open(str(tmp), "wb") as f:
            np.save(f, np.asarray(array), allow_pickle=False)
    return Path(path)


def depth_to_mm16(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres, 0 where the depth is invalid or does not fit (> 65.535 m)."""
    d = np.asarray(depth_m, dtype=np.float64)
    mm = np.round(d * 1000.0)
    ok = np.isfinite(mm) & (mm >= 1) & (mm <= round(MAX_DEPTH_PNG_M * 1000.0))
    return np.where(ok, mm, 0).astype(np.uint16)


def encode_image(image: np.ndarray, ext: str = ".png") -> bytes:
    """Encode an RGB(A)/grayscale uint8/uint16 array to the bytes of an ``ext`` file."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    elif a.ndim == 3 and a.shape[2] == 4:
        a = cv2.cvtColor(a, cv2.COLOR_RGBA2BGRA)
    ok, buf = cv2.imencode(ext, a)
    if not ok:
        raise OutputError("OpenCV cannot encode a %s image of shape %s" % (ext, a.shape))
    return buf.tobytes()


def write_image(path: PathLike, image: np.ndarray) -> Path:
    """Write an RGB/RGBA/grayscale image (format from the extension) atomically."""
    return write_bytes_atomic(path, encode_image(image, Path(path).suffix.lower() or ".png"))


def write_depth_png(path: PathLike, depth_m: np.ndarray) -> Path:
    """Write depth in metres as a 16-bit PNG of millimetres (0 = invalid) atomically."""
    return write_bytes_atomic(path, encode_image(depth_to_mm16(depth_m), ".png"))


# ---------------------------------------------------------------------------------------------
# Video


VIDEO_FOURCC = {".avi": "MJPG", ".mp4": "mp4v", ".mkv": "MJPG", ".mov": "mp4v"}


def _video_short(path: Path, frames: int) -> Optional[str]:
    """Why the video file ``path`` does not hold the ``frames`` frames written to it, or None."""
    try:
        size = path.stat().st_size
    except OSError as exc:
        return "it is gone: %s" % (exc.strerror or exc)
    if size == 0:
        return "0 bytes after %d frames" % frames
    quiet_opencv()
    # FFmpeg where the build has it: OpenCV's fallback MJPEG reader prints on stderr for a cut file.
    registry = getattr(cv2, "videoio_registry", None)
    ffmpeg = registry is not None and registry.hasBackend(cv2.CAP_FFMPEG)
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG if ffmpeg else cv2.CAP_ANY)
    try:
        if not cap.isOpened():
            return "it cannot be opened again after %d frames" % frames
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if count > 0 and count != frames:
            return "it holds %d of the %d frames written" % (count, frames)
        # The header's count is patched in at release, even when the frames before it were lost.
        if frames > 1:
            cap.set(cv2.CAP_PROP_POS_FRAMES, frames - 1)
        ok, last = cap.read()
        if not ok or last is None:
            return "its last frame (%d of %d) cannot be read back" % (frames, frames)
    finally:
        cap.release()
    return None


class AtomicVideoWriter:
    """cv2.VideoWriter that writes to a temporary name and renames it at :meth:`close`.

    Frames are RGB uint8 of one size (taken from the first frame). :meth:`close` checks the file
    before the rename (:meth:`finish`); :meth:`abort` (also on an exception inside ``with``)
    deletes the partial file. Raises OutputError when OpenCV has no encoder for the extension,
    or when the file it wrote is cut short.
    """

    def __init__(self, path: PathLike, fps: float) -> None:
        self.path = Path(path)
        ext = self.path.suffix.lower()
        if ext not in VIDEO_FOURCC:
            raise OutputError("cannot write video %s: use one of %s" % (self.path, ", ".join(VIDEO_FOURCC)))
        self.fourcc = VIDEO_FOURCC[ext]
        self.fps = float(fps) if fps and fps > 0 else 30.0
        self._tmp = temp_path_for(self.path)  # type: Optional[Path]
        self._writer = None
        self._size = None  # type: Optional[Tuple[int, int]]
        self.frames = 0

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if self._writer is None:
            quiet_opencv()
            self._writer = cv2.VideoWriter(str(self._tmp), cv2.VideoWriter_fourcc(*self.fourcc), self.fps, (w, h))
            if not self._writer.isOpened():
                self.abort()
                raise OutputError("OpenCV cannot write %s video %s here: try an .avi output" % (self.fourcc, self.path))
            self._size = (h, w)
        elif (h, w) != self._size:
            raise OutputError("video frame of %dx%d after frames of %dx%d" % (h, w, self._size[0], self._size[1]))
        self._writer.write(cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
        self.frames += 1

    def finish(self) -> None:
        """Release the encoder and check the file it wrote (cv2.VideoWriter reports no write
        error: on a full disk the video is silently cut short). The file must be non-empty,
        open again with cv2.VideoCapture, hold as many frames as were written where the
        container says, and give its last frame back. Otherwise the temporary file is deleted
        and OutputError names the video (nothing is written for zero frames either)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        if self.frames == 0:
            self.abort()
            raise OutputError("no frame was written to %s" % self.path)
        why = _video_short(self._tmp, self.frames) if self._tmp is not None else None
        if why is not None:
            self.abort()
            raise OutputError("video %s came out incomplete (%s): is the disk full? free space or choose another "
                              "--output-dir, and run again" % (self.path, why))

    def commit(self) -> Path:
        """Move the finished file into place (after :meth:`finish`)."""
        tmp, self._tmp = self._tmp, None
        if tmp is not None:
            try:
                os.replace(str(tmp), str(self.path))
            except OSError as exc:
                tmp.unlink()
                raise output_error(self.path, exc) from None
        return self.path

    def close(self) -> Path:
        """Finish the file, check it and move it into place (see :meth:`finish`)."""
        self.finish()
        return self.commit()

    def abort(self) -> None:
        """Drop the partial file."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        tmp, self._tmp = self._tmp, None
        if tmp is not None and tmp.exists():
            tmp.unlink()

    def __enter__(self) -> "AtomicVideoWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
