"""Loading checkpoints safely into METER (torch side).

Always ``torch.load(..., weights_only=True)``: a pickle that would run code is refused.
Accepts the authors' plain state dicts and, for convenience, dicts that wrap one under
"state_dict" or "model" (meter-edge's training resume files).
"""
import pickle
from pathlib import Path
from typing import Dict, Optional, Union

import torch

from . import weights as official
from .errors import CheckpointError, DamagedCheckpointError
from .variants import VARIANTS


def load_safely(path: Union[str, Path]):
    """``torch.load(path, weights_only=True)`` with every failure mapped to a CheckpointError.

    The one place meter-edge calls ``torch.load``: a pickle that would run code is refused.
    """
    p = Path(path)
    if p.is_dir():
        raise CheckpointError("checkpoint %s is a folder: give the checkpoint file inside it" % p)
    if not p.is_file():
        raise CheckpointError("checkpoint %s does not exist: give a file path or an official name "
                              "such as nyu-xxs (see `meter-edge weights list`)" % p)
    if p.stat().st_size == 0:
        raise DamagedCheckpointError("checkpoint %s is empty (0 bytes): download it again" % p)
    with open(str(p), "rb") as f:
        head = f.read(4)
    # torch.save writes a zip archive (PK..); older torch wrote a bare pickle (protocol 2+: 0x80).
    if not head.startswith(b"PK") and not head.startswith(b"\x80"):
        raise CheckpointError("%s is not a PyTorch checkpoint (neither a zip archive nor a pickle): give the "
                              "checkpoint file, e.g. build_model_best_nyu_xxs" % p)
    try:
        return torch.load(str(p), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else ""
        if "weights_only" in str(exc) or "Unsupported global" in str(exc) or "GLOBAL" in str(exc):
            raise CheckpointError("refusing %s: it is a pickle that would execute code (weights_only load "
                                  "failed); only plain state dicts are accepted" % p) from None
        raise CheckpointError("%s is not a PyTorch checkpoint (%s)" % (p, msg)) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, KeyError, BadZipFile... on bad files
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "weights_only" in str(exc):
            raise CheckpointError("refusing %s: it is a pickle that would execute code; only plain state "
                                  "dicts are accepted" % p) from None
        raise DamagedCheckpointError("%s is truncated or not a PyTorch checkpoint (%s): download it again"
                                     % (p, _first_sentence(first))) from None


def _first_sentence(text: str, limit: int = 160) -> str:
    """The first sentence of an exception's message, without its final full stop."""
    end = text.find(". ")
    text = text if end < 0 else text[:end]
    return text[:limit].rstrip(".")


def load_checkpoint(path: Union[str, Path]) -> Dict[str, torch.Tensor]:
    """Read a state dict from ``path`` with weights_only=True; raise CheckpointError if unsafe/broken."""
    p = Path(path)
    obj = load_safely(p)
    if isinstance(obj, dict) and not _is_state_dict(obj):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), dict) and _is_state_dict(obj[key]):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not _is_state_dict(obj):
        raise CheckpointError("%s holds no state dict of tensors: is it a METER checkpoint?" % p)
    # Some training scripts save from DataParallel/DDP with a "module." prefix.
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return dict(obj)


def _is_state_dict(obj: dict) -> bool:
    return bool(obj) and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())


def _shapes_of_variant(name: str) -> Dict[str, tuple]:
    from .model import METER

    return {k: tuple(v.shape) for k, v in METER(VARIANTS[name]).state_dict().items()}


def detect_variant(state_dict: Dict[str, torch.Tensor]) -> Optional[str]:
    """The variant whose keys and shapes this state dict has exactly, or None."""
    shapes = {k: tuple(v.shape) for k, v in state_dict.items()}
    for name in VARIANTS:
        if shapes == _shapes_of_variant(name):
            return name
    return None


def resolve_weights(weights: Union[str, Path]) -> Path:
    """A path for ``weights``: an existing file, or an official name resolved through the cache."""
    return official.checkpoint_path(weights)


class VariantMismatchError(CheckpointError):
    """Weights of another METER variant (``found``) than the model's (``wanted``). The message
    suits commands that take --variant (export, eval, train); where the variant is fixed (check:
    the ONNX file's), the caller words its own from ``source``, ``found`` and ``wanted``."""

    def __init__(self, source: str, found: str, wanted: str, official_name: bool = False) -> None:
        what = "official checkpoint %s is a METER-%s" if official_name else "%s is a METER-%s checkpoint"
        super().__init__((what + ", not %s: pass --variant %s") % (source, found, wanted, found))
        self.source, self.found, self.wanted = source, found, wanted


def load_weights_into(model: torch.nn.Module, weights: Union[str, Path, dict]) -> Path:
    """Load ``weights`` (path, official name or state dict) into ``model`` with strict=True."""
    path = None
    if isinstance(weights, dict):
        sd = weights
        source = "state dict"
    else:
        if official.is_official_name(str(weights)) and not Path(str(weights)).exists():
            ck = official.get_official(str(weights))
            if ck.variant != model.variant:
                raise VariantMismatchError(ck.name, ck.variant, model.variant, official_name=True)
        path = resolve_weights(weights)
        sd = load_checkpoint(path)
        source = str(path)
    own = model.state_dict()
    mismatch = [k for k in own if k not in sd or tuple(sd[k].shape) != tuple(own[k].shape)]
    extra = [k for k in sd if k not in own]
    if mismatch or extra:
        found = detect_variant(sd)
        if found is not None:
            raise VariantMismatchError(source, found, model.variant)
        raise CheckpointError("%s does not fit METER-%s: %d missing or mis-shaped keys (first: %s), %d unexpected: "
                              "it is no METER checkpoint of any variant; pass one `meter-edge train` wrote, or an "
                              "official one (`meter-edge weights`)"
                              % (source, model.variant, len(mismatch), (mismatch or extra)[0], len(extra)))
    model.load_state_dict(sd, strict=True)
    return path
