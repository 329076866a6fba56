"""Evaluate a METER model on an RGB-D dataset with the paper's metrics. Python 3.8.

Torch-free at import and whenever the model is an ONNX file (the device runtime path); the
torch model (``--variant --weights``) is imported only when asked for.

Protocol (see :mod:`meter_edge.metrics`): each prediction is made at the network's input size
from the full image with the model card's preprocessing and brought back to metres at the
ground truth's resolution (bilinear), not clamped to the card's cap; valid pixels have ground
truth in (min, cap] inside the crop; optional per-image median scaling; then the prediction is
clamped once to [min, cap] (the evaluation's cap, ``--cap``); the mean is over images.
"""
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .atomic import check_output_file, write_text_atomic
from .cards import MIN_DEPTH_M, ModelCard, card_for_weights, weights_have_card
from .datasets import DepthDataset, depth_scale_doubt, get_format, open_dataset
from .errors import InputError, OutputError, UsageError
from .metrics import CROP_DATASETS, METRIC_NAMES, crop_mask, image_metrics, mean_metrics, pooled_metrics
from .paper import PAPER_TEST_SETS, paper_accuracy
from .runtime.postprocess import postprocess
from .runtime.preprocess import preprocess

ProgressFn = Callable[[int, int], None]  # (images done, total)


class OnnxPredictor:
    """An exported .onnx through the torch-free runtime (DepthEstimator): rgb uint8 -> metres,
    not clamped (the evaluation clamps to its own cap)."""

    def __init__(self, model_path: Union[str, Path], providers: Optional[Sequence[str]] = None,
                 threads: Optional[int] = None, dataset: Optional[str] = None):
        from .runtime.estimator import DepthEstimator

        # ``dataset`` describes a card-less file (its preprocessing, unit and cap); a carded file
        # refuses one that differs from its card.
        self.estimator = DepthEstimator(
            model_path, providers=providers, threads=threads,
            card_options={"dataset": dataset} if dataset is not None else None,
            no_card_hint="pass --dataset nyu|kitti to evaluate it with that dataset's preprocessing, unit and "
                         "depth cap, or re-export it with `meter-edge export`")
        self.card = self.estimator.card  # type: ModelCard
        self.source = str(model_path)
        self.provider_note = self.estimator.runner.provider_note  # providers asked for, not here

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        est = self.estimator
        return postprocess(est.infer_raw(est.prepare(rgb)), self.card, rgb.shape[:2], clamp=False)


class TorchPredictor:
    """A METER torch module with the card's pre- and post-processing: rgb uint8 -> metres (H, W),
    not clamped (the evaluation clamps to its own cap).

    ``model`` is an nn.Module (used as is, switched to eval mode per call and restored) or built
    from ``variant`` + ``weights`` with :func:`meter_edge.model.create_model`.
    """

    def __init__(self, card: ModelCard, model: Any = None, variant: Optional[str] = None,
                 weights: Optional[Union[str, Path]] = None, device: str = "cpu"):
        import torch

        from .model import create_model

        self.torch = torch
        self.device = torch.device(device)
        if model is None:  # built here, so moved here; a given module stays where its owner put it
            model = create_model(variant or card.variant, weights=weights).to(self.device)
        self.model = model
        self.card = card
        self.source = str(weights) if weights is not None else "torch module"

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        torch = self.torch
        x = torch.from_numpy(preprocess(rgb, self.card)).to(self.device)
        was_training = self.model.training
        self.model.eval()
        try:
            with torch.no_grad():
                raw = self.model(x).float().cpu().numpy()
        finally:
            self.model.train(was_training)
        return postprocess(raw, self.card, rgb.shape[:2], clamp=False)


