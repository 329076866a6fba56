"""What ``meter-edge infer`` does, as a library: inputs -> planned outputs -> written files.

- :func:`collect_inputs` turns files, globs and folders into image and video lists, refusing a
  missing path, an unreadable folder or a folder without images before any work;
- :func:`check_plan` refuses options that do not fit the inputs, :func:`check_output_folder`
  an output folder that is an input folder or cannot be made, :func:`plan_outputs` outputs
  that exist (unless ``overwrite``): all before any work;
- :func:`plan_image_outputs` / :func:`plan_video_outputs` name every output file;
- :func:`run_images` / :func:`run_video` run the stream pipeline and write each output
  atomically; an image that cannot be read is reported and skipped.
Torch-free, Python 3.8.
"""
import glob
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Set, Tuple, Union

import numpy as np

from ..atomic import current_dir, name_max, os_errors_named
from ..errors import InputError, OutputError, UsageError
from .colormap import RANGE_MODES, colorize_for, side_by_side
from .io import (AtomicVideoWriter, IMAGE_EXTENSIONS, check_output_dir, check_writable_dir, is_image_path,
                 is_video_path, read_image, write_depth_png, write_image, write_npy)
from .pointcloud import (Intrinsics, check_camera_for, check_intrinsics, pointcloud_camera, resolve_intrinsics,
                         write_pointcloud)
from .postprocess import check_upsampling
from .stream import SourceItem, StreamReport, VideoSource, check_camera_index, run_stream

PathLike = Union[str, Path]
GLOB_CHARS = "*?["


@dataclass
class InputPlan:
    """Images (in order, without repeats) and videos to run; ``camera`` is a device index.
    ``folders``: the folders whose contents were listed (folder arguments, the folders a glob
    matched in), which must not receive the outputs."""

    images: List[Path] = field(default_factory=list)
    videos: List[Path] = field(default_factory=list)
    camera: Optional[int] = None
    folders: List[Path] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)  # e.g. videos in a folder, which are not read

    @property
    def count(self) -> int:
        return len(self.images) + len(self.videos) + (self.camera is not None)

    @property
    def streams(self) -> bool:
        """True when a video or the camera is among the inputs."""
        return bool(self.videos) or self.camera is not None

    def stream_sources(self) -> List[Tuple[Union[Path, int], str]]:
        """(video path or camera index, output stem) per stream, in order; two videos with one
        name (a/clip.mp4, b/clip.mp4) get clip and clip-2, as images do."""
        sources = list(self.videos)  # type: List[Union[Path, int]]
        names = [p.stem for p in self.videos]
        if self.camera is not None:
            sources.append(self.camera)
            names.append("camera%d" % self.camera)
        return list(zip(sources, _unique_stems(names)))


def _images_in_folder(folder: Path) -> List[Path]:
    try:
        names = sorted(os.listdir(str(folder)))
    except OSError as exc:
        raise InputError("cannot read folder %s (%s): check its permissions" % (folder, exc.strerror or exc)) from None
    return [folder / n for n in names if not n.startswith(".") and is_image_path(n) and (folder / n).is_file()]


def _videos_in_folder(folder: Path) -> List[Path]:
    return [folder / n for n in sorted(os.listdir(str(folder)))
            if not n.startswith(".") and is_video_path(n) and (folder / n).is_file()]


