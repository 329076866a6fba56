"""``meter-edge infer`` as one library call: :func:`run_infer` takes an :class:`InferRequest`
and returns an :class:`InferOutcome`. The CLI parses the flags into the request, draws the
progress bars it is handed and prints the outcome; a Python user gets the same behaviour:

- everything that can be refused is refused before any output (the arguments, then the
  inputs and the outputs, then the model), so an error is the only thing a failed run leaves;
- every video is opened before the model loads, the camera after it (its frames are fresh),
  and all of them are closed whatever happens;
- an image that cannot be read or a video that cannot be opened is a failed item of the report
  among others; when it is the only input it is refused before the model loads, unless
  ``report_every_input`` asks for its report (``infer --json``: the model loads, the item fails);
- a new output folder that received nothing is removed again;
- the exit code: 0 all written, 1 some inputs failed, 2 none written completely, 130 interrupted (Ctrl-C or
  SIGTERM; not for a camera, which is how a camera run ends).

Torch-free, Python 3.8.
"""
import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple

from ..cards import DEFAULT_DATASET
from ..atomic import current_dir
from ..errors import MeterEdgeError, UsageError
from . import batch
from .preprocess import GRAYSCALE_WARNING

Notify = Callable[[str], None]
# bar(total or None, what, hide) -> a context manager whose value has advance(): the caller's
# progress display. ``hide`` is the library's advice (a single image needs no bar).
BarFactory = Callable[[Optional[int], str, bool], Any]


class _NoBar:
    def __enter__(self) -> "_NoBar":
        return self

    def advance(self) -> None:
        pass

    def __exit__(self, *exc: Any) -> None:
        pass


def no_bar(total: Optional[int], what: str, hide: bool) -> _NoBar:
    return _NoBar()


@dataclass
class InferRequest:
    """What to run: the inputs (files, quoted globs, folders; ``sample`` adds the bundled image;
    ``camera`` a device index), the model (``model`` an ONNX file, or ``variant``/``dataset`` the
    cached export of the official checkpoint), where to write (``output_dir``, default a new
    depth-TIME/ here) and what (``options``). ``input_size``/``normalize``/``unit`` describe a
    card-less file; ``depth_cap`` overrides the card's cap. ``report_every_input``: a single input
    that cannot be read or opened is a failed item of the outcome's report (exit code 2, its error
    the closing line), as among several inputs, instead of an error raised before the model loads."""

    inputs: Sequence[str] = ()
    model: Optional[Path] = None
    variant: Optional[str] = None
    dataset: Optional[str] = None
    camera: Optional[int] = None
    sample: bool = False
    max_frames: Optional[int] = None
    output_dir: Optional[Path] = None
    options: batch.OutputOptions = field(default_factory=batch.OutputOptions)
    threads: Optional[int] = None
    providers: Optional[Sequence[str]] = None
    input_size: Optional[str] = None
    normalize: Optional[str] = None
    unit: Optional[str] = None
    depth_cap: Optional[float] = None
    report_every_input: bool = False


@dataclass
class InferOutcome:
    report: batch.InferReport
    estimator: Any
    count: int          # inputs planned
    exit_code: int      # 0, 1, 2 or 130 (see the module's docstring)
    interrupted: bool   # stopped by Ctrl-C / SIGTERM (not a camera run's normal end)
    notes: List[str] = field(default_factory=list)  # the run's notes (e.g. videos in a folder, not read)

    def to_dict(self) -> Dict[str, Any]:
        d = self.report.to_dict()
        note = getattr(self.estimator.runner, "provider_note", None)
        d.update({"count": self.count,  # the inputs planned: an interrupted run started fewer (ok + failed)
                  "model": self.estimator.card.summary(self.estimator.model_path), "providers": self.estimator.providers,
                  "notes": ([note] if note else []) + list(self.notes), "card": self.estimator.card.to_dict(),
                  "exit_code": self.exit_code})
        return d

    def failure(self) -> Optional[str]:
        """The one line a failed run ends with (exit codes 130 and 2), else None."""
        if self.interrupted:
            items = self.report.items
            cut = " (the video %s ends at its last frame written)" % Path(items[-1].input).name \
                if items and items[-1].frames else ""
            return ("interrupted after %d of %d inputs: every file written is complete%s, the rest was not started"
                    % (len(items), self.count, cut))
        if self.exit_code == 2:
            items = self.report.items
            if len(items) == 1:
                return items[0].error
            if all(it.size_hw is None for it in items):  # none was read (an input read has its size)
                return "none of the %d inputs could be read" % len(items)
            return "none of the %d inputs was written completely (see the lines above)" % len(items)
        return None


