"""Depth + pinhole intrinsics -> coloured point cloud (PLY). Torch-free, Python 3.8.

Camera convention (OpenCV): x right, y down, z forward; pixel (u, v) = (column, row) with
integer coordinates at pixel centres; depth is the z distance (the NYU/KITTI convention), so
X = (u - cx) * Z / fx, Y = (v - cy) * Z / fy.
"""
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..atomic import atomic_path, os_errors_named
from ..cards import DATASETS, ModelCard
from ..errors import UsageError, shown


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera in pixels of an image of ``size_wh``."""

    fx: float
    fy: float
    cx: float
    cy: float
    size_wh: Tuple[int, int]

    def scaled_to(self, size_wh: Tuple[int, int]) -> "Intrinsics":
        """The same camera for the image resized to ``size_wh`` (each axis on its own). Pixel
        centres are at integer coordinates, so the image's edges are at -0.5 and W - 0.5, and
        a resize maps u to (u + 0.5) * s - 0.5: cx' = (cx + 0.5) * sx - 0.5, fx' = fx * sx."""
        sx = float(size_wh[0]) / self.size_wh[0]
        sy = float(size_wh[1]) / self.size_wh[1]
        return Intrinsics(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                          (int(size_wh[0]), int(size_wh[1])))

    def as_dict(self) -> Dict[str, float]:
        """{fx, fy, cx, cy} in pixels (the item JSON of ``infer``)."""
        return {"fx": round(self.fx, 4), "fy": round(self.fy, 4), "cx": round(self.cx, 4), "cy": round(self.cy, 4)}

    def ply_comment(self) -> str:
        """The PLY header's record of the camera: ``intrinsics fx .. fy .. cx .. cy .. size WxH``."""
        return "intrinsics fx %.10g fy %.10g cx %.10g cy %.10g size %dx%d" % (
            self.fx, self.fy, self.cx, self.cy, self.size_wh[0], self.size_wh[1])


def dataset_intrinsics(dataset: str) -> Intrinsics:
    """The camera of a dataset in ``cards.DATASETS`` at its native size; UsageError if unknown."""
    cfg = DATASETS.get(str(dataset))
    if cfg is None:
        raise UsageError("dataset %r has no default camera: pass --fx --fy --cx --cy" % dataset)
    fx, fy, cx, cy = cfg.intrinsics
    return Intrinsics(fx, fy, cx, cy, tuple(cfg.intrinsics_size))