def collect_inputs(inputs: Sequence[PathLike], camera: Optional[int] = None) -> InputPlan:
    """Expand ``inputs`` (image/video files, quoted globs, folders of images) into an InputPlan.

    Raises InputError for a missing path, a glob that matches nothing, an unreadable folder or a
    folder without images; UsageError for no input at all or a camera mixed with files.
    """
    plan = InputPlan(camera=camera)
    if camera is not None:
        check_camera_index(camera)
    if camera is not None and inputs:
        raise UsageError("--camera runs alone: drop the file arguments or the --camera option")
    if camera is None and not inputs:
        raise UsageError("give image files, a folder, a video or --camera N (or --sample to try the bundled image)")
    seen = set()
    folders = set()  # type: set

    def listed(folder: Path) -> None:
        key = os.path.realpath(str(folder))
        if key not in folders:
            folders.add(key)
            plan.folders.append(folder)

    def add(p: Path) -> None:
        key = os.path.realpath(str(p))
        if key in seen:
            return
        seen.add(key)
        (plan.videos if is_video_path(p) else plan.images).append(p)

    for raw in inputs:
        text = str(raw)
        p = Path(text).expanduser()
        if not p.exists() and any(ch in text for ch in GLOB_CHARS):
            matches = sorted(m for m in glob.glob(str(p)) if Path(m).is_file())
            if not matches:
                raise InputError("no file matches %s: check the pattern" % text)
            for m in matches:
                listed(Path(m).parent)
                add(Path(m))
        elif p.is_dir():
            found = _images_in_folder(p)
            videos = _videos_in_folder(p)
            if videos and not found:
                raise InputError("folder %s holds %s and no images: a folder gives its images; pass the %s, e.g. %s"
                                 % (p, "1 video" if len(videos) == 1 else "%d videos" % len(videos),
                                    "video as a file" if len(videos) == 1 else "videos as files", videos[0]))
            if videos:
                plan.notes.append("%s: %d video%s not read (a folder gives its images; name a video to run it, "
                                  "e.g. %s)" % (p, len(videos), "" if len(videos) == 1 else "s", videos[0]))
            if not found:
                raise InputError("folder %s has no images (%s): point at the images or their folder"
                                 % (p, " ".join(IMAGE_EXTENSIONS)))
            listed(p)
            for m in found:
                add(m)
        elif p.exists():
            add(p)
        else:
            raise InputError("%s does not exist: check the path" % p)
    return plan


@dataclass
class OutputOptions:
    """Which files to write per image and how (see ``meter-edge infer --help``)."""

    npy: bool = True
    depth_png: bool = True
    color: bool = True
    side_by_side: bool = False
    pointcloud: bool = False
    frames: bool = False            # video: per-frame files as well as the output video
    range_mode: str = "card"        # colour range: the card's fixed range or per image
    upsampling: str = "bilinear"
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    ply_stride: Optional[int] = None  # None: every pixel (1)
    overwrite: bool = False

    def __post_init__(self) -> None:
        """Refuses, before any work, a bad value or a point-cloud option without ``pointcloud``
        (UsageError naming the flag)."""
        if self.range_mode not in RANGE_MODES:
            raise UsageError("unknown colour range %r: choose one of %s" % (self.range_mode, ", ".join(RANGE_MODES)))
        check_upsampling(self.upsampling)
        if not self.pointcloud:
            for flag, value in (("--fx", self.fx), ("--fy", self.fy), ("--cx", self.cx), ("--cy", self.cy),
                                ("--ply-stride", self.ply_stride)):
                if value is not None:
                    raise UsageError("%s is a point cloud option: add --pointcloud, or drop %s" % (flag, flag))
        if self.ply_stride is not None:
            from ..values import whole_number

            self.ply_stride = whole_number(self.ply_stride, "--ply-stride")
        if self.ply_stride is not None and self.ply_stride < 1:
            raise UsageError("--ply-stride must be at least 1, got %d" % self.ply_stride)
        check_intrinsics(self.fx, self.fy, self.cx, self.cy)

    @property
    def stride(self) -> int:
        return self.ply_stride if self.ply_stride is not None else 1


def check_plan(plan: InputPlan, opts: OutputOptions, max_frames: Optional[int] = None) -> None:
    """Refuse options that do nothing for these inputs (UsageError naming the flag): --max-frames
    or --frames without a video or camera; --pointcloud when every input is a stream without
    --frames (a video's point clouds are per frame). With images too, a video without --frames
    gets a note instead (see :func:`run_video`). Library callers: options that write nothing
    per image (every kind off) are refused too. Inputs whose outputs get a number (two a.*
    files: a and a-2) are named in ``plan.notes``."""
    if max_frames is not None and not plan.streams:
        raise UsageError("--max-frames applies to a video or --camera input")
    if opts.frames and not plan.streams:
        raise UsageError("--frames applies to a video or --camera input")
    if opts.pointcloud and plan.streams and not opts.frames and not plan.images:
        raise UsageError("--pointcloud on a video or camera writes one PLY per frame: add --frames")
    if (plan.images or opts.frames) and not output_names("x", opts):  # (the library's options only)
        raise UsageError("nothing to write per image: OutputOptions has npy, depth_png, color, side_by_side and "
                         "pointcloud all off; turn one on")
    renamed = [(p, stem) for p, stem in zip(plan.images, _unique_stems([p.stem for p in plan.images]))
               if stem != p.stem]
    renamed += [(p, stem) for p, stem in plan.stream_sources() if isinstance(p, Path) and stem != p.stem]
    if renamed:
        shown = ", ".join("%s writes %s.*" % (p, stem) for p, stem in renamed[:3])
        more = " and %d more" % (len(renamed) - 3) if len(renamed) > 3 else ""
        plan.notes.append("inputs of the same name get numbered outputs: %s%s" % (shown, more))


