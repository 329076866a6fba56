"""PyTorch METER -> ONNX with the model card embedded (host side: torch, onnx).

The graph: input ``image`` [N, 3, H, W] float32 normalized as the card says, output ``depth``
[N, 1, h, w] in the card's unit. The card goes into ``metadata_props`` under
``meter_edge.card`` (JSON) and into a sidecar ``<file>.json``. Both are written to temporary
names and renamed only after ``onnx.checker`` (full shape inference) and the gate pass.
"""
import dataclasses
import errno
import json
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from .atomic import check_output_file, output_error, probe_writable, temp_path_for
from ._version import __version__
from .cards import (CARD_METADATA_KEY, DEFAULT_DATASET, DEFAULT_OPSET, MAX_OPSET, MIN_OPSET, ModelCard,
                    card_for_weights, get_dataset, official_card)
from .deps import require
from .errors import OutputError, ProfileError, UsageError, WeightsNotFoundError
from .weights import sha256_file

INPUT_NAME = "image"
OUTPUT_NAME = "depth"


def sidecar_path(onnx_path: Union[str, Path]) -> Path:
    """The model card beside an export: ``m.onnx`` -> ``m.json`` (any case of .onnx); a file of
    another name (written before exports required .onnx) -> its name + ``.json``."""
    p = Path(onnx_path)
    return p.with_suffix(p.suffix + ".json") if p.suffix.lower() != ".onnx" else p.with_suffix(".json")


def check_output_path(path: Union[str, Path], overwrite: bool) -> Path:
    """Refuse an existing file (without overwrite) or a missing/unwritable folder, before any work."""
    return check_output_file(path, overwrite, option="--output", example="model.onnx", suffixes=(".onnx",))


def check_sidecar_path(side: Path, onnx_path: Path, overwrite: bool) -> None:
    """Refuse, before any work, a sidecar path that cannot take the card: a folder, or an
    existing file without ``overwrite`` (its folder is the ONNX file's, already checked)."""
    try:
        if side.is_dir():
            raise OutputError("%s (the model card written beside %s) is a folder: move it away or choose another "
                              "--output" % (side, onnx_path))
        if (side.exists() or side.is_symlink()) and not overwrite:
            raise OutputError("%s exists: pass --overwrite to replace it, or choose another --output" % side)
    except OSError as exc:
        raise OutputError("cannot write %s (%s): choose another --output" % (side, exc.strerror or exc)) from None


def _check_default_folder(folder: Path) -> Optional[Path]:
    """The default output folder, checked before any work like an explicit --output: None when
    it exists as a folder (the output file is then checked as usual), else ``folder``, to be
    created only when the export writes (a file of that name, or a current folder that cannot
    take a new folder, is an OutputError)."""
    try:
        if folder.is_dir():
            return None
        if folder.exists() or folder.is_symlink():
            raise OutputError("%s is a file, not a folder: exports go to %s/ without --output; move it away or "
                              "pass --output FILE.onnx" % (folder, folder))
    except OSError as exc:
        raise OutputError("cannot use the output folder %s (%s): pass --output FILE.onnx"
                          % (folder, exc.strerror or exc)) from None
    parent = folder.parent
    why = probe_writable(parent)
    if why is not None:
        raise OutputError("cannot create the output folder %s in %s (%s): pass --output FILE.onnx in a writable "
                          "folder, or run in one" % (folder.name, os.path.abspath(str(parent)), why))
    return folder


def install_pair(tmp: Path, path: Path, side: Path, side_data: bytes, overwrite: bool = True) -> None:
    """Move the finished ONNX file ``tmp`` to ``path`` and write ``side_data`` to ``side``, all
    or nothing: the sidecar is written to its own temporary file first; with ``overwrite`` an
    existing ``path`` is kept aside until both renames are done and put back (the new file
    removed) when one fails; without it, a file that appeared at ``path`` since the checks
    (another export) is never replaced (OutputError). Raises the OSError otherwise (the caller
    names it); no temporary file is left behind."""
    side_tmp = temp_path_for(side)
    backup = None  # type: Optional[Path]  # the old file, moved aside
    aside = None  # type: Optional[Path]  # its temporary name, while it may hold a placeholder
    placed = False
    try:
        with open(str(side_tmp), "wb") as f:
            f.write(side_data)
            f.flush()
            os.fsync(f.fileno())
        if overwrite:
            if path.exists():  # the old file stays until the new pair is in place
                aside = temp_path_for(path.with_name(path.name + ".old" + path.suffix))
                try:
                    os.replace(str(path), str(aside))
                    backup = aside
                except FileNotFoundError:
                    pass  # another writer moved it meanwhile: nothing of ours to keep
            os.replace(str(tmp), str(path))
        else:
            _link_new(tmp, path)
        placed = True
        os.replace(str(side_tmp), str(side))
    except BaseException:
        if placed and backup is None and path.exists():
            path.unlink()
        if backup is not None:
            restore, backup, aside = backup, None, None  # kept on disk (not removed below) if it cannot go back
            os.replace(str(restore), str(path))  # the old file back (over the new one, if placed)
        raise
    finally:
        for p in (side_tmp, aside, tmp):
            if p is not None and p.exists():
                p.unlink()


