"""DepthEstimator: an exported METER .onnx + its model card -> metric depth maps. Torch-free."""
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from ..cards import ModelCard
from ..errors import InputError, MeterEdgeError, ModelCardError, UsageError, shown
from ..sizes import as_size
from .backends import create_runner, read_card
from .postprocess import check_upsampling, postprocess
from .preprocess import preprocess


@dataclass
class DepthResult:
    """depth_m: (H, W) float32 metres at the input image's resolution, clamped to the cap.
    raw: the network output (1, 1, h, w) in the card's unit. timings_ms: per stage."""

    depth_m: np.ndarray
    raw: np.ndarray
    timings_ms: Dict[str, float] = field(default_factory=dict)


class DepthEstimator:
    """Wraps a runner with the card's pre- and post-processing.

    model_path: an ONNX file exported by meter-edge (card in its metadata). For a file without a
    card, pass ``card=`` explicitly or ``card_options`` (keywords of :func:`card_from_options`:
    input_size, normalization, output_unit, dataset, depth_cap_m). A file with a card refuses
    card_options that contradict it (UsageError naming the flag, :func:`check_options_fit_card`);
    equal values are accepted. ``card_overrides`` replaces single fields of the card (e.g.
    depth_cap_m, checked by :func:`check_depth_cap`).
    ``no_card_hint`` replaces the advice of the error for a card-less file given neither (the
    caller's own options). Raises ModelCardError when there is no card and none is given, or when the graph does not
    fit the card (:func:`check_graph_fits_card`).
    """

    def __init__(self, model_path: Union[str, Path], *, backend: str = "onnxruntime",
                 providers: Optional[Sequence[str]] = None, threads: Optional[int] = None,
                 card: Optional[ModelCard] = None, card_overrides: Optional[Dict[str, Any]] = None,
                 card_options: Optional[Dict[str, Any]] = None, no_card_hint: Optional[str] = None,
                 **runner_kwargs: Any) -> None:
        self.runner = create_runner(backend, model_path, providers=providers, threads=threads, **runner_kwargs)
        embedded = read_card(self.runner, str(model_path))
        size_from = "card"
        if card is None and embedded is not None:
            card = embedded
            if card_options:
                check_options_fit_card(card_options, embedded, str(model_path))
        if card is None and card_options is not None:
            check_depth_graph(self.runner, str(model_path))  # no depth network: say so, not "bad card size"
            card = card_from_options(self.runner, **card_options)
            if card_options.get("input_size") is not None:
                size_from = "--input-size"
        if card is None:
            raise ModelCardError("%s has no meter-edge model card: %s" % (model_path, no_card_hint or (
                "re-export it with `meter-edge export`, or give --input-size, --normalize and --unit explicitly")))
        if card_overrides:
            overrides = {k: v for k, v in card_overrides.items() if v is not None}
            if "depth_cap_m" in overrides:
                check_depth_cap(overrides["depth_cap_m"], card.min_depth_m)
            if "input_size" in overrides:
                size_from = "override"
            card = card.with_overrides(**overrides)
        self.card = card
        self.model_path = Path(model_path)
        self.has_embedded_card = embedded is not None
        check_graph_fits_card(self.runner, card, str(model_path), size_from=size_from)

    @property
    def providers(self):
        return self.runner.providers

    # The three stages on their own, so that stream mode can run them on different threads.
    def prepare(self, image: np.ndarray, bgr: bool = False) -> np.ndarray:
        """Image -> (1, 3, H, W) float32 network input, as the card says."""
        return preprocess(image, self.card, bgr=bgr)

    def infer_raw(self, x: np.ndarray) -> np.ndarray:
        """Network input -> raw output (1, 1, h, w) in the card's unit."""
        try:
            return self.runner.infer({self.runner.input_name: x})[self.runner.output_names[0]]
        except Exception as exc:  # onnxruntime's own error types; a MeterEdgeError passes unchanged
            if isinstance(exc, MeterEdgeError):  # e.g. BackendError from a failed TensorRT run
                raise
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise InputError("%s failed on an input of shape %s (%s)" % (self.model_path, list(x.shape),
                                                                         first[:200])) from None

    def finish(self, raw: np.ndarray, size_hw: Sequence[int], upsampling: str = "bilinear") -> np.ndarray:
        """Raw output -> (H, W) float32 metres at ``size_hw``, clamped to the card's range."""
        return postprocess(raw, self.card, (int(size_hw[0]), int(size_hw[1])), upsampling)

    def predict(self, image: np.ndarray, *, bgr: bool = False, upsampling: str = "bilinear") -> DepthResult:
        """One image (H, W[, C], uint8, uint16 or float in [0, 1]; RGB unless ``bgr``) -> DepthResult."""
        check_upsampling(upsampling)  # before the inference, not after it
        t0 = time.perf_counter()
        x = self.prepare(image, bgr=bgr)
        t1 = time.perf_counter()
        raw = self.infer_raw(x)
        t2 = time.perf_counter()
        depth = self.finish(raw, np.asarray(image).shape[:2], upsampling)
        t3 = time.perf_counter()
        return DepthResult(depth, raw, {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3,
                                        "postprocess": (t3 - t2) * 1e3})


