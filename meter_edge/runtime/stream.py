"""Stream mode: decode, inference and writing overlapped on threads with bounded queues.

Three stages, each on its own thread, in order (one thread per stage keeps frame order):

    source thread:  decode (next frame from a video/camera/file list) + preprocess  -> queue A
    caller thread:  inference (onnxruntime releases the GIL while it runs)          -> queue B
    writer thread:  postprocess (resize, metres, clamp) + the sink (colour map, files, video)

The queues hold a few frames (``queue_size``), so memory stays bounded when one stage is slower
than another and a live camera is never buffered without limit. Per-stage times are measured
for every frame (decode, preprocess, inference, postprocess, write). ``write`` is the sink's
time, or what the sink itself puts in ``timings["write"]`` (the sinks of :mod:`.batch` time the
making and writing of the outputs: colour map, encoding, files, not their bookkeeping or the
progress display), so a run's mean and an item's ``timings_ms`` measure the same thing.
Torch-free, Python 3.8.
"""
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple, Union

import numpy as np

from ..errors import InputError, MeterEdgeError, UsageError
from .io import quiet_opencv
from .preprocess import cv2

STAGES = ("decode", "preprocess", "inference", "postprocess", "write")
# onnxruntime's idle intra-op workers spin by default, burning the cores the decode and write
# threads need: with 2 threads, stream mode takes ~15 ms of CPU per frame spinning and ~9 ms
# without (benchmarks/stream.md, cpu_per_frame). Pass as DepthEstimator(..., session_config=...).
STREAM_SESSION_CONFIG = {"session.intra_op.allow_spinning": "0"}


def stream_threads() -> int:
    """Default intra-op threads in stream mode: all CPUs but one, which the decode/preprocess and
    postprocess/write threads need (benchmarks/stream.md: on 2 CPUs, 1 inference thread gives the
    highest stream fps, 0.95x the bare model's with no sink and 0.86x writing a video, paired)."""
    from .backends import default_threads

    return max(1, default_threads() - 1)


_END = object()

# A source yields (key, image) pairs; an image that could not be read is yielded as
# (key, exception) so that it is reported in order and the stream goes on.
SourceItem = Tuple[Any, Union[np.ndarray, BaseException]]
Sink = Callable[[Any, np.ndarray, np.ndarray, Dict[str, float]], None]
ErrorSink = Callable[[Any, BaseException], None]


@dataclass
class StreamReport:
    """What a stream run did: frames written, failures, wall time, per-stage mean ms."""

    frames: int = 0
    failed: int = 0
    seconds: float = 0.0
    interrupted: bool = False
    stage_ms: Dict[str, List[float]] = field(default_factory=lambda: {s: [] for s in STAGES})

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def mean_ms(self) -> Dict[str, float]:
        return {s: (float(np.mean(v)) if v else 0.0) for s, v in self.stage_ms.items()}

    def to_dict(self) -> Dict[str, Any]:
        return {"frames": self.frames, "failed": self.failed, "seconds": round(self.seconds, 4),
                "fps": round(self.fps, 3), "interrupted": self.interrupted,
                "mean_ms": {k: round(v, 3) for k, v in self.mean_ms().items()}}


def check_camera_index(index: int) -> int:
    """Refuse a negative camera index (cv2.VideoCapture(-1) crashes OpenCV): UsageError."""
    if index < 0:
        raise UsageError("--camera takes a device index, 0 or more (0 for /dev/video0; ls /dev/video* lists them), "
                         "got %d" % index)
    return index


class VideoSource:
    """Frames (RGB uint8) of a video file or a camera via cv2.VideoCapture.

    Raises InputError naming the video or camera when it cannot be opened or gives no frame.
    ``max_frames`` stops a camera (which never ends on its own) or shortens a video.
    """

    def __init__(self, source: Union[str, Path, int], max_frames: Optional[int] = None) -> None:
        quiet_opencv()
        self.is_camera = isinstance(source, int)
        if self.is_camera:
            check_camera_index(source)
        self.name = "camera %d" % source if self.is_camera else str(source)
        if not self.is_camera:
            p = Path(source)
            if not p.is_file():
                raise InputError("video %s does not exist: check the path" % p)
            if p.stat().st_size == 0:
                raise InputError("video %s is empty (0 bytes): re-copy it" % p)
        cap = cv2.VideoCapture(source if self.is_camera else str(source))
        if not cap.isOpened():
            raise InputError("cannot open %s: %s" % (self.name, "check that it is connected and not in use "
                             "(ls /dev/video*)" if self.is_camera else "not a video OpenCV can decode"))
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise InputError("%s gives no frame: %s" % (self.name, "check the camera" if self.is_camera
                                                        else "the video is empty, truncated or not a video"))
        self._cap = cap
        self._first = first  # type: Optional[np.ndarray]
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if 0 < fps < 1000 else 30.0
        count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = None if self.is_camera or count <= 0 else count  # type: Optional[int]
        if max_frames is not None and self.frame_count is not None:
            self.frame_count = min(self.frame_count, max_frames)
        self.max_frames = max_frames
        self.size_hw = tuple(first.shape[:2])
        self.frames_read = 0
        # Set when the file ended before the frames its header counts (a truncated video).
        self.cut_short = False

    def __iter__(self) -> Iterator[SourceItem]:
        n = 0
        try:
            while self.max_frames is None or n < self.max_frames:
                if self._first is not None:
                    frame, self._first = self._first, None
                else:
                    ok, frame = self._cap.read()
                    if not ok or frame is None:
                        self.cut_short = self.frame_count is not None and n < self.frame_count
                        return
                n += 1
                self.frames_read = n
                yield n - 1, cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        finally:
            self.close()

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None