def _link_new(tmp: Path, path: Path) -> None:
    """``tmp`` to ``path`` only if nothing is at ``path`` (a hard link fails with EEXIST; where
    the filesystem has none, a check just before the rename); OutputError if something is."""
    appeared = OutputError("%s appeared while this export ran (another export?): pass --overwrite to replace it, "
                           "or choose another --output" % path)
    try:
        os.link(str(tmp), str(path))
    except FileExistsError:
        raise appeared from None
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV, errno.EMLINK):
            raise
        if path.exists():
            raise appeared from None
        os.replace(str(tmp), str(path))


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


def declare_output_shape(onnx_model, input_size, dynamic_batch: bool) -> None:
    """Declare the output as [N or 1, 1, h, w] with (h, w) from :func:`meter_edge.sizes.output_size`
    (the exporter's own guess for a dynamic-batch graph reuses the batch symbol for the height
    and leaves the width symbolic)."""
    from .sizes import output_size

    dims = ["N" if dynamic_batch else 1, 1] + list(output_size(input_size))
    shape = onnx_model.graph.output[0].type.tensor_type.shape
    del shape.dim[:]
    for d in dims:
        entry = shape.dim.add()
        if isinstance(d, str):
            entry.dim_param = d
        else:
            entry.dim_value = d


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


