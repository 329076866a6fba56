"""The numerical-equivalence gate: does an ONNX file compute the same function as PyTorch?

Polygraphy's semantics: an element fails when its error exceeds BOTH tolerances,
``|a - b| > atol and |a - b| > rtol * |b|`` (b is the reference); a NaN or inf on either side
always fails, and the report counts them per side. A report per output gives
max/mean/median absolute and relative error and the smallest atol (at the given rtol) and rtol
(at the given atol) that would pass; the report has a truth value. Only the CLI turns a failed
report into an exit code; :func:`meter_edge.onnx_export.export_onnx` raises GateFailedError.

Default tolerances (outputs are depth in cm for NYU and dm for KITTI, values up to ~800),
chosen from measurement (ONNX Runtime 1.32 CPU vs PyTorch 2.13 CPU, the optimized graph,
seeded random inputs and ../shared/data images, all variants at both datasets' sizes):
  fp32: atol 1e-2, rtol 1e-4. The official XXS checkpoints differ by at most 7.3e-4 abs and
        2.1e-6 rel on the images tried (4.3e-4 on the bundled sample, 6.1e-4 on a SUN RGB-D
        image, 7.3e-4 there with one PyTorch thread; rel 1.35e-6 on NYU's 308_image.png, 2.1e-6
        for the KITTI model on an indoor image), every element within rtol 1e-5;
        seeded random-init S/XS models need at most atol 1.4e-3 at rtol 1e-4 (a 7x margin;
        the tiny "test" fixture 1e-3 at NYU size, but 3e-2 on the sample image at KITTI
        size, where its outputs are near zero). A single first-layer weight off by 10 %
        already fails it (0.04 cm abs, 1.4e-4 rel).
  fp16: atol 3.0, rtol 1e-2, plus REL / RMSE (m) / delta1 of fp16 against the fp32 reference
        on the real images. Official XXS fp16 on the default inputs: max 0.48 abs, 1.6e-3 rel
        (REL 3e-4 on NYU); on all the NYU test images up to 0.94 abs. Random-init XS/S need
        atol up to 1.6 at rtol 1e-2 on the default inputs (XS at KITTI size: a 1.9x margin),
        2.5 with the NYU test images as well.

This module is numpy + onnxruntime only (torch-free), so ``meter-edge check --load-io`` runs on
a device. The PyTorch reference is a callable passed in by host-side code.
"""
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .atomic import atomic_path, check_output_file
from .cards import ModelCard
from .errors import (CheckpointError, InputError, MeterEdgeError, ModelCardError, UsageError,
                     WeightsNotFoundError)
from .metrics import compute_errors


@dataclass(frozen=True)
class Tolerance:
    atol: float
    rtol: float


DEFAULT_TOLERANCES = {"fp32": Tolerance(1e-2, 1e-4), "fp16": Tolerance(3.0, 1e-2)}  # type: Dict[str, Tolerance]


def atol_help() -> str:
    """The units and defaults of --atol, from DEFAULT_TOLERANCES and the datasets' output units
    (the one place for the fact): "cm NYU, dm KITTI (default fp32 0.01, fp16 3: 3 cm NYU, 30 cm
    KITTI)"."""
    from .cards import DATASETS, UNITS

    fp32, fp16 = DEFAULT_TOLERANCES["fp32"].atol, DEFAULT_TOLERANCES["fp16"].atol
    units = ", ".join("%s %s" % (d.output_unit, n.upper()) for n, d in DATASETS.items())
    in_cm = ", ".join("%g cm %s" % (round(fp16 * UNITS[d.output_unit] / UNITS["cm"], 9), n.upper())
                      for n, d in DATASETS.items())
    return "%s (default fp32 %g, fp16 %g: %s)" % (units, fp32, fp16, in_cm)


def resolve_tolerance(precision: str, atol: Optional[float] = None, rtol: Optional[float] = None) -> Tolerance:
    """The precision's default tolerance with the given overrides; raise UsageError if negative."""
    from .values import real_number

    if precision not in DEFAULT_TOLERANCES:
        raise UsageError("no gate tolerance for precision %r: choose one of %s"
                         % (precision, ", ".join(DEFAULT_TOLERANCES)))
    base = DEFAULT_TOLERANCES[precision]
    t = Tolerance(base.atol if atol is None else real_number(atol, "--atol"),
                  base.rtol if rtol is None else real_number(rtol, "--rtol"))
    for flag, value, default in (("--atol", t.atol, base.atol), ("--rtol", t.rtol, base.rtol)):
        if value < 0:
            raise UsageError("%s %g: tolerances must be >= 0 (0 demands equality): leave %s out for the %s "
                             "default %g" % (flag, value, flag, precision, default))
    return t


