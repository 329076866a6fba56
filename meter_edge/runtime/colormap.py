"""Depth -> colour, plasma reversed as in the paper's figures (near = bright). Torch-free, 3.8.

The LUT is matplotlib's ``plasma`` (256 entries, CC0, van der Walt & Smith), sampled once with
``matplotlib.colormaps["plasma"](np.linspace(0, 1, 256))`` rounded to uint8 and stored here so
the device needs neither matplotlib nor a particular OpenCV build; it equals OpenCV's
``COLORMAP_PLASMA`` entry for entry (a test checks both).
"""
from typing import Tuple

import numpy as np

from ..cards import ModelCard
from ..errors import UsageError
from .preprocess import cv2

# 256 x RGB, hex: index 0 is plasma's dark blue-violet (13, 8, 135), 255 its yellow (240, 249, 33).
_PLASMA_HEX = (
    "0d088710078813078916078a19068c1b068d1d068e20068f2206902406912605912805922a05932c05942e05952f0596"
    "31059733059735049837049938049a3a049a3c049b3e049c3f049c41049d43039e44039e46039f48039f4903a04b03a1"
    "4c02a14e02a25002a25102a35302a35502a45601a45801a45901a55b01a55c01a65e01a66001a66100a76300a76400a7"
    "6600a76700a86900a86a00a86c00a86e00a86f00a87100a87201a87401a87501a87701a87801a87a02a87b02a87d03a8"
    "7e03a88004a88104a78305a78405a78606a68707a68808a68a09a58b0aa58d0ba58e0ca48f0da4910ea3920fa39410a2"
    "9511a19613a19814a099159f9a169f9c179e9d189d9e199da01a9ca11b9ba21d9aa31e9aa51f99a62098a72197a82296"
    "aa2395ab2494ac2694ad2793ae2892b02991b12a90b22b8fb32c8eb42e8db52f8cb6308bb7318ab83289ba3388bb3488"
    "bc3587bd3786be3885bf3984c03a83c13b82c23c81c33d80c43e7fc5407ec6417dc7427cc8437bc9447aca457acb4679"
    "cc4778cc4977cd4a76ce4b75cf4c74d04d73d14e72d24f71d35171d45270d5536fd5546ed6556dd7566cd8576bd9586a"
    "da5a6ada5b69db5c68dc5d67dd5e66de5f65de6164df6263e06363e16462e26561e26660e3685fe4695ee56a5de56b5d"
    "e66c5ce76e5be76f5ae87059e97158e97257ea7457eb7556eb7655ec7754ed7953ed7a52ee7b51ef7c51ef7e50f07f4f"
    "f0804ef1814df1834cf2844bf3854bf3874af48849f48948f58b47f58c46f68d45f68f44f79044f79143f79342f89441"
    "f89540f9973ff9983ef99a3efa9b3dfa9c3cfa9e3bfb9f3afba139fba238fca338fca537fca636fca835fca934fdab33"
    "fdac33fdae32fdaf31fdb130fdb22ffdb42ffdb52efeb72dfeb82cfeba2cfebb2bfebd2afebe2afec029fdc229fdc328"
    "fdc527fdc627fdc827fdca26fdcb26fccd25fcce25fcd025fcd225fbd324fbd524fbd724fad824fada24f9dc24f9dd25"
    "f8df25f8e125f7e225f7e425f6e626f6e826f5e926f5eb27f4ed27f3ee27f3f027f2f227f1f426f1f525f0f724f0f921"
)
PLASMA_LUT = np.frombuffer(bytes.fromhex("".join(_PLASMA_HEX)), np.uint8).reshape(256, 3)
_PLASMA_LUT3 = np.ascontiguousarray(PLASMA_LUT.reshape(256, 1, 3))  # cv2.LUT's shape for 3 channels
RANGE_MODES = ("card", "image")
INVALID_RGB = (0, 0, 0)


def depth_range(depth_m: np.ndarray, card: ModelCard, mode: str = "card") -> Tuple[float, float]:
    """(near, far) metres the colours span: the card's fixed [min_depth_m, depth_cap_m] (same
    colour = same distance across images and frames) or this image's finite min..max."""
    if mode == "card":
        return float(card.min_depth_m), float(card.depth_cap_m)
    if mode == "image":
        d = np.asarray(depth_m)
        finite = d[np.isfinite(d)]
        if finite.size == 0:
            return float(card.min_depth_m), float(card.depth_cap_m)
        lo, hi = float(finite.min()), float(finite.max())
        return (lo, hi) if hi > lo else (lo, lo + 1e-3)
    raise UsageError("unknown colour range %r: choose one of %s" % (mode, ", ".join(RANGE_MODES)))


def colorize(depth_m: np.ndarray, near_m: float, far_m: float) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB: ``near_m`` (and closer) is plasma's brightest
    yellow, ``far_m`` (and farther) its darkest violet; non-finite pixels are black."""
    if not far_m > near_m:
        raise UsageError("colour range needs far > near, got %r..%r" % (near_m, far_m))
    d = np.asarray(depth_m, dtype=np.float32)
    scale = 255.0 / (far_m - near_m)
    # index = round((far - d) * scale), saturated to 0..255 (reversed: near -> 255). OpenCV does
    # the arithmetic, rounding and table look-up in one pass each, 2-3x faster than numpy, which
    # matters in stream mode; the values are the same.
    idx = cv2.convertScaleAbs(np.minimum(d, np.float32(far_m)), alpha=-scale, beta=far_m * scale)
    rgb = cv2.LUT(cv2.merge([idx, idx, idx]), _PLASMA_LUT3)
    invalid = ~np.isfinite(d)
    if invalid.any():
        rgb[invalid] = INVALID_RGB
    return rgb


def colorize_for(depth_m: np.ndarray, card: ModelCard, mode: str = "card") -> np.ndarray:
    """:func:`colorize` over :func:`depth_range` of ``mode``."""
    near, far = depth_range(depth_m, card, mode)
    return colorize(depth_m, near, far)


def side_by_side(image_rgb: np.ndarray, color_rgb: np.ndarray, gap: int = 0) -> np.ndarray:
    """The input (8/16-bit, gray/RGB/RGBA, converted to 8-bit RGB) left of the colour map,
    resized to its height."""
    a = np.asarray(image_rgb)
    if a.dtype == np.uint16:
        a = (a >> 8).astype(np.uint8)
    elif a.dtype != np.uint8:
        a = np.clip(a.astype(np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    a = a[:, :, :3]
    h = color_rgb.shape[0]
    if a.shape[0] != h:
        w = max(1, int(round(a.shape[1] * h / float(a.shape[0]))))
        a = cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
    parts = [a]
    if gap:
        parts.append(np.zeros((h, gap, 3), np.uint8))
    parts.append(color_rgb)
    return np.ascontiguousarray(np.concatenate(parts, axis=1))
