"""RGB-D dataset readers with one interface. Torch-free (numpy + OpenCV), Python 3.8.

Every reader is a :class:`DepthDataset`: ``len(ds)`` pairs, ``ds[i]`` -> :class:`Sample` with
``rgb`` (H, W, 3) uint8 RGB, ``depth_m`` (H, W) float32 metres (0 = no measurement) and a
``name``. Files are listed when the dataset is opened and read lazily, one pair per
``__getitem__``; a missing, unreadable or malformed file raises DataError naming the file.
A listed frame without ground truth (a KITTI list's "None", or no ground-truth file) is left out
when the dataset is opened and named in ``without_ground_truth``.

Formats (``open_dataset(path, format)``; the table is :data:`FORMATS`):
  folder     rgb/ + depth/ paired by file stem; depth PNG/TIFF (16-bit or 8-bit) or .npy, metres =
             value / depth_scale (default 1000: 16-bit millimetres; float and 8-bit depth have no
             default and need an explicit depth_scale, 1 for float metres)
  icl        ICL-NUIM as in ../shared/data: rgb/NNNNN.jpg, depth/NNNNN.png, uint16 millimetres
  redwood    Redwood RGB-D: the same layout (rgb/, color/ or image/), uint16 millimetres
  tum        TUM RGB-D: a folder with rgb.png + depth.png, or a sequence with rgb.txt/depth.txt
             (associated by nearest timestamp, at most 0.02 s apart); uint16, 5000 per metre
  sun        SUN RGB-D: rgb.jpg + depth.png, or image/ + depth/ sample folders; uint16 rotated
             right by 3 bits: metres = ((d >> 3) | (d << 13)) & 0xFFFF) / 1000
  nyu-raw    NYU Depth v2 raw Kinect dumps: colour .ppm + raw disparity .pgm (either byte order);
             metres = 351.3 / (1092.5 - r), r >= 2047 missing. Not registered to the colour frame.
  nyu-mat    nyu_depth_v2_labeled.mat (HDF5, read with h5py): "images" and "depths" (metres);
             ``index_file``: the images to use, 1-based as in the official splits.mat
  nyu-csv    DenseDepth-style CSV of "rgb,depth" PNG/JPG pairs (nyu2_train.csv, nyu2_test.csv);
             8-bit depth PNGs are value / 255 * 10 m, 16-bit ones millimetres
  kitti      KITTI Eigen split from a file list: "rgb depth [focal]" lines (BTS/AdaBins style) or
             "drive frame l|r" lines (monodepth2 style); projected LiDAR ground truth, uint16 / 256
"""
import csv
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Set, Tuple, Union

import numpy as np

from .errors import DataError, UsageError

try:
    import cv2
except ImportError:  # pragma: no cover - cv2 is a hard dependency
    cv2 = None

PathLike = Union[str, Path]
IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff")
DEPTH_EXTS = (".png", ".tif", ".tiff", ".pgm", ".npy")


@dataclass
class Sample:
    """One RGB-D pair: rgb (H, W, 3) uint8 RGB; depth_m (H, W) float32 metres, 0 = invalid."""

    rgb: np.ndarray
    depth_m: np.ndarray
    name: str


class DepthDataset:
    """Base of every reader: a list of pairs, each read on demand by ``load(i)``.

    Subclasses fill ``self.pairs`` (a list of anything ``load_pair`` understands) and ``self.names``,
    and implement ``load_pair``. ``__getitem__`` checks the invariants every reader promises
    (uint8 RGB, float32 depth of the same size, no negative or non-finite depth).
    """

    format_name = "base"
    dataset = "nyu"  # the card (nyu|kitti) whose caps and crops suit these data by default
    # The evaluation crop of these data's standard protocol (metrics.CROPS), None for no crop.
    default_crop = None  # type: Optional[str]
    # What an evaluation on these data should say about its figures, None for nothing.
    eval_note = None  # type: Optional[str]

    def __init__(self, root: PathLike):
        self.root = Path(root)
        self.pairs = []  # type: List[object]
        self.names = []  # type: List[str]
        # Listed frames left out because they have no ground truth (see KITTIDataset).
        self.without_ground_truth = []  # type: List[str]

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, index: int) -> Sample:
        if not -len(self) <= index < len(self):
            raise IndexError("sample %d out of range (dataset has %d)" % (index, len(self)))
        rgb, depth, rgb_src, depth_src = self.load_pair(self.pairs[index])
        if rgb.shape[:2] != depth.shape[:2]:
            raise DataError("%s is %dx%d but its depth %s is %dx%d: image and depth must have the same size"
                            % (rgb_src, rgb.shape[1], rgb.shape[0], depth_src, depth.shape[1], depth.shape[0]))
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        return Sample(np.ascontiguousarray(rgb), depth, self.names[index])

    def load_pair(self, pair: object) -> Tuple[np.ndarray, np.ndarray, str, str]:
        """Read one pair -> (rgb uint8 HxWx3, depth float32 HxW metres, rgb source, depth source)."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return "%s(%s, %d pairs)" % (type(self).__name__, self.root, len(self))


# --- file readers ---------------------------------------------------------------------------

def read_rgb(path: PathLike) -> np.ndarray:
    """An image file -> (H, W, 3) uint8 RGB; DataError naming the file if it cannot be read."""
    p = Path(path)
    if not p.is_file():
        raise DataError("image %s does not exist" % p)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError("image %s cannot be read (not an image, or truncated)" % p)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.dtype != np.uint8:
        raise DataError("image %s has dtype %s: expected an 8-bit colour image" % (p, img.dtype))
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise DataError("image %s has shape %s: expected H x W x 3" % (p, img.shape))
    return cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)


def read_depth_raw(path: PathLike) -> np.ndarray:
    """A depth file as stored: 2-D array of any dtype (PNG/TIFF/PGM via OpenCV, .npy via numpy).

    Raises DataError naming the file when it is missing, unreadable or not single-channel.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError("depth map %s does not exist" % p)
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(str(p), allow_pickle=False)
        except (ValueError, OSError) as exc:
            # numpy's own text can advise allow_pickle (object arrays, or a file that is no .npy at all)
            why = "an array of objects, or not a .npy file" if "pickle" in str(exc) else str(exc)
            raise DataError("depth map %s is not a readable .npy array (%s)" % (p, why)) from None
        if not isinstance(d, np.ndarray) or d.dtype.kind not in "uif":
            raise DataError("depth map %s holds %s, not numbers: expected a 2-D array of depth values"
                            % (p, "an archive" if not isinstance(d, np.ndarray) else "dtype %s" % d.dtype))
    else:
        d = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise DataError("depth map %s cannot be read (not an image, or truncated)" % p)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise DataError("depth map %s has shape %s: expected a single-channel depth image (is it a colour "
                        "image in the depth folder?)" % (p, d.shape))
    return d


