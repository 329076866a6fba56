"""Training METER with the paper's recipe (host side: torch).

Recipe (paper section IV-A): AdamW (betas 0.9/0.999, weight decay 0.01), lr 1e-3 multiplied
by 0.1 every 20 epochs (StepLR, stepped once per epoch), batch 128, 60 epochs, the balanced
loss (:mod:`meter_edge.loss`, weights per training unit) and the augmentation of
:mod:`meter_edge.augment` (each transform p = 0.5).

Data path, per sample:
  - input: the RGB image (augmented in [0, 1] when training) through the model card's
    preprocessing (:func:`meter_edge.runtime.preprocess.preprocess`: INTER_AREA resize to the
    card's input size, per-image standardization for the NYU card, x/255 for KITTI);
  - target: depth in the card's unit (cm for NYU, dm for KITTI) at the model's output
    resolution (1/4 of the input). The ground truth is reduced with a *masked area* resize:
    each output cell is the mean of the valid ground-truth pixels it covers (depth in
    (min_depth_m, depth_cap_m] of the card, the pixels evaluation counts), and
    is invalid when it covers none. Area keeps the average depth of a cell (nearest would pick
    one noisy pixel); masking keeps holes from dragging depths toward 0. Invalid cells are
    excluded from the loss (see :class:`meter_edge.loss.BalancedLoss`'s ``mask``).

Each epoch ends with a validation by :func:`meter_edge.evaluate.evaluate` (the paper's metrics,
same protocol as ``meter-edge eval``). The best epoch by validation RMSE is kept at ``output``
as a plain state dict in the official layout (``METER.state_dict()``), written through a
temporary file and ``os.replace`` and never replaced by a worse epoch, with its card (the one
trained for, and the checkpoint's sha256) in ``<output>.card.json``. ``<output>.resume``
holds model + optimizer + scheduler + epoch + variant and, under "run", what defines the run (the
card's dataset, input size, normalization, unit and cap; batch, lr schedule, optimizer, seed,
validation split or set, augmentation, loss weights; a custom log) for ``resume=True``: a resume
takes every such option it leaves out (None) from there and refuses one given with another value
(see :func:`resolve_config`; the log may move); ``<output>.log.jsonl`` gets one JSON object per
event. A new run writes its log at its name from the start (``tail -f`` follows it); with
``overwrite`` an earlier run's log is first renamed to ``<log>.previous``, put back if the new run
fails before its first checkpoint and deleted at it: such a failure leaves the earlier run's files
as they were (and, without an earlier log, no log). A run killed outright leaves ``.previous`` in
sight, and the next run refuses to start until it is moved.

Distributed: under ``torchrun`` (WORLD_SIZE > 1) training runs as DDP (gloo on CPU, NCCL on
CUDA) with a DistributedSampler; ``batch_size`` is the global batch, split evenly across
processes; rank 0 validates, saves and logs.
"""
import contextlib
import hashlib
import json
import math
import os
import time
from dataclasses import asdict, astuple, dataclass, field, replace
from pathlib import Path
from typing import IO, Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from ._version import __version__
from .atomic import atomic_path, check_output_file, output_error
from .augment import NO_AUGMENT, AugmentConfig, augment, make_rng
from .cards import (DATASETS, ModelCard, card_for_weights, checkpoint_card_path, get_dataset, official_card,
                    weights_have_card)
from .checkpoints import load_checkpoint, load_safely, load_weights_into
from .datasets import DepthDataset, depth_scale_doubt, get_format, open_dataset
from .errors import CheckpointError, DataError, MeterEdgeError, OutputError, UsageError
from .recipe import EPOCHS, RECIPE
from .evaluate import TorchPredictor, evaluate
from .loss import BalancedLoss, LossWeights, default_loss_weights
from .metrics import crop_mask
from .model import create_model
from .runtime.preprocess import cv2, preprocess
from .sizes import as_size, output_size, parse_input_size
from .variants import get_variant
from .weights import sha256_file

RESUME_KIND = "meter-edge-resume"
DEFAULT_VAL_FRACTION = 0.1
# The paper's recipe: what a TrainConfig field left at None means in a new run.
# The fields that define a run, stored in the resume file under "run". A resume cannot change them
# consistently: the optimizer and scheduler state restore lr, step, gamma, betas and weight decay
# whatever is passed; the card (dataset, input size) is what the stored weights were trained for;
# batch, seed, validation split and augmentation make the resumed epochs the ones the uninterrupted
# run would have seen, and the stored best RMSE comparable.
RUN_FIELDS = ("dataset", "input_size", "batch_size", "lr", "lr_step_epochs", "lr_gamma", "weight_decay",
              "betas", "seed", "augment", "val_fraction", "loss_weights")
CARD_RUN_FIELDS = ("normalization", "output_unit", "depth_cap_m")
# How a field is spelled on the command line (library-only fields keep their TrainConfig name).
OPTION_NAMES = {"dataset": "--dataset", "input_size": "--input-size", "batch_size": "--batch-size", "lr": "--lr",
                "lr_step_epochs": "--lr-step", "seed": "--seed", "val_fraction": "--val-fraction"}
LOSS_TERMS = ("loss", "depth", "grad", "norm", "ssim")
StepCallback = Callable[[Dict[str, Any]], None]
NoteCallback = Callable[[str], None]


