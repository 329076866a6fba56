"""Model cards: what a runtime needs to use a METER model correctly. Torch-free.

A card travels with the model: export writes it into the ONNX file's ``metadata_props``
(key ``meter_edge.card``) and a sidecar ``.json``; the runtime reads it back with ``json.loads``.
The preprocessing facts of the official checkpoints come from ../shared/spec/architecture.md
("Pre- and post-processing"): the NYU checkpoints take per-image standardized input and
answer in centimetres, the KITTI ones take x/255 and answer in decimetres.
"""
import json
import re
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from ._version import __version__
from .errors import ModelCardError, UsageError
from .sizes import as_size, check_input_size

CARD_METADATA_KEY = "meter_edge.card"

# Metres per output unit.
UNITS = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001}
NORMALIZATIONS = ("standardize", "unit", "imagenet")
INTERPOLATIONS = ("area", "linear", "nearest", "cubic")
PRECISIONS = ("fp32", "fp16")
# The opsets an export may have (the card records one).
DEFAULT_OPSET = 13  # the highest opset TensorRT 8.2's ONNX parser takes (JetPack 4.6)
# The lowest opset this graph is exported and gated at: opset 11 brings Pad with tensor inputs
# and the Resize/Slice forms TensorRT 8.x parses; 9-10 export too, but no target needs them
# and they are not tested.
MIN_OPSET = 11
# The highest opset tested: at 17 nn.LayerNorm becomes one LayerNormalization node (TRT >= 8.6).
MAX_OPSET = 17


@dataclass(frozen=True)
class DatasetConfig:
    """Per-dataset facts shared by its checkpoints (and by eval/train defaults).

    intrinsics: pinhole (fx, fy, cx, cy) at ``intrinsics_size`` (W, H), the dataset's camera;
    scaled to the image at hand when writing point clouds.
    """

    name: str
    input_size: Tuple[int, int]
    normalization: str
    output_unit: str
    depth_cap_m: float
    min_depth_m: float
    intrinsics: Tuple[float, float, float, float]
    intrinsics_size: Tuple[int, int]
    interpolation: str = "area"


# The smallest depth (metres) that counts: ground truth at or below it is invalid (Kinect and
# LiDAR write 0 for no return), and predictions are clamped to it.
MIN_DEPTH_M = 1e-3

DATASETS = {
    # NYU Depth v2 Kinect colour camera (the intrinsics of the NYU toolbox), 640x480.
    "nyu": DatasetConfig("nyu", (192, 256), "standardize", "cm", 10.0, MIN_DEPTH_M,
                         (518.8579, 519.4696, 325.5824, 253.7362), (640, 480)),
    # KITTI raw 2011_09_26 P_rect_02, 1242x375.
    "kitti": DatasetConfig("kitti", (192, 636), "unit", "dm", 80.0, MIN_DEPTH_M,
                           (721.5377, 721.5377, 609.5593, 172.854), (1242, 375)),
}
DATASET_NAMES = tuple(DATASETS)
DEFAULT_DATASET = "nyu"  # the dataset (card) a command uses when neither it nor the weights say


def official_name(dataset: str, variant: str) -> str:
    """The name of the authors' checkpoint of ``variant`` trained on ``dataset``: "nyu-xxs"."""
    return "%s-%s" % (dataset, variant)


def get_dataset(name: str) -> DatasetConfig:
    key = str(name).strip().lower()
    try:
        return DATASETS[key]
    except KeyError:
        raise UsageError("unknown dataset %r: choose one of %s" % (name, ", ".join(DATASET_NAMES))) from None