@dataclass
class EvalReport:
    """Result of one evaluation: per-image rows, the mean, the protocol and the paper's row.

    per_image: {"name", "skipped", metric...}; mean: metric -> mean over evaluated images;
    pooled: metric -> over all valid pixels of all evaluated images at once (metrics.pooled_metrics);
    paper: the paper's rmse_m/rel/delta1 for the model's variant and card dataset (or None).
    skipped: images without a valid ground-truth pixel; without_ground_truth: listed frames left
    out when the data were opened (no ground-truth file); nonfinite_pixels: valid pixels whose
    prediction was NaN or inf (counted as the cap); notes: one line each about these.
    """

    per_image: List[Dict[str, Any]]
    mean: Dict[str, float]
    protocol: Dict[str, Any]
    model: Dict[str, Any]
    paper: Optional[Dict[str, float]] = None
    paper_test_set: Optional[str] = None
    evaluated: int = 0
    skipped: int = 0
    without_ground_truth: int = 0
    nonfinite_pixels: int = 0
    notes: List[str] = field(default_factory=list)
    extra: Dict[str, Any] = field(default_factory=dict)
    pooled: Dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> Dict[str, Any]:
        return {"mean": self.mean, "pooled": self.pooled, "evaluated": self.evaluated, "skipped": self.skipped,
                "without_ground_truth": self.without_ground_truth, "nonfinite_pixels": self.nonfinite_pixels,
                "notes": list(self.notes), "protocol": self.protocol, "model": self.model, "paper": self.paper,
                "paper_test_set": self.paper_test_set, "per_image": self.per_image}


def _resize_to(pred: np.ndarray, shape_hw) -> np.ndarray:
    from .runtime.preprocess import cv2

    if pred.shape == tuple(shape_hw):
        return pred
    return cv2.resize(pred.astype(np.float32), (int(shape_hw[1]), int(shape_hw[0])), interpolation=cv2.INTER_LINEAR)