def _refuse_input_size_for_card(req: InferRequest) -> None:
    """UsageError when ``req.model`` has a model card (its size is the card's, --input-size is
    for card-less files); nothing otherwise."""
    if req.model is None:
        return
    from .backends import read_card, read_onnx_metadata
    from .estimator import check_options_fit_card

    card = read_card(read_onnx_metadata(Path(req.model).expanduser()), str(req.model))
    if card is not None:
        check_options_fit_card({"input_size": req.input_size}, card, str(req.model))


def check_request(req: InferRequest) -> Tuple[batch.InputPlan, Optional[List[str]]]:
    """Refuse, before any work, what the request alone or its inputs and outputs rule out.
    Returns the input plan and the full provider names."""
    from .backends import check_model_file, check_providers, check_threads
    from .estimator import check_depth_cap
    from .io import check_output_dir, read_image, sample_image_path
    from ..sizes import parse_input_size

    if req.model is not None and req.variant is not None:
        raise UsageError("give --model or --variant, not both")
    if req.sample and req.camera is not None:
        raise UsageError("--sample and --camera are two inputs and a camera runs alone: drop one of them")
    if req.threads is not None:
        check_threads(req.threads)
    providers = check_providers(list(req.providers) if req.providers else None)
    if req.depth_cap is not None:
        check_depth_cap(req.depth_cap)
    if req.model is not None:
        check_model_file(Path(req.model).expanduser())
    if req.input_size:
        try:
            parse_input_size(req.input_size)
        except MeterEdgeError:
            # a carded file refuses any --input-size: say that first, not how to fix a size it refuses
            _refuse_input_size_for_card(req)
            raise
    names = list(req.inputs or [])
    if req.sample:
        names.append(str(sample_image_path()))
    plan = batch.collect_inputs(names, camera=req.camera)
    batch.check_plan(plan, req.options, req.max_frames)
    if req.output_dir is not None:
        batch.check_output_folder(plan, req.output_dir)
        batch.plan_outputs(plan, Path(req.output_dir).expanduser(), req.options)  # a new folder has none
    else:
        check_output_dir(current_dir())  # the new depth-TIME/ folder goes here
    if plan.count == 1 and plan.images and not req.report_every_input:
        read_image(plan.images[0])  # one image: a bad file is refused before the model loads
    return plan, providers


class UnopenedVideo:
    """A video of a run with other inputs that could not be opened: a failed item, in order."""

    is_camera = False
    frame_count = None

    def __init__(self, name: str, error: str) -> None:
        self.name, self.error = name, error

    def close(self) -> None:
        pass


def open_videos(plan: batch.InputPlan, max_frames: Optional[int], refuse_single: bool = True) -> List[Any]:
    """Every video of ``plan`` opened, with its stem. One that cannot be opened is refused before
    any work when it is the only input and ``refuse_single`` (InputError), else it is an
    :class:`UnopenedVideo` (reported and skipped like an unreadable image)."""
    from ..errors import InputError
    from .stream import VideoSource

    opened = []  # type: List[Any]
    try:
        for src, stem in plan.stream_sources():
            if not isinstance(src, int):  # the camera opens after the model is loaded
                try:
                    opened.append((VideoSource(src, max_frames=max_frames), stem))
                except InputError as exc:
                    if plan.count == 1 and refuse_single:
                        raise
                    opened.append((UnopenedVideo(str(src), str(exc)), stem))
    except BaseException:
        for video, _ in opened:
            video.close()
        raise
    return opened


def load_estimator(req: InferRequest, providers: Optional[List[str]], notify: Notify) -> Any:
    """The DepthEstimator of ``req``'s model (exported into the cache first for ``variant`` on a
    host), set up for streams."""
    from .estimator import DepthEstimator
    from .models import ensure_model
    from .stream import STREAM_SESSION_CONFIG, stream_threads

    model = req.model
    if model is None:
        if req.variant is None:
            raise UsageError("which model? pass --model FILE.onnx, or --variant xxs|xs|s (and --dataset nyu|kitti)")
        model = ensure_model(req.variant, req.dataset or DEFAULT_DATASET, notify=notify)
    size = None
    if req.input_size:
        from ..sizes import parse_input_size

        size = parse_input_size(req.input_size)
    # They describe a card-less file; a carded one (every --variant model) refuses other values.
    card_options = {"input_size": size, "normalization": req.normalize, "output_unit": req.unit,
                    "dataset": req.dataset}  # type: Dict[str, Any]
    overrides = {"depth_cap_m": req.depth_cap} if req.depth_cap is not None else None
    return DepthEstimator(Path(model).expanduser(), providers=providers, threads=req.threads or stream_threads(),
                          card_options=card_options, card_overrides=overrides, session_config=STREAM_SESSION_CONFIG)


