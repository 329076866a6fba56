"""`meter-edge bench`: latency, fps and peak memory of a METER model on a target profile.

Torch-free and Python 3.8 (device runtime); only the ``torch`` backend imports torch, inside
the measuring process. MACs are counted with torch (where installed) only for the torch backend
and for ``--variant`` (exported here with torch anyway); an ONNX file (``--model``) is benched
without importing torch, with parameters and MACs from the variant and paper tables.

How it measures (trtexec / Ultralytics style): ``warmup`` untimed runs, then ``runs`` timed
single-image inferences with ``time.perf_counter()``; latency mean / p50 / p90 / p99 and
fps = 1000 / mean latency. Pre- and post-processing are not timed (trtexec's "GPU compute"
plus host copies). The input is a seeded standard-normal (1, 3, H, W) tensor: speed does not
depend on the values.

Why a child process: the peak RSS reported is that of a fresh ``python -m meter_edge.bench``
process that imports only numpy, onnxruntime and meter_edge's runtime (or torch for
``--backend torch``), so what the parent imported (torch for MACs, the CLI) does not count and
the figure is what the same model costs on the board. The child reads VmHWM from
/proc/self/status (``ru_maxrss`` elsewhere) after the session is created and after every run,
and stops as soon as it is over the budget (BudgetExceededError). It does not use
``RLIMIT_AS``: onnxruntime reserves about 4x its resident memory as address space (measured:
VmPeak 327 MB at 81 MB VmHWM for XXS) and CUDA on a Jetson maps far more, so an address-space
limit would fail runs that fit.

Host emulation: on a machine that is not the profile's board, onnxruntime's CPU provider runs
with intra-op threads = min(profile cores, cores available) under the profile's memory budget;
the report says ``emulated: true`` and "host figures, not device fps". On a Jetson (detected
from $METER_EDGE_JETSON_MODEL (on aarch64), /proc/device-tree/model or /etc/nv_tegra_release: targets.detect_jetson)
``auto`` picks TensorRT at the profile's precision: native ``tensorrt`` when it and pycuda are
importable (JetPack 5/6 with pycuda installed), else onnxruntime's TensorRT execution provider
(JetPack 4.6's Python 3.8 container, where the tensorrt bindings do not exist) with its engine cache.
"""
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ._version import __version__
from .atomic import check_output_file, write_text_atomic
from .cards import DEFAULT_DATASET, official_name
from .errors import (BackendUnavailableError, BudgetExceededError, MeterEdgeError, ModelCardError,
                     UsageError)
from .runtime.backends import CPU_EP, CUDA_EP, TRT_EP, check_model_file
from .runtime.models import cached_export_path, find_cached_model
from .targets import (JETSON_MODEL_ENV, Profile, available_cores, detect_jetson, host_cpu, jetson_model_env_ignored,
                      jetson_model_unknown, load_profile)

BACKEND_CHOICES = ("auto", "onnxruntime", "tensorrt", "torch")
HOST_NOTE = "host figures, not device fps"
DEFAULT_VARIANT = "xxs"

TENSORRT_MISSING = ("--backend tensorrt needs TensorRT's Python bindings (module tensorrt) and pycuda, which are "
                    "not both installed here: on JetPack 5/6 install python3-libnvinfer and `pip install pycuda`; "
                    "on JetPack 4.6 the bindings exist only for python3.6, so use the Dockerfile.jetson image, "
                    "where --backend auto runs TensorRT through onnxruntime's TensorRT execution provider; on "
                    "this host use --backend onnxruntime")


@dataclass(frozen=True)
class BackendChoice:
    """What will run: backend name, onnxruntime providers (empty for tensorrt/torch), and why."""

    backend: str
    providers: Tuple[str, ...]
    reason: str


def choose_backend(requested: str, *, on_jetson: bool, tensorrt_importable: bool,
                   ort_providers: Sequence[str]) -> BackendChoice:
    """Resolve ``--backend`` for this machine.

    auto: on a Jetson, native TensorRT if importable, else onnxruntime with the TensorRT EP (then
    CUDA, CPU), else CUDA; on a host, onnxruntime CPU (the emulation). onnxruntime: on a Jetson
    every GPU provider it has, on a host CPU only. tensorrt: native TensorRT, or
    BackendUnavailableError saying what to install. torch: PyTorch on the CPU.
    """
    if requested not in BACKEND_CHOICES:
        raise UsageError("unknown backend %r: choose one of %s" % (requested, ", ".join(BACKEND_CHOICES)))
    gpu_eps = tuple(p for p in (TRT_EP, CUDA_EP) if p in ort_providers)
    if requested == "torch":
        return BackendChoice("torch", (), "PyTorch on the CPU, for comparison with the authors' code")
    if requested == "tensorrt":
        if not tensorrt_importable:
            raise BackendUnavailableError(TENSORRT_MISSING)
        return BackendChoice("tensorrt", (), "native TensorRT engine")
    if on_jetson and gpu_eps:
        why = ("onnxruntime's TensorRT execution provider" if TRT_EP in gpu_eps else "onnxruntime CUDA provider")
        if requested == "auto" and tensorrt_importable:
            return BackendChoice("tensorrt", (), "Jetson detected: native TensorRT engine")
        return BackendChoice("onnxruntime", gpu_eps + (CPU_EP,), "Jetson detected: %s" % why)
    if requested == "auto" and on_jetson and tensorrt_importable:
        return BackendChoice("tensorrt", (), "Jetson detected: native TensorRT engine")
    if on_jetson:
        return BackendChoice("onnxruntime", (CPU_EP,), "Jetson detected but neither TensorRT nor a GPU "
                                                       "onnxruntime is installed: CPU provider")
    return BackendChoice("onnxruntime", (CPU_EP,), "host emulation: onnxruntime CPU provider")


def emulation_threads(profile_cores: int, cores_available: Optional[int] = None) -> int:
    """Intra-op threads for a run: min(profile cores, cores this process may use)."""
    avail = available_cores() if cores_available is None else cores_available
    return max(1, min(int(profile_cores), int(avail)))