def check_intrinsics(fx: Optional[float] = None, fy: Optional[float] = None, cx: Optional[float] = None,
                     cy: Optional[float] = None) -> None:
    """Refuse, before any work, given intrinsics no camera has: fx, fy not finite and > 0, or
    cx, cy not finite. None means "not given" (the dataset's camera is used). UsageError."""
    for name, value in (("fx", fx), ("fy", fy)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError("--%s %s is not a focal length: pass a positive number of pixels (e.g. --%s 525), "
                             "or leave --%s out for the dataset's camera" % (name, shown(value), name, name))
    for name, value in (("cx", cx), ("cy", cy)):
        if value is not None and not math.isfinite(value):
            raise UsageError("--%s %s is not a principal point: pass a finite pixel position (e.g. --%s 320), "
                             "or leave --%s out for the dataset's camera" % (name, shown(value), name, name))


def check_camera_for(card: ModelCard, fx: Optional[float] = None) -> None:
    """Refuse, before any work, a point cloud with no camera: a card whose dataset has no
    default camera and no --fx. UsageError."""
    if card.dataset not in DATASETS and fx is None:
        raise UsageError("the model's dataset %r has no default camera: pass --fx (and --fy --cx --cy)"
                         % card.dataset)


def resolve_intrinsics(card: ModelCard, size_wh: Tuple[int, int], fx: Optional[float] = None,
                       fy: Optional[float] = None, cx: Optional[float] = None,
                       cy: Optional[float] = None) -> Intrinsics:
    """Intrinsics for an image of ``size_wh``: the given values, the rest from the card's dataset
    camera scaled to the image. fy defaults to fx and cx, cy to the image centre when a focal is
    given without a dataset camera. Raises UsageError for non-positive or non-finite values
    (:func:`check_intrinsics`) and for no camera at all (:func:`check_camera_for`)."""
    check_intrinsics(fx, fy, cx, cy)
    check_camera_for(card, fx)
    w, h = int(size_wh[0]), int(size_wh[1])
    base = None
    if card.dataset in DATASETS:
        base = dataset_intrinsics(card.dataset).scaled_to((w, h))
    fx_ = fx if fx is not None else base.fx
    fy_ = fy if fy is not None else (base.fy if base is not None and fx is None else fx_)
    cx_ = cx if cx is not None else (base.cx if base is not None else (w - 1) / 2.0)
    cy_ = cy if cy is not None else (base.cy if base is not None else (h - 1) / 2.0)
    if not (fx_ > 0 and fy_ > 0):
        raise UsageError("focal lengths must be positive, got fx=%r fy=%r" % (fx_, fy_))
    return Intrinsics(float(fx_), float(fy_), float(cx_), float(cy_), (w, h))


# Aspect ratios (W/H) further apart than this make the dataset camera's scaling non-uniform.
ASPECT_TOLERANCE = 0.01


def default_camera_note(card: ModelCard, size_wh: Tuple[int, int], fx: Optional[float] = None) -> Optional[str]:
    """The note for an image whose aspect ratio differs (by more than :data:`ASPECT_TOLERANCE`)
    from the dataset camera's when the focal lengths are the default ones (no ``fx``): scaling
    that camera to the image scales x and y by different factors, right only for a dataset frame
    resized non-uniformly and a stretched cloud for any other camera. None otherwise."""
    if fx is not None or card.dataset not in DATASETS:
        return None
    base = dataset_intrinsics(card.dataset)
    w, h = int(size_wh[0]), int(size_wh[1])
    bw, bh = base.size_wh
    ratio = (float(w) / h) / (float(bw) / bh)
    if abs(ratio - 1.0) <= ASPECT_TOLERANCE:
        return None
    cam = base.scaled_to((w, h))
    return ("the %s camera (%dx%d) was scaled non-uniformly to this %dx%d image (fx %.1f, fy %.1f): the point "
            "cloud is stretched unless the image is a resized %s frame; pass --fx/--fy/--cx/--cy (pixels of this "
            "image) for the camera that took it" % (card.dataset, bw, bh, w, h, cam.fx, cam.fy, card.dataset))


def pointcloud_camera(card: ModelCard, size_wh: Tuple[int, int], fx: Optional[float] = None,
                      fy: Optional[float] = None, cx: Optional[float] = None,
                      cy: Optional[float] = None) -> Tuple[Intrinsics, List[str]]:
    """:func:`resolve_intrinsics` and the notes to give with the cloud (:func:`default_camera_note`)."""
    cam = resolve_intrinsics(card, size_wh, fx, fy, cx, cy)
    note = default_camera_note(card, size_wh, fx)
    return cam, [note] if note is not None else []


# Pixels per block when writing a PLY: the arrays of one block (about 80 bytes a pixel, 20 MB) are all
# the memory writing adds, whatever the size of the image.
BLOCK_PIXELS = 1 << 18


def _check_depth(depth_m: np.ndarray, stride: int) -> np.ndarray:
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise UsageError("depth must be (H, W), got shape %s" % (d.shape,))
    if stride < 1:
        raise UsageError("point cloud stride must be at least 1, got %d" % stride)
    return d


def _block_points(block: np.ndarray, row0: int, cam: Intrinsics,
                  stride: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """x, y, z (float32) of the valid pixels of ``block`` (rows row0.. of the depth taken every
    ``stride``-th pixel), row-major, and their row and column indices in ``block``."""
    d = block.astype(np.float32, copy=False)
    ri, ci = np.nonzero(np.isfinite(d) & (d > 0))
    z = d[ri, ci]
    # Pixel coordinates are whole numbers below 2**24: exact in float32, as the old int64 grid cast was.
    u = np.arange(d.shape[1], dtype=np.float32) * np.float32(stride) - np.float32(cam.cx)
    v = (np.arange(d.shape[0], dtype=np.float32) + np.float32(row0)) * np.float32(stride) - np.float32(cam.cy)
    x = u[ci] * z / np.float32(cam.fx)
    y = v[ri] * z / np.float32(cam.fy)
    return x, y, z, ri, ci


def backproject(depth_m: np.ndarray, cam: Intrinsics, stride: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """(H, W) z-depth in metres -> (N, 3) float32 XYZ of the valid pixels (finite, > 0) and
    their (N, 2) int (row, column) indices, every ``stride``-th pixel in each direction."""
    d = _check_depth(depth_m, stride)
    x, y, z, ri, ci = _block_points(d[::stride, ::stride], 0, cam, stride)
    return np.stack([x, y, z], axis=1), np.stack([ri * stride, ci * stride], axis=1)


def _ply_dtype(coloured: bool) -> np.dtype:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if coloured:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    return np.dtype(fields)


def ply_header(n: int, coloured: bool, comments: Sequence[str] = ()) -> bytes:
    """The header of a binary little-endian PLY of ``n`` float x, y, z (+ uchar red, green, blue),
    with a ``comment`` line for each of ``comments``."""
    header = ["ply", "format binary_little_endian 1.0", "comment written by meter-edge"]
    header += ["comment %s" % c for c in comments]
    header += ["element vertex %d" % n, "property float x", "property float y", "property float z"]
    if coloured:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode("ascii")


def _records(x: np.ndarray, y: np.ndarray, z: np.ndarray, colors: Optional[np.ndarray]) -> np.ndarray:
    rec = np.empty(x.shape[0], dtype=_ply_dtype(colors is not None))
    rec["x"], rec["y"], rec["z"] = x, y, z
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    return rec


def ply_bytes(points: np.ndarray, colors: Optional[np.ndarray] = None) -> bytes:
    """Binary little-endian PLY: float x, y, z (+ uchar red, green, blue)."""
    rec = _records(points[:, 0], points[:, 1], points[:, 2], colors)
    return ply_header(int(points.shape[0]), colors is not None) + rec.tobytes()


def read_ply(path: Union[str, Path]) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Read back a PLY written by :func:`write_pointcloud`: (N, 3) float32 XYZ, (N, 3) uint8 RGB or None."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    n = int(next(line.split()[2] for line in header if line.startswith("element vertex")))
    coloured = any(line.endswith(" red") for line in header)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + ([("red", "u1"), ("green", "u1"), ("blue", "u1")]
                                                            if coloured else [])
    rec = np.frombuffer(data[end:], dtype=np.dtype(fields), count=n)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1)
    rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1) if coloured else None
    return xyz, rgb


def _rgb8(pixels: np.ndarray) -> np.ndarray:
    """(N,) or (N, C) pixels -> (N, 3) uint8: 16-bit to its high byte, gray replicated, alpha dropped."""
    if pixels.dtype == np.uint16:
        pixels = pixels >> 8
    if pixels.ndim == 1:
        pixels = pixels[:, None]
    if pixels.shape[1] < 3:
        pixels = pixels[:, :1].repeat(3, axis=1)
    return pixels[:, :3].astype(np.uint8)


def write_pointcloud(path: Union[str, Path], depth_m: np.ndarray, cam: Intrinsics,
                     image_rgb: Optional[np.ndarray] = None, stride: int = 1) -> int:
    """Write the valid pixels of ``depth_m`` as a PLY, coloured by ``image_rgb`` (same size;
    8/16-bit, gray/RGB/RGBA) when given, atomically; the header's comments record ``cam``
    (:meth:`Intrinsics.ply_comment`). Returns the number of points.

    Written in blocks of rows (:data:`BLOCK_PIXELS` pixels): the memory this adds stays that
    of one block's records, however large the image (a Jetson has 2-4 GB for everything)."""
    d = _check_depth(depth_m, stride)
    img = None
    if image_rgb is not None:
        img = np.asarray(image_rgb)
        if img.shape[:2] != d.shape:
            raise UsageError("image %s and depth %s differ in size" % (img.shape[:2], d.shape))
        img = img[::stride, ::stride]
    d = d[::stride, ::stride]
    rows = max(1, BLOCK_PIXELS // max(1, d.shape[1]))
    n = 0
    for r0 in range(0, d.shape[0], rows):  # the header comes first and needs the count
        b = d[r0:r0 + rows].astype(np.float32, copy=False)
        n += int(np.count_nonzero(np.isfinite(b) & (b > 0)))
    with atomic_path(path) as tmp, os_errors_named(path):
        with open(str(tmp), "wb") as f:
            f.write(ply_header(n, img is not None, [cam.ply_comment()]))
            for r0 in range(0, d.shape[0], rows):
                x, y, z, ri, ci = _block_points(d[r0:r0 + rows], r0, cam, stride)
                colors = _rgb8(img[r0:r0 + rows][ri, ci]) if img is not None else None
                f.write(_records(x, y, z, colors).tobytes())
            f.flush()
            os.fsync(f.fileno())
    return n