def _put(q: "queue.Queue", item: Any, stop: threading.Event) -> bool:
    # A bounded put that gives up when the run is stopping (so no thread blocks forever).
    while not stop.is_set():
        try:
            q.put(item, timeout=0.05)
            return True
        except queue.Full:
            continue
    return False


def _get(q: "queue.Queue", stop: threading.Event) -> Any:
    while True:
        try:
            return q.get(timeout=0.05)
        except queue.Empty:
            if stop.is_set():
                return _END


def run_stream(estimator: Any, source: Iterable[SourceItem], sink: Sink, *,
               on_error: Optional[ErrorSink] = None, upsampling: str = "bilinear",
               queue_size: int = 4) -> StreamReport:
    """Run ``estimator`` over ``source`` with the three stages overlapped; call
    ``sink(key, image, depth_m, timings_ms)`` for every frame in source order (on the writer
    thread) and ``on_error(key, exc)`` for every item the source could not read.

    A MeterEdgeError or any other exception in a stage stops the run and is raised here after
    all threads have ended. Ctrl-C stops reading and returns with ``interrupted`` set (a camera
    recording is ended this way): the frames already inferred are written, the one being
    inferred and those queued behind it are not, so the sink has seen a prefix of the source.
    """
    if queue_size < 1:
        raise ValueError("queue_size must be at least 1")
    q_in = queue.Queue(maxsize=queue_size)  # type: queue.Queue
    q_out = queue.Queue(maxsize=queue_size)  # type: queue.Queue
    stop = threading.Event()      # abort everything (an error)
    no_more = threading.Event()   # stop reading new frames (Ctrl-C)
    errors = []  # type: List[BaseException]
    report = StreamReport()

    def read_stage() -> None:
        it = iter(source)
        try:
            while not no_more.is_set() and not stop.is_set():
                t0 = time.perf_counter()
                try:
                    key, image = next(it)
                except StopIteration:
                    break
                t1 = time.perf_counter()
                if isinstance(image, BaseException):
                    if not _put(q_in, (key, image, None, {}), stop):
                        return
                    continue
                try:
                    x = estimator.prepare(image)
                except InputError as exc:  # e.g. a 2-channel image: this item fails, the stream goes on
                    if not _put(q_in, (key, exc, None, {}), stop):
                        return
                    continue
                t2 = time.perf_counter()
                timings = {"decode": (t1 - t0) * 1e3, "preprocess": (t2 - t1) * 1e3}
                if not _put(q_in, (key, image, x, timings), stop):
                    return
        except BaseException as exc:  # reported by run_stream once every thread is done
            errors.append(exc)
            stop.set()
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()
            _put(q_in, _END, stop)

    def write_stage() -> None:
        try:
            while True:
                item = _get(q_out, stop)
                if item is _END:
                    return
                key, image, raw, timings = item
                if raw is None:
                    report.failed += 1
                    if on_error is not None:
                        on_error(key, image)
                    continue
                t0 = time.perf_counter()
                depth = estimator.finish(raw, image.shape[:2], upsampling)
                t1 = time.perf_counter()
                timings["postprocess"] = (t1 - t0) * 1e3
                sink(key, image, depth, timings)
                timings.setdefault("write", (time.perf_counter() - t1) * 1e3)  # unless the sink measured it
                for s in STAGES:
                    report.stage_ms[s].append(timings.get(s, 0.0))
                report.frames += 1
        except BaseException as exc:
            errors.append(exc)
            stop.set()

    reader = threading.Thread(target=read_stage, name="meter-edge-read", daemon=True)
    writer = threading.Thread(target=write_stage, name="meter-edge-write", daemon=True)
    start = time.perf_counter()
    reader.start()
    writer.start()
    try:
        while True:
            try:
                item = _get(q_in, stop)
                if item is _END:
                    break
                if report.interrupted:
                    continue  # after Ctrl-C: drained (the reader can end), never written
                key, image, x, timings = item
                raw = None
                if x is not None:
                    t0 = time.perf_counter()
                    raw = estimator.infer_raw(x)
                    timings["inference"] = (time.perf_counter() - t0) * 1e3
                if not _put(q_out, (key, image, raw, timings), stop):
                    break
            except KeyboardInterrupt:
                # The item in hand may be lost (the interrupt can land anywhere in this loop), so
                # nothing after it is written either: what was written stays a contiguous prefix
                # of the source (no gap in a video, no missing image in the middle). Items
                # already handed to the writer finish; the reader ends after its current one.
                report.interrupted = True
                no_more.set()
    except BaseException as exc:
        errors.append(exc)
        stop.set()
    finally:
        _put(q_out, _END, stop)
        reader.join()
        writer.join()
        report.seconds = time.perf_counter() - start
    if errors:
        first = next((e for e in errors if isinstance(e, MeterEdgeError)), errors[0])
        raise first
    return report


def measure_bare_fps(estimator: Any, image: np.ndarray, frames: int = 50, warmup: int = 5) -> float:
    """Frames per second of the network alone (inference on one prepared input, back to back):
    the reference stream mode is compared with."""
    x = estimator.prepare(image)
    for _ in range(warmup):
        estimator.infer_raw(x)
    t0 = time.perf_counter()
    for _ in range(frames):
        estimator.infer_raw(x)
    return frames / (time.perf_counter() - t0)