class GateFailedError(MeterEdgeError):
    """The ONNX graph's outputs differ from PyTorch's beyond the tolerances; ``.report`` has the numbers."""

    exit_code = 1

    def __init__(self, report: "GateReport", path: Optional[Union[str, Path]] = None,
                 kept_existing: bool = False) -> None:
        worst = report.worst()
        where = ("" if path is None else " (nothing written: the existing file %s was kept)" % path
                 if kept_existing else " (nothing written to %s)" % path)
        broken = report.nonfinite_summary()
        if broken is not None:
            msg = "equivalence gate failed: %s%s" % (broken, where)
        elif worst is not None:
            msg = ("equivalence gate failed: %s/%s max abs error %.3g, %d of %d elements beyond atol=%g and rtol=%g%s; "
                   "rerun with larger --atol/--rtol only if the error is expected"
                   % (worst.case, worst.name, worst.max_abs, worst.failed, worst.total, report.tolerance.atol,
                      report.tolerance.rtol, where))
        else:
            msg = "equivalence gate failed%s" % where
        super().__init__(msg)
        self.report = report


@dataclass(frozen=True)
class OutputReport:
    """Errors of one output on one input case (``actual`` vs the reference ``expected``)."""

    case: str
    name: str
    shape: Tuple[int, ...]
    max_abs: float
    mean_abs: float
    median_abs: float
    max_rel: float
    mean_rel: float
    median_rel: float
    min_atol: float   # the smallest atol that passes at the report's rtol
    min_rtol: float   # the smallest rtol that passes at the report's atol (inf if a zero reference fails)
    failed: int
    total: int
    atol: float
    rtol: float
    nonfinite_actual: int = 0     # NaN/inf elements in ``actual`` (each one fails)
    nonfinite_expected: int = 0   # NaN/inf elements in the reference (each one fails)

    @property
    def passed(self) -> bool:
        return self.failed == 0

    def __bool__(self) -> bool:
        return self.passed


def compare_arrays(actual: np.ndarray, expected: np.ndarray, tol: Tolerance, *, case: str = "input",
                   name: str = "depth") -> OutputReport:
    """Compare ``actual`` with the reference ``expected`` under Polygraphy's rule.

    A shape mismatch fails every element; an element that is NaN or inf on either side fails
    (its error counts as inf), whatever the tolerances, and the report counts them per side.
    """
    a = np.asarray(actual, dtype=np.float64)
    b = np.asarray(expected, dtype=np.float64)
    total = int(b.size)
    if a.shape != b.shape:
        inf = float("inf")
        return OutputReport(case, name, tuple(a.shape), inf, inf, inf, inf, inf, inf, inf, inf, total, total,
                            tol.atol, tol.rtol)
    a_bad, b_bad = ~np.isfinite(a), ~np.isfinite(b)
    broken = a_bad | b_bad
    with np.errstate(invalid="ignore"):
        diff = np.where(broken, np.inf, np.abs(a - b))
    mag = np.where(b_bad, 0.0, np.abs(b))
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(mag > 0, diff / np.where(mag > 0, mag, 1.0), np.where(diff > 0, np.inf, 0.0))
    bad = ((diff > tol.atol) & (diff > tol.rtol * mag)) | broken
    beyond_rtol = diff > tol.rtol * mag
    beyond_atol = diff > tol.atol
    min_atol = float(diff[beyond_rtol].max()) if beyond_rtol.any() else 0.0
    min_rtol = float(rel[beyond_atol].max()) if beyond_atol.any() else 0.0
    return OutputReport(case, name, tuple(b.shape), float(diff.max()) if total else 0.0,
                        float(diff.mean()) if total else 0.0, float(np.median(diff)) if total else 0.0,
                        float(rel.max()) if total else 0.0, float(rel.mean()) if total else 0.0,
                        float(np.median(rel)) if total else 0.0, min_atol, min_rtol, int(bad.sum()), total,
                        tol.atol, tol.rtol, int(a_bad.sum()), int(b_bad.sum()))


def depth_agreement(pred: np.ndarray, ref: np.ndarray, card: ModelCard) -> Dict[str, float]:
    """REL, RMSE (metres) and delta1 of ``pred`` against ``ref`` (raw outputs in the card's unit),
    both clamped to the card's [min_depth, cap] as the runtime does."""
    m = card.metres_per_unit
    p = np.clip(np.asarray(pred, np.float64) * m, card.min_depth_m, card.depth_cap_m)
    g = np.clip(np.asarray(ref, np.float64) * m, card.min_depth_m, card.depth_cap_m)
    errors = compute_errors(p, g)
    return {k: errors[k] for k in ("rel", "rmse_m", "delta1")}