# The flags that describe a card-less ONNX file, by card_options key.
CARD_OPTION_FLAGS = (("input_size", "--input-size"), ("normalization", "--normalize"), ("output_unit", "--unit"),
                     ("dataset", "--dataset"))


def _option_text(key: str, value: Any) -> str:
    if key == "input_size" and not isinstance(value, str):  # a size as given (even one refused) stays text
        return "%dx%d" % (int(value[0]), int(value[1]))
    return str(value)


def check_options_fit_card(card_options: Dict[str, Any], card: ModelCard, source: str) -> None:
    """Refuse options that describe a card-less file (--input-size, --normalize, --unit,
    --dataset) when they contradict the file's own card: the card is what the model was
    exported with, so a different value would silently misread it. UsageError naming the
    flag, the card's value and the fix. depth_cap_m is not checked (it overrides the card)."""
    for key, flag in CARD_OPTION_FLAGS:
        value = card_options.get(key)
        if value is None:
            continue
        given, own = _option_text(key, value), _option_text(key, getattr(card, key))
        if given.lower() != own.lower():
            what = "--variant or card-less models" if key == "dataset" else "card-less models"
            raise UsageError("%s %s is for %s: %s's card says %s; drop %s" % (flag, given, what, source, own, flag))


def check_depth_cap(depth_cap_m: Any, min_depth_m: float = 0.0) -> float:
    """``depth_cap_m`` as a float: finite and above ``min_depth_m`` (the card's minimum depth),
    else UsageError naming --depth-cap and the valid range."""
    try:
        cap = float(depth_cap_m)
    except (TypeError, ValueError):
        cap = float("nan")
    if not (math.isfinite(cap) and cap > 0):
        raise UsageError("--depth-cap %s is not a depth cap: pass a positive number of metres, e.g. --depth-cap 10 "
                         "(NYU) or 80 (KITTI), or leave it out for the card's" % shown(depth_cap_m))
    if not cap > min_depth_m:
        raise UsageError("--depth-cap %s must be above the card's minimum depth %g m: pass a larger cap, e.g. "
                         "--depth-cap 10, or leave it out for the card's" % (shown(depth_cap_m), min_depth_m))
    return cap


def check_graph_fits_card(runner: Any, card: ModelCard, source: str, size_from: str = "card") -> None:
    """Refuse a graph that is no depth network for ``card``: input not [N, 3, H, W] or a static
    H, W other than the card's, output not one channel. ``size_from`` says where the card's
    input size came from, for the message: "card" (the file's own), "--input-size" (the user's
    flag, card-less file) or "override" (card_overrides). Raises ModelCardError."""
    check_depth_graph(runner, source)
    shape = list(runner.input_shape)
    static = [v for v in shape[2:] if isinstance(v, int)]
    if len(static) == 2 and tuple(static) != tuple(card.input_size):
        graph, want = "%dx%d" % tuple(static), "%dx%d" % tuple(card.input_size)
        if size_from == "--input-size":
            raise ModelCardError("%s takes %s images, not the %s --input-size gives: pass --input-size %s, or "
                                 "leave it out (the graph's size is used)" % (source, graph, want, graph))
        if size_from == "override":
            raise ModelCardError("%s takes %s images but the card, with its input_size override, says %s: drop "
                                 "the override or make it %s" % (source, graph, want, graph))
        raise ModelCardError("%s takes %s images but its card says %s: the card does not match the graph; "
                             "re-export it with `meter-edge export`" % (source, graph, want))