def depth_from_scaled(raw: np.ndarray, scale: float, path: PathLike,
                      dtypes: Sequence[type] = (np.uint16,)) -> np.ndarray:
    """Integer/float depth ``raw`` -> metres = raw / scale, checking its dtype is one of ``dtypes``."""
    if not any(raw.dtype == np.dtype(t) for t in dtypes):
        raise DataError("depth map %s has dtype %s: this format stores %s depth (wrong file or wrong --format?)"
                        % (path, raw.dtype, " or ".join(np.dtype(t).name for t in dtypes)))
    return raw.astype(np.float32) / np.float32(scale)


# No RGB-D camera scene has half of its measured depth closer than this: a median below it
# means depth read in the wrong unit (metres taken for millimetres, say).
PLAUSIBLE_MEDIAN_M = 0.05


def depth_scale_doubt(depth_m: np.ndarray, dataset: "DepthDataset") -> Optional[str]:
    """A line doubting ``dataset``'s depth scale when the median measured depth of ``depth_m``
    (metres) is below PLAUSIBLE_MEDIAN_M; None when it is plausible, empty, or the format has
    no --depth-scale."""
    scale = getattr(dataset, "depth_scale", None)
    d = depth_m[depth_m > 0]
    if scale is None or d.size == 0 or float(np.median(d)) >= PLAUSIBLE_MEDIAN_M:
        return None
    return ("the ground truth's median depth is %.3g m, closer than any camera scene: check --depth-scale, the "
            "stored value per metre (now %g; 1 for metres)" % (float(np.median(d)), scale))


def _files_by_stem(folder: Path, exts: Sequence[str]) -> Dict[str, Path]:
    out = {}  # type: Dict[str, Path]
    for p in sorted(folder.iterdir()):
        if p.is_file() and p.suffix.lower() in exts and not p.name.startswith("."):
            out.setdefault(p.stem, p)
    return out


def check_depth_scale(depth_scale: Optional[float], default: float) -> float:
    """The stored depth value per metre: ``depth_scale``, or ``default`` when it is None.

    The one check of every format that takes a depth scale: UsageError unless it is a positive,
    finite number (0, negative, nan and inf are refused before any file is read).
    """
    if depth_scale is None:
        return float(default)
    try:
        value = float(depth_scale)
        text = "%g" % value
    except (TypeError, ValueError):
        value, text = float("nan"), repr(depth_scale)
    if not (math.isfinite(value) and value > 0):
        raise UsageError("--depth-scale %s is not a depth scale: pass the stored value per metre, a positive "
                         "number (1000 for millimetres, 5000 for TUM, 1 for metres)" % text)
    return value


def _require_dir(path: Path, what: str) -> None:
    if not path.exists():
        raise DataError("%s %s does not exist" % (what, path))
    if not path.is_dir():
        raise DataError("%s %s is a file, not a folder: pass the folder that holds the data" % (what, path))


def _no_pairs(path: Path, expected: str) -> DataError:
    return DataError("no RGB-D pairs in %s: expected %s" % (path, expected))


# --- readers --------------------------------------------------------------------------------