def latency_stats(latencies_ms: Sequence[float]) -> Dict[str, float]:
    """mean, p50, p90, p99, min, max, std of the latencies (ms), percentiles linearly interpolated."""
    a = np.asarray(latencies_ms, dtype=np.float64)
    if a.size == 0:
        raise UsageError("no timed runs: pass --runs 1 or more")
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"mean": float(a.mean()), "p50": float(p50), "p90": float(p90), "p99": float(p99),
            "min": float(a.min()), "max": float(a.max()), "std": float(a.std())}


@dataclass
class BenchReport:
    """One benchmark run. ``to_dict()`` is the JSON of `meter-edge bench --json`.

    profile_kind: the profile's kind ("jetson" or "host"); :attr:`tag` is the report's label.
    latency_ms: mean/p50/p90/p99/min/max/std over the timed runs; fps = 1000 / mean.
    peak_rss_mb: VmHWM of the measuring process; nvmap_mb: the NvMapMemUsed growth during the run
    (GPU allocations in the shared DRAM of a Jetson), None where not measured (a host).
    within_budget: budget_used_mb <= memory_budget_mb, where budget_used_mb (in ``to_dict()``) is
    :func:`budget_used_mb`: peak_rss_mb plus nvmap_mb when measured.
    emulated: True when a board profile ran off its board (this machine emulating it); False on
    the board itself and for the host profile, which emulates nothing. paper_fps: the paper's figure for
    this board/variant/dataset at the paper's input size (PyTorch on the board's GPU), or None;
    paper_power: the board's power consumption as the paper lists it (profile ``power.paper_power``,
    e.g. "5 W" for the Nano), None without a paper figure; not the setting those fps were measured
    at, which the paper does not give.
    fps_vs_paper (in ``to_dict()``): fps / paper_fps on the board itself; None when emulated (host
    CPU figures divided by the board GPU's would be a meaningless ratio) or without a paper figure.
    threads: intra-op CPU threads (onnxruntime, torch); None for native TensorRT (GPU, not applicable).
    engine_built: True when this run built the TensorRT engine (its peak memory includes the build),
    False when it loaded a cached one, None without TensorRT.
    """

    profile: str
    profile_kind: str
    device: str
    emulated: bool
    note: str
    backend: str
    backend_reason: str
    providers: List[str]
    precision: str
    threads: Optional[int]
    warmup: int
    runs: int
    input_shape: List[int]
    latency_ms: Dict[str, float]
    fps: float
    peak_rss_mb: float
    memory_budget_mb: int
    within_budget: bool
    paper_fps: Optional[float]
    model: Dict[str, Any]
    torch_in_process: bool
    trtexec: Optional[str] = None
    engine: Optional[Dict[str, Any]] = None
    engine_built: Optional[bool] = None
    nvmap_mb: Optional[float] = None
    paper_power: Optional[str] = None
    versions: Dict[str, Optional[str]] = field(default_factory=dict)
    latencies_ms: List[float] = field(default_factory=list)

    def to_dict(self, include_latencies: bool = False) -> Dict[str, Any]:
        d = asdict(self)
        if not include_latencies:
            d.pop("latencies_ms")
        d["fps_vs_paper"] = self.fps_vs_paper
        d["budget_used_mb"] = round(self.budget_used_mb, 1)
        return d

    @property
    def budget_used_mb(self) -> float:
        """What counts against the budget: :func:`budget_used_mb` of this run's measurements."""
        return budget_used_mb(self.peak_rss_mb, self.nvmap_mb)

    @property
    def tag(self) -> Optional[str]:
        """The report's label: "HOST: ..." for the host profile (nothing emulated, host figures),
        "EMULATED: ..." for a board profile run off its board, None on the board itself."""
        if self.profile_kind == "host":
            return "HOST: %s" % HOST_NOTE
        return "EMULATED: %s" % HOST_NOTE if self.emulated else None

    @property
    def fps_vs_paper(self) -> Optional[float]:
        """fps / paper_fps measured on the board; None when emulated (host figures) or no paper figure."""
        if self.emulated or not self.paper_fps:
            return None
        return round(self.fps / self.paper_fps, 4)


def budget_used_mb(peak_rss_mb: float, nvmap_mb: Optional[float]) -> float:
    """The memory a run counts against its budget: the peak resident memory, plus the nvmap (GPU)
    allocations made during the run where they are measured (a Jetson: CPU and GPU share the
    DRAM, so the budget is "resident memory plus nvmap allocations", profile budget_note). A
    negative nvmap change (another process freed GPU memory) counts as 0."""
    return float(peak_rss_mb) + (max(0.0, float(nvmap_mb)) if nvmap_mb is not None else 0.0)


def tensorrt_precision(prof: Profile, precision: Optional[str]) -> str:
    """The precision TensorRT builds at for bench on ``prof``'s board: ``precision``, default the
    profile's (fp16 on sm_53), whatever the model card's. The one decision, for the run on the
    board and for the trtexec line printed everywhere (also beside a host emulation)."""
    if precision is None:
        return prof.default_precision
    if precision not in prof.precisions:
        raise UsageError("profile %s runs %s, not %s: choose --precision %s"
                         % (prof.name, ", ".join(prof.precisions), precision, " or ".join(prof.precisions)))
    return precision