@contextmanager
def _output_folder(output_dir: Optional[Path]) -> Iterator[Path]:
    """The output folder (a new depth-TIME/ by default), removed again if it was made and stays empty."""
    from .io import check_writable_dir

    if output_dir is None:
        out, made = batch.new_output_dir(), True
    else:
        out = Path(output_dir).expanduser()
        made = not out.exists()
        out = check_writable_dir(out)
    try:
        yield out
    finally:
        if made and out.is_dir() and not any(out.iterdir()):
            out.rmdir()


def run_infer(req: InferRequest, notify: Optional[Notify] = None, bar: BarFactory = no_bar) -> InferOutcome:
    """Run ``req`` end to end (see the module's docstring). ``notify`` gets the human lines
    (model, output folder, notes, skipped inputs); ``bar`` makes the progress displays.
    Raises the MeterEdgeError of anything refused before work starts."""
    say = notify or (lambda line: None)
    if isinstance(req.inputs, (str, Path)):  # one path given as such, not a list of them
        req = replace(req, inputs=[str(req.inputs)])
    if isinstance(req.providers, str):
        req = replace(req, providers=[req.providers])
    plan, providers = check_request(req)
    sources = open_videos(plan, req.max_frames, refuse_single=not req.report_every_input)
    try:
        estimator = load_estimator(req, providers, say)
        if req.options.pointcloud and (plan.images or req.options.frames):
            from .pointcloud import check_camera_for

            check_camera_for(estimator.card, req.options.fx)  # a card-less model has no default camera
        if plan.camera is not None:
            from .stream import VideoSource

            sources.append((VideoSource(plan.camera, max_frames=req.max_frames), "camera%d" % plan.camera))
        card = estimator.card
        if getattr(estimator.runner, "provider_note", None):
            say("note: %s" % estimator.runner.provider_note)
        say("model: %s (METER-%s, %s card, %dx%d, output in %s, cap %g m) on %s" % (
            estimator.model_path, card.variant, card.dataset, card.input_size[0], card.input_size[1],
            card.output_unit, card.depth_cap_m, ", ".join(estimator.providers)))
        with _output_folder(req.output_dir) as out_dir:
            report = batch.InferReport(str(out_dir))
            _run(estimator, plan, sources, out_dir, req.options, report, say, bar)
        if not out_dir.exists():  # made for this run, received nothing, removed again
            plan.notes.append("nothing was written, so the new output folder %s was removed again" % out_dir)
    finally:
        for video, _ in sources:
            video.close()
    interrupted = report.stream.interrupted and plan.camera is None  # Ctrl-C is how a camera run ends
    return InferOutcome(report, estimator, plan.count, 130 if interrupted else report.exit_code(), interrupted,
                        list(plan.notes))


def _run(estimator: Any, plan: batch.InputPlan, sources: List[Any], out_dir: Path, opts: batch.OutputOptions,
         report: batch.InferReport, say: Notify, bar: BarFactory) -> None:
    say("output: %s" % out_dir)
    for note in plan.notes:
        say("note: %s" % note)
    with warnings.catch_warnings():
        # The runtime reports grayscale/alpha/16-bit inputs in each item's notes, said below.
        warnings.filterwarnings("ignore", message=re.escape(GRAYSCALE_WARNING))
        if plan.images:
            with bar(len(plan.images), "images", len(plan.images) < 2) as shown:
                def progress(item: Any) -> None:
                    shown.advance()
                    for note in item.notes:
                        say("note: %s: %s" % (item.input, note))
                    if not item.ok and plan.count > 1:  # a single input's error is the closing line
                        say("skipped: %s" % item.error)

                batch.run_images(estimator, plan.images, out_dir, opts, progress=progress, report=report)
        for video, stem in sources:
            if report.stream.interrupted:
                return  # Ctrl-C: what was written stays a prefix of the inputs; the rest is not started
            if isinstance(video, UnopenedVideo):
                report.items.append(batch.ItemResult(video.name, False, error=video.error))
                if plan.count > 1:  # a single input's error is the closing line
                    say("skipped: %s" % video.error)
                continue
            if video.is_camera:
                say("recording %s: Ctrl-C stops" % video.name)
            before = len(report.items)
            with bar(video.frame_count, "%s frames" % Path(video.name).name, False) as shown:
                batch.run_video(estimator, video, stem, out_dir, opts, progress=lambda i: shown.advance(),
                                report=report)
            if len(report.items) == before:  # interrupted before its first frame: not started
                continue
            item = report.items[-1]
            for note in item.notes:
                say("note: %s: %s" % (video.name, note))
            if not item.ok and plan.count > 1:  # a single input's error is the closing line
                say("skipped: %s" % item.error)