class FolderDataset(DepthDataset):
    """rgb/ + depth/ folders paired by file stem; metres = stored value / ``depth_scale``.

    depth_scale is the stored value per metre (1000 for millimetres, 5000 for TUM, 256 for
    KITTI, 1 for float metres in .npy). 8- and 16-bit PNGs and float .npy are accepted; float
    and 8-bit depth have no default unit, so they need an explicit ``depth_scale`` (UsageError
    otherwise).
    """

    format_name = "folder"
    default_scale = 1000.0
    depth_dtypes = (np.uint16, np.uint8, np.float32, np.float64)  # type: Sequence[type]

    def __init__(self, root: PathLike, depth_scale: Optional[float] = None,
                 rgb_dir: str = "rgb", depth_dir: str = "depth"):
        super().__init__(root)
        self.depth_scale = check_depth_scale(depth_scale, self.default_scale)
        # Float depth carries no unit of its own (metres and millimetres are both common), so
        # the default scale (integer millimetres) is not applied to it silently.
        self.scale_given = depth_scale is not None
        self._first_kind = None  # type: Optional[Tuple[str, Path]]  # the first depth map read: its kind, path
        _require_dir(self.root, "data folder")
        rgb_root, depth_root = self.root / rgb_dir, self.root / depth_dir
        expected = "%s/ and %s/ subfolders with files of the same name" % (rgb_dir, depth_dir)
        if not rgb_root.is_dir() or not depth_root.is_dir():
            raise _no_pairs(self.root, expected)
        rgbs = _files_by_stem(rgb_root, IMAGE_EXTS)
        depths = _files_by_stem(depth_root, DEPTH_EXTS)
        for stem in sorted(set(rgbs) & set(depths)):
            self.pairs.append((rgbs[stem], depths[stem]))
            self.names.append(stem)
        if not self.pairs:
            raise _no_pairs(self.root, expected)
        if not self.scale_given:  # refuse at opening, before any training or eval work
            self._check_unit(read_depth_raw(self.pairs[0][1]), self.pairs[0][1])

    def _check_unit(self, raw: np.ndarray, path: Path) -> None:
        """The default scale is for 16-bit millimetres: floats and 8-bit values need it given."""
        if self.scale_given or raw.dtype not in [np.dtype(t) for t in self.depth_dtypes]:
            return
        valid = raw[np.isfinite(raw) & (raw > 0)] if raw.dtype.kind == "f" else raw[raw > 0]
        typical = " (median %.4g)" % float(np.median(valid)) if valid.size else ""
        if raw.dtype.kind == "f":
            raise UsageError("depth map %s stores floats%s, which have no default unit: pass --depth-scale 1 "
                             "if they are metres, --depth-scale 1000 if millimetres" % (path, typical))
        if raw.dtype == np.uint8:  # 255 mm at most: never millimetres
            raise UsageError("depth map %s stores 8-bit values%s, which have no default unit: pass --depth-scale, "
                             "the stored value per metre (25.5 if 0-255 spans 0-10 m)" % (path, typical))

    def _check_same_kind(self, raw: np.ndarray, path: Path) -> None:
        """One depth scale fits one kind of file: refuse a depth map stored otherwise (floats,
        8-bit or 16-bit) than the first one read. DataError naming both files."""
        kind = "floats" if raw.dtype.kind == "f" else "%d-bit values" % (8 * raw.dtype.itemsize)
        first = self._first_kind
        if first is None:
            self._first_kind = (kind, path)
        elif first[0] != kind:
            raise DataError("depth map %s stores %s, but %s stores %s: one --depth-scale cannot fit both; keep one "
                            "kind of depth file in %s" % (path, kind, first[1], first[0], path.parent))

    def load_pair(self, pair):
        rgb_path, depth_path = pair
        raw = read_depth_raw(depth_path)
        self._check_unit(raw, depth_path)
        self._check_same_kind(raw, depth_path)
        return read_rgb(rgb_path), depth_from_scaled(raw, self.depth_scale, depth_path, self.depth_dtypes), \
            str(rgb_path), str(depth_path)


class ICLDataset(FolderDataset):
    """ICL-NUIM as shipped in ../shared/data: rgb/*.jpg + depth/*.png, uint16 millimetres."""

    format_name = "icl"
    depth_dtypes = (np.uint16,)


class RedwoodDataset(FolderDataset):
    """Redwood indoor RGB-D: rgb/ (or color/ or image/) + depth/*.png, uint16 millimetres."""

    format_name = "redwood"
    depth_dtypes = (np.uint16,)

    def __init__(self, root: PathLike, depth_scale: Optional[float] = None):
        root = Path(root)
        rgb_dir = next((d for d in ("rgb", "color", "image") if (root / d).is_dir()), "rgb")
        super().__init__(root, depth_scale, rgb_dir=rgb_dir)


class TUMDataset(DepthDataset):
    """TUM RGB-D: rgb.png + depth.png in a folder, or a sequence (rgb.txt, depth.txt, rgb/, depth/).

    Sequence frames are associated by nearest timestamp (at most ``max_dt`` seconds apart), as
    TUM's associate.py does. Depth is uint16 with 5000 per metre (override with depth_scale).
    """

    format_name = "tum"
    default_scale = 5000.0

    def __init__(self, root: PathLike, depth_scale: Optional[float] = None, max_dt: float = 0.02):
        super().__init__(root)
        self.depth_scale = check_depth_scale(depth_scale, self.default_scale)
        _require_dir(self.root, "data folder")
        if (self.root / "rgb.txt").is_file() and (self.root / "depth.txt").is_file():
            rgbs = _read_tum_list(self.root / "rgb.txt")
            depths = _read_tum_list(self.root / "depth.txt")
            for i, j in _associate([t for t, _ in rgbs], [t for t, _ in depths], max_dt):
                self.pairs.append((self.root / rgbs[i][1], self.root / depths[j][1]))
                self.names.append(Path(rgbs[i][1]).stem)
        else:
            rgb = next((self.root / n for n in ("rgb.png", "rgb.jpg") if (self.root / n).is_file()), None)
            if rgb is not None and (self.root / "depth.png").is_file():
                self.pairs.append((rgb, self.root / "depth.png"))
                self.names.append(self.root.name)
        if not self.pairs:
            raise _no_pairs(self.root, "rgb.png + depth.png, or a TUM sequence with rgb.txt and depth.txt")

    def load_pair(self, pair):
        rgb_path, depth_path = pair
        raw = read_depth_raw(depth_path)
        return read_rgb(rgb_path), depth_from_scaled(raw, self.depth_scale, depth_path), str(rgb_path), str(depth_path)