def run_benchmark(profile: Union[str, Path, Profile] = "host", *, model: Optional[Union[str, Path]] = None,
                  variant: Optional[str] = None, dataset: Optional[str] = None, weights: Optional[str] = None,
                  input_size: Optional[Union[str, Sequence[int]]] = None, backend: str = "auto",
                  precision: Optional[str] = None, runs: int = 100, warmup: int = 10,
                  memory_budget_mb: Optional[int] = None, threads: Optional[int] = None,
                  cache_dir: Optional[Union[str, Path]] = None, timeout_s: Optional[float] = None,
                  output: Optional[Union[str, Path]] = None, overwrite: bool = False,
                  notify: Optional[Callable[[str], None]] = None) -> BenchReport:
    """Benchmark ``model`` (an exported .onnx) or ``variant``/``dataset`` on ``profile``.

    ``weights`` (a path or official name, not "random") bring their own card
    (:func:`cards.card_for_weights`: official, or the one `meter-edge train` wrote beside them):
    its variant, dataset and input size (unless ``input_size``) are the benchmark's, and a
    ``variant``/``dataset`` that contradicts it is refused (UsageError), as is a file with neither
    card and no ``variant``. With neither weights nor variant, the variant is "xxs" (the paper's
    Jetson headline model) on ``dataset`` (default :data:`cards.DEFAULT_DATASET`).

    Without ``model``, the variant is exported once (needs torch) into
    ``$METER_EDGE_HOME/models/`` and reused; its weights are ``weights``, else the official
    checkpoint when cached, else random init (speed does not depend on the values).
    ``memory_budget_mb`` overrides the profile's budget; ``threads`` (at most the cores
    available) overrides min(profile cores, available); native TensorRT takes none (UsageError;
    ``report.threads`` is None). ``output``: also write the JSON report
    there (checked before anything runs; an existing file only with ``overwrite``). ``notify``
    gets a line before slow or silent steps: the one-time export of a variant, random init
    chosen because the official checkpoint is not cached.

    ``precision`` is what the backend computes at: on TensorRT the builder's precision (default
    the profile's); onnxruntime runs the graph as stored (the model card's precision); PyTorch runs
    fp32. ``report.model["precision"]`` is the model card's.

    Raises UsageError (runs < 1, warmup < 0, bad combination, precision the profile or backend
    cannot run), ProfileError, InputError (missing/unreadable model), OutputError (``output`` is a
    folder, exists without ``overwrite``, or its folder is missing/unwritable),
    BackendUnavailableError (backend not installed: the message says what to install),
    BudgetExceededError (peak RSS, plus nvmap where measured, over the budget; the exception's
    ``report`` holds the measurement when the run finished; no report is written).
    """
    prof = load_profile(profile)
    runs, warmup = _check_counts(runs, warmup)
    budget = _check_budget(prof, memory_budget_mb)
    _check_model_options(model, variant, dataset, weights, input_size, backend)
    out_path = _check_output(output, overwrite)  # before anything runs: never a refused path after the measurement

    device = detect_jetson()
    on_board = bool(device) and prof.is_jetson and prof.matches_device(device)
    choice = _backend_here(backend, device)
    n_threads = _run_threads(prof, choice, threads, backend)

    target = _open_model(model, variant, dataset, weights, input_size)
    prec = _choose_precision(prof, choice, precision, target.precision)
    _prepare_model(target, choice, notify)
    opset = target.card.opset if target.card is not None else None
    if notify is not None and opset is not None and opset > prof.max_opset:
        notify("%s is an opset %d graph; %s's TensorRT %s parses opsets up to %d, so the board cannot load it: "
               "re-export it with `meter-edge export --profile %s`"
               % (target.path.name if target.path else "the model", opset, prof.name, prof.tensorrt, prof.max_opset,
                  prof.name))
    run = _BenchRun(prof=prof, device=device, on_board=on_board, choice=choice, threads=n_threads,
                    precision=prec, asked_precision=precision, runs=runs, warmup=warmup, budget=budget,
                    workspace=_trt_workspace(choice, budget))
    result = _run_child(_child_spec(run, target, cache_dir), timeout_s)
    report = _assemble_report(run, target, result)
    _refuse_over_budget(report, run, result)
    if out_path is not None:
        write_report(report, out_path, overwrite=overwrite)
    return report


def _check_counts(runs: int, warmup: int) -> Tuple[int, int]:
    from .values import whole_number

    runs, warmup = whole_number(runs, "--runs"), whole_number(warmup, "--warmup")
    if runs < 1:
        raise UsageError("--runs must be at least 1, got %d" % runs)
    if warmup < 0:
        raise UsageError("--warmup must be 0 or more, got %d" % warmup)
    return runs, warmup


def _check_budget(prof: Profile, memory_budget_mb: Optional[int]) -> int:
    """The run's memory budget in MB: ``memory_budget_mb``, default the profile's; refused unless
    positive and at most the profile's memory (a board's DRAM, the host's MemTotal)."""
    from .values import whole_number

    budget = prof.memory_budget_mb if memory_budget_mb is None else whole_number(memory_budget_mb,
                                                                                 "--memory-budget-mb")
    if budget < 1:
        raise UsageError("memory budget must be a positive number of MB, got %d" % budget)
    if budget > prof.memory_total_mb:
        raise UsageError("--memory-budget-mb %d is more than %s's %d MB of memory: pass at most %d"
                         % (budget, prof.name, prof.memory_total_mb, prof.memory_total_mb))
    return budget


def _check_model_options(model: Optional[Union[str, Path]], variant: Optional[str], dataset: Optional[str],
                         weights: Optional[str], input_size: Any, backend: str) -> None:
    """Refuse --model together with --variant, or with the options that only a variant (or torch) uses."""
    if model is not None and variant is not None:
        raise UsageError("give either --model PATH or --variant/--dataset, not both")
    if model is not None and backend != "torch":
        for flag, value in (("--dataset", dataset), ("--weights", weights), ("--input-size", input_size)):
            if value is not None:
                raise UsageError("%s applies to --variant (or --backend torch); the ONNX file of --model runs as "
                                 "exported, with its own card: leave out %s" % (flag, flag))


def _check_output(output: Optional[Union[str, Path]], overwrite: bool) -> Optional[Path]:
    """The checked --output path of the JSON report, or None without one."""
    if overwrite and output is None:
        raise UsageError("--overwrite replaces the --output report, but no --output is given: pass --output FILE "
                         "or leave out --overwrite")
    if output is None:
        return None
    return check_output_file(output, overwrite=overwrite, option="--output", example="bench.json",
                             suffixes=(".json",))


def _backend_here(requested: str, device: Optional[str]) -> BackendChoice:
    """:func:`choose_backend` for this machine (``device``: its Jetson model, None on a host)."""
    ort_providers = _ort_providers()
    from .runtime.tensorrt import tensorrt_available

    return choose_backend(requested, on_jetson=bool(device), tensorrt_importable=tensorrt_available(),
                          ort_providers=ort_providers)


def _run_threads(prof: Profile, choice: BackendChoice, threads: Optional[int], requested: str) -> Optional[int]:
    """The run's intra-op CPU threads: ``threads``, default min(profile cores, available); None on TensorRT."""
    avail = available_cores()
    if choice.backend == "tensorrt":  # the GPU engine has no CPU thread count: threads is None in the report
        if threads is not None:
            raise UsageError("--threads sets the CPU threads of onnxruntime or torch; TensorRT (--backend %s) runs "
                             "on the GPU: leave out --threads, or pass --backend onnxruntime" % requested)
        return None
    if threads is not None:
        from .runtime.backends import check_threads

        return check_threads(threads)
    return emulation_threads(prof.cpu_cores, avail)


