"""Inference backends as small runner objects (Polygraphy's idea, simplified). Torch-free.

A runner has ``input_name``, ``input_shape``, ``output_names``, ``providers`` and
``infer(feed) -> {name: array}``; it does not time itself (timing belongs to the benchmark).
``BACKENDS`` maps a backend name to a factory that imports its heavy dependency inside, so a
missing backend is an error with an install hint, never an ImportError at import time.
"""
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..cards import CARD_METADATA_KEY, ModelCard
from ..deps import require
from ..errors import BackendUnavailableError, InputError, OutputError, UsageError

# onnxruntime's names of its execution providers: the one definition (bench and tensorrt import them).
TRT_EP = "TensorrtExecutionProvider"
CUDA_EP = "CUDAExecutionProvider"
CPU_EP = "CPUExecutionProvider"
# Preference order when the user does not choose (issue: TensorRT, CUDA, CPU).
PROVIDER_PREFERENCE = (TRT_EP, CUDA_EP, CPU_EP)
PROVIDER_ALIASES = {"tensorrt": TRT_EP, "trt": TRT_EP, "cuda": CUDA_EP, "cpu": CPU_EP}
PROVIDER_NAMES = "cpu, cuda, tensorrt"  # what the messages offer (full onnxruntime names work too)


def available_providers() -> List[str]:
    ort = require("onnxruntime", "running an ONNX model")
    return list(ort.get_available_providers())


def provider_full_name(name: str) -> str:
    """``name`` as onnxruntime spells it: an alias (cpu, cuda, tensorrt, trt) or a full
    provider name such as CUDAExecutionProvider (any case). UsageError for an unknown name,
    listing the valid ones; checked before any session is made."""
    text = str(name).strip()
    full = PROVIDER_ALIASES.get(text.lower())
    if full is not None:
        return full
    ort = require("onnxruntime", "running an ONNX model")
    known = {p.lower(): p for p in ort.get_all_providers()}
    if text.lower() in known:
        return known[text.lower()]
    raise UsageError("unknown onnxruntime provider %r: choose from %s (available here: %s)"
                     % (text, PROVIDER_NAMES, ", ".join(provider_alias(p) for p in PROVIDER_PREFERENCE
                                                        if p in available_providers())))


def provider_list(names: Any) -> Optional[List[str]]:
    """``names`` as a list: a string is one name or a comma list ("cpu", "tensorrt,cuda"), as
    --provider takes it, not a sequence of one-letter names; None and empty stay None."""
    if names is None:
        return None
    if isinstance(names, str):
        names = names.split(",")
    out = [str(n).strip() for n in names if str(n).strip()]
    return out or None


def check_providers(names: Optional[Sequence[str]]) -> Optional[List[str]]:
    """Full onnxruntime names of ``names`` (see :func:`provider_full_name`), None for none given.
    Checked before any session: UsageError for an unknown name, BackendUnavailableError when none
    of them is available here. Unavailable ones among available ones are skipped by the session
    (:func:`choose_providers`), with a note."""
    names = provider_list(names)
    if not names:
        return None
    full = [provider_full_name(n) for n in names]
    select_providers(full, available_providers())  # raises when none is available
    return full


def provider_alias(full: str) -> str:
    """The short name of a provider (cpu, cuda, tensorrt), or its full name when it has none."""
    return next((k for k, v in PROVIDER_ALIASES.items() if v == full and k != "trt"), full)


def select_providers(requested: Sequence[str], available: Sequence[str]) -> Tuple[List[str], List[str]]:
    """(chosen, skipped) for an explicit list of full provider names, onnxruntime's own rule: in
    the order given, the ones available here (each once); CPU appended as the last fallback when
    available. BackendUnavailableError when none of ``requested`` is available."""
    chosen = []  # type: List[str]
    skipped = []  # type: List[str]
    for full in requested:
        target = chosen if full in available else skipped
        if full not in target:
            target.append(full)
    if not chosen:
        usable = [provider_alias(p) for p in PROVIDER_PREFERENCE if p in available]  # what --provider takes
        raise BackendUnavailableError(
            "%s available here (available: %s): pass %s, or on a Jetson install the onnxruntime-gpu wheel for "
            "JetPack (see Dockerfile.jetson)"
            % ("the onnxruntime provider %s is not" % provider_alias(skipped[0]) if len(skipped) == 1 else
               "none of the onnxruntime providers %s is" % ", ".join(provider_alias(p) for p in skipped),
               ", ".join(usable) or "none", "one of those" if len(usable) > 1 else "that one"))
    if CPU_EP not in chosen and CPU_EP in available:
        chosen.append(CPU_EP)
    return chosen, skipped


def skipped_providers_note(skipped: Sequence[str], chosen: Sequence[str]) -> Optional[str]:
    """The one note line for providers asked for but not available here, or None."""
    if not skipped:
        return None
    return ("onnxruntime provider%s %s %s not available here: using %s" % (
        "s" if len(skipped) > 1 else "", ", ".join(provider_alias(p) for p in skipped),
        "are" if len(skipped) > 1 else "is", ", ".join(provider_alias(p) for p in chosen)))