def check_output_folder(plan: InputPlan, out_dir: PathLike) -> Path:
    """Refuse, before any work and without creating it, an output folder that is one of the
    folders the inputs were listed from (the next run would read the depth maps back as
    images), a file, or a folder that cannot be made or written. OutputError. An output folder
    that holds named input files gets a note in ``plan.notes`` instead."""
    d = Path(out_dir).expanduser()
    key = os.path.realpath(str(d))
    for folder in plan.folders:
        if os.path.realpath(str(folder)) == key:
            raise OutputError("--output-dir %s is also an input folder: the next run would read its depth maps as "
                              "images; choose another --output-dir, e.g. %s-depth" % (d, Path(key).name or "depth"))
    beside = [p for p in plan.images if os.path.realpath(str(p.parent)) == key]
    if beside:  # named files, not a listed folder: allowed, but a later run on the folder would mix them
        plan.notes.append("the outputs go beside %s in %s: a later `meter-edge infer %s` would read the depth and "
                          "colour PNGs as images too" % (beside[0].name if len(beside) == 1 else "%d of the inputs"
                                                         % len(beside), d, d))
    return check_output_dir(d)


def plan_outputs(plan: InputPlan, out_dir: Path, opts: OutputOptions) -> None:
    """Refuse, before any work, outputs of the whole run that exist (unless ``opts.overwrite``):
    every image's files and every stream's videos and frame folder; and, even with
    ``opts.overwrite``, an output that is one of the run's inputs (a.png's colour map
    a_color.png when a_color.png is an input too). OutputError."""
    made = list(zip(plan.images, _image_output_paths(plan.images, out_dir, opts)))
    made += [(source, _video_output_paths(stem, out_dir, opts)) for source, stem in plan.stream_sources()]
    inputs = {os.path.realpath(str(p)): p for p in plan.images}
    inputs.update((os.path.realpath(str(p)), p) for p, _ in plan.stream_sources() if isinstance(p, Path))
    for source, outputs in made:  # first: --overwrite is no way out of this one
        for out in outputs.values():
            hit = inputs.get(os.path.realpath(str(out)))
            if hit is not None:
                raise OutputError("%s is an input, and the output %s of %s would replace it: choose another "
                                  "--output-dir" % (hit, out.name, source))
    plan_image_outputs(plan.images, out_dir, opts)
    for source, stem in plan.stream_sources():
        plan_video_outputs(stem, out_dir, opts, source)


def output_names(stem: str, opts: OutputOptions) -> Dict[str, str]:
    """File names (kind -> name) of one image's outputs."""
    names = {}
    if opts.npy:
        names["npy"] = "%s.npy" % stem
    if opts.depth_png:
        names["depth_png"] = "%s_depth.png" % stem
    if opts.color:
        names["color_png"] = "%s_color.png" % stem
    if opts.side_by_side:
        names["side_by_side_png"] = "%s_side.png" % stem
    if opts.pointcloud:
        names["ply"] = "%s.ply" % stem
    return names


def _unique_stems(names: Sequence[str]) -> List[str]:
    """One output stem per input name, in order: a repeated name gets -2, -3, ..., skipping any
    stem already given and any name that another input has (a/x.png b/x.png x-2.png -> x, x-3,
    x-2), so that no two inputs write the same files."""
    originals = set(names)
    used = set()  # type: Set[str]
    stems = []
    for name in names:
        stem, n = name, 1
        while stem in used or (n > 1 and stem in originals):
            n += 1
            stem = "%s-%d" % (name, n)
        used.add(stem)
        stems.append(stem)
    return stems