@dataclass
class _BenchModel:
    """The model one benchmark runs: what was asked for, then what the measuring process loads."""

    from_variant: bool  # no --model: the variant is exported here (or built by the torch backend)
    variant: Optional[str]
    dataset: Optional[str]
    weights: Optional[str]
    input_size: Any
    path: Optional[Path] = None  # the ONNX file (None for the torch backend without --model)
    card: Any = None  # its model card, None for a file without one
    precision: Optional[str] = None  # the model card's (fp32 for a --variant export)
    torch_variant: Optional[str] = None
    torch_weights: Optional[str] = None
    weights_label: Optional[str] = None
    size: Optional[Tuple[int, ...]] = None
    facts: Dict[str, Any] = field(default_factory=dict)


def _open_model(model: Optional[Union[str, Path]], variant: Optional[str], dataset: Optional[str],
                weights: Optional[str], input_size: Any) -> _BenchModel:
    """The model asked for: the --model file and its card, or the variant; settled by the weights' card."""
    # The model: an ONNX file (with its card) for onnxruntime/tensorrt; a variant for torch.
    target = _BenchModel(from_variant=model is None, variant=variant, dataset=dataset, weights=weights,
                         input_size=input_size)
    card = None
    if model is not None:
        path = Path(model).expanduser()
        target.path = path = check_model_file(path)
        target.card = card = _read_card(path)
        target.precision = card.precision if card is not None else None
    else:
        target.precision = "fp32"  # bench exports --variant in fp32
    # The weights' own card (official, or the one `meter-edge train` wrote beside them) says the
    # variant, dataset and input size; --variant/--dataset only have to agree with it.
    wcard = _weights_card(weights, variant if model is None else (card.variant if card is not None else None),
                          dataset, known=model is None or card is not None)
    if wcard is not None:
        target.dataset = wcard.dataset
        if model is None:
            target.variant = wcard.variant
            if input_size is None:
                target.input_size = tuple(wcard.input_size)
    if model is None and target.variant is None:
        target.variant = DEFAULT_VARIANT  # the paper's Jetson headline model
    return target


def _prepare_model(target: _BenchModel, choice: BackendChoice,
                   notify: Optional[Callable[[str], None]] = None) -> None:
    """Settle what ``choice`` loads (torch's variant, or the ONNX file, exported for a variant) and the facts."""
    if choice.backend == "torch":
        (target.torch_variant, target.dataset, target.torch_weights, target.weights_label,
         target.size) = _torch_model_args(target.card, target.variant, target.dataset, target.weights,
                                          target.input_size)
    else:
        if target.path is None:
            target.path, target.weights_label = export_for_bench(
                target.variant, target.dataset or DEFAULT_DATASET, weights=target.weights,
                input_size=target.input_size, notify=notify)
            target.card = _read_card(target.path)
        target.size = tuple(target.card.input_size) if target.card is not None else None
    # MACs are counted (a PyTorch forward pass) only where this process needs torch anyway: the
    # torch backend, or --variant (exported here). An ONNX file keeps the device path torch-free.
    target.facts = model_facts(target.card, target.path, target.torch_variant, target.dataset, target.size,
                               target.weights_label, count=choice.backend == "torch" or target.from_variant,
                               precision=target.precision)


def _choose_precision(prof: Profile, choice: BackendChoice, precision: Optional[str],
                      model_precision: Optional[str] = None) -> str:
    """What the backend computes at. TensorRT: ``precision``, default the profile's. onnxruntime
    without TensorRT: the graph as stored (``model_precision``, the card's; fp32 without a card).
    PyTorch: fp32. A ``precision`` the backend would not run is refused, never silently rewritten."""
    on_trt = choice.backend == "tensorrt" or TRT_EP in choice.providers
    runs_as = "fp32" if choice.backend == "torch" else (model_precision or "fp32")
    board = tensorrt_precision(prof, precision)  # checks precision against the profile
    if on_trt:
        return board
    if precision is None:
        return runs_as
    if precision != runs_as:
        if runs_as == "fp32":
            raise UsageError("--precision %s needs TensorRT (on the device); the %s backend here runs fp32: "
                             "leave out --precision" % (precision, _backend_label(choice)))
        raise UsageError("--precision %s, but the model is %s (its card) and the %s backend runs it as stored: "
                         "leave out --precision, or bench an %s export" % (precision, runs_as,
                                                                           _backend_label(choice), precision))
    return precision


@dataclass(frozen=True)
class _BenchRun:
    """How one benchmark runs: the profile, this machine, the backend and its settings."""

    prof: Profile
    device: Optional[str]  # this machine's Jetson model, None on a host
    on_board: bool  # this machine is the profile's board: nothing emulated
    choice: BackendChoice
    threads: Optional[int]
    precision: str  # what the backend computes at
    asked_precision: Optional[str]  # --precision as given: TensorRT's on the board (the trtexec line)
    runs: int
    warmup: int
    budget: int
    workspace: Optional[int]  # TensorRT's builder workspace, None without TensorRT


def _trt_workspace(choice: BackendChoice, budget: int) -> Optional[int]:
    """TensorRT's builder workspace for ``choice`` (None where TensorRT does not run)."""
    if choice.backend == "tensorrt" or TRT_EP in choice.providers:
        from .runtime.tensorrt import default_workspace

        return default_workspace(budget)  # a quarter of the budget, the same rule as infer's default
    return None


def _child_spec(run: _BenchRun, target: _BenchModel, cache_dir: Optional[Union[str, Path]]) -> Dict[str, Any]:
    """What the measuring process is to run (its JSON on stdin)."""
    path, size, choice = target.path, target.size, run.choice
    return {
        "backend": choice.backend, "providers": list(choice.providers), "model": str(path) if path else None,
        "variant": target.torch_variant, "weights": target.torch_weights,
        "input_size": list(size) if size else None,
        "precision": run.precision, "threads": run.threads, "runs": run.runs, "warmup": run.warmup,
        "budget_mb": run.budget, "workspace": run.workspace, "cache_dir": str(cache_dir) if cache_dir else None,
        "profile_name": run.prof.name,
    }