class RankStoppedError(MeterEdgeError):
    """A rank > 0 whose collective op failed because rank 0 stopped (rank 0 reports the cause)."""

    exit_code = 1


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`train`; ``str()`` says what was kept and how to continue."""


@dataclass
class TrainConfig:
    """Everything one training run needs; a field left at None is the paper's recipe (``RECIPE``)
    in a new run and the stored value of the run being resumed with ``resume`` (see
    :func:`resolve_config`, which fills them in).

    dataset: the card ("nyu": standardized input, cm; "kitti": x/255, dm); default from the format
    (kitti for "kitti", nyu otherwise), which must then be the card of ``weights`` where they have
    one (an official checkpoint, or one `meter-edge train` wrote a card for): weights of another
    card need an explicit dataset; one that differs from the weights' card is allowed (transfer
    learning) and noted. input_size: default the weights'
    card's, else the card's. val_data/val_format: a separate validation set;
    otherwise ``val_fraction`` of the data is held out (None: 0.1; 0: validate on the training
    pairs, unaugmented). batch_size is global (split across DDP processes). resume continues the
    run in ``<output>.resume`` (a field given with a value other than that run's is refused; the
    validation set and the log default to the run's); overwrite starts over, replacing output,
    resume file and log at the new run's first checkpoint.
    """

    data: str
    format: str
    variant: str
    output: str
    dataset: Optional[str] = None
    epochs: int = EPOCHS
    batch_size: Optional[int] = None          # 128
    lr: Optional[float] = None                # 1e-3
    weight_decay: Optional[float] = None      # 0.01
    betas: Optional[Tuple[float, float]] = None  # (0.9, 0.999)
    lr_step_epochs: Optional[int] = None      # 20
    lr_gamma: Optional[float] = None          # 0.1
    weights: Optional[str] = None
    resume: bool = False
    overwrite: bool = False
    device: str = "cpu"
    input_size: Optional[Tuple[int, int]] = None
    val_data: Optional[str] = None
    val_format: Optional[str] = None
    val_fraction: Optional[float] = None
    val_crop: Optional[str] = None
    augment: Optional[bool] = None            # True
    augment_config: AugmentConfig = field(default_factory=AugmentConfig)
    loss_weights: Optional[LossWeights] = None
    workers: int = 0
    seed: Optional[int] = None                # 0
    log: Optional[str] = None
    dataset_options: Dict[str, Any] = field(default_factory=dict)


@dataclass
class TrainResult:
    """What a run produced: the best checkpoint (official layout), the resume file, the log."""

    output: Path
    resume_path: Path
    log_path: Path
    best_epoch: int
    best_metric: float
    epochs_run: int
    history: List[Dict[str, Any]]
    card: Optional[ModelCard] = None  # the card the model was trained for (input size, unit)
    rank: int = 0                     # DDP rank of this process; only rank 0 validates and saves
    notes: List[str] = field(default_factory=list)  # what the run noted at its start (also in the log)


def resume_path_for(output: Union[str, Path]) -> Path:
    p = Path(output)
    return p.with_name(p.name + ".resume")


def default_output(variant: str, dataset: Optional[str], fmt: str, weights: Optional[str] = None) -> Path:
    """``meter_<variant>_<dataset>.pt`` in the working folder: the dataset (card) given, else the
    card of ``weights`` (where they have one), else the data format's (kitti for "kitti", nyu for
    the others), as :func:`train` takes it."""
    own = weights_card(weights, variant) if weights else None
    return Path("meter_%s_%s.pt" % (variant, dataset or (own.dataset if own else get_format(fmt).reader.dataset)))


def resume_output(variant: str, fmt: str) -> Path:
    """The --output of the run a --resume without --output continues: the one default output name
    (:func:`default_output`, of each dataset in ``cards.DATASETS``) that has a resume file; a run
    started with --weights of another card than the format's is under that card's name. Raises
    CheckpointError when none has one, UsageError when several do (both: pass --output)."""
    names = [default_output(variant, d, fmt) for d in DATASETS]
    found = [p for p in names if resume_path_for(p).is_file()]
    if len(found) == 1:
        return found[0]
    if not found:
        raise CheckpointError("no resume file (looked for %s): pass --output of the run to continue"
                              % ", ".join(str(resume_path_for(p)) for p in names))
    raise UsageError("several resume files (%s): pass --output of the run to continue"
                     % ", ".join(str(resume_path_for(p)) for p in found))


def weights_card(weights: Optional[str], variant: Optional[str] = None) -> Optional[ModelCard]:
    """The card ``weights`` carry (:func:`cards.card_for_weights`: an official checkpoint's, or the
    one `meter-edge train` wrote beside a checkpoint), None for none or weights without a card.
    Raises CheckpointError for a path that is not there, UsageError for one of another variant."""
    if not weights or not weights_have_card(weights):
        return None
    return card_for_weights(weights, variant=variant)


def log_path_for(output: Union[str, Path]) -> Path:
    p = Path(output)
    return p.with_name(p.name + ".log.jsonl")


def valid_depth_units(depth_m: np.ndarray, card: ModelCard) -> np.ndarray:
    """Depth in metres -> the card's unit, 0 (invalid) outside (min_depth_m, depth_cap_m]: the
    pixels :func:`meter_edge.evaluate.evaluate` counts are the ones training learns from."""
    ok = (depth_m > card.min_depth_m) & (depth_m <= card.depth_cap_m)  # as metrics.valid_mask
    return np.where(ok, depth_m / np.float32(card.metres_per_unit), 0).astype(np.float32)


def masked_area_resize(depth: np.ndarray, size_hw: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """(H, W) depth with 0 = invalid -> (h, w) mean of the valid pixels per cell, and the valid mask."""
    h, w = int(size_hw[0]), int(size_hw[1])
    valid = (depth > 0).astype(np.float32)
    if depth.shape == (h, w):
        return depth.astype(np.float32), valid > 0
    num = cv2.resize(depth.astype(np.float32) * valid, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid, (w, h), interpolation=cv2.INTER_AREA)
    ok = den > 1e-6
    return np.where(ok, num / np.where(ok, den, 1.0), 0).astype(np.float32), ok


class TrainingSet(Dataset):
    """A DepthDataset (subset ``indices``) -> (input (3, H, W), target (1, h, w), mask (1, h, w)).

    Augmentation draws from a Generator seeded by (seed, epoch, index): a run is reproducible
    whatever the number of loader workers. Call ``set_epoch`` before each epoch.
    """

    def __init__(self, data: DepthDataset, indices: Sequence[int], card: ModelCard,
                 augment_config: Optional[AugmentConfig], seed: int = 0):
        self.data = data
        self.indices = list(indices)
        self.card = card
        self.augment_config = augment_config
        self.seed = seed
        self.epoch = 0
        self.out_hw = output_size(card.input_size)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int):
        sample = self.data[self.indices[i]]
        depth = valid_depth_units(sample.depth_m, self.card)
        if self.augment_config is not None and self.augment_config != NO_AUGMENT:
            rgb, depth, _ = augment(sample.rgb.astype(np.float32) / np.float32(255.0), depth,
                                    make_rng(self.seed, self.epoch, self.indices[i]), self.augment_config)
            x = preprocess(rgb, self.card)[0]
            # After the D shift, the same (min, cap] in the card's unit.
            ok = (depth > np.float32(self.card.min_depth_m / self.card.metres_per_unit)) & \
                (depth <= np.float32(self.card.depth_cap_units))
            depth = np.where(ok, depth, 0).astype(np.float32)
        else:
            x = preprocess(sample.rgb, self.card)[0]  # uint8: exactly the inference recipe
        target, mask = masked_area_resize(depth, self.out_hw)
        return torch.from_numpy(x), torch.from_numpy(target[None]), torch.from_numpy(mask[None])


def _dist_info() -> Tuple[int, int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return world, rank, local


def save_atomic(obj: Any, path: Union[str, Path]) -> None:
    """torch.save to a temporary file in ``path``'s folder, then os.replace: never a partial file.

    Saved through a file object, so the archive's records are named "archive/..." rather than
    after the random temporary name: the same weights give the same bytes, and the same sha256
    on the card, whatever run wrote them. A write that fails (a full disk: torch's RuntimeError
    "[enforce fail at inline_container.cc...] unexpected pos", or an OSError) is an OutputError
    naming ``path``; the temporary file is removed."""
    with atomic_path(path) as tmp:
        _torch_save(obj, tmp, path)


def _torch_save(obj: Any, tmp: Path, path: Union[str, Path]) -> None:
    """torch.save ``obj`` into the temporary file ``tmp`` of ``path`` (see :func:`save_atomic`)."""
    try:
        with open(str(tmp), "wb") as f:
            torch.save(obj, f)
    except OSError as exc:
        raise output_error(path, exc) from None
    except RuntimeError as exc:  # torch's zip writer on a full disk: "... unexpected pos N vs M"
        lines = str(exc).strip().splitlines()
        raise OutputError("cannot write %s (%s): %sfree space or choose another output folder"
                          % (path, lines[0] if lines else type(exc).__name__,
                             "is the disk full? " if "unexpected pos" in str(exc) else "")) from None


def load_resume_state(path: Union[str, Path], variant: str) -> Dict[str, Any]:
    """Read a resume file (weights_only=True) and check it is one, for ``variant``.

    The model weights go through :func:`meter_edge.checkpoints.load_checkpoint` like any
    checkpoint; optimizer and scheduler state are plain tensors and numbers, so weights_only
    loading takes them too. Raises CheckpointError (missing, broken, other variant).
    """
    p = Path(path)
    try:
        model_sd = load_checkpoint(p)  # validates the file and unwraps "model"
    except CheckpointError as exc:    # "download it again" is no advice for a resume file
        if not exc.damaged:
            raise
        raise CheckpointError("resume file %s is empty or truncated: start the run again with --overwrite (its "
                              "best checkpoint, if any, is kept until the new run's first)" % p) from None
    state = load_safely(p)
    if not isinstance(state, dict) or state.get("kind") != RESUME_KIND:
        raise CheckpointError("%s is not a meter-edge resume file: resume needs the <output>.resume file "
                              "written by `meter-edge train`" % p)
    if state.get("variant") != variant:
        raise CheckpointError("resume file %s is for METER-%s, not %s: pass --variant %s or another --output"
                              % (p, state.get("variant"), variant, state.get("variant")))
    state["model"] = model_sd
    return state


def _split(n: int, fraction: float, seed: int) -> Tuple[List[int], List[int]]:
    if fraction <= 0 or n < 2:
        idx = list(range(n))
        return idx, idx
    k = min(n - 1, max(1, int(round(n * fraction))))
    perm = np.random.default_rng(seed).permutation(n).tolist()
    return sorted(perm[k:]), sorted(perm[:k])


class _Subset(DepthDataset):
    def __init__(self, base: DepthDataset, indices: Sequence[int]):
        self.base, self.idx = base, list(indices)
        self.root, self.dataset, self.default_crop = base.root, base.dataset, base.default_crop
        self.pairs = self.idx
        self.names = [base.names[i] for i in self.idx]

    def __getitem__(self, i: int):
        return self.base[self.idx[i]]


def _typed_config(cfg: TrainConfig) -> TrainConfig:
    """``cfg`` with its counts and rates as numbers (a library caller's "10" or 16.0 is the number
    it spells; anything else is a UsageError naming the option), before any check compares them."""
    from .values import real_number, whole_number

    whole = {"epochs": "--epochs", "batch_size": "--batch-size", "lr_step_epochs": "--lr-step", "seed": "--seed",
             "workers": "--workers"}
    real = {"lr": "--lr", "lr_gamma": "the lr gamma", "weight_decay": "the weight decay",
            "val_fraction": "--val-fraction"}
    changes = {}  # type: Dict[str, Any]
    for name, option in list(whole.items()) + list(real.items()):
        value = getattr(cfg, name)
        if value is not None:
            changes[name] = (whole_number if name in whole else real_number)(value, option)
    return replace(cfg, **changes)


def _check_config(cfg: TrainConfig) -> None:
    if cfg.epochs < 1:
        raise UsageError("--epochs must be at least 1, got %d" % cfg.epochs)
    if cfg.batch_size is not None and cfg.batch_size < 1:
        raise UsageError("--batch-size must be at least 1, got %d" % cfg.batch_size)
    if cfg.lr is not None and not cfg.lr > 0:
        raise UsageError("--lr must be positive, got %r" % cfg.lr)
    if cfg.lr_step_epochs is not None and cfg.lr_step_epochs < 1:
        raise UsageError("the lr step must be at least 1 epoch, got %d" % cfg.lr_step_epochs)
    if cfg.val_fraction is not None and not 0 <= cfg.val_fraction < 1:
        raise UsageError("--val-fraction must be in [0, 1), got %r" % cfg.val_fraction)
    if cfg.val_data is None and cfg.val_format is not None:
        raise UsageError("--val-format %s says the format of --val-data, but no --val-data is given: pass "
                         "--val-data PATH or leave out --val-format" % cfg.val_format)
    if cfg.val_data is not None and cfg.val_fraction is not None:
        raise UsageError("--val-fraction holds out part of --data, but --val-data gives a separate validation set: "
                         "give only one")
    if cfg.resume and cfg.overwrite:
        raise UsageError("--resume continues the run in %s; --overwrite starts over and replaces it: give only one"
                         % resume_path_for(cfg.output))
    if cfg.device not in ("cpu", "cuda"):
        raise UsageError("--device must be cpu or cuda, got %r" % cfg.device)
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda, but this torch sees no CUDA GPU (torch %s): use --device cpu"
                         % torch.__version__)
    if cfg.resume and cfg.weights:
        raise UsageError("--weights starts a new run from a checkpoint; --resume continues one: give only one")
    if cfg.workers < 0:
        raise UsageError("--workers must be 0 or more")
    if cfg.seed is not None and not 0 <= cfg.seed < 2 ** 32:
        raise UsageError("--seed must be in 0..%d, got %d" % (2 ** 32 - 1, cfg.seed))
    if cfg.weight_decay is not None and not (math.isfinite(cfg.weight_decay) and cfg.weight_decay >= 0):
        raise UsageError("the weight decay must be 0 or more, got %r" % cfg.weight_decay)
    if cfg.lr_gamma is not None and not (math.isfinite(cfg.lr_gamma) and cfg.lr_gamma > 0):
        raise UsageError("the lr gamma must be positive, got %r" % cfg.lr_gamma)
    if cfg.betas is not None and not (len(cfg.betas) == 2 and all(0 <= float(b) < 1 for b in cfg.betas)):
        raise UsageError("Adam's betas must be two numbers in [0, 1), got %r" % (cfg.betas,))
    if cfg.val_crop is not None:
        crop_mask((1, 1), cfg.val_crop)  # an unknown crop is refused before any data is opened


@dataclass
class _Procs:
    """This process's place in the run: DDP world size, rank, local rank and device."""

    world: int
    rank: int
    local_rank: int
    device: torch.device
    owns_group: bool = False  # this run started the DDP process group (and so ends it)

    @property
    def distributed(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


@dataclass
class _Fit:
    """The model and what trains it."""

    model: torch.nn.Module
    net: torch.nn.Module  # the model as trained: itself, or its DDP wrapper
    loss_weights: LossWeights
    loss_fn: BalancedLoss
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.StepLR


@dataclass
class _Feed:
    """The training batches of this process, and what orders them."""

    train_set: TrainingSet
    sampler: Optional[DistributedSampler]
    gen: torch.Generator
    loader: DataLoader


@dataclass
class _Progress:
    """Where the run stands: its first epoch, the best so far, the epochs logged, the open log."""

    start_epoch: int
    best_metric: float
    best_epoch: int
    history: List[Dict[str, Any]] = field(default_factory=list)
    saved_epoch: int = 0  # the last epoch in the resume file (0: none)
    log: Optional[IO[str]] = None
    # A new run's log until its first checkpoint (None then, and on resume, which appends to the
    # log), and the earlier run's log it replaced (--overwrite), kept as <log>.previous until then.
    log_new: Optional[Path] = None
    log_backup: Optional[Path] = None


@dataclass
class _RunContext:
    """What the epochs of a run share: its resolved config, card, outputs, processes, validation."""

    cfg: TrainConfig
    variant: str
    card: ModelCard
    output: Path
    resume_file: Path
    log_file: Path
    procs: _Procs
    val_data: DepthDataset
    val_crop: str
    notes: List[str] = field(default_factory=list)
    pairs: Optional[Dict[str, Any]] = None  # pairs_record of the training data


def train(cfg: TrainConfig, on_step: Optional[StepCallback] = None,
          on_epoch: Optional[StepCallback] = None, on_note: Optional[NoteCallback] = None) -> TrainResult:
    """Train METER-``cfg.variant`` on ``cfg.data`` and keep the best checkpoint at ``cfg.output``.

    ``on_step`` / ``on_epoch`` (rank 0 only) receive dicts with the running loss terms / the
    epoch record (also written to the JSON-lines log); ``on_note`` (rank 0) each note of the run
    at its start (a --dataset other than the weights' card, a single pair validating on itself, a
    resume whose best checkpoint is missing; also in the log's start record and
    ``TrainResult.notes``). Every argument and the data are checked
    before the first step. Raises UsageError (bad options, batch larger than the data, CUDA
    missing; on resume, an option given with another value than the run being resumed, see
    :func:`resolve_config`), DataError (data folder missing, no pairs, sizes or dtypes wrong, no
    valid depth in the pair read first), CheckpointError (bad --weights, resume file missing or of
    another variant), OutputError (output, resume file or log exists without overwrite/resume, is
    a folder, or its folder is missing or not writable: all checked, like the resume file's
    settings, before the data is opened), TrainingInterrupted (Ctrl-C: its message says how to
    continue), RankStoppedError (under torchrun, on a rank > 0 when rank 0 failed). A new run
    writes its log at its name from the start; one that fails before its first checkpoint leaves
    no file, and an earlier run's files (--overwrite; its log from <log>.previous) as they were.
    """
    cfg = _typed_config(cfg)
    _check_config(cfg)
    variant = get_variant(cfg.variant).name
    fmt = get_format(cfg.format)
    # Every output path before any work: a refused path never costs a training run, and no log is
    # started for a run that cannot save.
    output, resume_file = _check_outputs(cfg)
    # The run being resumed, before the data: an option that contradicts it costs nothing.
    cfg, state, run = _resolve_resume(cfg, variant, resume_file)
    log_file = _check_log(cfg, output, resume_file)  # a resume's default: the run's log
    card, notes = _card_for(cfg, variant, fmt.reader.dataset, state, run)  # before the data: a refusal costs nothing
    data = open_dataset(cfg.data, fmt.name, **cfg.dataset_options)
    pairs = pairs_record(data)
    _check_same_pairs(cfg, pairs, run)
    train_idx, val_data = _split_data(cfg, data, fmt.name, card, notes)
    procs = _start_processes(cfg)
    progress = None  # type: Optional[_Progress]
    try:  # from here on, every exit destroys the process group (finally)
        fit = _build_model(cfg, variant, card, procs.device)
        progress = _restore(fit, state, output, notes)
        with _collective(procs):  # DDP broadcasts rank 0's parameters
            fit.net = _distribute(fit.model, procs)
        feed = _make_loader(cfg, data, train_idx, card, procs)
        ctx = _RunContext(cfg, variant, card, output, resume_file, log_file, procs, val_data,
                          _validation_crop(cfg, val_data), notes, pairs)
        if procs.is_main:
            progress.log, progress.log_new, progress.log_backup = _open_log(log_file, cfg.resume)
            _log(progress.log, _start_record(ctx, len(train_idx), progress.start_epoch, fit.loss_weights))
            for note in notes if on_note is not None else ():
                on_note(note)
        for epoch in range(progress.start_epoch, cfg.epochs + 1):
            t0 = time.perf_counter()
            trained = _train_epoch(ctx, fit, feed, epoch, on_step)
            if procs.is_main:
                record = _finish_epoch(ctx, fit, progress, epoch, trained, t0)
                if on_epoch is not None:
                    on_epoch(record)
            if procs.distributed:
                with _collective(procs):
                    dist.barrier()
        if procs.is_main:
            _log(progress.log, {"event": "end", "best_epoch": progress.best_epoch, "best_rmse_m": progress.best_metric,
                                "output": str(output), "resume": str(resume_file)})
    except KeyboardInterrupt:
        _undo_new_log(progress)
        saved = progress.saved_epoch if progress is not None else (int(state["epoch"]) if state else 0)
        raise _interrupted(cfg, resume_file, saved) from None
    except BaseException:
        # A new run that fails before its first checkpoint leaves nothing behind, not even a log.
        _undo_new_log(progress)
        raise
    finally:
        if progress is not None and progress.log is not None:
            progress.log.close()
        if procs.owns_group and dist.is_initialized():
            dist.destroy_process_group()
    return TrainResult(output, resume_file, log_file, progress.best_epoch, progress.best_metric,
                       len(progress.history), progress.history, card, procs.rank, notes)


def _undo_new_log(progress: Optional[_Progress]) -> None:
    """Close and delete a new run's log that has not reached its first checkpoint, and put back
    the earlier run's log it replaced (--overwrite)."""
    if progress is None or progress.log_new is None:
        return
    if progress.log is not None:
        progress.log.close()
        progress.log = None
    if progress.log_backup is not None:
        os.replace(str(progress.log_backup), str(progress.log_new))
    elif progress.log_new.is_file():
        progress.log_new.unlink()
    progress.log_new = progress.log_backup = None


def _interrupted(cfg: TrainConfig, resume_file: Path, saved_epoch: int) -> TrainingInterrupted:
    """The Ctrl-C message: what was kept, and how to continue."""
    if saved_epoch <= 0:
        return TrainingInterrupted("interrupted before the first epoch was saved: nothing of this run was kept; "
                                   "run the command again")
    # --resume refuses --weights and --overwrite: the advice names what to drop.
    if cfg.resume:
        how = "again"
    elif cfg.weights or cfg.overwrite:
        how = "with --resume%s%s" % (" instead of --weights %s" % cfg.weights if cfg.weights else "",
                                     ", without --overwrite" if cfg.overwrite else "")
    else:
        how = "and --resume"
    return TrainingInterrupted("interrupted after epoch %d of %d (saved in %s): continue with the same command %s, "
                               "from epoch %d" % (saved_epoch, cfg.epochs, resume_file, how, saved_epoch + 1))


@contextlib.contextmanager
def _collective(procs: _Procs) -> Iterator[None]:
    """Around the collective ops (DDP's parameter broadcast and gradient all-reduce, all_reduce,
    barrier): on a rank > 0 their error once rank 0 has stopped (:func:`_lost_peer`: gloo's
    "connection closed by peer") becomes one line, RankStoppedError; rank 0 reports the cause.
    Rank 0, a single process and any other error (out of memory, a bug in the forward) raise as
    they are."""
    try:
        yield
    except RuntimeError as exc:
        if procs.is_main or not procs.distributed or not _lost_peer(exc):
            raise
        raise RankStoppedError("rank %d stopped: rank 0 failed (see its error)" % procs.rank) from None


LOST_PEER = ("connection closed", "connection reset", "broken pipe")  # gloo's and NCCL's words for it


def _lost_peer(exc: RuntimeError) -> bool:
    """Whether ``exc`` says another process of the run is gone: torch.distributed's
    DistBackendError, or a RuntimeError whose message shows a closed or reset connection."""
    backend_error = getattr(dist, "DistBackendError", None)
    if backend_error is not None and isinstance(exc, backend_error):
        return True
    text = str(exc).lower()
    return any(words in text for words in LOST_PEER)


def _resolve_resume(cfg: TrainConfig, variant: str, resume_file: Path
                    ) -> Tuple[TrainConfig, Optional[Dict[str, Any]], Optional[Dict[str, Any]]]:
    """(``cfg`` resolved, the resume file's state, its stored run): the state and run are None in a new run."""
    state = load_resume_state(resume_file, variant) if cfg.resume else None  # type: Optional[Dict[str, Any]]
    run = stored_run(state) if state is not None else None
    cfg = resolve_config(cfg, run)
    if state is not None and int(state["epoch"]) >= cfg.epochs:
        raise UsageError("%s already finished epoch %d of %d: pass a larger --epochs to train on"
                         % (resume_file, int(state["epoch"]), cfg.epochs))
    return cfg, state, run


def _card_for(cfg: TrainConfig, variant: str, data_dataset: str, state: Optional[Dict[str, Any]],
              run: Optional[Dict[str, Any]]) -> Tuple[ModelCard, List[str]]:
    """The card the run trains for, checked against the run being resumed, and its notes.

    ``data_dataset`` is the data format's dataset (its reader's ``dataset``). The dataset (card)
    is --dataset, else the one the --weights' own card (:func:`weights_card`) and the data format
    agree on, else the data format's: weights with a card of another dataset than the format's,
    without --dataset, are refused (UsageError), never a silent switch of card. The input size is
    --input-size, else the weights' card's when the run keeps their dataset, else the dataset's.
    A --dataset other than the weights' card is transfer learning: allowed, with a note saying
    what changes (normalization, output unit, size)."""
    own = weights_card(cfg.weights, variant)
    data_dataset = get_dataset(data_dataset).name
    if cfg.dataset is None and own is not None and own.dataset != data_dataset:
        raise UsageError("--weights %s are for the %s card, and --format %s data is %s's: pass --dataset %s or "
                         "--dataset %s (the card the run trains for)"
                         % (cfg.weights, own.dataset, cfg.format, data_dataset, own.dataset, data_dataset))
    dataset_name = get_dataset(cfg.dataset or data_dataset).name
    card = official_card(variant, dataset_name) if variant != "test" else _test_card(dataset_name)
    keeps_own = own is not None and own.dataset == dataset_name
    size = cfg.input_size if cfg.input_size is not None else (own.input_size if keeps_own else None)
    if size is not None:
        card = card.with_overrides(input_size=parse_input_size(size))
    card = card.with_overrides(checkpoint=str(cfg.output))
    if run is not None:
        _check_card(card, run, state)
    notes = []  # type: List[str]
    if own is not None and own.dataset != card.dataset:
        notes.append("--weights %s were trained for the %s card; --dataset %s trains them for the %s card: input "
                     "normalization %s -> %s, output unit %s -> %s, input size %s -> %s"
                     % (cfg.weights, own.dataset, card.dataset, card.dataset, own.normalization,
                        card.normalization, own.output_unit, card.output_unit,
                        "x".join(str(v) for v in own.input_size), "x".join(str(v) for v in card.input_size)))
    return card, notes


# dataset_options that pick --data's own pairs (KITTI's --list, nyu-mat's --indices), not a --val-data set's
DATA_PATH_OPTIONS = ("list_file", "index_file")


def _split_data(cfg: TrainConfig, data: DepthDataset, fmt_name: str, card: ModelCard,
                notes: List[str]) -> Tuple[List[int], DepthDataset]:
    """(the training pairs' indices into ``data``, the validation set), one pair of each read and
    checked for valid depth; a single pair that validates on itself is noted in ``notes``."""
    if cfg.val_data is not None:
        val_fmt = get_format(cfg.val_format or cfg.format).name
        # --data's own list (KITTI's --list, nyu-mat's --indices) is not the validation set's: a
        # KITTI one finds its own (a folder with one list, or the list file itself).
        # --depth-root, KITTI's annotated-depth folder with train/ and val/, serves both.
        shared = {k: v for k, v in cfg.dataset_options.items() if k not in DATA_PATH_OPTIONS}
        val_data = open_dataset(cfg.val_data, val_fmt, **(shared if val_fmt == fmt_name else {}))
        train_idx = list(range(len(data)))
    else:
        fraction = DEFAULT_VAL_FRACTION if cfg.val_fraction is None else cfg.val_fraction
        train_idx, val_idx = _split(len(data), fraction, cfg.seed)
        val_data = data if val_idx == train_idx else _Subset(data, val_idx)
        if len(data) == 1 and fraction > 0:
            notes.append("%s has a single pair: it validates on that training pair (pass --val-data for a separate "
                         "validation set)" % cfg.data)
    if cfg.batch_size > len(train_idx):
        if cfg.resume:  # a resume keeps its batch size (a run from before the pairs were stored)
            raise UsageError("batch size %d of the run being resumed is larger than the %d training pairs in %s: "
                             "resume on the run's data, or start a new run with another --output"
                             % (cfg.batch_size, len(train_idx), cfg.data))
        raise UsageError("batch size %d is larger than the %d training pairs in %s: pass --batch-size %d or less"
                         % (cfg.batch_size, len(train_idx), cfg.data, len(train_idx)))
    # Read one pair of each set now, so a malformed file, or depth in another scale, fails before any training.
    _check_valid_depth(data, train_idx[0], card)
    _check_valid_depth(val_data, 0, card)
    return train_idx, val_data


def pairs_record(data: DepthDataset) -> Dict[str, Any]:
    """Which pairs a run trains on, independent of where the data lies: their number and a hash
    of their sorted names (the resume file's run "pairs")."""
    names = "\n".join(sorted(data.names)).encode("utf-8")
    return {"count": len(data), "names_sha256": hashlib.sha256(names).hexdigest()}


def _check_same_pairs(cfg: TrainConfig, now: Dict[str, Any], run: Optional[Dict[str, Any]]) -> None:
    """Refuse a resume on other pairs (``now``, the data's :func:`pairs_record`) than the run's: the
    held-out split would be drawn again from other data, and the stored best RMSE would no longer
    be comparable. The data may move (the names are relative); a single pair is named after its
    folder, so only its count is compared."""
    stored = run.get("pairs") if run else None
    if not stored:  # a new run, or a resume file from before the pairs were stored
        return
    where = " (%s)" % run["data"] if run.get("data") else ""
    if now["count"] != stored["count"]:
        raise UsageError("--data %s holds %d pairs, the run being resumed trained on %d%s: resume on that data, or "
                         "start a new run with another --output" % (cfg.data, now["count"], stored["count"], where))
    if now["count"] > 1 and now["names_sha256"] != stored["names_sha256"]:
        raise UsageError("--data %s holds other pairs than the run being resumed (%d pairs, other names)%s: resume "
                         "on that data, or start a new run with another --output" % (cfg.data, now["count"], where))


def _check_valid_depth(data: DepthDataset, index: int, card: ModelCard) -> None:
    """Read pair ``index`` and refuse it (DataError naming its depth file) when its median depth is
    implausibly close (:func:`datasets.depth_scale_doubt`: the wrong --depth-scale), or when no
    pixel of its depth is valid for ``card`` (in (min_depth_m, depth_cap_m], as evaluation counts
    them): a whole epoch would train on nothing."""
    sample = data[index]
    base, j = (data.base, data.idx[index]) if isinstance(data, _Subset) else (data, index)
    doubt = depth_scale_doubt(sample.depth_m, base)
    if doubt is not None:
        raise DataError("depth %s: %s" % (base.load_pair(base.pairs[j])[3], doubt))
    if valid_depth_units(sample.depth_m, card).any():
        return
    depth_file = base.load_pair(base.pairs[j])[3]
    d = sample.depth_m[sample.depth_m > 0]
    if d.size == 0:
        raise DataError("depth %s is 0 everywhere (no depth): check the depth files" % depth_file)
    scale = getattr(base, "depth_scale", None)
    raise DataError("depth %s has no valid pixel for the %s card (%g to %g m; valid: above %g m, up to %g m): %s"
                    % (depth_file, card.dataset, float(d.min()), float(d.max()), card.min_depth_m, card.depth_cap_m,
                       "check --depth-scale, the stored value per metre (now %g)" % scale if scale is not None
                       else "check the depth files"))


def _batches(loader: DataLoader) -> Iterator[Any]:
    """``loader``'s batches. An error a worker process raised (a malformed file, say) reaches
    here re-raised by the DataLoader with the worker's traceback in its message: it goes on
    as the same error with the original one-line message."""
    batches = iter(loader)
    while True:
        try:
            batch = next(batches)
        except StopIteration:
            return
        except MeterEdgeError as exc:
            text = str(exc).rstrip()
            if "Original Traceback" not in text:
                raise
            last = text.splitlines()[-1]
            head, sep, message = last.partition("%s: " % type(exc).__name__)
            raise type(exc)(message if sep else last) from None
        yield batch


def _start_processes(cfg: TrainConfig) -> _Procs:
    """This process's rank and device, with the DDP process group started under torchrun."""
    world, rank, local_rank = _dist_info()
    if world > 1 and cfg.batch_size % world:
        raise UsageError("batch size %d does not split evenly over %d processes: use a multiple of %d"
                         % (cfg.batch_size, world, world))
    distributed = world > 1
    owns_group = distributed and not dist.is_initialized()  # a caller's own group is theirs to end
    if owns_group:
        dist.init_process_group("nccl" if cfg.device == "cuda" else "gloo")
    device = torch.device("cuda", local_rank) if cfg.device == "cuda" else torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return _Procs(world, rank, local_rank, device, owns_group)


def _build_model(cfg: TrainConfig, variant: str, card: ModelCard, device: torch.device) -> _Fit:
    """A new model on ``device`` (from --weights if given), its loss, optimizer and lr schedule."""
    torch.manual_seed(cfg.seed)
    model = create_model(variant)
    if cfg.weights:
        load_weights_into(model, cfg.weights)
    model.to(device).train()
    weights = cfg.loss_weights or default_loss_weights(card.output_unit)
    loss_fn = BalancedLoss(value_range=card.depth_cap_units, weights=weights)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, betas=tuple(cfg.betas),
                                  weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=cfg.lr_step_epochs, gamma=cfg.lr_gamma)
    return _Fit(model, model, weights, loss_fn, optimizer, scheduler)