@dataclass(frozen=True)
class ModelCard:
    """Everything needed to feed a METER model and read its answer.

    input_size is (H, W); channel_order is the order the network expects ("rgb");
    output_unit is what the raw output means (``UNITS``); depth_cap_m clamps predictions.
    Export-time fields (opset, checkpoint_sha256, macs) are None before export; precision is "fp32"
    until an fp16 export says otherwise. checkpoint None and random_init_seed set: untrained
    weights from :func:`onnx_export.random_init_weights` with that seed.
    """

    variant: str
    dataset: str
    input_size: Tuple[int, int]
    interpolation: str
    normalization: str
    output_unit: str
    depth_cap_m: float
    min_depth_m: float = MIN_DEPTH_M
    channel_order: str = "rgb"
    checkpoint: Optional[str] = None
    checkpoint_sha256: Optional[str] = None
    opset: Optional[int] = None
    precision: str = "fp32"
    normalization_in_graph: bool = False
    meter_edge_version: str = field(default=__version__)
    random_init_seed: Optional[int] = None  # a --random-init export's seed: `check` rebuilds its weights
    # the model's multiply-accumulates per image at input_size (true count, meter_edge.macs),
    # counted at export, so that `bench --model` can show them without torch; None before export
    macs: Optional[int] = None

    def __post_init__(self):
        _validate(self)

    @property
    def metres_per_unit(self) -> float:
        return UNITS[self.output_unit]

    @property
    def export_filename(self) -> str:
        """``meter_<variant>_<dataset>_<H>x<W>_<precision>[_<weights>].onnx``: the name `export`
        gives this model. No weights tag for the official checkpoint (``nyu-xxs``), ``random``
        for untrained weights, else the checkpoint file's stem (``robot.pt`` -> ``robot``), so an
        export of other weights never takes the official export's name."""
        h, w = self.input_size
        return "meter_%s_%s_%dx%d_%s%s.onnx" % (self.variant, self.dataset, h, w, self.precision, self._weights_tag())

    def _weights_tag(self) -> str:
        if self.checkpoint is None:
            return "_random"
        if self.checkpoint == official_name(self.dataset, self.variant):
            return ""
        stem = self.checkpoint.rsplit("/", 1)[-1].split(".", 1)[0]
        return "_" + (re.sub(r"[^A-Za-z0-9]+", "-", stem).strip("-")[:40] or "custom")

    def summary(self, path: Any = None) -> Dict[str, Any]:
        """The keys every command's JSON ``model`` object starts with (infer, bench, eval): the
        model file (None for a PyTorch run) and what this card says it is."""
        return {"path": str(path) if path else None, "variant": self.variant, "dataset": self.dataset,
                "input_size": list(self.input_size), "precision": self.precision, "checkpoint": self.checkpoint}

    @property
    def depth_cap_units(self) -> float:
        return self.depth_cap_m / self.metres_per_unit

    def with_overrides(self, **overrides: Any) -> "ModelCard":
        """A copy with the given fields replaced (None values are ignored)."""
        clean = {k: v for k, v in overrides.items() if v is not None}
        unknown = set(clean) - {f.name for f in fields(self)}
        if unknown:
            raise UsageError("unknown model card field(s): %s" % ", ".join(sorted(unknown)))
        if "input_size" in clean:
            clean["input_size"] = as_size(clean["input_size"])
        return replace(self, **clean)

    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Dict[str, Any], source: str = "model card") -> "ModelCard":
        if not isinstance(data, dict):
            raise ModelCardError("%s is not a JSON object" % source)
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ModelCardError("%s has unknown field(s) %s: was it written by a newer meter-edge?"
                                 % (source, ", ".join(unknown)))
        try:
            data = dict(data)
            data["input_size"] = as_size(data["input_size"])
            return cls(**data)
        except (KeyError, TypeError, ValueError, UsageError) as exc:
            raise ModelCardError("%s is malformed (%s): re-export the model" % (source, exc)) from None

    @classmethod
    def from_json(cls, text: str, source: str = "model card") -> "ModelCard":
        try:
            data = json.loads(text)
        except ValueError:
            raise ModelCardError("%s is not valid JSON: re-export the model" % source) from None
        return cls.from_dict(data, source)