def _assemble_report(run: _BenchRun, target: _BenchModel, result: Dict[str, Any]) -> BenchReport:
    """The BenchReport of the measuring process's ``result``."""
    stats = latency_stats(result["latencies_ms"])
    prof, choice, budget = run.prof, run.choice, run.budget
    paper = _paper_fps(prof, target.facts, target.size)
    trtexec = _trtexec_line(run, target.path)
    note = _run_note(run, result.get("engine_built"))
    peak = float(result["peak_rss_mb"])
    nvmap = result.get("nvmap_mb")
    return BenchReport(
        profile=prof.name, profile_kind=prof.kind, device=_host_label(run.device),
        emulated=prof.is_jetson and not run.on_board,
        note=note, backend=choice.backend, backend_reason=choice.reason,
        providers=list(result.get("providers") or choice.providers), precision=run.precision, threads=run.threads,
        warmup=run.warmup, runs=run.runs, input_shape=list(result["input_shape"]),
        latency_ms={k: round(v, 4) for k, v in stats.items()}, fps=round(1000.0 / stats["mean"], 2),
        peak_rss_mb=round(peak, 1), memory_budget_mb=budget, within_budget=budget_used_mb(peak, nvmap) <= budget,
        paper_fps=paper, paper_power=prof.paper_power if paper is not None else None,
        model=target.facts, torch_in_process=bool(result.get("torch_imported")), trtexec=trtexec,
        engine=result.get("engine"), engine_built=result.get("engine_built"), nvmap_mb=nvmap,
        versions=result.get("versions", {}),
        latencies_ms=[round(v, 4) for v in result["latencies_ms"]])


def _paper_fps(prof: Profile, facts: Dict[str, Any], size: Optional[Sequence[int]]) -> Optional[float]:
    """The paper's fps for this model on ``prof``'s board, or None (no figure, or not the paper's input size)."""
    variant_name = facts.get("variant")
    ds_name = facts.get("dataset")
    if variant_name and ds_name and size is not None and _is_paper_size(ds_name, size):
        return prof.paper_fps(variant_name, ds_name)
    return None


def _trtexec_line(run: _BenchRun, path: Optional[Path]) -> Optional[str]:
    """The trtexec command that measures the ONNX file on a Jetson profile's board, or None."""
    if not (run.prof.is_jetson and path is not None):
        return None
    from .runtime.tensorrt import default_workspace, trtexec_command

    try:
        ws = run.workspace if run.workspace is not None else default_workspace(run.budget)
    except BudgetExceededError:
        # A budget too small for a TensorRT workspace: this run (not TensorRT, else the workspace
        # was refused before measuring) stands; there is no board command that would fit it.
        return None
    # TensorRT's precision on the board (the run's own when this is TensorRT), also beside an emulation.
    board_precision = tensorrt_precision(run.prof, run.asked_precision)
    import shlex  # a line to paste into a shell: a path with spaces stays one argument

    return " ".join(shlex.quote(a) for a in trtexec_command(path, precision=board_precision, workspace=ws,
                                                            tensorrt_version=run.prof.tensorrt, iterations=run.runs))


def _run_note(run: _BenchRun, engine_built: Optional[bool] = None) -> str:
    """The report's note: where the figures were measured, what a host run emulates, a Jetson
    whose board is unknown, and a peak that includes building the TensorRT engine."""
    prof, choice, device = run.prof, run.choice, run.device
    if run.on_board:
        note = "measured on the device (%s) with %s" % (device, _backend_label(choice))
    elif prof.is_jetson:
        cores = ("%d of its %d cores" % (run.threads, prof.cpu_cores) if run.threads is not None else
                 "this machine's GPU, not its own")
        note = ("%s: %s on %s, emulating %s (%s, %d MB budget); the paper's fps is PyTorch on "
                "the board's GPU" % (HOST_NOTE, _backend_label(choice), _host_label(device), prof.name,
                                     cores, run.budget))
        if jetson_model_unknown(device):  # not guessed: Nano and TX1 share one nv_tegra_release
            note += ("; this Jetson's board is unknown (/proc/device-tree/model is hidden, as in Docker): set %s "
                     "to the board's model (docs/jetson.md)" % JETSON_MODEL_ENV)
    else:
        note = "%s: %s on %s" % (HOST_NOTE, _backend_label(choice), _host_label(device))
    if jetson_model_env_ignored():
        note += "; %s is ignored: this is not an aarch64 machine (%s), so not a Jetson" % (
            JETSON_MODEL_ENV, platform.machine() or "?")
    if engine_built:
        note += "; this run built the TensorRT engine, so the peak memory includes the build: the next run loads " \
                "the cached engine"
    return note


def _refuse_over_budget(report: BenchReport, run: _BenchRun, result: Dict[str, Any]) -> None:
    """Raise BudgetExceededError, the report attached, when the run went over its memory budget."""
    if report.within_budget:
        return
    peak = float(result["peak_rss_mb"])
    nvmap = result.get("nvmap_mb")
    err = BudgetExceededError(_over_budget_message(peak, run.budget, run.prof.name, "the timed runs", nvmap))
    err.report = report  # type: ignore[attr-defined]
    raise err


def _backend_label(choice: BackendChoice) -> str:
    if choice.backend == "onnxruntime":
        short = [p.replace("ExecutionProvider", "") for p in choice.providers]
        return "onnxruntime (%s)" % ", ".join(short)
    return {"tensorrt": "TensorRT", "torch": "PyTorch (CPU)"}.get(choice.backend, choice.backend)


def _host_label(device: Optional[str]) -> str:
    if device:
        return device
    return "host %s (%s, %s, %d cores available)" % (platform.node() or "?", platform.machine(), host_cpu(),
                                                       available_cores())


def _is_paper_size(dataset: str, size: Sequence[int]) -> bool:
    from .cards import DATASETS

    return dataset in DATASETS and tuple(int(v) for v in size) == tuple(DATASETS[dataset].input_size)


def _over_budget_message(peak_mb: float, budget_mb: int, profile: str, stage: str,
                         nvmap_mb: Optional[float] = None) -> str:
    used = budget_used_mb(peak_mb, nvmap_mb)
    what = ("peak memory %.1f MB" % peak_mb if nvmap_mb is None else
            "memory %.1f MB (peak resident %.1f MB + nvmap/GPU %.1f MB)" % (used, peak_mb, max(0.0, nvmap_mb)))
    return ("%s went over the %d MB budget of profile %s during %s: choose a smaller variant or "
            "input size, or raise --memory-budget-mb" % (what, budget_mb, profile, stage))