def _restore(fit: _Fit, state: Optional[Dict[str, Any]], output: Path, notes: List[str]) -> _Progress:
    """Where the run starts: epoch 1 in a new run, else after the resume file's epoch, with its
    state loaded. A resume whose best checkpoint (``output``) is gone starts the best over, so
    that its next epoch is saved (with its card), and says so in ``notes``."""
    if state is None:
        return _Progress(start_epoch=1, best_metric=math.inf, best_epoch=0)
    fit.model.load_state_dict(state["model"], strict=True)
    fit.optimizer.load_state_dict(state["optimizer"])
    fit.scheduler.load_state_dict(state["scheduler"])
    epoch = int(state["epoch"])
    progress = _Progress(start_epoch=epoch + 1, best_metric=float(state.get("best_metric", math.inf)),
                         best_epoch=int(state.get("best_epoch", 0)), saved_epoch=epoch)
    if not output.is_file():
        notes.append("the best checkpoint %s (epoch %d) is missing: epoch %d is saved as the best, with its card"
                     % (output, progress.best_epoch, epoch + 1))
        progress.best_metric, progress.best_epoch = math.inf, 0
    return progress


def _distribute(model: torch.nn.Module, procs: _Procs) -> torch.nn.Module:
    """``model`` as this process trains it: wrapped in DDP under torchrun, else itself."""
    if not procs.distributed:
        return model
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=[procs.local_rank] if procs.device.type == "cuda" else None)