def _validate(card: ModelCard) -> None:
    def bad(name, value, allowed):
        raise ModelCardError("model card field %s=%r is invalid: use one of %s" % (name, value, ", ".join(allowed)))

    if card.output_unit not in UNITS:
        bad("output_unit", card.output_unit, UNITS)
    if card.normalization not in NORMALIZATIONS:
        bad("normalization", card.normalization, NORMALIZATIONS)
    if card.interpolation not in INTERPOLATIONS:
        bad("interpolation", card.interpolation, INTERPOLATIONS)
    if card.precision not in PRECISIONS:
        bad("precision", card.precision, PRECISIONS)
    if card.channel_order not in ("rgb", "bgr"):
        bad("channel_order", card.channel_order, ("rgb", "bgr"))
    if not (card.depth_cap_m > card.min_depth_m >= 0):
        raise ModelCardError("model card needs depth_cap_m > min_depth_m >= 0, got %r and %r"
                             % (card.depth_cap_m, card.min_depth_m))
    if card.variant != "test":
        try:
            check_input_size(card.input_size)
        except UsageError as exc:  # the card's own size: its fix is the export's, not an option of this run
            raise ModelCardError("model card input_size %dx%d is not a METER input size (%s): re-export the model "
                                 "at a valid --input-size" % (card.input_size[0], card.input_size[1],
                                                              str(exc).split(": ", 1)[-1].split("; try")[0])) from None


def official_card(variant: str, dataset: str) -> ModelCard:
    """The card of the authors' checkpoint for ``variant`` trained on ``dataset``."""
    from .variants import get_variant

    v = get_variant(variant)
    d = get_dataset(dataset)
    return ModelCard(variant=v.name, dataset=d.name, input_size=d.input_size, interpolation=d.interpolation,
                     normalization=d.normalization, output_unit=d.output_unit, depth_cap_m=d.depth_cap_m,
                     min_depth_m=d.min_depth_m, checkpoint=official_name(d.name, v.name))


# --- the card of a checkpoint ------------------------------------------------------------------
# `meter-edge train` writes OUTPUT.card.json beside its checkpoint: the card it trained for
# (dataset, input size, normalization, unit, cap) and the checkpoint's sha256. export, check and
# eval read it, so that a model trained for the KITTI card is not exported with NYU's.

def checkpoint_card_path(checkpoint: Any) -> Path:
    """``best.pt`` -> ``best.pt.card.json``."""
    p = Path(str(checkpoint)).expanduser()
    return p.with_name(p.name + ".card.json")


def read_checkpoint_card(checkpoint: Any) -> Optional[ModelCard]:
    """The card `meter-edge train` wrote for ``checkpoint``: the one beside it
    (:func:`checkpoint_card_path`), else, for a renamed or copied checkpoint, a ``*.card.json`` in
    its folder whose sha256 is this file's; None when there is none. Raises ModelCardError when
    the card beside it is malformed or describes another file (its sha256 differs). A symlinked
    checkpoint with no card beside the link is looked up beside the file it points to."""
    ckpt = Path(str(checkpoint)).expanduser()
    card = _card_near(ckpt)
    if card is None and ckpt.is_symlink():
        card = _card_near(ckpt.resolve())
    return card


def _card_near(ckpt: Path) -> Optional[ModelCard]:
    """:func:`read_checkpoint_card` for the path ``ckpt`` itself (no symlink followed)."""
    from .weights import sha256_file

    side = checkpoint_card_path(ckpt)
    if not side.is_file():
        others = sorted(ckpt.parent.glob("*.card.json")) if ckpt.parent.is_dir() else []
        if not others:
            return None
        sha = sha256_file(ckpt)
        for other in others:
            try:
                card = ModelCard.from_json(other.read_text(), source=str(other))
            except (OSError, ModelCardError):
                continue
            if card.checkpoint_sha256 == sha:
                return card
        return None
    try:
        text = side.read_text()
    except OSError as exc:
        raise ModelCardError("cannot read %s (%s): check its permissions" % (side, exc.strerror or exc)) from None
    try:
        card = ModelCard.from_json(text, source=str(side))
    except ModelCardError as exc:
        raise ModelCardError("%s: delete it, or train again to rewrite it" % exc) from None
    if card.checkpoint_sha256 and card.checkpoint_sha256 != sha256_file(ckpt):
        raise ModelCardError("%s describes another checkpoint (its sha256 differs from %s's): delete it, or put "
                             "back the checkpoint it was written for" % (side, ckpt.name))
    return card