def _refuse_existing(paths: Sequence[Path], overwrite: bool, frames_dir: Optional[Path] = None) -> None:
    """Refuse output files that exist (unless ``overwrite``) and, even with ``overwrite``, an
    output file's name taken by a folder or the frames folder's by a file (no rename can
    replace them). ``frames_dir`` is refused as existing when it holds anything."""
    for p in paths:
        if p.is_dir():
            raise OutputError("%s is a folder where an output file goes: move it away or choose another --output-dir"
                              % p)
    if frames_dir is not None and frames_dir.exists() and not frames_dir.is_dir():
        raise OutputError("%s is a file where the per-frame folder goes: move it away or choose another --output-dir"
                          % frames_dir)
    if overwrite:
        return
    existing = [p for p in paths if p.exists()]
    if frames_dir is not None and frames_dir.is_dir() and any(frames_dir.iterdir()):
        existing.append(frames_dir)
    if existing:
        more = " (and %d more outputs)" % (len(existing) - 1) if len(existing) > 1 else ""
        raise OutputError("%s exists%s: pass --overwrite to replace, or choose another --output-dir"
                          % (existing[0], more))


def _refuse_long_names(source: Any, paths: Sequence[Path], out_dir: Path) -> None:
    """Refuse an input whose output names are longer than the output folder's filesystem takes
    (before anything looks at them: a stat of such a name fails). OutputError naming the input."""
    limit = name_max(out_dir)
    for p in paths:
        n = len(os.fsencode(p.name))
        if n > limit:
            raise OutputError("%s: its output %s...%s would have a %d-byte name, over the %d a file name can have in "
                              "%s: rename the input to a shorter name" % (source, p.name[:12], p.name[-12:], n, limit,
                                                                        out_dir))


def plan_image_outputs(images: Sequence[Path], out_dir: Path, opts: OutputOptions) -> List[Dict[str, Path]]:
    """Output paths per image (same order); OutputError if any exists and not ``opts.overwrite``,
    or if a name is too long for the folder's filesystem."""
    plans = _image_output_paths(images, out_dir, opts)
    for image, plan in zip(images, plans):
        _refuse_long_names(image, list(plan.values()), out_dir)
    _refuse_existing([p for plan in plans for p in plan.values()], opts.overwrite)
    return plans


def _image_output_paths(images: Sequence[Path], out_dir: Path, opts: OutputOptions) -> List[Dict[str, Path]]:
    return [{k: out_dir / v for k, v in output_names(stem, opts).items()}
            for stem in _unique_stems([p.stem for p in images])]


def _video_output_paths(stem: str, out_dir: Path, opts: OutputOptions) -> Dict[str, Path]:
    plan = {"color_video": out_dir / ("%s_color.avi" % stem)}
    if opts.side_by_side:
        plan["side_by_side_video"] = out_dir / ("%s_side.avi" % stem)
    if opts.frames:
        plan["frames_dir"] = out_dir / ("%s_frames" % stem)
    return plan


def plan_video_outputs(stem: str, out_dir: Path, opts: OutputOptions, source: Any = None) -> Dict[str, Path]:
    """The output video(s) and, with ``opts.frames``, the per-frame folder of a video or camera
    (``source``, named in errors: the video's path; default ``stem``)."""
    plan = _video_output_paths(stem, out_dir, opts)
    _refuse_long_names(source if source is not None else stem, list(plan.values()), out_dir)
    _refuse_existing([p for k, p in plan.items() if k != "frames_dir"], opts.overwrite, plan.get("frames_dir"))
    return plan


FRAME_STEM = "%06d"  # a video's frame k writes STEM_frames/000042.npy, 000042_depth.png, ...


def _is_frame_file(name: str) -> bool:
    """True for a name meter-edge gives a frame's output (:data:`FRAME_STEM` + an output suffix)."""
    suffixes = output_names("", OutputOptions(side_by_side=True, pointcloud=True)).values()
    return re.fullmatch(r"[0-9]{6,}(?:%s)" % "|".join(re.escape(x) for x in suffixes), name) is not None


def remove_frame_files(frames_dir: Path) -> int:
    """Delete the files of meter-edge's frame naming in ``frames_dir`` (a previous, longer run's
    frames would stay beside the new ones); any other file is kept. Returns how many."""
    removed = 0
    for name in sorted(os.listdir(str(frames_dir))):
        p = frames_dir / name
        if _is_frame_file(name) and p.is_file() and not p.is_symlink():
            with os_errors_named(p):
                p.unlink()
            removed += 1
    return removed