def _make_loader(cfg: TrainConfig, data: DepthDataset, train_idx: List[int], card: ModelCard,
                 procs: _Procs) -> _Feed:
    """The training batches of this process: its share of the global batch, shuffled by the seed."""
    train_set = TrainingSet(data, train_idx, card, cfg.augment_config if cfg.augment else None, cfg.seed)
    sampler = DistributedSampler(train_set, num_replicas=procs.world, rank=procs.rank, shuffle=True, seed=cfg.seed) \
        if procs.distributed else None
    gen = torch.Generator()
    gen.manual_seed(cfg.seed)
    loader = DataLoader(train_set, batch_size=cfg.batch_size // procs.world, shuffle=sampler is None, sampler=sampler,
                        num_workers=cfg.workers, generator=gen, drop_last=False,
                        pin_memory=procs.device.type == "cuda")
    return _Feed(train_set, sampler, gen, loader)


def _validation_crop(cfg: TrainConfig, val_data: DepthDataset) -> str:
    """The crop validation uses (a given one was checked by _check_config)."""
    # The data format's crop, as `meter-edge eval` takes it (Garg for KITTI, Eigen's for NYU's test sets).
    return cfg.val_crop if cfg.val_crop is not None else (val_data.default_crop or "none")


def previous_log_path(log_file: Path) -> Path:
    """Where a new --overwrite run keeps the earlier run's log until its first checkpoint."""
    return log_file.with_name(log_file.name + ".previous")