def evaluate(dataset: DepthDataset, predictor: Callable[[np.ndarray], np.ndarray], *, cap_m: float,
             min_m: float = MIN_DEPTH_M, crop: Optional[str] = None, median_scaling: bool = False,
             limit: Optional[int] = None, progress: Optional[ProgressFn] = None) -> EvalReport:
    """Run ``predictor`` (rgb uint8 (H, W, 3) -> depth metres, not clamped) on each sample and score it.

    Images without a valid ground-truth pixel are listed as skipped; the dataset's frames
    without ground truth and any NaN/inf predictions are counted, each with a note. Raises
    DataError from the reader, UsageError when nothing could be evaluated or for a bad crop/cap.
    """
    from .values import real_number, whole_number

    cap_m, min_m = real_number(cap_m, "--cap"), real_number(min_m, "--min-depth")
    limit = whole_number(limit, "--limit") if limit is not None else None
    if not cap_m > min_m >= 0:
        raise UsageError("evaluation needs cap > min >= 0 (metres), got cap %r, min %r" % (cap_m, min_m))
    if min_m == 0:  # predictions are clamped to [min, cap]: a 0 makes log(pred) infinite
        raise UsageError("evaluation needs a minimum depth above 0 m: at 0 the log metrics (RMSE log, log10) are "
                         "infinite; use e.g. 0.001")
    crop_mask((1, 1), crop)  # validates the crop name before any work
    n = len(dataset) if limit is None else min(len(dataset), int(limit))
    if n <= 0:
        raise UsageError("nothing to evaluate: --limit must be at least 1")
    rows = []  # type: List[Dict[str, Any]]
    scored = []  # type: List[Optional[Dict[str, float]]]
    doubt = None  # type: Optional[str]
    first_hw = (0, 0)  # type: Tuple[int, int]
    for i in range(n):
        sample = dataset[i]
        if i == 0:
            doubt = depth_scale_doubt(sample.depth_m, dataset)
            first_hw = sample.rgb.shape[:2]
        pred = _resize_to(np.asarray(predictor(sample.rgb), dtype=np.float32), sample.depth_m.shape)
        m = image_metrics(pred, sample.depth_m, cap_m=cap_m, min_m=min_m, crop=crop, median_scaling=median_scaling)
        scored.append(m)
        row = {"name": sample.name, "skipped": m is None}  # type: Dict[str, Any]
        if m is not None:
            row.update(m)
            row["valid_pixels"] = int(m["valid_pixels"])
            row["nonfinite_pixels"] = int(m["nonfinite_pixels"])
        rows.append(row)
        if progress is not None:
            progress(i + 1, n)
    mean = mean_metrics(scored)
    skipped = sum(1 for m in scored if m is None)
    protocol = {"cap_m": float(cap_m), "min_m": float(min_m), "crop": crop or "none",
                "median_scaling": bool(median_scaling), "images": n,
                "averaging": "per-image metrics, mean over images (pooled: over all valid pixels at once)",
                "prediction": "full image resized (card interpolation) to the network input; output bilinear "
                              "to ground-truth size in metres; %sclamped once to [min, cap]"
                              % ("median-scaled, then " if median_scaling else "")}
    report = EvalReport(rows, mean, protocol, {}, evaluated=n - skipped, skipped=skipped,
                        pooled=pooled_metrics(scored))
    missing = len(getattr(dataset, "without_ground_truth", ()))
    if missing:
        report.without_ground_truth = missing
        report.notes.append(
            "%d of the %d listed frames have no ground truth (None in the list, or no ground-truth file) and are "
            "not evaluated%s" % (missing, missing + len(dataset), " (KITTI's annotated depth covers 652 of the 697 "
                                 "Eigen test frames)" if dataset.format_name == "kitti" else ""))
    if getattr(dataset, "eval_note", None):
        report.notes.append(dataset.eval_note)
    if doubt is not None:
        report.notes.append("%s: these figures compare against depth in the wrong unit" % doubt)
    card = getattr(predictor, "card", None)
    if card is not None:
        from .runtime.batch import aspect_note

        squeezed = aspect_note(first_hw, card.input_size)
        if squeezed:
            report.notes.append("the first frame: %s" % squeezed)
    bad = [r["nonfinite_pixels"] for r in rows if r.get("nonfinite_pixels")]
    if bad:
        report.nonfinite_pixels = int(sum(bad))
        report.notes.append(
            "the model predicted NaN or inf at %d valid pixels in %d of %d images; they count as the cap (%g m): "
            "check the model (an fp16 overflow?) before trusting these figures" % (sum(bad), len(bad), n, cap_m))
    return report


def _card_for_torch(variant: Optional[str], weights: Union[str, Path], dataset: Optional[str],
                    fallback_dataset: str) -> ModelCard:
    """The card that fits ``weights`` (:func:`cards.card_for_weights`): the official one for an
    official checkpoint, the training card beside a `meter-edge train` checkpoint, else the
    official card of (``variant``, ``dataset`` or the data format's default)."""
    return card_for_weights(weights, variant=variant, dataset=dataset, default_dataset=fallback_dataset)


DEVICE_PATTERN = re.compile(r"^(cpu|cuda(:\d+)?)$")


def check_device(device: str) -> str:
    """A torch device for ``--device``: cpu, cuda or cuda:N; UsageError otherwise."""
    if not DEVICE_PATTERN.match(str(device)):
        raise UsageError("--device %r is not a device: use cpu, cuda or cuda:N" % (device,))
    return str(device)


def check_per_image_path(path: Union[str, Path], overwrite: bool = False) -> Path:
    """Refuse, before any work, a --per-image path that cannot become a new .csv/.json file (a
    folder, an existing file without ``overwrite``, a missing or unwritable folder, another
    extension). OutputError."""
    return check_output_file(path, overwrite, option="--per-image", example="rows.csv", suffixes=(".csv", ".json"))