def _associate(a: Sequence[float], b: Sequence[float], max_dt: float) -> List[Tuple[int, int]]:
    """One-to-one matches (i, j) of timestamps a[i] and b[j] at most ``max_dt`` apart, as TUM's
    associate.py makes them: the closest candidate pairs first, each timestamp used once. In
    the order of ``a``."""
    order = np.argsort(np.asarray(b, dtype=np.float64)) if len(b) else np.zeros(0, np.int64)
    bs = np.asarray(b, dtype=np.float64)[order] if len(b) else np.zeros(0)
    candidates = []
    for i, t in enumerate(a):
        lo, hi = np.searchsorted(bs, t - max_dt, "left"), np.searchsorted(bs, t + max_dt, "right")
        candidates.extend((abs(bs[k] - t), i, int(order[k])) for k in range(lo, hi))
    used_a, used_b, matches = set(), set(), []  # type: Set[int], Set[int], List[Tuple[int, int]]
    for _, i, j in sorted(candidates):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            matches.append((i, j))
    return sorted(matches)


def read_text_lines(path: PathLike, what: str) -> List[str]:
    """The lines of the text file ``path`` (a file list, an index file), or DataError naming
    ``what`` it is when it cannot be read as UTF-8 text (an image given where a list belongs)."""
    try:
        with open(str(path), encoding="utf-8", newline="") as f:
            return f.read().splitlines()
    except UnicodeDecodeError:
        raise DataError("%s %s is not a text file (not UTF-8): give the list of pairs, one per line"
                        % (what, path)) from None
    except OSError as exc:
        raise DataError("%s %s cannot be read (%s)" % (what, path, exc.strerror or exc)) from None