def _open_log(log_file: Path, resume: bool) -> Tuple[IO[str], Optional[Path], Optional[Path]]:
    """(the log open for writing; ``log_file`` in a new run, else None; the backup of the earlier
    run's log it replaces, else None). On resume the log is appended to. A new run writes
    ``log_file`` from the start; an earlier log there (--overwrite) is first renamed to
    :func:`previous_log_path`, deleted at the first checkpoint (:func:`_finish_epoch`) or put back
    if the run fails before it (:func:`_undo_new_log`)."""
    backup = None  # type: Optional[Path]  (a leftover <log>.previous is refused by _check_log)
    try:
        if resume:
            return open(str(log_file), "a"), None, None
        if log_file.is_file():
            backup = previous_log_path(log_file)
            os.replace(str(log_file), str(backup))
        return open(str(log_file), "w"), log_file, backup
    except OSError as exc:
        if backup is not None and backup.is_file() and not log_file.exists():
            os.replace(str(backup), str(log_file))
        raise OutputError("cannot write the log %s (%s): choose another --log"
                          % (log_file, exc.strerror or exc)) from None


def _start_record(ctx: _RunContext, train_pairs: int, start_epoch: int, loss_weights: LossWeights) -> Dict[str, Any]:
    """The log's "start" record of the run."""
    return {"event": "start", "time": time.time(), "variant": ctx.variant, "card": ctx.card.to_dict(),
            "train_pairs": train_pairs, "val_pairs": len(ctx.val_data), "world_size": ctx.procs.world,
            "start_epoch": start_epoch, "config": _config_dict(ctx.cfg),
            "loss_weights": asdict(loss_weights), "notes": list(ctx.notes), "meter_edge_version": __version__}