def weights_have_card(weights: Any) -> bool:
    """True when ``weights`` say what card they fit: an official checkpoint (by name, or a file by
    its checksum) or one from `meter-edge train` (:func:`read_checkpoint_card`)."""
    from . import weights as official

    text = str(weights)
    if official.is_official_name(text) and not Path(text).exists():
        return True
    path = official.checkpoint_path(text)
    return official.identify(path) is not None or read_checkpoint_card(path) is not None


def _or_leave_out(flag: str) -> str:
    # --dataset may be left out (the weights say it); --variant is required by export.
    return ", or leave --dataset out" if flag == "--dataset" else ""


def card_for_weights(weights: Any, variant: Optional[str] = None, dataset: Optional[str] = None,
                     default_dataset: Optional[str] = DEFAULT_DATASET) -> ModelCard:
    """The card that fits a checkpoint (official name or path), with ``checkpoint`` naming it
    (the official name, or the file's absolute path).

    The official checkpoints (by name, or by hash for a file) have the official card; a checkpoint
    from `meter-edge train` its card (:func:`read_checkpoint_card`); any other file the official
    card of (``variant``, ``dataset`` or ``default_dataset``); with ``default_dataset`` None such
    a file needs ``dataset`` (export: the card decides the units, a guess would be silent). A
    ``variant`` or ``dataset`` that contradicts what the checkpoint is for raises UsageError; a
    file that is neither official nor carded needs ``variant`` (UsageError)."""
    from . import weights as official
    from .variants import VARIANT_NAMES

    text = str(weights)
    if official.is_official_name(text) and not Path(text).exists():
        ck = official.get_official(text)  # type: Any
        path = None
    else:
        path = official.checkpoint_path(text)
        ck = official.identify(path)
    if ck is not None:
        for flag, given, own in (("--dataset", dataset, ck.dataset), ("--variant", variant, ck.variant)):
            if given is not None and str(given).lower() != own:
                raise UsageError("%s is the official %s checkpoint (%s %s): pass %s %s%s"
                                 % (text, ck.name, flag[2:], own, flag, own, _or_leave_out(flag)))
        return official_card(ck.variant, ck.dataset).with_overrides(checkpoint=ck.name)
    trained = read_checkpoint_card(path)
    if trained is not None:
        for flag, given, own in (("--dataset", dataset, trained.dataset), ("--variant", variant, trained.variant)):
            if given is not None and str(given).lower() != own:
                raise UsageError("%s was trained for %s %s (%s): pass %s %s%s"
                                 % (text, flag[2:], own, checkpoint_card_path(path).name, flag, own,
                                    _or_leave_out(flag)))
        return trained.with_overrides(checkpoint=str(path.resolve()))
    side = checkpoint_card_path(path).name
    if variant is None:
        raise UsageError("%s is not an official checkpoint and has no %s beside it: pass --variant (%s)"
                         % (text, side, ", ".join(VARIANT_NAMES)))
    if dataset is None and default_dataset is None:
        raise UsageError("%s is not an official checkpoint and has no %s beside it, so the dataset it was trained "
                         "for is unknown: pass --dataset (%s)" % (text, side, ", ".join(DATASET_NAMES)))
    return official_card(variant, dataset or default_dataset).with_overrides(checkpoint=str(path.resolve()))