@dataclass
class GateReport:
    """All comparisons of one gate run; true when every output of every case passed."""

    tolerance: Tolerance
    precision: str
    outputs: List[OutputReport]
    label: str = "onnxruntime vs pytorch"
    depth_metrics: Optional[Dict[str, float]] = None   # fp16: vs the fp32 reference on real images
    depth_metrics_images: int = 0
    providers: List[str] = field(default_factory=list)
    notes: List[str] = field(default_factory=list)   # e.g. a grayscale gate image

    @property
    def passed(self) -> bool:
        return bool(self.outputs) and all(o.passed for o in self.outputs)

    def __bool__(self) -> bool:
        return self.passed

    def worst(self) -> Optional[OutputReport]:
        failing = [o for o in self.outputs if not o.passed] or self.outputs
        return max(failing, key=lambda o: (o.failed, o.max_abs)) if failing else None

    def nonfinite_summary(self) -> Optional[str]:
        """One sentence on the NaN/inf values of either side (None when there are none): a
        PyTorch reference that has them means broken weights, not a bad export."""
        ours, ref = self.label.split(" vs ", 1) if " vs " in self.label else ("the output", "the reference")

        def where(attr: str) -> Tuple[int, str]:
            cases = [o.case for o in self.outputs if getattr(o, attr)]
            text = ", ".join(cases[:3]) + (", ..." if len(cases) > 3 else "")
            return sum(getattr(o, attr) for o in self.outputs), text

        parts = []
        n, cases = where("nonfinite_expected")
        if n and "pytorch" in ref.lower():
            parts.append("the PyTorch reference itself has %d NaN/inf value(s) (%s): the weights are broken, "
                         "check the checkpoint" % (n, cases))
        elif n:
            parts.append("%s has %d NaN/inf value(s) (%s)" % (ref, n, cases))
        n, cases = where("nonfinite_actual")
        if n:
            parts.append("%s gives %d NaN/inf value(s) (%s)" % (ours, n, cases))
        return "; ".join(parts) if parts else None

    def to_dict(self) -> Dict[str, Any]:
        return {"passed": self.passed, "label": self.label, "precision": self.precision,
                "atol": self.tolerance.atol, "rtol": self.tolerance.rtol, "providers": list(self.providers),
                "outputs": [dict(asdict(o), shape=list(o.shape), passed=o.passed) for o in self.outputs],
                "depth_metrics": self.depth_metrics, "depth_metrics_images": self.depth_metrics_images,
                "depth_metrics_label": self.depth_metrics_label() if self.depth_metrics is not None else None,
                "notes": list(self.notes)}

    def depth_metrics_label(self) -> str:
        """What the depth metrics compare: "fp16 vs fp32 depth" against the PyTorch (fp32)
        reference, else the report's own two sides (e.g. stored fp16 outputs vs fp16 here)."""
        ref = self.label.split(" vs ", 1)[1] if " vs " in self.label else ""
        if "pytorch" in ref.lower():
            return "%s vs fp32 depth" % self.precision
        return "depth of %s (%s both)" % (self.label, self.precision)

    def format_table(self) -> str:
        """A readable table: one row per (case, output), then the verdict. A case name longer
        than its column keeps its end ("...oom_0001.png"), where image names differ."""
        lines = ["equivalence gate (%s, %s): atol=%g rtol=%g, an element fails when it exceeds both"
                 % (self.label, self.precision, self.tolerance.atol, self.tolerance.rtol)]
        lines.append("%-15s %8s %8s %8s %8s %8s %8s %8s %8s %9s" % (
            "case", "max abs", "mean abs", "med abs", "max rel", "mean rel", "med rel", "min atol", "min rtol",
            "failed"))
        for o in self.outputs:
            case = o.case if o.name == "depth" else "%s/%s" % (o.case, o.name)  # "depth": every METER graph
            case = case if len(case) <= 15 else "..." + case[-12:]
            lines.append("%-15s %8.3g %8.3g %8.3g %8.3g %8.3g %8.3g %8.3g %8.3g %9s %s" % (
                case, o.max_abs, o.mean_abs, o.median_abs, o.max_rel, o.mean_rel, o.median_rel, o.min_atol,
                o.min_rtol, "%d/%d" % (o.failed, o.total), "ok" if o.passed else "FAIL"))
        if self.depth_metrics is not None:
            d = self.depth_metrics
            lines.append("%s on %d real image(s): REL %.5f  RMSE %.5f m  delta1 %.5f"
                         % (self.depth_metrics_label(), self.depth_metrics_images, d["rel"], d["rmse_m"],
                            d["delta1"]))
        broken = self.nonfinite_summary()
        if broken is not None:
            lines.append(broken)
        lines.append("gate %s" % ("PASSED" if self.passed else "FAILED"))
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------

GateCase = Tuple[str, np.ndarray, bool]  # (name, input array, is a real image)