def _train_epoch(ctx: _RunContext, fit: _Fit, feed: _Feed, epoch: int,
                 on_step: Optional[StepCallback]) -> Dict[str, Any]:
    """Train one epoch; the training part of its record (lr, mean loss terms over all processes, samples, steps)."""
    cfg, procs = ctx.cfg, ctx.procs
    device = procs.device
    feed.train_set.set_epoch(epoch)
    # Shuffle order from (seed, epoch) alone, so a resumed run sees the batches the
    # uninterrupted run would have seen.
    feed.gen.manual_seed(cfg.seed * 1000003 + epoch)
    if feed.sampler is not None:
        feed.sampler.set_epoch(epoch)
    fit.net.train()
    steps = len(feed.loader)
    sums = torch.zeros(len(LOSS_TERMS) + 1, dtype=torch.float64)
    for step, (x, y, m) in enumerate(_batches(feed.loader), 1):
        x, y, m = x.to(device, non_blocking=True), y.to(device, non_blocking=True), m.to(device)
        with _collective(procs):  # DDP's forward may broadcast buffers
            terms = fit.loss_fn(fit.net(x), y, m)
        lr = fit.optimizer.param_groups[0]["lr"]
        if not torch.isfinite(terms["loss"]):
            # Stop before the optimizer spreads NaNs; the best checkpoint so far stays intact.
            raise UsageError("training diverged at epoch %d, step %d (loss %s at lr %g): lower --lr (now %g)"
                             % (epoch, step, float(terms["loss"].detach()), lr, cfg.lr))
        fit.optimizer.zero_grad(set_to_none=True)
        with _collective(procs):  # DDP all-reduces the gradients
            terms["loss"].backward()
        fit.optimizer.step()
        b = x.shape[0]
        sums[:-1] += torch.tensor([float(terms[k].detach()) * b for k in LOSS_TERMS], dtype=torch.float64)
        sums[-1] += b
        if on_step is not None and procs.is_main:
            on_step({"epoch": epoch, "epochs": cfg.epochs, "step": step, "steps": steps,
                     **{k: float(terms[k].detach()) for k in LOSS_TERMS}})
    if procs.distributed:
        with _collective(procs):
            dist.all_reduce(sums)
    lr = fit.optimizer.param_groups[0]["lr"]
    fit.scheduler.step()
    return {"lr": lr, "train": {k: float(sums[i] / sums[-1]) for i, k in enumerate(LOSS_TERMS)},
            "samples": int(sums[-1]), "steps": steps, "world_size": procs.world}


