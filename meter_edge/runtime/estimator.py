"""DepthEstimator: an exported METER .onnx + its model card -> metric depth maps. Torch-free."""
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from ..cards import ModelCard
from ..errors import ModelCardError
from .backends import create_runner, read_card
from .postprocess import postprocess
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
    card, pass ``card=`` explicitly; ``card_overrides`` replaces single fields of the embedded card.
    Raises ModelCardError when there is no card and none is given.
    """

    def __init__(self, model_path: Union[str, Path], *, backend: str = "onnxruntime",
                 providers: Optional[Sequence[str]] = None, threads: Optional[int] = None,
                 card: Optional[ModelCard] = None, card_overrides: Optional[Dict[str, Any]] = None,
                 **runner_kwargs: Any) -> None:
        self.runner = create_runner(backend, model_path, providers=providers, threads=threads, **runner_kwargs)
        embedded = read_card(self.runner, str(model_path))
        if card is None:
            card = embedded
        if card is None:
            raise ModelCardError(
                "%s has no meter-edge model card: re-export it with `meter-edge export`, or give "
                "--input-size, --normalize and --unit explicitly" % model_path)
        if card_overrides:
            card = card.with_overrides(**card_overrides)
        self.card = card
        self.model_path = Path(model_path)

    @property
    def providers(self):
        return self.runner.providers

    def predict(self, image: np.ndarray, *, bgr: bool = False, upsampling: str = "bilinear") -> DepthResult:
        """One image (H, W[, C], uint8/uint16/float; RGB unless ``bgr``) -> DepthResult."""
        t0 = time.perf_counter()
        x = preprocess(image, self.card, bgr=bgr)
        t1 = time.perf_counter()
        raw = self.runner.infer({self.runner.input_name: x})[self.runner.output_names[0]]
        t2 = time.perf_counter()
        depth = postprocess(raw, self.card, np.asarray(image).shape[:2], upsampling)
        t3 = time.perf_counter()
        return DepthResult(depth, raw, {"preprocess": (t1 - t0) * 1e3, "inference": (t2 - t1) * 1e3,
                                        "postprocess": (t3 - t2) * 1e3})