# ---------------------------------------------------------------------------------------------
# High-level export: arguments -> checked ONNX file with card, behind the equivalence gate.
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_onnx` produced.

    path: the ONNX file (only written when the gate passed or was skipped); sidecar: its card JSON;
    gate: the equivalence report (None when ``gate=False``); timings: seconds per stage;
    ops: node count per op type in the written graph.
    """

    path: Path
    sidecar: Path
    card: ModelCard
    gate: Optional[Any]
    timings: Dict[str, float]
    ops: Dict[str, int] = field(default_factory=dict)
    optimized: bool = True

    def to_dict(self) -> Dict[str, Any]:
        return {"path": str(self.path), "sidecar": str(self.sidecar), "card": self.card.to_dict(),
                "gate": self.gate.to_dict() if self.gate is not None else None,
                "timings_s": dict(self.timings), "ops": dict(self.ops), "optimized": self.optimized}


def default_output_path(card: ModelCard, folder: Union[str, Path] = "export", dynamic_batch: bool = False) -> Path:
    """``export/meter_<variant>_<dataset>_<H>x<W>_<precision>[_<weights>][_dyn].onnx`` (relative to
    the cwd): ``_dyn`` for a dynamic-batch graph, so that it never takes the name `infer`/`bench
    --variant` look for (TensorRT builds static engines; a dynamic file there is refused)."""
    name = card.export_filename
    if dynamic_batch:
        name = name[:-len(".onnx")] + "_dyn.onnx"
    return Path(folder) / name


def resolve_profile(profile: Any):
    """A Profile object for ``profile`` (None, a loaded Profile, a name or a TOML path)."""
    if profile is None or not isinstance(profile, (str, Path)):
        return profile
    try:
        from .targets import load_profile
    except ImportError:
        raise ProfileError("target profiles are not available in this install (meter_edge.targets is "
                           "missing): leave out --profile") from None
    return load_profile(profile)


def check_opset(opset: Optional[int], profile: Any = None) -> int:
    """The opset to export at: ``opset`` if given (checked), else DEFAULT_OPSET capped by nothing.

    Raises UsageError for an opset below MIN_OPSET or above MAX_OPSET, and for an opset above
    the profile's ``max_opset`` (never lowered silently).
    """
    limit = getattr(profile, "max_opset", None) if profile is not None else None
    if limit is not None and limit < MIN_OPSET:  # (load_profile refuses such a file; a Profile made in code)
        raise ProfileError("target %s parses ONNX opsets up to %d, below %d, the lowest a METER export needs: it "
                           "cannot take a METER export; choose another --profile" % (profile.name, limit, MIN_OPSET))
    if opset is None:
        opset = DEFAULT_OPSET
        if limit is not None and limit < opset:
            raise UsageError("target %s parses ONNX opsets up to %d, below the %d this graph is built for: "
                             "pass --opset %d..%d explicitly if you know it parses"
                             % (profile.name, limit, opset, MIN_OPSET, limit))
    from .values import whole_number

    opset = whole_number(opset, "--opset")
    if opset < MIN_OPSET:
        raise UsageError("opset %d is below %d, the lowest this graph needs (Pad/Slice with tensor inputs): "
                         "pass --opset %d or higher" % (opset, MIN_OPSET, MIN_OPSET))
    if opset > MAX_OPSET:
        raise UsageError("opset %d is above %d, the highest meter-edge exports and tests: pass --opset %d..%d"
                         % (opset, MAX_OPSET, MIN_OPSET, MAX_OPSET))
    if limit is not None and opset > limit:
        raise UsageError("target %s parses ONNX opsets up to %d, not %d: pass --opset %d or lower, or another "
                         "--profile" % (profile.name, limit, opset, limit))
    return opset


def _resolve_source_weights(variant: str, dataset: Optional[str], weights: Any, random_init: bool
                            ) -> Tuple[Optional[Path], ModelCard]:
    """(checkpoint path, the card that fits it) for the export's weights arguments; the card's
    ``checkpoint`` names the weights (None for random init). ``dataset`` None: the weights'
    own (official or trained card), else NYU's."""
    from . import weights as official

    if random_init and weights is not None:
        raise UsageError("--random-init and --weights contradict each other: pass one of them")
    if random_init:
        return None, dataclasses.replace(official_card(variant, dataset or DEFAULT_DATASET), checkpoint=None)
    if weights is None:
        if variant == "test":
            raise UsageError("variant test has no official checkpoint: pass random_init=True or weights=<path>")
        ck = official.official_for(variant, dataset or DEFAULT_DATASET)
        if official.cache_status(ck) == "no":
            raise WeightsNotFoundError("official checkpoint %s is not cached: %s; or pass --weights PATH, or "
                                       "--random-init for an untrained model" % (ck.name, official.fetch_hint(ck)))
        weights = ck.name
    # A file that is neither official nor carded needs --dataset: the card decides the units.
    card = card_for_weights(weights, variant=variant, dataset=dataset, default_dataset=None)
    text = str(weights)
    if official.is_official_name(text) and not Path(text).exists():
        path = official.resolve(text)
    else:
        path = official.checkpoint_path(text)
    return path, card


def _temp_path_beside(path: Path) -> Path:
    # Always "....part.onnx" (onnx.load picks a text parser for .json/.txt names), with a plain
    # file's permissions.
    return temp_path_for(path if path.suffix == ".onnx" else path.with_name(path.name + ".onnx"))


def count_ops(onnx_model) -> Dict[str, int]:
    """Node count per op type (main graph)."""
    counts = {}  # type: Dict[str, int]
    for n in onnx_model.graph.node:
        counts[n.op_type] = counts.get(n.op_type, 0) + 1
    return dict(sorted(counts.items()))


def export_onnx(variant: str, *, dataset: Optional[str] = None, weights: Any = None, random_init: bool = False,
                input_size: Any = None, opset: Optional[int] = None, profile: Any = None,
                dynamic_batch: bool = False, fp16: bool = False, fp16_keep_fp32: Optional[Sequence[str]] = None,
                optimize: bool = True, bake_normalization: bool = False,
                output: Optional[Union[str, Path]] = None, overwrite: bool = False,
                gate: bool = True, gate_images: Sequence[Union[str, Path]] = (), gate_seeds: Sequence[int] = (0, 1),
                atol: Optional[float] = None, rtol: Optional[float] = None, seed: int = 0) -> ExportResult:
    """Export METER ``variant`` to a checked ONNX file with its model card, behind the gate.

    weights: None (the official checkpoint for (variant, dataset), which must be cached), a path
    or an official name; ``random_init=True`` for untrained weights (seeded by ``seed``).
    input_size: (H, W) or "HxW" (default: the dataset's). opset: default DEFAULT_OPSET; a
    ``profile`` (name, TOML path or Profile) caps the opset and says whether fp16 may be used.
    optimize: export the faster, equivalent graph (export_modules + graph_opt) instead of a
    plain trace. gate: compare PyTorch with ONNX Runtime (CPU) on seeded random inputs
    (``gate_seeds``) and ``gate_images`` with (atol, rtol) (defaults per precision, see
    :mod:`meter_edge.gate`).

    Promises: the file at the output path (default :func:`default_output_path`) exists only if
    the graph passed ``onnx.checker`` (full shape inference) and the gate; it and its sidecar
    ``.json`` are written all or nothing (both through temporary files and renames; with
    ``overwrite`` the old pair is kept when a write fails). The default folder is checked
    before any work like an explicit one, and created only when the export is written.
    Raises UsageError / InputSizeError / ProfileError / CheckpointError / WeightsNotFoundError /
    OutputError / InputError (a gate image that does not decode) before any work for bad arguments, and ``gate.GateFailedError`` (carrying the
    report) when the gate fails, in which case nothing is written (no file at the output path,
    or with ``overwrite`` the existing one kept).
    """
    from . import gate as gate_mod
    from .sizes import parse_input_size
    from .variants import get_variant

    t_start = time.perf_counter()
    v = get_variant(variant).name
    ds = get_dataset(dataset).name if dataset is not None else None
    prof = resolve_profile(profile)
    opset = check_opset(opset, prof)
    precision = "fp16" if fp16 else "fp32"
    if prof is not None and precision not in tuple(getattr(prof, "precisions", ("fp32",))):
        raise UsageError("target %s cannot run %s (it runs %s): leave out --fp16 or choose another --profile"
                         % (prof.name, precision, ", ".join(prof.precisions)))
    if fp16_keep_fp32 is not None and not fp16:
        raise UsageError("--fp16-keep-fp32 only applies with --fp16: add --fp16 or leave it out")
    keep = _check_keep_fp32(FP16_KEEP_CHOICES if fp16_keep_fp32 is None else fp16_keep_fp32)
    if input_size is not None:
        parse_input_size(input_size)  # InputSizeError before any other work
    tol = gate_mod.resolve_tolerance(precision, atol, rtol)
    images = gate_mod.image_paths(gate_images)
    gate_mod.check_image_paths(images, "gate image")
    for img in images:
        from .runtime.io import read_image

        read_image(img)  # InputError for a file that does not decode, before the export's work
    ckpt_path, base = _resolve_source_weights(v, ds, weights, random_init)
    size = parse_input_size(input_size) if input_size is not None else base.input_size
    card = dataclasses.replace(base, input_size=tuple(size), opset=opset, precision=precision,
                               random_init_seed=int(seed) if ckpt_path is None else None,
                               checkpoint_sha256=sha256_file(ckpt_path) if ckpt_path is not None else None,
                               normalization_in_graph=bool(bake_normalization), meter_edge_version=__version__)
    make_folder = None  # type: Optional[Path]
    if output is None:
        out = default_output_path(card, dynamic_batch=dynamic_batch)
        make_folder = _check_default_folder(out.parent)
    else:
        out = Path(output).expanduser()
    if make_folder is None:  # (a folder still to be made holds nothing to refuse)
        out = check_output_path(out, overwrite)
    side = sidecar_path(out)
    check_sidecar_path(side, out, overwrite)

    require("torch", "exporting")
    onnx = require("onnx", "exporting")
    from .model import create_model

    timings = {}  # type: Dict[str, float]
    model = create_model(v, weights=ckpt_path)
    if ckpt_path is None:
        random_init_weights(model, seed)
    from .macs import count_macs

    card = dataclasses.replace(card, macs=count_macs(model, size).macs)
    reference = reference_module(model, card)
    done = False
    if make_folder is not None:
        try:
            make_folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise output_error(make_folder, exc) from None
    tmp = None  # type: Optional[Path]
    try:
        tmp = _temp_path_beside(out)
        t0 = time.perf_counter()
        if optimize:
            from .export_modules import to_export_form

            # fp16: Softmax (kept fp32) and the LayerNorm biases stay (both folds need float32)
            traced = to_export_form(reference, exp_softmax=not fp16, fold_ln_bias=not fp16)
        else:
            traced = reference
        torch_export(traced, size, tmp, opset=opset, dynamic_batch=dynamic_batch)
        timings["export_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        onnx_model = onnx.load(str(tmp))
        from .graph_opt import fold_export_constants

        fold_export_constants(onnx_model)  # every export: no ConstantOfShape pad chain (TensorRT 8.x)
        if optimize:
            from .graph_opt import optimize_graph

            onnx_model = optimize_graph(onnx_model)
        if fp16:
            from .graph_opt import convert_to_fp16

            onnx_model = convert_to_fp16(onnx_model, keep_fp32=keep)
        declare_output_shape(onnx_model, size, dynamic_batch)
        embed_card(onnx_model, card)
        onnx.checker.check_model(onnx_model, full_check=True)
        onnx.save(onnx_model, str(tmp))
        timings["optimize_s"] = time.perf_counter() - t0
        report = None
        if gate:
            t0 = time.perf_counter()
            notes = []  # type: List[str]
            cases = gate_mod.make_gate_inputs(card, seeds=gate_seeds, images=images,
                                              batch=2 if dynamic_batch else 1, notes=notes)
            report = gate_mod.run_gate(tmp, torch_reference_fn(reference), cases, tol, card=card)
            report.notes = notes
            timings["gate_s"] = time.perf_counter() - t0
            if not report.passed:
                raise gate_mod.GateFailedError(report, out, kept_existing=out.exists())
        install_pair(tmp, out, side, (json.dumps(card.to_dict(), indent=2, sort_keys=True) + "\n").encode(),
                     overwrite=overwrite)
        done = True
    except OSError as exc:  # a full disk, a folder with the name...: one line naming the output (tmp removed below)
        raise output_error(out, exc) from None
    finally:
        if tmp is not None and tmp.exists():
            tmp.unlink()
        if make_folder is not None and not done:  # made for this export: not left behind empty
            try:
                make_folder.rmdir()
            except OSError:
                pass
    timings["total_s"] = time.perf_counter() - t_start
    return ExportResult(out, side, card, report, timings, count_ops(onnx_model), optimize)


FP16_KEEP_CHOICES = ("layernorm", "softmax")


def _check_keep_fp32(keep: Sequence[str]) -> Tuple[str, ...]:
    if isinstance(keep, str):
        keep = [k for k in keep.split(",") if k.strip()]
    names = tuple(str(k).strip().lower() for k in keep)
    choices = ", ".join(FP16_KEEP_CHOICES)
    if not names:
        raise UsageError("--fp16-keep-fp32 is empty: pass none for no fp32 ops, or a comma list of %s" % choices)
    if names == ("none",):
        return ()
    if "none" in names:
        raise UsageError("--fp16-keep-fp32 %s: none cannot be combined with other values; pass none alone, or a "
                         "comma list of %s" % (",".join(names), choices))
    bad = [k for k in names if k not in FP16_KEEP_CHOICES]
    if bad:
        raise UsageError("unknown --fp16-keep-fp32 value %r: use a comma list of %s, or none"
                         % (bad[0], ", ".join(FP16_KEEP_CHOICES)))
    return names


def reference_module(model, card: ModelCard):
    """The PyTorch function the ONNX graph must equal: ``model``, behind the card's normalization
    when ``card.normalization_in_graph`` (then the graph takes RGB in [0, 1])."""
    if not card.normalization_in_graph:
        return model.eval()
    from .export_modules import NormalizedModel

    return NormalizedModel(model, card.normalization).eval()


def torch_reference_fn(module):
    """A numpy -> numpy callable running ``module`` in float32 under ``torch.no_grad``."""
    torch = require("torch", "the PyTorch side of the gate")

    def run(x):
        with torch.no_grad():
            return module(torch.from_numpy(x)).numpy()

    return run


def random_init_weights(model, seed: int = 0):
    """Seeded He-normal weights (fan-in, ReLU gain), zero biases, for ``random_init`` exports.

    PyTorch's default init shrinks the signal about 6x per layer, so an untrained METER answers
    ~1e-9 and any gate passes on atol alone; with variance-preserving weights the output is of
    the trained model's scale (tens to hundreds), the gate is as strict as for a checkpoint and
    fp16 sees realistic magnitudes. Returns ``model``.
    """
    torch = require("torch", "exporting")
    nn = torch.nn
    gen = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        for mod in model.modules():
            w = getattr(mod, "weight", None)
            if isinstance(mod, (nn.Conv2d, nn.Linear)):
                fan_in = w[0].numel()
            elif isinstance(mod, nn.ConvTranspose2d):
                # each output pixel of a stride-s transposed conv sees cin * (k / s)^2 inputs
                fan_in = w.shape[0] * w.shape[2] * w.shape[3] / float(mod.stride[0] * mod.stride[1])
            else:
                continue
            w.copy_(torch.randn(w.shape, generator=gen) * (2.0 / fan_in) ** 0.5)
            if mod.bias is not None:
                mod.bias.zero_()
    return model