def image_paths(images: Any) -> List[Path]:
    """``images`` as a list of paths: one path (str or Path) is one image, not its characters."""
    if isinstance(images, (str, Path)):
        images = [images]
    return [Path(p) for p in images or ()]


def check_image_paths(images: Sequence[Union[str, Path]], label: str = "image") -> None:
    """UsageError for an --image that is missing or a folder (before any work)."""
    for img in images:
        p = Path(img)
        if p.is_dir():
            raise UsageError("%s %s is a folder, not an image file: pass an image file to --image (repeat it for "
                             "several)" % (label, img))
        if not p.is_file():
            raise UsageError("%s %s does not exist: pass an existing image file to --image" % (label, img))


def bundled_images() -> List[Path]:
    """Sample images shipped in ``meter_edge/data`` (may be none)."""
    folder = Path(__file__).resolve().parent / "data"
    return sorted(p for p in folder.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))


def make_gate_inputs(card: ModelCard, *, seeds: Sequence[int] = (0, 1),
                     images: Sequence[Union[str, Path]] = (), batch: int = 1,
                     use_bundled: bool = True, notes: Optional[List[str]] = None) -> List[GateCase]:
    """Seeded random inputs and preprocessed real images for ``card``'s graph.

    Random inputs follow what the graph sees in use: N(0, 1) for standardized input, U[0, 1)
    for unit-range input (KITTI, or normalization baked into the graph), ImageNet-normalized
    U[0, 1) for "imagenet". Images go through the runtime's own preprocess. ``batch`` > 1
    (dynamic-batch graphs) stacks the first image/random input with others. What preprocessing
    warns about (a grayscale image) goes to ``notes`` as "IMAGE: message", not to stderr.
    """
    import warnings

    from .runtime.io import read_image
    from .runtime.preprocess import IMAGENET_MEAN, IMAGENET_STD, preprocess

    h, w = card.input_size
    cases = []  # type: List[GateCase]
    for s in seeds:
        rng = np.random.default_rng(int(s))
        shape = (batch, 3, h, w)
        if card.normalization == "standardize" and not card.normalization_in_graph:
            x = rng.standard_normal(shape, dtype=np.float32)
        else:
            x = rng.random(shape, dtype=np.float32)
            if card.normalization == "imagenet" and not card.normalization_in_graph:
                x = (x - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]
        cases.append(("random seed=%d" % s, np.ascontiguousarray(x, dtype=np.float32), False))
    paths = list(images) + (bundled_images() if use_bundled and not images else [])
    for p in paths:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            x = preprocess(read_image(p), card)
        if notes is not None:
            notes.extend("%s: %s" % (p, w.message) for w in caught)
        if batch > 1:
            x = np.concatenate([x] * batch, axis=0)
        cases.append((Path(p).name, x, True))
    return cases


# ---------------------------------------------------------------------------------------------
# Running
# ---------------------------------------------------------------------------------------------

def run_onnxruntime(model_path: Union[str, Path], cases: Sequence[GateCase]) -> Tuple[List[np.ndarray], List[str]]:
    """Outputs of the ONNX file on every case with onnxruntime's CPU provider (the gate's reference
    provider: deterministic and available everywhere)."""
    from .runtime.backends import OnnxRuntimeRunner

    runner = OnnxRuntimeRunner(model_path, providers=["cpu"])
    outs = [runner.infer({runner.input_name: x})[runner.output_names[0]] for _, x, _ in cases]
    return outs, runner.providers


def compare_cases(cases: Sequence[GateCase], actual: Sequence[np.ndarray], expected: Sequence[np.ndarray],
                  tol: Tolerance, *, precision: str, card: Optional[ModelCard] = None,
                  label: str = "onnxruntime vs pytorch", output_name: str = "depth") -> GateReport:
    """A GateReport of ``actual`` against ``expected`` per case; for fp16 also the depth metrics on
    the real-image cases. UsageError unless there is one actual and one expected output per case."""
    if not len(cases) == len(actual) == len(expected):
        raise UsageError("compare_cases needs one actual and one expected output per case: got %d cases, %d actual, "
                         "%d expected" % (len(cases), len(actual), len(expected)))
    reports = [compare_arrays(a, e, tol, case=c[0], name=output_name) for c, a, e in zip(cases, actual, expected)]
    report = GateReport(tol, precision, reports, label=label)
    if precision == "fp16" and card is not None:
        real = [(a, e) for c, a, e in zip(cases, actual, expected) if c[2]]
        if real:
            per = [depth_agreement(a, e, card) for a, e in real]
            report.depth_metrics = {k: float(np.mean([m[k] for m in per])) for k in per[0]}
            report.depth_metrics_images = len(real)
    return report