def _check_protocol(cap_m: Optional[float], min_m: Optional[float], limit: Optional[int]) -> None:
    # The arguments alone, before the dataset and the model are opened.
    if cap_m is not None and not (math.isfinite(cap_m) and cap_m > 0):
        raise UsageError("--cap %g is not a depth cap: pass metres, e.g. --cap 10 (NYU) or --cap 80 (KITTI)" % cap_m)
    if min_m is not None and not (math.isfinite(min_m) and min_m >= 0):
        raise UsageError("--min-depth %g is not a depth: pass metres above 0, e.g. --min-depth 0.001" % min_m)
    if min_m == 0:
        raise UsageError("--min-depth 0 makes the log metrics (RMSE log, log10) infinite (predictions are clamped to "
                         "it): pass a positive floor, e.g. --min-depth 0.001")
    if cap_m is not None and min_m is not None and not cap_m > min_m:
        raise UsageError("--cap %g must be above --min-depth %g (metres)" % (cap_m, min_m))
    if limit is not None and limit < 1:
        raise UsageError("--limit %d evaluates nothing: pass at least 1, or leave it out for every image" % limit)


def evaluate_model(data: Union[str, Path], format: str, *, model: Optional[Union[str, Path]] = None,
                   variant: Optional[str] = None, weights: Optional[Union[str, Path]] = None,
                   dataset: Optional[str] = None, median_scaling: bool = False, crop: Optional[str] = None,
                   cap_m: Optional[float] = None, min_m: Optional[float] = None, limit: Optional[int] = None,
                   providers: Optional[Sequence[str]] = None, threads: Optional[int] = None,
                   device: Optional[str] = None, dataset_options: Optional[Dict[str, Any]] = None,
                   input_size: Optional[Union[str, Sequence[int]]] = None,
                   progress: Optional[ProgressFn] = None) -> EvalReport:
    """Open ``data`` in ``format``, build the predictor, evaluate, attach the paper's row.

    Exactly one of ``model`` (an exported .onnx, torch-free) or ``weights`` (+ ``variant`` for a
    non-official checkpoint; torch) must be given. ``input_size`` (torch path only) replaces
    the card's network input size, for a checkpoint trained at another size. Defaults follow
    the card's dataset: cap 10 m (NYU) / 80 m (KITTI); the data format's crop (``default_crop``:
    "garg" for kitti, Eigen's "nyu" for nyu-mat and nyu-csv, none otherwise). ``providers`` and ``threads`` are for ``model`` (ONNX Runtime), ``device``
    (cpu, cuda, cuda:N) and ``input_size`` for ``weights`` (PyTorch); ``dataset`` with ``model``
    must agree with its card, or describes a card-less file (that dataset's preprocessing, unit
    and cap, at the graph's input size). Every argument is checked before the dataset or model is opened.
    Raises UsageError, DataError, CheckpointError, ModelCardError, BackendUnavailableError.
    """
    from .runtime.backends import check_model_file, check_providers, check_threads

    if (model is None) == (weights is None):
        raise UsageError("give either --model FILE.onnx or --variant V --weights CHECKPOINT (exactly one)")
    if model is not None:
        if input_size is not None:
            raise UsageError("--input-size goes with --weights; an ONNX model has its input size built in")
        if variant is not None:
            raise UsageError("--variant goes with --weights; an ONNX model's card already names its variant")
        if device is not None:
            raise UsageError("--device is for --weights (PyTorch); an ONNX model runs on --provider: drop --device"
                             "%s" % (" and pass --provider cuda" if str(device).startswith("cuda") else ""))
        if threads is not None:
            threads = check_threads(threads)
        providers = check_providers(providers)
        try:
            check_model_file(Path(str(model)).expanduser())
        except InputError as exc:  # a bad argument of this call, as it always was here
            raise UsageError(str(exc)) from None
    else:
        if providers:
            raise UsageError("--provider is for --model (ONNX Runtime); --weights runs PyTorch: drop --provider "
                             "(PyTorch uses --device)")
        if threads is not None:
            raise UsageError("--threads is for --model (ONNX Runtime); --weights runs PyTorch: drop --threads "
                             "(or set OMP_NUM_THREADS)")
        from .deps import require

        require("torch", "eval --weights (PyTorch; an exported file is evaluated torch-free with --model FILE.onnx)")
        device = check_device(device or "cpu")
        if device.startswith("cuda"):
            import torch

            if not torch.cuda.is_available():
                raise UsageError("--device %s: PyTorch sees no CUDA device here; use --device cpu" % device)
    _check_protocol(cap_m, min_m, limit)
    fmt = get_format(format)
    ds = open_dataset(data, fmt.name, **(dataset_options or {}))
    if model is not None:
        predictor = OnnxPredictor(Path(str(model)).expanduser(), providers=providers, threads=threads,
                                  dataset=dataset)  # type: Any
    else:
        card = _card_for_torch(variant, weights, dataset, ds.dataset)
        if input_size is not None:
            from .sizes import parse_input_size

            card = card.with_overrides(input_size=parse_input_size(input_size))
        predictor = TorchPredictor(card, variant=card.variant, weights=weights, device=device)
    card = predictor.card
    if cap_m is None:
        cap_m = card.depth_cap_m
    if min_m is None:
        min_m = card.min_depth_m
    if not cap_m > min_m:
        raise UsageError("--cap %g must be above --min-depth %g (metres)" % (cap_m, min_m))
    crop_given = crop is not None
    if crop is None:
        crop = ds.default_crop or "none"
    report = evaluate(ds, predictor, cap_m=cap_m, min_m=min_m, crop=crop, median_scaling=median_scaling,
                      limit=limit, progress=progress)
    report.protocol.update({"data": str(data), "format": fmt.name})
    if crop_given and CROP_DATASETS.get(crop, card.dataset) != card.dataset:
        report.notes.append("--crop %s is %s crop, and this model has the %s card: is that the crop you meant?"
                            % (crop, {"kitti": "a KITTI", "nyu": "an NYU"}[CROP_DATASETS[crop]], card.dataset))
    if model is None and dataset is None and not weights_have_card(weights):
        report.notes.append("%s has neither an official checksum nor a model card (train writes one): evaluated with "
                            "the %s card, this data format's; pass --dataset if it was trained for another"
                            % (weights, card.dataset))
    if getattr(predictor, "provider_note", None):
        report.notes.insert(0, predictor.provider_note)
    report.model = dict(card.summary(model), source=predictor.source,
                        runtime="onnxruntime" if model is not None else "torch",
                        normalization=card.normalization, output_unit=card.output_unit)
    report.paper = paper_accuracy(card.variant, card.dataset)
    report.paper_test_set = PAPER_TEST_SETS.get(card.dataset)
    return report


def write_per_image(report: EvalReport, path: Union[str, Path], overwrite: bool = False) -> Path:
    """Write the per-image rows to ``path`` (.csv, or .json with the whole report), atomically.

    Raises OutputError when the file exists (without overwrite) or cannot be written.
    """
    p = check_per_image_path(path, overwrite)
    if p.suffix.lower() == ".json":
        text = json.dumps(report.to_dict(), indent=2) + "\n"
    else:
        cols = ["name", "skipped", "valid_pixels"] + list(METRIC_NAMES) + ["nonfinite_pixels"] + \
            (["scale"] if report.protocol.get("median_scaling") else [])
        lines = [",".join(cols)]
        for r in report.per_image:
            lines.append(",".join(_fmt_cell(r.get(c)) for c in cols))
        text = "\n".join(lines) + "\n"
    try:
        write_text_atomic(p, text)
    except OSError as exc:
        raise OutputError("cannot write %s (%s)" % (p, exc.strerror or exc)) from None
    return p


def _fmt_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return "%.6g" % v
    s = str(v)
    return '"%s"' % s.replace('"', '""') if ("," in s or '"' in s) else s