def _ort_providers() -> List[str]:
    try:
        import onnxruntime as ort
    except ImportError:
        return []
    return list(ort.get_available_providers())


def _read_card(path: Path):
    """The model card of an exported ONNX file, or None (then the input shape comes from the graph,
    which must be static). Refuses, as infer does, a graph that is no depth model, or whose card
    does not fit it (ModelCardError)."""
    from .runtime.backends import OnnxRuntimeRunner, read_card
    from .runtime.estimator import check_depth_graph, check_graph_fits_card

    runner = OnnxRuntimeRunner(path, providers=[CPU_EP], threads=1)
    card = read_card(runner, str(path))
    if card is not None:
        check_graph_fits_card(runner, card, str(path))
        return card
    check_depth_graph(runner, str(path))
    dims = list(runner.input_shape)[2:]
    if not all(isinstance(v, int) and v > 0 for v in dims):
        raise ModelCardError("%s has no meter-edge model card and a dynamic input size %s: bench times one "
                             "fixed size; re-export it with `meter-edge export` (its card gives the size)"
                             % (path, list(runner.input_shape)))
    return None


def _torch_model_args(card, variant: Optional[str], dataset: Optional[str], weights: Optional[str],
                      input_size: Any) -> Tuple[str, str, Optional[str], Optional[str], Tuple[int, int]]:
    """(variant, dataset, weights, label, size) for the torch backend, from --variant or the ONNX card."""
    from .cards import get_dataset
    from .sizes import parse_input_size

    if variant is None:
        if card is None:
            raise UsageError("--backend torch needs the variant, and this ONNX file has no model card to read it "
                             "from: pass --variant (and --dataset) instead of --model")
        variant = card.variant
        dataset = dataset or card.dataset
        size = tuple(card.input_size)
        if weights is None and card.checkpoint and _official_cached(card.checkpoint):
            weights = card.checkpoint
    else:
        size = None
    ds = get_dataset(dataset or DEFAULT_DATASET).name
    if input_size is not None:
        size = parse_input_size(input_size)
    if size is None:
        size = get_dataset(ds).input_size
    if weights is None and variant != "test" and _official_cached(official_name(ds, variant)):
        weights = official_name(ds, variant)
    if weights == "random":
        weights = None
    return variant, ds, weights, weights or RANDOM_INIT, (int(size[0]), int(size[1]))


def _weights_card(weights: Optional[str], variant: Optional[str], dataset: Optional[str], *, known: bool = True):
    """The card of ``weights`` (:func:`cards.card_for_weights`: the official card, or the trained
    one beside the file), checked against ``variant``/``dataset``; None for no weights, "random",
    or where the variant is not known yet (a cardless ONNX file: its own error comes later)."""
    if weights is None or weights == "random" or not known:
        return None
    from .cards import card_for_weights

    return card_for_weights(weights, variant=variant, dataset=dataset, default_dataset=DEFAULT_DATASET)


def _official_cached(name: str) -> bool:
    from . import weights as official

    try:
        return official.is_official_name(name) and official.is_cached(official.get_official(name))
    except MeterEdgeError:
        return False


def export_for_bench(variant: str, dataset: str, *, weights: Optional[str] = None,
                     input_size: Any = None, notify: Optional[Callable[[str], None]] = None) -> Tuple[Path, str]:
    """The ONNX file for ``variant``/``dataset`` in :func:`models_dir`, exported once (needs torch).

    weights: a path or official name; "random" or None-with-no-cached-checkpoint = random init.
    An export of the official checkpoint that `infer --variant` would take
    (:func:`runtime.models.find_cached_model`: the cache, then ./export/) is used as it is, even
    where the checkpoint itself is not cached (a board that was given only the .onnx). Otherwise
    the file is :func:`runtime.models.cached_export_path`, whose name ends in the exporter's
    fingerprint: a file exported by other exporter code or another meter-edge version is never
    reused.
    Returns (path, weights label). Raises BackendUnavailableError when torch is missing (export
    on a host and pass --model on the device). ``notify`` gets a line for random init chosen
    for want of the cached checkpoint, and before an export.
    """
    from .cards import get_dataset
    from .sizes import parse_input_size
    from .variants import get_variant

    v = get_variant(variant).name
    ds = get_dataset(dataset).name
    size = parse_input_size(input_size) if input_size is not None else get_dataset(ds).input_size
    if (v != "test" and weights in (None, official_name(ds, v))
            and tuple(size) == tuple(get_dataset(ds).input_size)):
        found = find_cached_model(v, ds)  # the export `infer --variant` would take, checkpoint cached or not
        if found is not None:
            return found, official_name(ds, v)
    official_cached = v != "test" and _official_cached(official_name(ds, v))
    random_init = weights == "random" or (weights is None and not official_cached)
    if random_init:
        label, tag, w = RANDOM_INIT, "random", None
    elif weights is None:
        label = tag = official_name(ds, v)
        w = label
    else:
        w = weights
        if Path(str(weights)).expanduser().is_file():
            from .weights import sha256_file

            label, tag = str(weights), "w" + sha256_file(Path(str(weights)).expanduser())[:12]
        else:
            label = tag = str(weights)
    say = notify or (lambda line: None)
    out = cached_export_path(v, ds, size, tag)
    out_dir = out.parent
    if not out.is_file():
        import importlib.util

        if importlib.util.find_spec("torch") is None:  # refused before the random-init note: one line
            raise BackendUnavailableError("benchmarking --variant %s exports it first, which needs torch: export on "
                                          "a host (`meter-edge export`) and pass --model FILE.onnx here" % v)
    if random_init and weights is None and v != "test":
        say("%s is not cached: benchmarking random-init weights (speed and memory do not depend on them; "
            "`meter-edge weights fetch %s` for the official ones)" % (official_name(ds, v), official_name(ds, v)))
    if out.is_file():
        return out, label
    from .onnx_export import export_onnx

    from .atomic import make_cache_dir

    make_cache_dir(out_dir)
    say("exporting METER-%s (%s) to %s (once; later runs reuse it)" % (v, label, out))
    result = export_onnx(v, dataset=ds, weights=w, random_init=random_init, input_size=size, output=out,
                         overwrite=False)
    return Path(result.path), label