def _finish_epoch(ctx: _RunContext, fit: _Fit, progress: _Progress, epoch: int, trained: Dict[str, Any],
                  t0: float) -> Dict[str, Any]:
    """Validate the epoch, save the best checkpoint and the resume file, log the epoch; its record."""
    card = ctx.card
    report = evaluate(ctx.val_data, TorchPredictor(card, model=fit.model, device=ctx.procs.device.type),
                      cap_m=card.depth_cap_m, min_m=card.min_depth_m, crop=ctx.val_crop)
    metric = report.mean["rmse_m"]
    improved = metric < progress.best_metric
    if improved:
        progress.best_metric, progress.best_epoch = metric, epoch
    _save_epoch(ctx, fit, progress, epoch, improved)
    progress.saved_epoch = epoch
    if progress.log_new is not None:  # the first checkpoint of a new run: the earlier run's log goes
        if progress.log_backup is not None and progress.log_backup.is_file():
            progress.log_backup.unlink()
        progress.log_new = progress.log_backup = None
    record = {"event": "epoch", "epoch": epoch, **trained,
              "val": {k: report.mean[k] for k in ("rmse_m", "rel", "delta1", "delta2", "delta3",
                                                   "rmse_log", "log10")},
              "val_images": report.evaluated, "best": improved, "best_epoch": progress.best_epoch,
              "best_rmse_m": progress.best_metric, "time_s": time.perf_counter() - t0}
    progress.history.append(record)
    _log(progress.log, record)
    return record


def _save_epoch(ctx: _RunContext, fit: _Fit, progress: _Progress, epoch: int, improved: bool) -> None:
    """Write the resume file after ``epoch`` and, when it ``improved``, the best checkpoint and its
    card: each to a temporary file first, renamed together once all are written, so that a failed
    write (a full disk) changes none of them (an earlier run's files stay as they were)."""
    state = {k: v.detach().cpu() for k, v in fit.model.state_dict().items()}
    with contextlib.ExitStack() as written:  # on leaving: renamed (success) or removed (error), all of them
        if improved:
            # Plain state dict in the official layout, CPU tensors: the authors' code and every
            # meter-edge command load it as is.
            tmp = written.enter_context(atomic_path(ctx.output))
            _torch_save(state, tmp, ctx.output)
            # Its card beside it: export, check and eval read the dataset, input size and units
            # from it (a KITTI-card run is not exported with NYU's card).
            card_tmp = written.enter_context(atomic_path(checkpoint_card_path(ctx.output)))
            card_tmp.write_text(ctx.card.with_overrides(checkpoint=str(ctx.output), checkpoint_sha256=sha256_file(tmp),
                                                        precision="fp32").to_json() + "\n")
        resume_tmp = written.enter_context(atomic_path(ctx.resume_file))
        _torch_save({"kind": RESUME_KIND, "variant": ctx.variant, "dataset": ctx.card.dataset, "epoch": epoch,
                     "model": state, "optimizer": fit.optimizer.state_dict(), "scheduler": fit.scheduler.state_dict(),
                     "best_metric": progress.best_metric, "best_epoch": progress.best_epoch,
                     "input_size": list(ctx.card.input_size), "run": run_record(ctx.cfg, ctx.card, fit.loss_weights, ctx.pairs),
                     "meter_edge_version": __version__}, resume_tmp, ctx.resume_file)


def run_record(cfg: TrainConfig, card: ModelCard, loss_weights: LossWeights,
               pairs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """What defines the run of a resolved ``cfg``, in plain types (the resume file's "run");
    ``pairs``: the training data's :func:`pairs_record` (a resume must train on the same pairs;
    "data", where they were, is only quoted in the message when they are not)."""
    rec = {name: _plain(name, getattr(cfg, name)) for name in RUN_FIELDS}
    rec.update(dataset=card.dataset, input_size=list(card.input_size),
               loss_weights=_plain("loss_weights", loss_weights),
               val_fraction=None if cfg.val_data is not None else float(cfg.val_fraction))  # None: --val-data
    rec.update({name: getattr(card, name) for name in CARD_RUN_FIELDS})
    scale = cfg.dataset_options.get("depth_scale")
    rec.update(format=get_format(cfg.format).name, depth_scale=float(scale) if scale is not None else None)
    # The validation set (its RMSE picks the best epoch, so a resume may not change it) and a --log
    # other than OUTPUT.log.jsonl (a resume continues it); None: a held-out split, the default log.
    rec.update(val_data=_resolved(cfg.val_data),
               val_format=get_format(cfg.val_format or cfg.format).name if cfg.val_data is not None else None,
               log=_resolved(cfg.log))
    if pairs is not None:
        rec.update(pairs=dict(pairs), data=_resolved(cfg.data))
    return rec


def _resolved(path: Optional[str]) -> Optional[str]:
    return str(Path(path).expanduser().resolve()) if path is not None else None


def stored_run(state: Dict[str, Any]) -> Dict[str, Any]:
    """The "run" of a resume file's ``state``. Files written before it was stored give what they
    have: the dataset and input size, and the lr schedule and optimizer settings from the
    optimizer and scheduler state; the rest is missing, so not checked."""
    run = dict(state.get("run") or {})
    if state.get("dataset") is not None:
        run.setdefault("dataset", state["dataset"])
    if state.get("input_size") is not None:
        run.setdefault("input_size", [int(v) for v in state["input_size"]])
    sched = state.get("scheduler") or {}
    if sched.get("base_lrs"):
        run.setdefault("lr", float(sched["base_lrs"][0]))
    if "step_size" in sched:
        run.setdefault("lr_step_epochs", int(sched["step_size"]))
    if "gamma" in sched:
        run.setdefault("lr_gamma", float(sched["gamma"]))
    groups = (state.get("optimizer") or {}).get("param_groups") or [{}]
    if "weight_decay" in groups[0]:
        run.setdefault("weight_decay", float(groups[0]["weight_decay"]))
    if "betas" in groups[0]:
        run.setdefault("betas", [float(b) for b in groups[0]["betas"]])
    return run


def resolve_config(cfg: TrainConfig, run: Optional[Dict[str, Any]] = None) -> TrainConfig:
    """``cfg`` with its None fields filled in: from ``run`` (the :func:`stored_run` of the run being
    resumed) where it holds the field, else the paper's recipe (dataset and input size stay None
    when neither says: the data's and the card's). A field given with a value other than the
    stored one raises UsageError naming the option, both values and what to do. The validation
    set (--val-data, --val-format) and a custom --log default to the run's too; the validation set
    may not change, the log may."""
    run = run or {}
    cfg = _resume_validation_set(cfg, run)
    if cfg.log is None and run.get("log") is not None:
        cfg = replace(cfg, log=run["log"])
    new = {}  # type: Dict[str, Any]
    for name in RUN_FIELDS:
        given = getattr(cfg, name)
        if name == "val_fraction" and name in run:
            _check_validation(cfg, run[name])
            if cfg.val_data is not None:
                continue
        if name in run:
            stored = run[name]
            if given is None:
                new[name] = _from_plain(name, stored)
            elif not _same(_plain(name, given), stored):
                raise UsageError(_differs(name, given, stored))
        elif given is None and name in RECIPE:
            new[name] = RECIPE[name]
    if cfg.val_data is None and new.get("val_fraction", cfg.val_fraction) is None:
        new["val_fraction"] = DEFAULT_VAL_FRACTION
    # How the targets are read: the format and its depth scale. The data may move; these may not.
    if run.get("format") is not None and get_format(cfg.format).name != run["format"]:
        raise UsageError("--format %s differs from the run being resumed (%s): pass --format %s, or start a new "
                         "run with another --output" % (cfg.format, run["format"], run["format"]))
    if "depth_scale" in run:
        given = cfg.dataset_options.get("depth_scale")
        # a run on the format's default scale stored None: the default repeated is the same scale
        default = getattr(get_format(cfg.format).reader, "default_scale", None)
        ran_at = run["depth_scale"] if run["depth_scale"] is not None else default
        if given is None and run["depth_scale"] is not None:
            new["dataset_options"] = dict(cfg.dataset_options, depth_scale=run["depth_scale"])
        elif given is not None and not (ran_at is not None and _same(float(given), ran_at)):
            raise UsageError("--depth-scale %g differs from the run being resumed (%s): drop --depth-scale, or start "
                             "a new run with another --output" % (float(given), run["depth_scale"] or "the format's default"))
    return replace(cfg, **new)


def _resume_validation_set(cfg: TrainConfig, run: Dict[str, Any]) -> TrainConfig:
    """``cfg`` with the separate validation set of the run being resumed (its path and format),
    which it may leave out and not change: the best epoch is the lowest RMSE on it."""
    stored = run.get("val_data")
    if stored is None:  # a held-out split (checked with val_fraction), or a file from before it was stored
        return cfg
    if cfg.val_data is None:
        if cfg.val_fraction is not None:
            raise UsageError("--val-fraction %g differs from the run being resumed (it validated on --val-data %s): "
                             "drop --val-fraction, or start a new run with another --output"
                             % (cfg.val_fraction, stored))
        return replace(cfg, val_data=stored, val_format=cfg.val_format or run.get("val_format"))
    if _resolved(cfg.val_data) != stored:
        raise UsageError("--val-data %s differs from the run being resumed (%s): drop --val-data, or start a new run "
                         "with another --output" % (_resolved(cfg.val_data), stored))
    if cfg.val_format is None:
        return replace(cfg, val_format=run.get("val_format"))
    if run.get("val_format") is not None and get_format(cfg.val_format).name != run["val_format"]:
        raise UsageError("--val-format %s differs from the run being resumed (%s): drop --val-format, or start a new "
                         "run with another --output" % (get_format(cfg.val_format).name, run["val_format"]))
    return cfg


def _check_validation(cfg: TrainConfig, stored: Optional[float]) -> None:
    if stored is None and cfg.val_data is None:
        raise UsageError("the run being resumed validated on a separate --val-data: pass that --val-data again, "
                         "or start a new run with another --output")
    if stored is not None and cfg.val_data is not None:
        raise UsageError("--val-data differs from the run being resumed (it held out %g of --data for validation): "
                         "drop --val-data, or start a new run with another --output" % stored)


def _check_card(card: ModelCard, run: Dict[str, Any], state: Dict[str, Any]) -> None:
    """The card built now against the one the run being resumed was trained for (a card of
    another meter-edge version, same dataset name)."""
    for name in CARD_RUN_FIELDS:
        if name in run and not _same(getattr(card, name), run[name]):
            raise UsageError("the %s card's %s is %s, but the run being resumed was trained with %s (meter-edge %s): "
                             "finish it with that version, or start a new run with another --output"
                             % (card.dataset, name, getattr(card, name), run[name],
                                state.get("meter_edge_version", "unknown")))


def _plain(name: str, value: Any) -> Any:
    """A TrainConfig value as stored in the resume file: plain ints, floats, strings, lists."""
    if value is None:
        return None
    if name == "input_size":
        return list(as_size(value))  # "HxW" or two whole numbers (UsageError otherwise)
    if name == "betas":
        return [float(v) for v in value]
    if name == "loss_weights":
        return [float(v) for v in astuple(value)] if isinstance(value, LossWeights) else [float(v) for v in value]
    return value


def _from_plain(name: str, value: Any) -> Any:
    if value is None:
        return None
    if name in ("input_size", "betas"):
        return tuple(value)
    if name == "loss_weights":
        return LossWeights(*value)
    return value


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, bool) or isinstance(b, bool):
        return type(a) is type(b) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0)
    return a == b