def choose_providers(requested: Optional[Sequence[str]] = None) -> List[str]:
    """Providers to use: ``requested`` (aliases cpu/cuda/tensorrt allowed) in that order, the ones
    available here (:func:`select_providers`), else every available one in PROVIDER_PREFERENCE
    order. CPU is always last as a fallback. UsageError for an unknown name,
    BackendUnavailableError when none of ``requested`` is available."""
    available = available_providers()
    requested = provider_list(requested)
    if requested:
        return select_providers([provider_full_name(n) for n in requested], available)[0]
    chosen = [p for p in PROVIDER_PREFERENCE if p in available]
    if CPU_EP not in chosen and CPU_EP in available:
        chosen.append(CPU_EP)
    return chosen


class OnnxRuntimeRunner:
    """An onnxruntime InferenceSession behind the runner interface.

    threads: intra-op threads (None: onnxruntime's default, one per physical core).
    provider_options: per-provider option dicts, used as given.
    session_config: onnxruntime session config entries, e.g.
    ``{"session.intra_op.allow_spinning": "0"}`` so idle worker threads sleep instead of spinning
    (stream mode: the other stages need those cores).

    TensorRT EP: when it is among the providers (a Jetson's onnxruntime-gpu: first by default)
    and ``provider_options`` has nothing for it, the runner gives it the defaults of
    :func:`meter_edge.runtime.tensorrt.ort_tensorrt_provider_options` (the one definition bench
    uses too): engine cache on, under $METER_EDGE_HOME/engines/ort-trt/<precision>-ws<MiB>mb/<model
    sha256> (``cache_dir`` replaces $METER_EDGE_HOME/engines), fp16 only when ``precision`` says so,
    which defaults to the model card's (an fp32 ONNX stays fp32 unless asked), workspace
    ``workspace`` bytes, default :func:`meter_edge.runtime.tensorrt.default_workspace` (the board
    profile's, else 512 MiB, not ORT's 1 GiB). ``precision``/``workspace``/``cache_dir`` have no
    effect without the TensorRT EP. ``trt_options`` holds what the EP got (None without it);
    ``trt_engine_cached`` whether its engine cache held an engine before the session was created
    (True: loaded, False: this session builds it; None without the EP).

    ``providers`` in the order given, the ones available here (onnxruntime's own rule): those
    skipped are in ``skipped_providers`` and ``provider_note`` (one line, for the caller's notes:
    infer, eval and check print it); none available is BackendUnavailableError.
    """

    name = "onnxruntime"

    def __init__(self, model_path: Union[str, Path], *, providers: Optional[Sequence[str]] = None,
                 threads: Optional[int] = None,
                 provider_options: Optional[Dict[str, Dict[str, Any]]] = None,
                 session_config: Optional[Dict[str, str]] = None, precision: Optional[str] = None,
                 workspace: Optional[int] = None, cache_dir: Optional[Union[str, Path]] = None) -> None:
        ort = require("onnxruntime", "running an ONNX model")
        path = Path(model_path)
        check_model_file(path)
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if threads is not None:
            opts.intra_op_num_threads = check_threads(threads)
            opts.inter_op_num_threads = 1
        for key, value in (session_config or {}).items():
            opts.add_session_config_entry(str(key), str(value))
        providers = provider_list(providers)
        chosen = choose_providers(providers)
        asked = [provider_full_name(n) for n in providers or ()]
        self.skipped_providers = [p for p in dict.fromkeys(asked) if p not in chosen]  # type: List[str]
        self.provider_note = skipped_providers_note(self.skipped_providers, chosen)  # the caller reports it
        provider_options = dict(provider_options or {})
        self.trt_options = None  # type: Optional[Dict[str, Any]]
        self.trt_engine_cached = None  # type: Optional[bool]
        if TRT_EP in chosen:
            if TRT_EP not in provider_options:
                provider_options[TRT_EP] = default_trt_ep_options(path, precision, workspace, cache_dir)
                cache = Path(provider_options[TRT_EP]["trt_engine_cache_path"])
                try:  # ORT creates only the last folder level itself
                    cache.mkdir(parents=True, exist_ok=True)
                except OSError as exc:
                    raise OutputError("cannot create the TensorRT engine cache %s (%s): set METER_EDGE_HOME to a "
                                      "writable folder" % (cache, exc.strerror or exc)) from None
            elif (precision, workspace, cache_dir) != (None, None, None):
                raise UsageError("give the TensorRT EP either provider_options or precision/workspace/cache_dir, "
                                 "not both")
            self.trt_options = dict(provider_options[TRT_EP])
            from .tensorrt import ort_trt_engine_cached

            self.trt_engine_cached = ort_trt_engine_cached(self.trt_options)  # before the session builds one
        plist = [(p, provider_options[p]) if p in provider_options else p for p in chosen]
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=plist)
        except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph/... types
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise InputError("%s is not a model onnxruntime can load (%s): re-export it with `meter-edge export`, or "
                             "copy it again if it was cut short" % (path, first[:200])) from None
        self.path = path
        self.threads = threads
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_shape = list(inp.shape)
        self.input_type = inp.type
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.providers = list(self.session.get_providers())

    def metadata(self) -> Dict[str, str]:
        return dict(self.session.get_modelmeta().custom_metadata_map)

    def infer(self, feed: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        outs = self.session.run(self.output_names, feed)
        return dict(zip(self.output_names, outs))


def default_trt_ep_options(model_path: Union[str, Path], precision: Optional[str] = None,
                           workspace: Optional[int] = None,
                           cache_dir: Optional[Union[str, Path]] = None) -> Dict[str, str]:
    """The TensorRT EP options a runner uses for ``model_path`` when the caller gave none:
    :func:`meter_edge.runtime.tensorrt.ort_tensorrt_provider_options` at ``precision`` (default
    the model card's, :func:`meter_edge.runtime.tensorrt.default_precision`) and ``workspace``
    (default :func:`meter_edge.runtime.tensorrt.default_workspace`), with the engine cache in a
    folder of its own for this file's content (its sha256)."""
    from ..weights import sha256_file
    from .tensorrt import default_precision, ort_tensorrt_provider_options

    prec = precision if precision is not None else default_precision(model_path)
    return ort_tensorrt_provider_options(prec, workspace, cache_dir, onnx_sha256=sha256_file(Path(model_path)))


def read_onnx_metadata(model_path: Union[str, Path]) -> Dict[str, str]:
    """The ``metadata_props`` of an ONNX file (where the model card lives), from a CPU session
    without graph optimizations (milliseconds for METER; for what must be known before the real
    session exists, e.g. the TensorRT EP's precision). {} for a file that is missing or not an
    ONNX model onnxruntime can load (the real session reports that properly)."""
    try:
        ort = require("onnxruntime", "running an ONNX model")
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        opts.log_severity_level = 4  # no warnings on stderr for a file the caller reports itself
        sess = ort.InferenceSession(str(model_path), opts, providers=[CPU_EP])
        return dict(sess.get_modelmeta().custom_metadata_map)
    except Exception:  # onnxruntime raises its own classes for unreadable files
        return {}


def _onnxruntime_factory(model_path, **kw):
    return OnnxRuntimeRunner(model_path, **kw)


def _tensorrt_factory(model_path, **kw):
    from .tensorrt import TensorRTRunner  # imports tensorrt inside; BackendUnavailableError if absent

    return TensorRTRunner(model_path, **kw)


BACKENDS = {
    "onnxruntime": _onnxruntime_factory,
    "tensorrt": _tensorrt_factory,
}  # type: Dict[str, Callable[..., Any]]


def create_runner(backend: str, model_path: Union[str, Path], **kwargs: Any):
    """A runner for ``model_path`` on ``backend`` (a key of BACKENDS)."""
    try:
        factory = BACKENDS[backend]
    except KeyError:
        raise UsageError("unknown backend %r: choose one of %s" % (backend, ", ".join(BACKENDS))) from None
    return factory(model_path, **kwargs)


def read_card(runner_or_metadata: Any, source: str = "model") -> Optional[ModelCard]:
    """The model card embedded in an ONNX file's metadata, or None when it has none."""
    meta = runner_or_metadata if isinstance(runner_or_metadata, dict) else runner_or_metadata.metadata()
    text = meta.get(CARD_METADATA_KEY)
    if text is None:
        return None
    return ModelCard.from_json(text, "model card in %s" % source)


def default_threads() -> int:
    """Cores this process may run on (its affinity mask, which containers and taskset narrow)."""
    from ..targets import available_cores  # the one definition (profiles and bench use it too)

    return available_cores()


def check_threads(threads: Any, option: str = "--threads") -> int:
    """``threads`` as an int in 1..cores available here (:func:`default_threads`), else
    UsageError. The one check of a thread count for infer, eval and bench, made before any
    session: onnxruntime starts every thread it is told to, and a huge count exhausts the
    process table. Torch-free and cheap (no onnxruntime import)."""
    from ..values import whole_number

    avail = default_threads()
    try:
        n = whole_number(threads, option)
    except UsageError:
        raise UsageError("%s %r is not a whole number in 1..%d (the cores available here)"
                         % (option, threads, avail)) from None
    if not 1 <= n <= avail:
        raise UsageError("%s %d is not in 1..%d (the cores available here)" % (option, n, avail))
    return n


def check_model_file(path: Union[str, Path], option: str = "--model") -> Path:
    """``path`` as an existing model file; InputError saying what is wrong (missing, a folder)."""
    p = Path(path)
    if p.is_dir():
        onnx = sorted(q.name for q in p.glob("*.onnx"))
        hint = ("pass the .onnx file inside it, e.g. %s %s" % (option, p / onnx[0]) if onnx
                else "pass the path of an exported .onnx file")
        raise InputError("model %s is a folder, not a model file: %s" % (p, hint))
    if not p.is_file():
        raise InputError("model %s does not exist: export one with `meter-edge export` or check the path" % p)
    return p