# The weights label of untrained weights (export_for_bench, the torch backend): "checkpoint" null in the report.
RANDOM_INIT = "random init"


def _summary_without_card(path: Optional[Path]) -> Dict[str, Any]:
    """ModelCard.summary's keys, None-filled (its path), for a model without a card."""
    from .cards import official_card

    out = dict.fromkeys(official_card(DEFAULT_VARIANT, DEFAULT_DATASET).summary())  # type: Dict[str, Any]
    out["path"] = str(path) if path else None
    return out


def model_facts(card, path: Optional[Path], variant: Optional[str], dataset: Optional[str],
                size: Optional[Sequence[int]], weights_label: Optional[str], *, count: bool = False,
                precision: Optional[str] = None) -> Dict[str, Any]:
    """The report's ``model``: ``card.summary(path)`` (the keys infer and eval give; None-filled
    without a card) with what this run says over it (``variant``, ``dataset``, ``size``,
    ``precision``, the ``weights_label``; random init is checkpoint None), then the model's
    size, parameters and MACs.

    With ``count`` and torch installed, parameters and MACs are counted with meter_edge.macs (a
    forward pass: torch is imported). Otherwise nothing imports torch: parameters come from the
    variant table, MACs from the card (counted at export; older cards have none), and the
    paper-convention MACs from the paper's table at the paper's input size, else None.
    ``macs_source`` says which.
    """
    out = card.summary(path) if card is not None else _summary_without_card(path)
    overrides = {"variant": variant, "dataset": dataset, "input_size": list(size) if size else None,
                 "precision": precision, "checkpoint": weights_label}  # type: Dict[str, Any]
    out.update((k, v) for k, v in overrides.items() if v is not None)
    if weights_label == RANDOM_INIT:
        out["checkpoint"] = None
    out.update(bytes=path.stat().st_size if path else None, params=None, macs_g=None, macs_paper_g=None,
               macs_source=None)
    variant, dataset = out["variant"], out["dataset"]
    if variant is None or size is None:
        return out
    import importlib.util

    torch_here = importlib.util.find_spec("torch") is not None
    if count and torch_here:
        from .info import model_info

        info = model_info(variant, dataset or DEFAULT_DATASET, size)
        out.update(params=info["params"], macs_g=info["macs_g"], macs_paper_g=info["macs_paper_g"],
                   macs_source="counted (meter_edge.macs)")
        return out
    from .variants import VARIANTS

    if variant in VARIANTS:
        out["params"] = VARIANTS[variant].params
    paper = None
    if dataset and _is_paper_size(dataset, size):
        from .paper import PAPER_MACS_G

        paper = PAPER_MACS_G.get(dataset, {}).get(variant)
    carded = card is not None and card.macs is not None and tuple(card.input_size) == tuple(size)
    if carded:
        out.update(macs_g=card.macs / 1e9, macs_paper_g=paper,
                   macs_source="model card (counted at export)" + ("" if paper is None else "; paper convention: paper table"))
    elif paper is not None:
        why = "not counted for an ONNX file" if torch_here else "torch not installed"
        out.update(macs_paper_g=paper, macs_source="paper table (%s)" % why)
    return out


def _child_env() -> Dict[str, str]:
    """The parent's environment; plus the folder holding this meter_edge when it is not a site
    folder (a source checkout), so the child runs the same code. A site folder is never put on
    PYTHONPATH: it would come before the standard library there."""
    import site

    env = dict(os.environ)
    root = Path(__file__).resolve().parents[1]
    sites = set()
    for d in list(getattr(site, "getsitepackages", lambda: [])()) + [site.getusersitepackages()]:
        try:
            sites.add(Path(d).resolve())
        except (OSError, RuntimeError):
            pass
    if root not in sites:
        env["PYTHONPATH"] = str(root) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# `python -m meter_edge.bench` without the current folder first on sys.path (where -m puts it):
# the child runs this meter_edge (see _child_env), not a copy that happens to be in the cwd.
CHILD_MAIN = ("import runpy, sys; del sys.path[0]; "
              "runpy.run_module('meter_edge.bench', run_name='__main__', alter_sys=True)")