def _differs(name: str, given: Any, stored: Any) -> str:
    if name == "augment":
        option = "--augment" if given else "--no-augment"
        was = "augmentation on" if stored else "trained with --no-augment"
        return ("%s differs from the run being resumed (%s): drop %s, or start a new run with another --output"
                % (option, was, option))
    option = OPTION_NAMES.get(name, name)
    return ("%s %s differs from the run being resumed (%s): drop %s, or start a new run with another --output"
            % (option, _show(name, _plain(name, given)), _show(name, stored), option))


def _show(name: str, value: Any) -> str:
    if name == "input_size":
        return "x".join(str(v) for v in value)
    if name == "loss_weights":
        return "lambda1=%g lambda2=%g lambda3=%g" % tuple(value)
    if isinstance(value, (list, tuple)):
        return ",".join("%g" % v for v in value)
    if isinstance(value, float):
        return "%g" % value
    return str(value)


def _check_outputs(cfg: TrainConfig) -> Tuple[Path, Path]:
    """(output, resume file) of ``cfg``, refused before any work (OutputError, CheckpointError)
    when one cannot be written: a folder, a missing or unwritable folder, an existing run without
    --resume/--overwrite, a --resume without a resume file. The log: :func:`_check_log`."""
    output = Path(cfg.output).expanduser()
    resume_file = resume_path_for(output)
    check_output_file(output, overwrite=True, option="--output", example="model.pt")
    card_file = checkpoint_card_path(output)
    for path, what in ((resume_file, "the resume file"), (card_file, "the model card")):
        if path.is_dir():
            raise OutputError("%s (%s of --output) is a folder: move it away or choose another --output"
                              % (path, what))
    if cfg.resume:
        if not resume_file.is_file():
            raise CheckpointError("--resume, but there is no resume file %s: start without --resume" % resume_file)
    elif not cfg.overwrite:
        existing = next((p for p in (output, resume_file, card_file) if p.exists()), None)
        if existing is not None:
            raise OutputError("%s exists: pass --resume to continue that run, --overwrite to start over, "
                              "or choose another --output" % existing)
    return output, resume_file


def _check_log(cfg: TrainConfig, output: Path, resume_file: Path) -> Path:
    """The log of the resolved ``cfg`` (on resume, a --log left out is the run's), refused before
    any work (UsageError, OutputError) when it is another output of the run, a folder, exists
    without --overwrite/--resume, or its folder is missing or not writable."""
    log_file = Path(cfg.log).expanduser() if cfg.log else log_path_for(output)
    if cfg.log:
        taken = {output.resolve(): "--output checkpoint", resume_file.resolve(): "resume file of --output",
                 checkpoint_card_path(output).resolve(): "model card of --output"}
        if log_file.resolve() in taken:
            raise UsageError("--log %s is where the %s goes: choose another --log"
                             % (log_file, taken[log_file.resolve()]))
    check_output_file(log_file, overwrite=cfg.overwrite or cfg.resume, option="--log", example="train.log.jsonl")
    if not cfg.resume and previous_log_path(log_file).exists():
        raise OutputError("%s exists: the log of an earlier run, set aside by a run that did not finish; move it "
                          "back to %s (or away) first" % (previous_log_path(log_file), log_file.name))
    return log_file


def _test_card(dataset: str) -> ModelCard:
    d = get_dataset(dataset)
    return ModelCard(variant="test", dataset=d.name, input_size=(64, 64), interpolation=d.interpolation,
                     normalization=d.normalization, output_unit=d.output_unit, depth_cap_m=d.depth_cap_m,
                     min_depth_m=d.min_depth_m)


def _config_dict(cfg: TrainConfig) -> Dict[str, Any]:
    d = asdict(cfg)
    return json.loads(json.dumps(d, default=str))


def _log(f, record: Dict[str, Any]) -> None:
    f.write(json.dumps(record, default=str) + "\n")
    f.flush()