def _read_tum_list(path: Path) -> List[Tuple[float, str]]:
    out = []  # type: List[Tuple[float, str]]
    for lineno, line in enumerate(read_text_lines(path, "TUM list"), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            out.append((float(parts[0]), parts[1]))
        except (ValueError, IndexError):
            raise DataError("%s line %d is not 'timestamp filename': %r" % (path, lineno, line[:80])) from None
    return out


def sun_depth_to_m(raw: np.ndarray) -> np.ndarray:
    """SUN RGB-D's stored uint16 -> metres: the value is rotated right by 3 bits, millimetres."""
    d = raw.astype(np.uint32)
    return ((((d >> 3) | (d << 13)) & 0xFFFF).astype(np.float32) / np.float32(1000.0))


class SUNDataset(DepthDataset):
    """SUN RGB-D: rgb.jpg + depth.png in the folder, or sample folders each with image/ and depth/."""

    format_name = "sun"

    def __init__(self, root: PathLike):
        super().__init__(root)
        _require_dir(self.root, "data folder")
        rgb = next((self.root / n for n in ("rgb.jpg", "rgb.png") if (self.root / n).is_file()), None)
        if rgb is not None and (self.root / "depth.png").is_file():
            self.pairs.append((rgb, self.root / "depth.png"))
            self.names.append(self.root.name)
        else:
            for sample in sorted(p.parent for p in self.root.rglob("image") if p.is_dir()):
                imgs = _files_by_stem(sample / "image", IMAGE_EXTS) if (sample / "image").is_dir() else {}
                deps = _files_by_stem(sample / "depth", (".png",)) if (sample / "depth").is_dir() else {}
                if imgs and deps:
                    self.pairs.append((next(iter(imgs.values())), next(iter(deps.values()))))
                    self.names.append(str(sample.relative_to(self.root)))
        if not self.pairs:
            raise _no_pairs(self.root, "rgb.jpg + depth.png, or SUN RGB-D sample folders with image/ and depth/")

    def load_pair(self, pair):
        rgb_path, depth_path = pair
        raw = read_depth_raw(depth_path)
        if raw.dtype != np.uint16:
            raise DataError("depth map %s has dtype %s: SUN RGB-D stores uint16 depth" % (depth_path, raw.dtype))
        return read_rgb(rgb_path), sun_depth_to_m(raw), str(rgb_path), str(depth_path)


def read_pgm16(path: PathLike) -> np.ndarray:
    """A binary PGM (P5) with maxval > 255 -> uint16, in whichever byte order gives Kinect data.

    The PGM standard is big-endian, some NYU dumps are little-endian: the order whose values all
    fit the Kinect's 11 bits (0..2047) wins. Raises DataError for anything else.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError("depth map %s does not exist" % p)
    data = p.read_bytes()
    m = re.match(rb"P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(\d+)\s+(\d+)\s", data)
    if not m:
        raise DataError("depth map %s is not a binary PGM (P5) file" % p)
    w, h, maxval = (int(g) for g in m.groups())
    if maxval < 256:
        raise DataError("depth map %s is an 8-bit PGM (maxval %d): NYU raw depth is 16-bit" % (p, maxval))
    body = data[m.end():m.end() + 2 * w * h]
    if len(body) != 2 * w * h:
        raise DataError("depth map %s is truncated: %d of %d bytes of pixel data" % (p, len(body), 2 * w * h))
    big = np.frombuffer(body, ">u2").reshape(h, w)
    if int(big.max()) <= 2047:
        return big.astype(np.uint16)
    little = np.frombuffer(body, "<u2").reshape(h, w)
    if int(little.max()) <= 2047:
        return little.astype(np.uint16)
    raise DataError("depth map %s holds values above 2047 in both byte orders: not raw Kinect disparity" % p)


def nyu_raw_to_m(raw: np.ndarray) -> np.ndarray:
    """NYU raw Kinect disparity -> metres (351.3 / (1092.5 - r)); r >= 2047 (and r >= 1092) missing."""
    r = raw.astype(np.float32)
    ok = r < 1092.0  # also excludes 2047, the Kinect's "no measurement", and a zero denominator
    return np.where(ok, np.float32(351.3) / (np.float32(1092.5) - np.where(ok, r, 0)), 0).astype(np.float32)


class NYURawDataset(DepthDataset):
    """NYU Depth v2 raw dumps: *color*.ppm + *depth*.pgm, or r-<t>.ppm + d-<t>.pgm by nearest time."""

    format_name = "nyu-raw"
    eval_note = ("nyu-raw depth is the Kinect's own frame, not registered to the colour image: pixel-wise "
                 "figures are approximate (the labelled nyu-mat data are registered)")

    def __init__(self, root: PathLike):
        super().__init__(root)
        _require_dir(self.root, "data folder")
        files = sorted(p for p in self.root.iterdir() if p.is_file())
        colors = [p for p in files if p.suffix.lower() == ".ppm"]
        depths = [p for p in files if p.suffix.lower() == ".pgm"]
        named_c = [p for p in colors if "color" in p.name.lower()]
        named_d = [p for p in depths if "depth" in p.name.lower()]
        if named_c and len(named_c) == len(named_d):
            for c, d in zip(named_c, named_d):
                self.pairs.append((c, d))
                self.names.append(c.stem.lower().replace("color", "").strip("_-") or c.stem)
        else:
            times = [(_nyu_time(p), p) for p in depths if p.name.startswith("d-")]
            times = [(t, p) for t, p in times if t is not None]
            for c in (p for p in colors if p.name.startswith("r-")):
                tc = _nyu_time(c)
                if tc is None or not times:
                    continue
                t, d = min(times, key=lambda tp: abs(tp[0] - tc))
                self.pairs.append((c, d))
                self.names.append(c.stem)
        if not self.pairs:
            raise _no_pairs(self.root, "NYU raw dumps: *color*.ppm + *depth*.pgm, or r-<time>.ppm + d-<time>.pgm")

    def load_pair(self, pair):
        rgb_path, depth_path = pair
        return read_rgb(rgb_path), nyu_raw_to_m(read_pgm16(depth_path)), str(rgb_path), str(depth_path)


def _nyu_time(path: Path) -> Optional[float]:
    m = re.match(r"[rd]-(\d+(?:\.\d+)?)", path.name)
    return float(m.group(1)) if m else None


def read_index_file(path: PathLike) -> List[int]:
    """A text file of 1-based image indices (whitespace, comma or newline separated, ``#`` starts
    a comment), as in the official NYU Depth v2 splits.mat (``testNdxs``: 654 of 1..1449).

    Returns the indices as written (1-based). DataError naming the file and line for a missing
    file, a token that is not a whole number >= 1, a repeated index or an empty file.
    """
    p = Path(os.path.expanduser(str(path)))
    if not p.is_file():
        raise DataError("index file %s does not exist%s" % (p, " (it is a folder)" if p.is_dir() else ""))
    out = []  # type: List[int]
    seen = {}  # type: Dict[int, int]
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError("index file %s cannot be read as text (%s)" % (p, exc)) from None
    for lineno, line in enumerate(text.splitlines(), 1):
        for tok in line.split("#", 1)[0].replace(",", " ").split():
            try:
                v = float(tok)
            except ValueError:
                v = float("nan")
            if not (math.isfinite(v) and v == int(v) and v >= 1):
                raise DataError("%s line %d: %r is not an image index: the file lists 1-based indices (1, 2, ...), "
                                "as splits.mat's testNdxs" % (p, lineno, tok[:40]))
            i = int(v)
            if i in seen:
                raise DataError("%s line %d: index %d is already on line %d: list each image once"
                                % (p, lineno, i, seen[i]))
            seen[i] = lineno
            out.append(i)
    if not out:
        raise DataError("index file %s lists no image index: write one 1-based index per line" % p)
    return out


class NYUMatDataset(DepthDataset):
    """nyu_depth_v2_labeled.mat (MATLAB v7.3 = HDF5) through h5py: the 1449 labelled pairs.

    ``index_file`` picks a subset: a text file of 1-based indices (:func:`read_index_file`), e.g.
    the 654 official test images of splits.mat's ``testNdxs``; ``indices`` does the same from
    Python with 0-based indices. Names are the image's MATLAB number (1-based, as splits.mat and
    ``--indices`` count), "%05d": image 1 is "00001". h5py stores the MATLAB
    arrays transposed: images (N, 3, W, H) uint8, depths (N, W, H) float32 metres. The default
    evaluation crop is Eigen's "nyu" crop (the labelled frames' border has no measured depth).
    """

    format_name = "nyu-mat"
    default_crop = "nyu"

    def __init__(self, root: PathLike, indices: Optional[Sequence[int]] = None,
                 index_file: Optional[PathLike] = None):
        super().__init__(root)
        if indices is not None and index_file is not None:
            raise UsageError("give either indices (0-based) or an index file (1-based), not both")
        one_based = read_index_file(index_file) if index_file is not None else None
        from .deps import require

        h5py = require("h5py", "reading NYU Depth v2 .mat files")
        path = self.root
        if path.is_dir():
            mats = sorted(path.glob("*.mat"))
            if len(mats) != 1:
                raise DataError("%s holds %d .mat files: give the path of nyu_depth_v2_labeled.mat" % (path, len(mats)))
            path = mats[0]
        if not path.is_file():
            raise DataError("NYU .mat file %s does not exist" % path)
        self.path = path
        try:
            with h5py.File(str(path), "r") as f:
                if "images" not in f or "depths" not in f:
                    raise DataError("%s has no 'images' and 'depths' arrays: is it nyu_depth_v2_labeled.mat?" % path)
                n, ni = f["depths"].shape[0], f["images"].shape[0]
                if n != ni or f["images"].ndim != 4 or f["images"].shape[1] != 3 or f["depths"].ndim != 3:
                    raise DataError("%s has images %s and depths %s: expected (N, 3, W, H) and (N, W, H)"
                                    % (path, f["images"].shape, f["depths"].shape))
        except OSError as exc:
            raise DataError("%s is not a readable MATLAB v7.3/HDF5 file (%s)" % (path, exc)) from None
        if one_based is not None:
            bad = [i for i in one_based if i > n]
            if bad:
                raise DataError("%s lists index %d, outside %s's %d images (1-based: 1..%d)"
                                % (index_file, bad[0], path, n, n))
            idx = [i - 1 for i in one_based]
        else:
            idx = list(range(n)) if indices is None else [int(i) for i in indices]
        bad = [i for i in idx if not 0 <= i < n]
        if bad:
            raise DataError("index %d is outside %s's %d images" % (bad[0], path, n))
        self.pairs = idx
        self.names = ["%05d" % (i + 1) for i in idx]
        if not self.pairs:
            raise _no_pairs(path, "at least one image")
        self._h5 = None

    def load_pair(self, pair):
        import h5py

        if self._h5 is None:  # opened on first read, so the dataset pickles into loader workers
            self._h5 = h5py.File(str(self.path), "r")
        i = int(pair)
        rgb = np.ascontiguousarray(self._h5["images"][i].transpose(2, 1, 0))
        depth = np.ascontiguousarray(self._h5["depths"][i].T).astype(np.float32)
        if rgb.dtype != np.uint8:
            raise DataError("%s images have dtype %s: expected uint8" % (self.path, rgb.dtype))
        return rgb, depth, "%s[images][%d]" % (self.path, i), "%s[depths][%d]" % (self.path, i)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_h5"] = None
        return state


class NYUCSVDataset(DepthDataset):
    """DenseDepth-style CSV lists ("rgb_path,depth_path" per line), e.g. data/nyu2_train.csv.

    Paths are relative to the CSV's folder or to its parent (DenseDepth's zip writes
    "data/nyu2_train/..." beside data/nyu2_train.csv). 8-bit depth PNGs are value / 255 * 10 m
    (DenseDepth's training set), 16-bit ones millimetres (its test set). The default evaluation
    crop is Eigen's "nyu" crop, as for nyu-mat.
    """

    format_name = "nyu-csv"
    default_crop = "nyu"

    def __init__(self, root: PathLike):
        super().__init__(root)
        path = self.root
        if path.is_dir():
            csvs = sorted(path.glob("*.csv")) or sorted(path.glob("data/*.csv"))
            if len(csvs) != 1:
                raise DataError("%s holds %d CSV files: give the path of one list, e.g. data/nyu2_test.csv"
                                % (path, len(csvs)))
            path = csvs[0]
        if not path.is_file():
            raise DataError("CSV list %s does not exist: give the path of a DenseDepth list (e.g. data/nyu2_test.csv)"
                            % path)
        self.csv_path = path
        self._lineno = {}  # type: Dict[Tuple[Path, Path], int]  # pair -> its line, for load errors
        bases = (path.parent, path.parent.parent)
        for lineno, row in enumerate(csv.reader(read_text_lines(path, "CSV list")), 1):
            if not row or not "".join(row).strip():
                continue
            if len(row) < 2:
                raise DataError("%s line %d is not 'rgb,depth': %r" % (path, lineno, ",".join(row)[:80]))
            rgb_rel, depth_rel = row[0].strip(), row[1].strip()
            base = next((b for b in bases if (b / rgb_rel).is_file()), bases[0])
            self.pairs.append((base / rgb_rel, base / depth_rel))
            self._lineno[self.pairs[-1]] = lineno
            self.names.append(Path(rgb_rel).with_suffix("").as_posix())
        if not self.pairs:
            raise _no_pairs(path, "lines of 'rgb_path,depth_path'")

    def load_pair(self, pair):
        try:
            return self._load_pair(pair)
        except DataError as exc:  # name the list line too: the fix is in the list or beside it
            line = self._lineno.get(pair)
            if line is None:
                raise
            raise DataError("%s (%s line %d): fix that line or restore the file" % (exc, self.csv_path.name, line)) \
                from None

    def _load_pair(self, pair):
        rgb_path, depth_path = pair
        raw = read_depth_raw(depth_path)
        if raw.dtype == np.uint8:
            depth = raw.astype(np.float32) * np.float32(10.0 / 255.0)
        elif raw.dtype == np.uint16:
            depth = raw.astype(np.float32) / np.float32(1000.0)
        else:
            raise DataError("depth map %s has dtype %s: DenseDepth lists hold 8-bit (0..10 m) or 16-bit (mm) PNGs"
                            % (depth_path, raw.dtype))
        return read_rgb(rgb_path), depth, str(rgb_path), str(depth_path)


class KITTIDataset(DepthDataset):
    """KITTI Eigen split from a file list; ground truth = projected LiDAR, uint16 PNG / 256.

    Two list styles are read:
      "<rgb path> <depth path|None> [focal]"  (BTS / AdaBins eigen_*_files_with_gt.txt): paths are
          relative to ``root`` (RGB) and ``depth_root`` (ground truth, default ``root``);
      "<date>/<drive> <frame> l|r"  (monodepth2's splits): RGB at <root>/<date>/<drive>/image_0{2,3}/
          data/<frame 10 digits>.png, ground truth at <depth_root>/[train|val/]<drive>/proj_depth/
          groundtruth/image_0{2,3}/<frame>.png.
    ``path`` is the list file, or a folder holding exactly one .txt list. Ground-truth paths are
    resolved and checked when the list is read: a frame whose depth is None or whose file does
    not exist is left out and named in ``without_ground_truth`` (KITTI's annotated depth covers
    652 of the 697 Eigen test frames); a list in which no frame has ground truth is a DataError.
    """

    format_name = "kitti"
    dataset = "kitti"
    default_crop = "garg"

    def __init__(self, root: PathLike, list_file: Optional[PathLike] = None,
                 depth_root: Optional[PathLike] = None):
        path = Path(root)
        if list_file is None:
            if path.is_file():
                list_file, path = path, path.parent
            else:
                _require_dir(path, "data folder")
                lists = sorted(path.glob("*.txt"))
                if len(lists) != 1:
                    raise DataError("%s holds %d .txt file lists: pass the Eigen split list with --list"
                                    % (path, len(lists)))
                list_file = lists[0]
        super().__init__(path)
        _require_dir(self.root, "data folder")
        list_file = Path(list_file)
        if not list_file.is_file():
            raise DataError("file list %s %s" % (list_file, "is a folder: give the list file in it"
                                                 if list_file.is_dir() else "does not exist: give --list the path "
                                                 "of an Eigen split list (e.g. eigen_test_files_with_gt.txt)"))
        self.list_file = list_file
        self.depth_root = Path(depth_root) if depth_root is not None else self.root
        self._depth_root_given = depth_root is not None
        if depth_root is not None:
            _require_dir(self.depth_root, "ground-truth folder (--depth-root)")
        looked = []  # type: List[Path]  # the first frame's ground-truth candidates, for the error
        looked_layout = ""  # and its line's layout
        no_rgb = []  # type: List[Path]
        for lineno, line in enumerate(read_text_lines(list_file, "file list"), 1):
            parts = line.split()
            if not parts:
                continue
            rgb, candidates, layout = self._parse_line(parts, list_file, lineno)
            depth = next((c for c in candidates if c.is_file()), None)
            name = (rgb.relative_to(self.root).with_suffix("").as_posix()
                    if self.root in rgb.parents else rgb.stem)
            if depth is None:
                self.without_ground_truth.append(name)
                if not looked:
                    looked, looked_layout = candidates, layout
                continue
            if not rgb.is_file():
                no_rgb.append(rgb)
            self.pairs.append((rgb, depth))
            self.names.append(name)
        if no_rgb:  # annotated frames without their image: a broken download, refused before any work
            raise DataError("%d frame(s) of %s have ground truth but no image, e.g. %s: pass the KITTI raw data "
                            "folder as --data" % (len(no_rgb), list_file, no_rgb[0]))
        if not self.pairs:
            if not self.without_ground_truth:
                raise _no_pairs(list_file, "lines of 'rgb depth [focal]' or 'drive frame l|r'")
            raise DataError(self._no_ground_truth(list_file, looked, looked_layout))

    def _no_ground_truth(self, list_file: Path, looked: List[Path], layout: str) -> str:
        """Why no frame has ground truth, and what to pass, in the terms of the list's layout."""
        n = len(self.without_ground_truth)
        if not looked:  # every line's depth is None
            return "none of the %d frames in %s has ground truth: every line's depth is None" % (n, list_file)
        head = "none of the %d frames in %s has a ground-truth file" % (n, list_file)
        if layout == "drive":  # <depth_root>/[train|val/]<drive>/...: the example is the train/ candidate
            what = "the folder of KITTI's annotated depth (with train/ and val/)"
            return ("%s: looked for %s/[train/|val/]<drive>/proj_depth/groundtruth/image_0{2,3}/<frame>.png (e.g. %s); "
                    "%s" % (head, self.depth_root.as_posix(), looked[min(1, len(looked) - 1)],
                            "check that --depth-root %s is %s" % (self.depth_root, what) if self._depth_root_given
                            else "pass --depth-root, %s" % what))
        # "<rgb> <depth> [focal]": each depth path is taken as it is, relative to the depth root
        what = "the folder the list's depth paths start from"
        if self._depth_root_given:
            base, advice = "--depth-root %s" % self.depth_root, "check that --depth-root is %s" % what
        else:
            base, advice = "the data folder %s (no --depth-root)" % self.depth_root, "pass --depth-root, %s" % what
        return "%s: its depth paths are taken relative to %s (e.g. %s); %s" % (head, base, looked[0], advice)

    def _parse_line(self, parts: List[str], list_file: Path, lineno: int) -> Tuple[Path, List[Path], str]:
        """One list line -> (rgb path, ground-truth candidates (empty for None), layout "drive"|"paths")."""
        if len(parts) >= 2 and parts[-1] in ("l", "r") and parts[1].isdigit() and len(parts) == 3:
            folder, frame, side = parts
            cam = "image_02" if side == "l" else "image_03"
            name = "%010d.png" % int(frame)
            drive = Path(folder).name
            candidates = [self.depth_root / sub / drive / "proj_depth" / "groundtruth" / cam / name
                          for sub in ("", "train", "val")]
            return self.root / folder / cam / "data" / name, candidates, "drive"
        if len(parts) >= 2:
            return self.root / parts[0], ([] if parts[1] == "None" else [self.depth_root / parts[1]]), "paths"
        raise DataError("%s line %d is not 'rgb depth [focal]' or 'drive frame l|r': %r"
                        % (list_file, lineno, " ".join(parts)[:80]))

    def load_pair(self, pair):
        rgb_path, depth_path = pair
        raw = read_depth_raw(depth_path)
        return read_rgb(rgb_path), depth_from_scaled(raw, 256.0, depth_path), str(rgb_path), str(depth_path)


# --- the format table -----------------------------------------------------------------------

@dataclass(frozen=True)
class FormatInfo:
    """One dataset format: its reader, one line of help, and the options the reader takes."""

    name: str
    reader: Callable[..., DepthDataset]
    help: str
    options: Tuple[str, ...] = ()


FORMATS = {f.name: f for f in (
    FormatInfo("folder", FolderDataset,
               "rgb/ + depth/ by file name; metres = value / --depth-scale (1000; float, 8-bit: none)",
               ("depth_scale",)),
    FormatInfo("icl", ICLDataset, "ICL-NUIM: rgb/*.jpg + depth/*.png, uint16 mm", ("depth_scale",)),
    FormatInfo("redwood", RedwoodDataset, "Redwood: rgb/ + depth/*.png, uint16 mm", ("depth_scale",)),
    FormatInfo("tum", TUMDataset, "TUM RGB-D: rgb.png + depth.png or rgb.txt/depth.txt, 5000 per m",
               ("depth_scale",)),
    FormatInfo("sun", SUNDataset, "SUN RGB-D: rgb.jpg + depth.png (bit-rotated mm)"),
    FormatInfo("nyu-raw", NYURawDataset, "NYU Depth v2 raw: .ppm colour + .pgm Kinect disparity"),
    FormatInfo("nyu-mat", NYUMatDataset, "NYU Depth v2 labelled .mat (h5py); --indices: 1-based list",
               ("indices", "index_file")),
    FormatInfo("nyu-csv", NYUCSVDataset, "DenseDepth-style CSV of rgb,depth PNG pairs"),
    FormatInfo("kitti", KITTIDataset, "KITTI Eigen split file list, uint16 PNG / 256",
               ("list_file", "depth_root")),
)}  # type: Dict[str, FormatInfo]
FORMAT_NAMES = tuple(FORMATS)
# The command-line flag of each reader option (eval, train), for messages.
OPTION_FLAGS = {"depth_scale": "--depth-scale", "index_file": "--indices", "list_file": "--list",
                "depth_root": "--depth-root"}


def get_format(name: str) -> FormatInfo:
    """The format called ``name``; UsageError listing the known ones otherwise."""
    key = str(name).strip().lower().replace("_", "-")
    if key not in FORMATS:
        raise UsageError("unknown dataset format %r: choose one of %s" % (name, ", ".join(FORMAT_NAMES)))
    return FORMATS[key]


def open_dataset(path: PathLike, format: str, **options: object) -> DepthDataset:
    """Open the dataset at ``path`` in ``format`` (see :data:`FORMATS`).

    Options a format does not take, or that are None, are ignored only when None; any other
    unsupported option is a UsageError (so a typo never silently changes the depth scale).
    Raises DataError for a missing folder, no pairs or malformed list files.
    """
    info = get_format(format)
    given = {k: v for k, v in options.items() if v is not None}
    extra = sorted(set(given) - set(info.options))
    if extra:
        takes = [OPTION_FLAGS.get(k, k) for k in info.options if k != "indices"]
        raise UsageError("format %s does not take %s (it takes: %s)"
                         % (info.name, ", ".join(OPTION_FLAGS.get(k, k) for k in extra), ", ".join(takes) or "none"))
    p = Path(os.path.expanduser(str(path)))
    if not p.exists():
        raise DataError("data path %s does not exist: check the --data path" % p)
    return info.reader(p, **given)