def run_gate(model_path: Union[str, Path], reference: Callable[[np.ndarray], np.ndarray],
             cases: Sequence[GateCase], tol: Tolerance, *, card: ModelCard) -> GateReport:
    """Run the ONNX file (onnxruntime CPU) and ``reference`` (PyTorch, fp32) on ``cases`` and compare."""
    if not cases:
        raise UsageError("the gate needs at least one input: give a seed or an image")
    actual, providers = run_onnxruntime(model_path, cases)
    expected = [reference(x) for _, x, _ in cases]
    report = compare_cases(cases, actual, expected, tol, precision=card.precision, card=card)
    report.providers = providers
    return report


# ---------------------------------------------------------------------------------------------
# Input/output files, for comparing a device's outputs with the host's later
# ---------------------------------------------------------------------------------------------

def save_io(path: Union[str, Path], cases: Sequence[GateCase], outputs: Sequence[np.ndarray],
            card: ModelCard, providers: Sequence[str] = (), overwrite: bool = False) -> Path:
    """Write inputs, outputs, case names and the card to an ``.npz`` atomically (exactly at
    ``path``, which must end in .npz). Raises OutputError when ``path`` is a folder, has another
    extension, exists (unless ``overwrite``), or its folder is missing or not writable."""
    p = check_output_file(path, overwrite=overwrite, option="--save-io", example="io.npz", suffixes=(".npz",))
    arrays = {}  # type: Dict[str, Any]
    for i, ((name, x, real), y) in enumerate(zip(cases, outputs)):
        arrays["input_%03d" % i] = x
        arrays["output_%03d" % i] = np.asarray(y)
    meta = {"cases": [[c[0], bool(c[2])] for c in cases], "card": card.to_dict(), "providers": list(providers),
            "format": "meter-edge-io/1"}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    with atomic_path(p) as tmp:
        with open(str(tmp), "wb") as f:  # a file object: np.savez adds no ".npz" to the name
            np.savez(f, **arrays)
    return p


