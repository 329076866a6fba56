"""PyTorch METER -> ONNX with the model card embedded (host side: torch, onnx).

The graph: input ``image`` [N, 3, H, W] float32 normalized as the card says, output ``depth``
[N, 1, h, w] in the card's unit. The card goes into ``metadata_props`` under
``meter_edge.card`` (JSON) and into a sidecar ``<file>.json``. The file is written to a
temporary name and renamed only after ``onnx.checker`` (full shape inference) passes.
"""
import json
import os
import tempfile
import warnings
from pathlib import Path
from typing import Optional, Union

from .cards import CARD_METADATA_KEY, ModelCard
from .deps import require
from .errors import OutputError

INPUT_NAME = "image"
OUTPUT_NAME = "depth"
DEFAULT_OPSET = 13  # the highest opset TensorRT 8.2's ONNX parser takes (JetPack 4.6)


def sidecar_path(onnx_path: Union[str, Path]) -> Path:
    p = Path(onnx_path)
    return p.with_suffix(p.suffix + ".json") if p.suffix != ".onnx" else p.with_suffix(".json")


def write_atomic(path: Union[str, Path], data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=".%s." % p.name, suffix=".part", dir=str(p.parent))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, str(p))
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def check_output_path(path: Union[str, Path], overwrite: bool) -> Path:
    """Refuse an existing file (without overwrite) or a missing/unwritable folder, before any work."""
    p = Path(path)
    if p.exists() and not overwrite:
        raise OutputError("%s exists: pass --overwrite to replace it, or choose another --output" % p)
    if not p.parent.is_dir():
        raise OutputError("folder %s does not exist: create it or choose another --output" % p.parent)
    if not os.access(str(p.parent), os.W_OK):
        raise OutputError("folder %s is not writable: choose another --output" % p.parent)
    return p


def torch_export(model, input_size, path: Union[str, Path], *, opset: int = DEFAULT_OPSET,
                 dynamic_batch: bool = False, batch: int = 1) -> None:
    """Plain ``torch.onnx.export`` (TorchScript exporter) of ``model`` to ``path``."""
    torch = require("torch", "exporting")
    h, w = input_size
    x = torch.zeros(batch, 3, h, w)
    axes = {INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}} if dynamic_batch else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings on shape arithmetic, deprecation notes
        torch.onnx.export(model.eval(), (x,), str(path), opset_version=opset, input_names=[INPUT_NAME],
                          output_names=[OUTPUT_NAME], dynamic_axes=axes, do_constant_folding=True,
                          dynamo=False)


def embed_card(onnx_model, card: ModelCard) -> None:
    """Put the card JSON into ``metadata_props`` (replacing an older one)."""
    props = [p for p in onnx_model.metadata_props if p.key != CARD_METADATA_KEY]
    del onnx_model.metadata_props[:]
    onnx_model.metadata_props.extend(props)
    entry = onnx_model.metadata_props.add()
    entry.key = CARD_METADATA_KEY
    entry.value = card.to_json()
    onnx_model.producer_name = "meter-edge"
    onnx_model.producer_version = card.meter_edge_version
    onnx_model.doc_string = "METER-%s (%s), depth in %s" % (card.variant, card.dataset, card.output_unit)


def read_card_from_onnx_model(onnx_model, source: str = "ONNX file") -> Optional[ModelCard]:
    for p in onnx_model.metadata_props:
        if p.key == CARD_METADATA_KEY:
            return ModelCard.from_json(p.value, "model card in %s" % source)
    return None


def save_onnx(onnx_model, card: ModelCard, path: Union[str, Path]) -> Path:
    """Embed ``card``, check the model with full shape inference, write it and its sidecar atomically."""
    onnx = require("onnx", "exporting")
    embed_card(onnx_model, card)
    onnx.checker.check_model(onnx_model, full_check=True)
    p = Path(path)
    write_atomic(p, onnx_model.SerializeToString())
    write_atomic(sidecar_path(p), (json.dumps(card.to_dict(), indent=2, sort_keys=True) + "\n").encode())
    return p