def _run_child(spec: Dict[str, Any], timeout_s: Optional[float]) -> Dict[str, Any]:
    """Run the measurement in a fresh interpreter; map its error back to the same MeterEdgeError."""
    fd, result_path = tempfile.mkstemp(prefix="meter-edge-bench-", suffix=".json")
    os.close(fd)
    spec = dict(spec, result_path=result_path)
    try:
        try:
            proc = subprocess.run([sys.executable, "-c", CHILD_MAIN], input=json.dumps(spec).encode(),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=_child_env(),
                                  timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise UsageError("the benchmark did not finish within %s s: use fewer --runs" % timeout_s) from None
        try:
            with open(result_path) as f:
                text = f.read()
            result = json.loads(text) if text.strip() else None
        except (OSError, ValueError):
            result = None
    finally:
        if os.path.exists(result_path):
            os.unlink(result_path)
    if result is None:
        tail = proc.stderr.decode("utf-8", "replace").strip().splitlines()
        if proc.returncode < 0 and -proc.returncode == 9:
            raise BudgetExceededError("the benchmark process was killed (SIGKILL, usually out of memory): choose a "
                                      "smaller variant or free memory on the device")
        raise MeterEdgeError("the benchmark process failed (exit %s): %s" % (
            proc.returncode, tail[-1][:300] if tail else "no message"))
    if "error" in result:
        # What the libraries logged before the failure (TensorRT's build log, onnxruntime's warnings):
        # the messages point to it "above".
        sys.stderr.write(proc.stderr.decode("utf-8", "replace"))
        import meter_edge.errors as errors_mod

        cls = getattr(errors_mod, result["error"], MeterEdgeError)
        if not (isinstance(cls, type) and issubclass(cls, MeterEdgeError)):
            cls = MeterEdgeError
        raise cls(result["message"])
    return result


# ---------------------------------------------------------------------------------------------
# The measuring process (python -m meter_edge.bench, spec as JSON on stdin).


def _proc_field_mb(path: str, key: str) -> Optional[float]:
    """A ``key:  N kB`` line of a /proc file, in MB; None where the file or line is absent."""
    try:
        with open(path) as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def read_peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM) in MB; ru_maxrss where /proc is absent."""
    peak = _proc_field_mb("/proc/self/status", "VmHWM")
    if peak is not None:
        return peak
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / (1024.0 * 1024.0) if sys.platform == "darwin" else kb / 1024.0


def read_nvmap_mb() -> Optional[float]:
    """NvMapMemUsed of /proc/meminfo (GPU allocations on a Jetson, jetson.md [76]) or None."""
    return _proc_field_mb("/proc/meminfo", "NvMapMemUsed")


class _TorchRunner:
    """PyTorch METER behind the runner interface (imports torch: only in the measuring process)."""

    def __init__(self, variant: str, weights: Optional[str], threads: int) -> None:
        from .deps import require

        torch = require("torch", "--backend torch")
        torch.set_num_threads(int(threads))
        from .model import create_model

        self._torch = torch
        self.model = create_model(variant, weights=weights)
        self.input_name = "image"
        self.output_names = ["depth"]
        self.providers = ["torch-cpu"]

    def infer(self, feed: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        with self._torch.inference_mode():
            out = self.model(self._torch.from_numpy(feed[self.input_name]))
        return {"depth": out.numpy()}


def _measure(spec: Dict[str, Any]) -> Dict[str, Any]:
    budget = float(spec["budget_mb"])
    nvmap0 = read_nvmap_mb()

    def check(stage: str) -> None:  # the same count as the report's: resident plus nvmap where measured
        peak = read_peak_rss_mb()
        now = read_nvmap_mb() if nvmap0 is not None else None
        nvmap = now - nvmap0 if now is not None and nvmap0 is not None else None
        if budget_used_mb(peak, nvmap) > budget:
            raise BudgetExceededError(_over_budget_message(peak, int(budget), spec["profile_name"], stage, nvmap))

    engine = None
    backend = spec["backend"]
    if backend == "torch":
        runner = _TorchRunner(spec["variant"], spec.get("weights"), spec["threads"])
        shape = [1, 3] + [int(v) for v in spec["input_size"]]
    elif backend == "tensorrt":
        from .runtime.tensorrt import TensorRTRunner

        runner = TensorRTRunner(spec["model"], precision=spec["precision"], workspace=spec["workspace"],
                                cache_dir=spec.get("cache_dir"))
        shape = list(runner.input_shape)
        engine = {"path": str(runner.engine_path), "cache_hit": runner.cache_hit}
    else:
        from .runtime.backends import OnnxRuntimeRunner

        trt_kw = {}  # type: Dict[str, Any]
        if TRT_EP in spec["providers"]:  # the TensorRT EP's options come from the runner's one definition
            trt_kw = {"precision": spec["precision"], "workspace": spec["workspace"], "cache_dir": spec.get("cache_dir")}
        runner = OnnxRuntimeRunner(spec["model"], providers=spec["providers"], threads=spec["threads"], **trt_kw)
        if TRT_EP in spec["providers"] and TRT_EP not in runner.providers:  # ORT drops an EP it cannot create
            raise BackendUnavailableError(
                "onnxruntime could not create its %s and would run on %s instead: see onnxruntime's warning above "
                "(in Docker, run with --runtime nvidia -e NVIDIA_REQUIRE_JETPACK=csv-mounts=all so TensorRT's "
                "libraries are mounted)" % (TRT_EP, ", ".join(runner.providers) or "no provider"))
        if runner.trt_options is not None:
            engine = {"path": runner.trt_options["trt_engine_cache_path"], "cache_hit": runner.trt_engine_cached}
        shape = [int(d) if isinstance(d, int) else 1 for d in runner.input_shape]
    check("model loading")
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    feed = {runner.input_name: x}
    for _ in range(int(spec["warmup"])):
        runner.infer(feed)
        check("warm-up")
    lat = []  # type: List[float]
    clock = time.perf_counter
    for _ in range(int(spec["runs"])):
        t0 = clock()
        runner.infer(feed)
        lat.append((clock() - t0) * 1e3)
        check("the timed runs")  # outside the timed span
    nvmap1 = read_nvmap_mb()
    versions = {"python": platform.python_version(), "meter_edge": __version__,
                "numpy": np.__version__}  # type: Dict[str, Optional[str]]
    for mod in ("onnxruntime", "tensorrt", "torch"):
        if mod in sys.modules:
            versions[mod] = getattr(sys.modules[mod], "__version__", None)
    return {"latencies_ms": lat, "peak_rss_mb": read_peak_rss_mb(), "input_shape": shape,
            "providers": list(getattr(runner, "providers", [])), "torch_imported": "torch" in sys.modules,
            "engine": engine, "versions": versions,
            "engine_built": None if engine is None or engine["cache_hit"] is None else not engine["cache_hit"],
            "nvmap_mb": (nvmap1 - nvmap0) if nvmap0 is not None and nvmap1 is not None else None}


def _child_main() -> int:
    spec = json.loads(sys.stdin.read())
    try:
        result = _measure(spec)
    except MeterEdgeError as exc:
        result = {"error": type(exc).__name__, "message": str(exc)}
    except MemoryError:
        result = {"error": "BudgetExceededError",
                  "message": "the benchmark ran out of memory: choose a smaller variant or input size"}
    except Exception as exc:  # report it as one line; the parent turns it into a MeterEdgeError
        first = (str(exc).strip().splitlines() or [""])[0][:300]
        result = {"error": "MeterEdgeError", "message": "benchmark failed: %s: %s" % (type(exc).__name__, first)}
    with open(spec["result_path"], "w") as f:
        json.dump(result, f)
    return 0


def write_report(report: BenchReport, path: Union[str, Path], overwrite: bool = False) -> Path:
    """Write the report JSON to ``path`` atomically (temp file in the same folder, then rename).

    Raises OutputError when ``path`` is a folder, does not end in .json, exists (unless
    ``overwrite``), or its folder is missing or not writable. (run_benchmark's ``output`` checks
    the same before measuring.)"""
    p = check_output_file(path, overwrite=overwrite, option="--output", example="bench.json", suffixes=(".json",))
    return write_text_atomic(p, json.dumps(report.to_dict(include_latencies=True), indent=2) + "\n")


if __name__ == "__main__":
    sys.exit(_child_main())