def load_io(path: Union[str, Path]) -> Tuple[List[GateCase], List[np.ndarray], Dict[str, Any]]:
    """Read a file written by :func:`save_io`: (cases, outputs, meta). Raise InputError if malformed."""
    p = Path(path)
    if not p.is_file():
        raise InputError("io file %s %s: write one with `meter-edge check MODEL --save-io FILE`"
                         % (p, "is a folder, not an .npz file" if p.is_dir() else "does not exist"))
    try:
        with np.load(str(p), allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            n = len(meta["cases"])
            cases = [(str(meta["cases"][i][0]), z["input_%03d" % i].astype(np.float32), bool(meta["cases"][i][1]))
                     for i in range(n)]
            outputs = [z["output_%03d" % i] for i in range(n)]
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if "pickle" in text or isinstance(exc, AttributeError):  # numpy's text for a file that is no .npz
            text = "not an .npz archive"
        text = text.strip("'\"")  # a KeyError's text comes quoted
        raise InputError("%s is not a meter-edge io file (%s): write one with `meter-edge check MODEL --save-io "
                         "FILE`" % (p, text[:120])) from None
    return cases, outputs, meta


# ---------------------------------------------------------------------------------------------
# Re-running the gate on an existing file (`meter-edge check`)
# ---------------------------------------------------------------------------------------------

@dataclass
class CheckResult:
    """The reports of one ``check`` run; true when something was compared and every report
    passed (``compared`` is False for ``--save-io`` on a machine without torch)."""

    path: Path
    card: ModelCard
    reports: List[GateReport]
    saved_io: Optional[Path] = None
    notes: List[str] = field(default_factory=list)

    @property
    def compared(self) -> bool:
        """False when nothing was compared (``--save-io`` on a machine without torch)."""
        return bool(self.reports)

    @property
    def passed(self) -> bool:
        return self.compared and all(r.passed for r in self.reports)

    def __bool__(self) -> bool:
        return self.passed

    def to_dict(self) -> Dict[str, Any]:
        return {"path": str(self.path), "passed": self.passed, "compared": self.compared, "card": self.card.to_dict(),
                "reports": [r.to_dict() for r in self.reports],
                "saved_io": str(self.saved_io) if self.saved_io else None, "notes": list(self.notes)}


def _reference_weights(card: ModelCard, weights: Optional[Union[str, Path]], model_path: Path) -> Optional[Path]:
    """The checkpoint file the model was exported from: ``weights`` or the card's official name;
    its sha256 must match the card's when the card has one. None for a --random-init export
    whose card has its seed (the reference rebuilds those weights)."""
    from . import weights as official

    if weights is None:
        if card.checkpoint is None and card.random_init_seed is not None:
            return None
        if card.checkpoint is None:
            raise UsageError("%s was exported with random weights and its card has no seed (an older meter-edge): "
                             "pass --weights, or compare stored outputs with --load-io" % model_path)
        if official.is_official_name(card.checkpoint):
            try:
                path = official.resolve(card.checkpoint)
            except WeightsNotFoundError as exc:  # check has two more ways than export's fetch
                raise WeightsNotFoundError("%s; or pass --weights PATH with that checkpoint, or compare outputs "
                                           "saved elsewhere with --load-io FILE" % exc) from None
        else:
            # The file the card names, as export saw it (relative to the folder export ran in,
            # or absolute), and beside the model: the first that is the card's checkpoint.
            named = Path(card.checkpoint).expanduser()
            found = list(dict.fromkeys(p for p in (named, model_path.parent / named.name) if p.is_file()))
            if not found:
                raise UsageError("%s was exported from %s, which is not here: pass --weights PATH with that checkpoint"
                                 % (model_path, card.checkpoint))
            if not card.checkpoint_sha256:
                return found[0]
            sums = [(p, official.sha256_file(p)) for p in found]
            match = [p for p, got in sums if got == card.checkpoint_sha256]
            if not match:
                raise UsageError("%s was exported from %s (sha256 %s...), but no file of that name here is it: %s; "
                                 "pass --weights PATH with that checkpoint"
                                 % (model_path, card.checkpoint, card.checkpoint_sha256[:12],
                                    ", ".join("%s has sha256 %s..." % (p, got[:12]) for p, got in sums)))
            return match[0]
    else:
        path = official.checkpoint_path(weights)
    if card.checkpoint_sha256:
        got = official.sha256_file(path)
        if got != card.checkpoint_sha256:
            raise UsageError("%s (sha256 %s...) is not the checkpoint %s was exported from (sha256 %s...): "
                             "pass the right --weights" % (path, got[:12], model_path, card.checkpoint_sha256[:12]))
    return path


def _default_opset(model_path: Path) -> Optional[int]:
    """The file's ai.onnx opset (its opset_import), or None where onnx is not installed (a device)."""
    try:
        import onnx
    except ImportError:
        return None
    m = onnx.load(str(model_path), load_external_data=False)
    return next((int(o.version) for o in m.opset_import if o.domain in ("", "ai.onnx")), None)


def _card_from_weights(weights: Optional[Union[str, Path]], runner: Any, model_path: Path) -> Tuple[ModelCard, str]:
    """The card of a card-less ONNX file from ``weights``: the official checkpoint it names (or
    whose file it is, by hash), at the graph's input size, fp32. Raises ModelCardError saying
    what to do when ``weights`` is missing or not official."""
    from . import weights as official
    from .cards import card_for_weights, checkpoint_card_path, weights_have_card

    if weights is None:
        raise ModelCardError("%s has no meter-edge model card: pass --weights with the official checkpoint it was "
                             "exported from (e.g. --weights nyu-xxs), or re-export it with `meter-edge export`"
                             % model_path)
    if not weights_have_card(weights):
        named = [c for c in official.OFFICIAL_CHECKPOINTS.values() if c.file == Path(str(weights)).name]
        if named:  # the official file's name with another checksum: damaged, not foreign
            raise ModelCardError("%s has the name of the official %s checkpoint but not its checksum (truncated or "
                                 "changed): fetch it again with `meter-edge weights fetch %s` and pass that file, or "
                                 "its name %s" % (weights, named[0].name, named[0].name, named[0].name))
        raise ModelCardError("%s has no meter-edge model card and %s is neither an official checkpoint nor one "
                             "from `meter-edge train` (with its %s), so the model's variant, dataset and "
                             "preprocessing are unknown: re-export it with `meter-edge export`"
                             % (model_path, weights, checkpoint_card_path(weights).name))
    from .runtime.estimator import check_graph_fits_card
    from .sizes import is_valid_side

    card = card_for_weights(weights)
    hw = list(runner.input_shape)[-2:]
    if len(hw) == 2 and all(isinstance(v, int) for v in hw) and tuple(hw) != tuple(card.input_size):
        if not all(is_valid_side(v) for v in hw):  # check has no size option: the graph is the wrong one
            raise ModelCardError("%s takes %dx%d input, a size no METER graph has (each side must fit its 2x2 "
                                 "patches at 1/8, 1/16 and 1/32): it is not a METER graph, so %s cannot be checked "
                                 "against it; check a file written by `meter-edge export`"
                                 % (model_path, hw[0], hw[1], weights))
        card = card.with_overrides(input_size=(int(hw[0]), int(hw[1])))
    check_graph_fits_card(runner, card, str(model_path))  # [N, 3, H, W] in, one channel out
    opset = _default_opset(model_path)
    if opset is not None:
        card = card.with_overrides(opset=opset)
    h, w = card.input_size
    what = ("the official %s model" % card.checkpoint if official.is_official_name(card.checkpoint or "")
            else "the model of %s" % card.checkpoint)
    note = ("%s has no model card: compared as %s (%s card, %dx%d input, fp32 tolerances; "
            "pass --atol/--rtol for an fp16 file)" % (model_path, what, card.dataset, h, w))
    return card, note


def _torch_reference(card: ModelCard, weights_path: Optional[Path], model_path: Any = None,
                     weights: Any = None) -> Callable[[np.ndarray], np.ndarray]:
    from .model import create_model  # torch, imported only when the PyTorch side is wanted
    from .onnx_export import random_init_weights, reference_module, torch_reference_fn

    if weights_path is None:  # a --random-init export: the same seeded weights again
        model = random_init_weights(create_model(card.variant), card.random_init_seed)
        return torch_reference_fn(reference_module(model, card))
    try:
        model = create_model(card.variant, weights=weights_path)
    except CheckpointError as exc:
        if getattr(exc, "found", None) is None:  # not checkpoints.VariantMismatchError
            raise
        # check has no --variant (the file fixes the variant): its own wording
        raise CheckpointError("%s is a METER-%s checkpoint, but %s is a METER-%s model: pass --weights with a "
                              "METER-%s checkpoint (the one it was exported from)"
                              % (weights if weights is not None else exc.source, exc.found, model_path, exc.wanted,
                                 exc.wanted)) from None
    if card.checkpoint is None and card.random_init_seed is not None:  # weights of the right variant, still not its
        raise UsageError("%s was exported with random weights (--random-init, seed %d), not from %s: leave out "
                         "--weights (check rebuilds the seeded weights)" % (model_path, card.random_init_seed, weights))
    return torch_reference_fn(reference_module(model, card))


# The card fields that make two exports the same function: an io file saved for a model that
# differs in one of them cannot tell anything about this one.
IO_CARD_FIELDS = ("variant", "dataset", "input_size", "normalization", "normalization_in_graph", "output_unit",
                  "checkpoint_sha256", "precision", "random_init_seed")


def _check_io_card(stored: Any, card: ModelCard, io_path: Any, model_path: Any, derived: bool = False) -> None:
    """UsageError when the card stored in an io file differs from ``card`` in IO_CARD_FIELDS
    (``derived``: ``card`` was built from --weights for a card-less file, so its checksum and
    precision are not the file's and are not compared)."""
    if not isinstance(stored, dict):
        return  # written without a card: nothing to compare
    mine = card.to_dict()
    fields = [k for k in IO_CARD_FIELDS if k in stored and not (derived and k in ("checkpoint_sha256", "precision"))]
    diff = ["%s %s, not %s" % (k, _short(stored[k]), _short(mine.get(k))) for k in fields if stored[k] != mine.get(k)]
    if diff:
        raise UsageError("io file %s was saved for another model than %s (its card has %s): use the io file "
                         "saved with this model" % (io_path, model_path, "; ".join(diff)))


def _short(v: Any) -> str:
    return "none" if v is None else (v[:12] + "..." if isinstance(v, str) and len(v) > 16 else
                                     ("%dx%d" % tuple(v) if isinstance(v, list) and len(v) == 2 else str(v)))


def check_model(model_path: Union[str, Path], *, weights: Optional[Union[str, Path]] = None,
                images: Sequence[Union[str, Path]] = (), seeds: Sequence[int] = (0, 1),
                atol: Optional[float] = None, rtol: Optional[float] = None,
                save_io_path: Optional[Union[str, Path]] = None,
                load_io_path: Optional[Union[str, Path]] = None,
                providers: Sequence[str] = ("cpu",), overwrite: bool = False) -> CheckResult:
    """Re-run the equivalence gate on an exported file.

    Without ``load_io_path``: onnxruntime (CPU) here vs PyTorch with the checkpoint the card names
    (or ``weights``, which must hash to the card's sha256) on seeded random inputs and ``images``;
    ``save_io_path`` also stores the inputs and onnxruntime's outputs in an ``.npz``; where torch
    is not installed (a device) the file is saved and the PyTorch comparison skipped (a note says
    so; ``result.reports`` is then empty). ``providers``: onnxruntime providers for "here"
    (default CPU; e.g. ("tensorrt",) on a Jetson to store what TensorRT computes).
    With ``load_io_path``: the stored outputs (e.g. from a device) vs onnxruntime here on the stored
    inputs, and, where torch and the weights are available, onnxruntime vs PyTorch as well; this
    path needs no torch. ``save_io_path`` is checked before anything runs: an existing file is
    replaced only with ``overwrite``; so are the PyTorch side's checkpoint and torch (where
    torch is installed, a wrong or missing checkpoint is an error before any file is written).
    A file without a model card is checked against the official
    checkpoint ``weights`` names (an official name, or a file that hashes to one): its card, at the
    graph's input size, fp32 (a note says so). Raises UsageError / InputError / OutputError /
    ModelCardError / WeightsNotFoundError / BackendUnavailableError with what to do; a failed
    comparison is a result, not an error.
    """
    from .deps import require
    from .errors import BackendUnavailableError
    from .runtime.backends import OnnxRuntimeRunner, provider_list, read_card
    from .runtime.estimator import check_graph_fits_card

    path = Path(model_path)
    if save_io_path is not None and load_io_path is not None:
        raise UsageError("--save-io and --load-io contradict each other: save on one machine, load on another")
    if load_io_path is not None and images:
        raise UsageError("--image adds inputs to a new comparison, but --load-io compares the inputs stored in %s: "
                         "give only one" % load_io_path)
    if overwrite and save_io_path is None:
        raise UsageError("--overwrite replaces the --save-io file, but no --save-io is given: pass --save-io FILE "
                         "or leave out --overwrite")
    if save_io_path is not None:  # before any work: never a refused path after the comparison
        save_io_path = check_output_file(save_io_path, overwrite=overwrite, option="--save-io", example="io.npz")
    images = image_paths(images)
    check_image_paths(images)
    runner = OnnxRuntimeRunner(path, providers=provider_list(providers))
    card = read_card(runner, str(path))
    notes = [runner.provider_note] if runner.provider_note else []  # type: List[str]
    derived = card is None  # a card-less file: the card comes from --weights
    if derived:
        card, note = _card_from_weights(weights, runner, path)
        notes.append(note)
    # infer's check: a card whose input_size is not the graph's (or a graph that is no depth
    # network) is one line here too, not an onnxruntime shape error in the first run
    check_graph_fits_card(runner, card, str(path))
    tol = resolve_tolerance(card.precision, atol, rtol)
    result = CheckResult(path, card, [], notes=notes)
    if load_io_path is not None:
        cases, stored, meta = load_io(load_io_path)
        _check_io_card(meta.get("card"), card, load_io_path, path, derived=derived)
        want = tuple(int(v) for v in card.input_size)
        for name, x, _ in cases:
            if tuple(x.shape[-2:]) != want or x.ndim != 4:
                raise UsageError("io file %s holds inputs of shape %s but %s takes %dx%d: use the file saved "
                                 "for this model" % (load_io_path, tuple(x.shape), path, want[0], want[1]))
        here = [runner.infer({runner.input_name: x})[runner.output_names[0]] for _, x, _ in cases]
        label = "stored (%s) vs onnxruntime here" % ",".join(meta.get("providers") or ["?"])
        rep = compare_cases(cases, stored, here, tol, precision=card.precision, card=card, label=label)
        rep.providers = list(runner.providers)
        result.reports.append(rep)
        try:
            require("torch", "the PyTorch comparison")
            ref = _torch_reference(card, _reference_weights(card, weights, path), path, weights)
        except MeterEdgeError as exc:
            # no torch here, or the card's checkpoint is not at hand: the stored outputs were still
            # compared; a --weights the caller named that does not fit is their error, though
            if weights is not None and not isinstance(exc, BackendUnavailableError):
                raise
            result.notes.append("PyTorch comparison skipped: %s" % exc)
            return result
        rep = compare_cases(cases, here, [ref(x) for _, x, _ in cases], tol, precision=card.precision, card=card)
        rep.providers = list(runner.providers)
        result.reports.append(rep)
        return result
    # The PyTorch side is settled before anything runs or is written: a wrong or missing
    # checkpoint is an error now, not after --save-io has written its file.
    ref = None  # type: Optional[Callable[[np.ndarray], np.ndarray]]
    try:
        require("torch", "the PyTorch comparison" if save_io_path is not None
                else "comparing with PyTorch (or use --load-io on a machine without torch)")
    except BackendUnavailableError as exc:
        if save_io_path is None:
            raise
        result.notes.append("PyTorch comparison skipped: %s; compare on the host with --load-io" % exc)
    else:
        ref = _torch_reference(card, _reference_weights(card, weights, path), path, weights)
    # a dynamic-batch graph is gated at batch 2, as export gates it (a batch-1 check would not
    # see a reshape that folds the batch into another axis)
    batch = 2 if not isinstance(runner.input_shape[0], int) else 1
    cases = make_gate_inputs(card, seeds=seeds, images=images, batch=batch, notes=result.notes)
    here = [runner.infer({runner.input_name: x})[runner.output_names[0]] for _, x, _ in cases]
    if save_io_path is not None:
        result.saved_io = save_io(save_io_path, cases, here, card, runner.providers, overwrite=overwrite)
    if ref is None:
        return result
    rep = compare_cases(cases, here, [ref(x) for _, x, _ in cases], tol, precision=card.precision, card=card)
    rep.providers = list(runner.providers)
    result.reports.append(rep)
    return result