def new_output_dir(base: Optional[PathLike] = None) -> Path:
    """Create and return a new folder ``depth-YYYYmmdd-HHMMSS`` (``-2``, ``-3``... if taken) in
    ``base`` (the current directory). Raises OutputError when ``base`` is not writable."""
    root = check_writable_dir(Path(base) if base is not None else current_dir(), create=False)
    stamp = time.strftime("depth-%Y%m%d-%H%M%S")
    for n in range(1, 1000):
        d = root / (stamp if n == 1 else "%s-%d" % (stamp, n))
        try:
            d.mkdir()
            return d
        except FileExistsError:
            continue
        except OSError as exc:
            raise OutputError("cannot create folder %s (%s): choose --output-dir" % (d, exc.strerror or exc)) from None
    raise OutputError("too many output folders named %s* in %s: choose --output-dir" % (stamp, root))


@dataclass
class ItemResult:
    """One input's outcome: the files written (kind -> path) or the error that skipped it."""

    input: str
    ok: bool
    outputs: Dict[str, str] = field(default_factory=dict)
    error: Optional[str] = None
    notes: List[str] = field(default_factory=list)
    size_hw: Optional[Tuple[int, int]] = None
    frames: int = 0
    files: int = 0  # files written: the outputs, plus every per-frame file of a video
    depth_min_m: Optional[float] = None
    depth_max_m: Optional[float] = None
    # ms per stage (stream.STAGES); "write": making and writing the outputs, as in the run's mean_ms
    timings_ms: Dict[str, float] = field(default_factory=dict)
    intrinsics: Optional[Dict[str, float]] = None  # the point cloud's camera {fx, fy, cx, cy}

    def to_dict(self) -> Dict[str, Any]:
        """Every key always there (null, 0, [] or {} where it does not apply: the size of an input
        that was not read, the frames of an image, the intrinsics without --pointcloud)."""
        return {"input": self.input, "ok": self.ok, "outputs": self.outputs, "error": self.error,
                "files": self.files, "notes": list(self.notes),
                "size_hw": list(self.size_hw) if self.size_hw is not None else None, "frames": self.frames,
                "depth_min_m": round(self.depth_min_m, 4) if self.depth_min_m is not None else None,
                "depth_max_m": round(self.depth_max_m, 4) if self.depth_max_m is not None else None,
                "intrinsics": self.intrinsics,
                "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()}}


# An input with a side under this fraction of the network's is upsampled so much that the depth
# says little (a 1x1 image still gets a confident-looking map).
SMALL_INPUT_FRACTION = 0.25
# Aspect ratios (W/H) further apart than this factor: the frame is squeezed that much to fit.
ASPECT_NOTE_FACTOR = 1.5


def aspect_note(size_hw: Sequence[int], input_size: Sequence[int]) -> Optional[str]:
    """The note for an input whose aspect ratio differs from the model's input (H, W) by more
    than :data:`ASPECT_NOTE_FACTOR`: it is resized to that input regardless, so its scene is
    squeezed, which the network never saw in training. None otherwise."""
    h, w = int(size_hw[0]), int(size_hw[1])
    ih, iw = int(input_size[0]), int(input_size[1])
    ratio = (float(w) / h) / (float(iw) / ih)
    if max(ratio, 1.0 / ratio) <= ASPECT_NOTE_FACTOR:
        return None
    return ("a %dx%d input (HxW, aspect %.2f) is resized to the model's %dx%d (aspect %.2f), squeezed %.1fx: its depth "
            "is less reliable; crop it to the model's aspect, or export at an --input-size of this camera's aspect"
            % (h, w, float(w) / h, ih, iw, float(iw) / ih, max(ratio, 1.0 / ratio)))


def _image_notes(image: np.ndarray, read_notes: Sequence[str] = (), input_size: Optional[Sequence[int]] = None
                 ) -> List[str]:
    """What was done to an input: ``read_notes`` from :func:`read_image` (a float image
    stretched), then channels and bit depth, and whether it is far smaller than the network's
    ``input_size`` (H, W) or of a far other aspect ratio (:func:`aspect_note`)."""
    notes = list(read_notes)
    if input_size is not None:
        h, w = image.shape[:2]
        if h < SMALL_INPUT_FRACTION * input_size[0] or w < SMALL_INPUT_FRACTION * input_size[1]:
            notes.append("a %dx%d input (HxW) is upsampled to the model's %dx%d: its depth is unreliable"
                         % (h, w, input_size[0], input_size[1]))
        squeezed = aspect_note((h, w), input_size)
        if squeezed:
            notes.append(squeezed)
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        notes.append("grayscale input replicated to 3 channels (METER was trained on colour images)")
    elif image.ndim == 3 and image.shape[2] == 4:
        notes.append("alpha channel dropped")
    if image.dtype == np.uint16 and not read_notes:
        notes.append("16-bit input scaled by 1/65535")
    return notes


def write_depth_outputs(paths: Dict[str, Path], image: np.ndarray, depth: np.ndarray, card: Any,
                        opts: OutputOptions, cam: Optional[Intrinsics] = None,
                        written: Optional[Dict[str, str]] = None) -> Dict[str, str]:
    """Write the outputs ``paths`` names for one image and its depth (each atomically); the
    point cloud's camera is ``cam``, or resolved from ``opts`` and the card. Each file written
    goes into ``written`` (returned) as it is done: after an OutputError it holds those before."""
    written = {} if written is None else written
    if "npy" in paths:
        written["npy"] = str(write_npy(paths["npy"], depth.astype(np.float32, copy=False)))
    if "depth_png" in paths:
        written["depth_png"] = str(write_depth_png(paths["depth_png"], depth))
    color = None
    if "color_png" in paths or "side_by_side_png" in paths:
        color = colorize_for(depth, card, opts.range_mode)
    if "color_png" in paths:
        written["color_png"] = str(write_image(paths["color_png"], color))
    if "side_by_side_png" in paths:
        written["side_by_side_png"] = str(write_image(paths["side_by_side_png"], side_by_side(image, color)))
    if "ply" in paths:
        if cam is None:
            cam = resolve_intrinsics(card, (depth.shape[1], depth.shape[0]), opts.fx, opts.fy, opts.cx, opts.cy)
        write_pointcloud(paths["ply"], depth, cam, image, stride=opts.stride)
        written["ply"] = str(paths["ply"])
    return written


def _file_source(images: Sequence[Path], notes: Dict[int, List[str]]) -> Iterator[SourceItem]:
    # notes[i]: what read_image did to image i (filled before the image is queued, read by the sink)
    for i, p in enumerate(images):
        try:
            read_notes = []  # type: List[str]
            image = read_image(p, notes=read_notes)
            notes[i] = read_notes
            yield i, image
        except InputError as exc:
            yield i, exc


@dataclass
class InferReport:
    """A whole ``infer`` run: one ItemResult per input plus the stream's timing."""

    output_dir: str
    items: List[ItemResult] = field(default_factory=list)
    stream: StreamReport = field(default_factory=StreamReport)

    @property
    def ok_count(self) -> int:
        return sum(1 for it in self.items if it.ok)

    @property
    def failed_count(self) -> int:
        return sum(1 for it in self.items if not it.ok)

    @property
    def files(self) -> int:
        """Files written in all (per-frame files included, also those of a video that failed)."""
        return sum(it.files for it in self.items)

    def exit_code(self) -> int:
        """0 all written, 1 some inputs failed (the others written), 2 none written completely."""
        if self.failed_count == 0:
            return 0
        return 1 if self.ok_count else 2

    def to_dict(self) -> Dict[str, Any]:
        return {"output_dir": self.output_dir, "count": len(self.items), "ok": self.ok_count,
                "failed": self.failed_count, "frames": self.stream.frames, "files": self.files,
                "seconds": round(self.stream.seconds, 4), "fps": round(self.stream.fps, 3),
                "mean_ms": {k: round(v, 3) for k, v in self.stream.mean_ms().items()},
                "interrupted": self.stream.interrupted, "items": [it.to_dict() for it in self.items]}


Progress = Callable[[ItemResult], None]


def run_images(estimator: Any, images: Sequence[Path], out_dir: Path, opts: OutputOptions,
               progress: Optional[Progress] = None, report: Optional[InferReport] = None) -> InferReport:
    """Depth for every image, outputs written to ``out_dir`` (decode, inference and writing
    overlapped). Unreadable images are reported in their ItemResult and skipped.

    Raises OutputError before any work when an output exists (without ``opts.overwrite``). A
    write that fails midway (a full disk) fails that image's item, with the files it wrote before
    (the file being written is never left half-written), and the run goes on.
    """
    if opts.pointcloud:
        check_camera_for(estimator.card, opts.fx)
    plans = plan_image_outputs(images, out_dir, opts)
    check_writable_dir(out_dir)
    report = report if report is not None else InferReport(str(out_dir))
    results = [None] * len(images)  # type: List[Optional[ItemResult]]
    read_notes = {}  # type: Dict[int, List[str]]

    def sink(i: int, image: np.ndarray, depth: np.ndarray, timings: Dict[str, float]) -> None:
        t0 = time.perf_counter()
        cam, cam_notes = None, []  # type: Optional[Intrinsics], List[str]
        if "ply" in plans[i]:
            cam, cam_notes = pointcloud_camera(estimator.card, (depth.shape[1], depth.shape[0]),
                                               opts.fx, opts.fy, opts.cx, opts.cy)
        written = {}  # type: Dict[str, str]
        try:
            write_depth_outputs(plans[i], image, depth, estimator.card, opts, cam, written)
        except OutputError as exc:  # a full disk...: this item fails (its complete files stay), the run goes on
            read_notes.pop(i, None)
            res = ItemResult(str(images[i]), False, dict(written), error=str(exc), files=len(written),
                             size_hw=tuple(depth.shape))
            results[i] = res
            if progress is not None:
                progress(res)
            return
        timings["write"] = (time.perf_counter() - t0) * 1e3  # the outputs only (the stream keeps this value)
        finite = depth[np.isfinite(depth)]
        res = ItemResult(str(images[i]), True, written,
                         notes=_image_notes(image, read_notes.pop(i, ()), estimator.card.input_size) + cam_notes,
                         intrinsics=cam.as_dict() if cam is not None else None,
                         files=len(written), size_hw=tuple(depth.shape),
                         depth_min_m=float(finite.min()) if finite.size else None,
                         depth_max_m=float(finite.max()) if finite.size else None, timings_ms=dict(timings))
        results[i] = res
        if progress is not None:
            progress(res)

    def on_error(i: int, exc: BaseException) -> None:
        res = ItemResult(str(images[i]), False, error=str(exc))
        results[i] = res
        if progress is not None:
            progress(res)

    stream = run_stream(estimator, _file_source(images, read_notes), sink, on_error=on_error,
                        upsampling=opts.upsampling)
    report.items.extend(r for r in results if r is not None)
    _merge_stream(report.stream, stream)
    return report


def _merge_stream(total: StreamReport, part: StreamReport) -> None:
    total.frames += part.frames
    total.failed += part.failed
    total.seconds += part.seconds
    total.interrupted = total.interrupted or part.interrupted
    for k, v in part.stage_ms.items():
        total.stage_ms[k].extend(v)


def run_video(estimator: Any, source: VideoSource, stem: str, out_dir: Path, opts: OutputOptions,
              progress: Optional[Callable[[int], None]] = None,
              report: Optional[InferReport] = None) -> InferReport:
    """Depth for every frame of ``source`` (video file or camera) -> ``<stem>_color.avi`` (and
    ``<stem>_side.avi`` with side-by-side; per-frame files in ``<stem>_frames/`` with
    ``opts.frames``). Ctrl-C ends a camera run and keeps what was recorded (before the first
    frame: no item is added, nothing is written); an error deletes the partial videos, and a
    video cut short on disk fails its item. Raises OutputError for existing outputs before any work. Point clouds
    are per frame: without ``opts.frames`` none is written and the item's notes say so.
    """
    if opts.pointcloud and opts.frames:
        check_camera_for(estimator.card, opts.fx)
    plan = plan_video_outputs(stem, out_dir, opts, source.name)
    check_writable_dir(out_dir)
    report = report if report is not None else InferReport(str(out_dir))
    frame_opts = None
    made_frames_dir = opts.frames and not plan["frames_dir"].exists()
    if opts.frames:
        check_writable_dir(plan["frames_dir"])
        if opts.overwrite:
            remove_frame_files(plan["frames_dir"])
        frame_opts = opts
    writers = {k: AtomicVideoWriter(plan[k], source.fps) for k in ("color_video", "side_by_side_video") if k in plan}
    ranges = []  # type: List[Tuple[float, float]]
    frame_files = [0]

    def drop_empty_frames_dir() -> None:
        """A per-frame folder this run made and wrote nothing into goes again."""
        if made_frames_dir and plan["frames_dir"].is_dir() and not any(plan["frames_dir"].iterdir()):
            plan["frames_dir"].rmdir()

    def sink(i: int, image: np.ndarray, depth: np.ndarray, timings: Dict[str, float]) -> None:
        t0 = time.perf_counter()
        color = colorize_for(depth, estimator.card, opts.range_mode)
        writers["color_video"].write(color)
        if "side_by_side_video" in writers:
            writers["side_by_side_video"].write(side_by_side(image, color))
        if frame_opts is not None:
            names = output_names(FRAME_STEM % i, frame_opts)
            written = {}  # type: Dict[str, str]
            try:
                write_depth_outputs({k: plan["frames_dir"] / v for k, v in names.items()}, image, depth,
                                    estimator.card, frame_opts, written=written)
            finally:  # a frame cut by a full disk: the files it did write are counted
                frame_files[0] += len(written)
        timings["write"] = (time.perf_counter() - t0) * 1e3  # as run_images measures it: the outputs only
        finite = depth[np.isfinite(depth)]
        if finite.size:
            ranges.append((float(finite.min()), float(finite.max())))
        if progress is not None:
            progress(i)

    try:
        stream = run_stream(estimator, source, sink, upsampling=opts.upsampling)
    except OutputError as exc:  # a per-frame file could not be written (a full disk): this item fails
        for w in writers.values():
            w.abort()
        drop_empty_frames_dir()
        report.items.append(ItemResult(source.name, False, {"frames_dir": str(plan["frames_dir"])}
                                       if frame_files[0] else {}, error=str(exc), size_hw=tuple(source.size_hw),
                                       files=frame_files[0]))
        return report
    except BaseException:
        for w in writers.values():
            w.abort()
        raise
    if stream.interrupted and stream.frames == 0:  # Ctrl-C before its first frame: not started
        for w in writers.values():
            w.abort()
        drop_empty_frames_dir()
        _merge_stream(report.stream, stream)
        return report
    outputs = {}  # type: Dict[str, str]
    if "frames_dir" in plan:
        outputs["frames_dir"] = str(plan["frames_dir"])
    try:
        for w in writers.values():
            w.finish()  # every video checked before any is moved into place
    except OutputError as exc:  # cut short (a full disk): this item fails, its videos are deleted
        for w in writers.values():
            w.abort()
        report.items.append(ItemResult(source.name, False, outputs if frame_files[0] else {}, error=str(exc),
                                       size_hw=tuple(source.size_hw), frames=stream.frames, files=frame_files[0]))
        _merge_stream(report.stream, stream)
        return report
    outputs.update((k, str(w.commit())) for k, w in writers.items())
    item = ItemResult(source.name, True, outputs, size_hw=tuple(source.size_hw), frames=stream.frames,
                      files=len(writers) + frame_files[0], timings_ms=stream.mean_ms())
    if opts.pointcloud and opts.frames:
        cam, cam_notes = pointcloud_camera(estimator.card, (source.size_hw[1], source.size_hw[0]),
                                           opts.fx, opts.fy, opts.cx, opts.cy)
        item.intrinsics = cam.as_dict()
        item.notes.extend(cam_notes)
    squeezed = aspect_note(source.size_hw, estimator.card.input_size)
    if squeezed:
        item.notes.append(squeezed)
    if source.cut_short:
        item.notes.append("the video ended after %d of the %d frames its header counts: it is probably truncated "
                          "(re-copy it for the rest)" % (source.frames_read, source.frame_count))
    if opts.pointcloud and not opts.frames:
        item.notes.append("no point cloud for a %s without --frames (add --frames for one PLY per frame)"
                          % ("camera" if source.is_camera else "video"))
    if ranges:
        item.depth_min_m = min(r[0] for r in ranges)
        item.depth_max_m = max(r[1] for r in ranges)
    report.items.append(item)
    _merge_stream(report.stream, stream)
    return report