def check_depth_graph(runner: Any, source: str) -> None:
    """Refuse a graph that is no depth network whatever its card: input not an image [N, 3, H, W],
    or output not a depth map [N, 1, h, w]. Raises ModelCardError."""
    shape = list(runner.input_shape)
    if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
        raise ModelCardError("%s takes input of shape %s, not an image [N, 3, H, W]: it is not a METER "
                             "depth model; export one with `meter-edge export`" % (source, shape))
    outs = runner.session.get_outputs() if hasattr(runner, "session") else []
    if outs:
        oshape = list(outs[0].shape)
        if len(oshape) not in (3, 4) or (len(oshape) == 4 and isinstance(oshape[1], int) and oshape[1] != 1):
            raise ModelCardError("%s answers with shape %s, not a depth map [N, 1, h, w]: it is not a "
                                 "METER depth model" % (source, oshape))


def card_from_options(runner_or_path: Any, *, input_size: Optional[Sequence[int]] = None,
                      normalization: Optional[str] = None, output_unit: Optional[str] = None,
                      depth_cap_m: Optional[float] = None, dataset: Optional[str] = None,
                      variant: str = "custom") -> ModelCard:
    """A card for an ONNX file that has none, from what the user says (``--input-size``,
    ``--normalize``, ``--unit``, ``--depth-cap``) on top of ``dataset``'s defaults when given.

    The input size may also come from the graph's static input shape. Raises ModelCardError
    naming every missing fact.
    """
    from ..cards import DATASETS, MIN_DEPTH_M, NORMALIZATIONS, UNITS, get_dataset

    base = get_dataset(dataset) if dataset else None
    if input_size is None and hasattr(runner_or_path, "input_shape"):
        # A static graph knows its own size better than a dataset's default does.
        dims = list(runner_or_path.input_shape)[2:]
        if len(dims) == 2 and all(isinstance(v, int) for v in dims):
            input_size = tuple(dims)
    if input_size is None and base is not None:
        input_size = base.input_size
    normalization = normalization or (base.normalization if base else None)
    output_unit = output_unit or (base.output_unit if base else None)
    missing = [flag for flag, value in (("--input-size HxW", input_size),
                                        ("--normalize " + "|".join(NORMALIZATIONS), normalization),
                                        ("--unit " + "|".join(UNITS),
                                         output_unit)) if value is None]
    if missing:
        like = "" if base else (", pass --dataset %s for a model fed and read as that dataset's official ones,"
                                % "|".join(DATASETS))
        raise ModelCardError("the model has no meter-edge model card: re-export it with `meter-edge export`%s "
                             "or describe it with %s" % (like, ", ".join(missing)))
    # Without --dataset, the depth range of the official dataset fed and read the same way
    # (standardize + cm is NYU's 10 m, unit + dm KITTI's 80 m), else the widest of their caps.
    like = base or next((d for d in DATASETS.values()
                         if (d.normalization, d.output_unit) == (normalization, output_unit)), None)
    min_depth_m = like.min_depth_m if like else MIN_DEPTH_M
    depth_cap_m = check_depth_cap(depth_cap_m, min_depth_m) if depth_cap_m is not None else (
        like.depth_cap_m if like else max(d.depth_cap_m for d in DATASETS.values()))
    return ModelCard(variant=variant, dataset=base.name if base else "custom",
                     input_size=as_size(input_size),
                     interpolation=base.interpolation if base else "area", normalization=normalization,
                     output_unit=output_unit, depth_cap_m=float(depth_cap_m), min_depth_m=min_depth_m)
