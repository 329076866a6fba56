"""Image -> network input, exactly as a model card says. Torch-free, Python 3.8.

The official recipe (../shared/spec/reference_outputs.json, "how"): RGB, cv2.resize to the
card's (W, H) with INTER_AREA, float32 / 255, then for "standardize" per-image per-channel
(x - mean_c) / std_c with the population std, then NCHW.
"""
import warnings
from typing import Tuple

import numpy as np

from ..cards import ModelCard
from ..errors import InputError

try:  # cv2 is a hard dependency of the runtime; imported here so errors name it
    import cv2
except ImportError:  # pragma: no cover - exercised only on broken installs
    cv2 = None

# The warning a grayscale input gets (both entry points); infer filters exactly this text (job._run).
GRAYSCALE_WARNING = "grayscale input: replicating it to 3 channels; METER was trained on colour images"
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def cv2_flag(name: str) -> int:
    return {"area": cv2.INTER_AREA, "linear": cv2.INTER_LINEAR, "nearest": cv2.INTER_NEAREST,
            "cubic": cv2.INTER_CUBIC}[name]


# Float inputs may stray this far outside [0, 1] (resampling overshoot, rounding) and still count as 0..1.
FLOAT_SLACK = 1e-3


def _not_empty(a: np.ndarray) -> np.ndarray:
    if a.ndim in (2, 3) and (a.shape[0] == 0 or a.shape[1] == 0):
        raise InputError("image of shape %s is empty: pass an image with at least one pixel" % (a.shape,))
    return a


def to_rgb_float(image: np.ndarray, bgr: bool = False) -> np.ndarray:
    """Any 2-D/3-D uint8/uint16/float image -> (H, W, 3) float32 RGB in [0, 1].

    Float images must already be in [0, 1] (InputError otherwise: a 0..255 float image read as
    0..1 would be silently wrong for a KITTI-style x/255 card). Grayscale is replicated to 3
    channels (with a warning), an alpha channel dropped; ``bgr=True`` for frames straight from
    OpenCV (imread, VideoCapture).
    """
    a = _not_empty(np.asarray(image))
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        warnings.warn(GRAYSCALE_WARNING, stacklevel=2)
        a = np.repeat(a[:, :, None], 3, axis=2)
    elif a.ndim != 3 or a.shape[2] not in (3, 4):
        raise InputError("image of shape %s is not HxW, HxWx3 or HxWx4" % (a.shape,))
    elif a.shape[2] == 4:
        a = a[:, :, :3]
    if bgr:
        a = a[:, :, ::-1]
    if a.dtype == np.uint8:
        x = a.astype(np.float32) / np.float32(255.0)
    elif a.dtype == np.uint16:
        x = a.astype(np.float32) * np.float32(1.0 / 65535.0)
    elif np.issubdtype(a.dtype, np.floating):
        x = a.astype(np.float32)
        lo, hi = float(x.min()), float(x.max())
        if not (np.isfinite(lo) and np.isfinite(hi)):
            raise InputError("float image holds NaN or infinite values: pass finite values in [0, 1]")
        if lo < -FLOAT_SLACK or hi > 1.0 + FLOAT_SLACK:
            raise InputError("float image values span %g..%g, not 0..1: divide a 0..255 image by 255 (or pass "
                             "it as uint8)" % (lo, hi))
    else:
        raise InputError("image dtype %s is not uint8, uint16 or float" % a.dtype)
    return np.ascontiguousarray(x)


def resize_rgb(image: np.ndarray, size_hw: Tuple[int, int], interpolation: str) -> np.ndarray:
    h, w = size_hw
    if image.shape[:2] == (h, w):
        return image
    return cv2.resize(image, (w, h), interpolation=cv2_flag(interpolation))


def _sequential_sum(x: np.ndarray) -> np.ndarray:
    """Per-channel float32 sum of an (H, W, 3) image, pixel after pixel in row-major order."""
    return np.cumsum(x.reshape(-1, x.shape[-1]), axis=0, dtype=np.float32)[-1]


def normalize(x: np.ndarray, how: str) -> np.ndarray:
    """(H, W, 3) float32 in [0, 1] -> normalized as the card's ``normalization`` says."""
    if how == "unit":
        return x
    if how == "standardize":
        # float32 statistics, as the reference recipe computes them: numpy's x.mean(axis=(0, 1))
        # and x.std(axis=(0, 1)) on the float32 image, which add the pixels one after another in
        # float32 (no pairwise summation when the reduced axes are the outer ones). Spelled out
        # here bit-identically but ~2x cheaper, because stream mode is CPU-bound on a Nano:
        # x - mean is computed once (numpy's std recomputes the mean), and the running float32
        # sum is taken from cumsum, which adds in the same order with a faster loop.
        # tests/test_runtime_preprocess.py checks the bits against x.mean / x.std.
        n = x.shape[0] * x.shape[1]
        mean = _sequential_sum(x) / n
        centred = x - mean
        std = np.sqrt(_sequential_sum(np.multiply(centred, centred)) / n)
        return np.divide(centred, np.maximum(std, np.float32(1e-6)), out=centred)
    if how == "imagenet":
        return (x - IMAGENET_MEAN) / IMAGENET_STD
    raise InputError("unknown normalization %r" % how)


def preprocess(image: np.ndarray, card: ModelCard, bgr: bool = False) -> np.ndarray:
    """One image (H, W[, C]) -> (1, 3, H', W') float32 network input for ``card``.

    The resize happens on 8-bit data as the official recipe does (INTER_AREA on uint8, then
    / 255); 8-bit grayscale is first made 3-channel uint8, so that it gets exactly the numbers
    of the same file read in colour (cv2.imread); 16-bit and float images are resized in float.
    """
    a = _not_empty(np.asarray(image))
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.dtype == np.uint8 and a.ndim == 2:
        warnings.warn(GRAYSCALE_WARNING, stacklevel=2)
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] in (3, 4):
        a = a[:, :, :3]
        if bgr:
            a = a[:, :, ::-1]
        a = resize_rgb(np.ascontiguousarray(a), card.input_size, card.interpolation)
        x = a.astype(np.float32) / np.float32(255.0)
    else:
        x = resize_rgb(to_rgb_float(a, bgr=bgr), card.input_size, card.interpolation)
    if card.channel_order == "bgr":
        x = x[:, :, ::-1]
    if not card.normalization_in_graph:
        x = normalize(x, card.normalization)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None], dtype=np.float32)
