"""DepthEstimator: an exported METER .onnx + its model card -> metric depth maps. Torch-free."""
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from ..cards import ModelCard
from ..errors import InputError, ModelCardError, UsageError
from .backends import create_runner, read_card
from .postprocess import UPSAMPLING, postprocess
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
    card, pass ``card=`` explicitly or ``card_options`` (keywords of :func:`card_from_options`,
    used only when the file has no card); ``card_overrides`` replaces single fields of the card.
    Raises ModelCardError when there is no card and none is given, or when the graph does not
    fit the card (:func:`check_graph_fits_card`).
    """

    def __init__(self, model_path: Union[str, Path], *, backend: str = "onnxruntime",
                 providers: Optional[Sequence[str]] = None, threads: Optional[int] = None,
                 card: Optional[ModelCard] = None, card_overrides: Optional[Dict[str, Any]] = None,
                 card_options: Optional[Dict[str, Any]] = None, **runner_kwargs: Any) -> None:
        self.runner = create_runner(backend, model_path, providers=providers, threads=threads, **runner_kwargs)
        embedded = read_card(self.runner, str(model_path))
        if card is None:
            card = embedded
        if card is None and card_options is not None:
            card = card_from_options(self.runner, **card_options)
        if card is None:
            raise ModelCardError(
                "%s has no meter-edge model card: re-export it with `meter-edge export`, or give "
                "--input-size, --normalize and --unit explicitly" % model_path)
        if card_overrides:
            card = card.with_overrides(**card_overrides)
        self.card = card
        self.model_path = Path(model_path)
        self.has_embedded_card = embedded is not None
        check_graph_fits_card(self.runner, card, str(model_path))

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
            if isinstance(exc, InputError):
                raise
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise InputError("%s failed on an input of shape %s (%s)" % (self.model_path, list(x.shape),
                                                                         first[:200])) from None

    def finish(self, raw: np.ndarray, size_hw: Sequence[int], upsampling: str = "bilinear") -> np.ndarray:
        """Raw output -> (H, W) float32 metres at ``size_hw``, clamped to the card's range."""
        return postprocess(raw, self.card, (int(size_hw[0]), int(size_hw[1])), upsampling)

    def predict(self, image: np.ndarray, *, bgr: bool = False, upsampling: str = "bilinear") -> DepthResult:
        """One image (H, W[, C], uint8/uint16/float; RGB unless ``bgr``) -> DepthResult."""
        if upsampling not in UPSAMPLING:
            raise UsageError("unknown upsampling %r: choose one of %s" % (upsampling, ", ".join(UPSAMPLING)))
        t0 = time.perf_counter()
        x = self.prepare(image, bgr=bgr)
        t1 = time.perf_counter()
        raw = self.infer_raw(x)
        t2 = time.perf_counter()
        depth = self.finish(raw, np.asarray(image).shape[:2], upsampling)
        t3 = time.perf_counter()
        return DepthResult(depth, raw, {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3,
                                        "postprocess": (t3 - t2) * 1e3})


def check_graph_fits_card(runner: Any, card: ModelCard, source: str) -> None:
    """Refuse a graph that is no depth network for ``card``: input not [N, 3, H, W] or a static
    H, W other than the card's, output not one channel. Raises ModelCardError."""
    shape = list(runner.input_shape)
    if len(shape) != 4 or (isinstance(shape[1], int) and shape[1] != 3):
        raise ModelCardError("%s takes input of shape %s, not an image [N, 3, H, W]: it is not a METER "
                             "depth model; export one with `meter-edge export`" % (source, shape))
    static = [v for v in shape[2:] if isinstance(v, int)]
    if len(static) == 2 and tuple(static) != tuple(card.input_size):
        raise ModelCardError("%s takes %dx%d images but the card says %dx%d: pass --input-size %dx%d"
                             % (source, static[0], static[1], card.input_size[0], card.input_size[1],
                                static[0], static[1]))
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
    from ..cards import get_dataset

    base = get_dataset(dataset) if dataset else None
    if input_size is None and base is not None:
        input_size = base.input_size
    if input_size is None and hasattr(runner_or_path, "input_shape"):
        dims = list(runner_or_path.input_shape)[2:]
        if len(dims) == 2 and all(isinstance(v, int) for v in dims):
            input_size = tuple(dims)
    normalization = normalization or (base.normalization if base else None)
    output_unit = output_unit or (base.output_unit if base else None)
    missing = [flag for flag, value in (("--input-size HxW", input_size), ("--normalize standardize|unit|imagenet",
                                        normalization), ("--unit cm|dm|m|mm", output_unit)) if value is None]
    if missing:
        raise ModelCardError("the model has no meter-edge model card: re-export it with `meter-edge export`, "
                             "or describe it with %s" % ", ".join(missing))
    if depth_cap_m is None:
        depth_cap_m = base.depth_cap_m if base else 80.0
    return ModelCard(variant=variant, dataset=base.name if base else "custom",
                     input_size=tuple(int(v) for v in input_size),
                     interpolation=base.interpolation if base else "area", normalization=normalization,
                     output_unit=output_unit, depth_cap_m=float(depth_cap_m),
                     min_depth_m=base.min_depth_m if base else 1e-3)
