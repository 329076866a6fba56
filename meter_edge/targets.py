"""Target profiles: what a deployment board offers, as validated frozen data. Torch-free, py3.8.

A profile is a TOML file (``profiles/<name>.toml`` in the repository, installed as the package
data ``meter_edge.profiles``; ``--profile`` also takes a path). Its facts come from
../shared/spec/jetson.md, with the source numbers in the files' comments. Loading checks every
key: an unknown or missing key, a wrong type or an impossible value is a ProfileError that
names the file, the key and the value.

Two values may be the string "auto" (used by the ``host`` profile): ``cpu.cores`` (the cores
this process may run on) and ``memory.total_mb`` (MemTotal from /proc/meminfo).
"""
import importlib.util
import os
import platform
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Set, Tuple, Union

from .cards import DATASET_NAMES, MIN_OPSET, PRECISIONS
from .errors import ProfileError
from .variants import VARIANT_NAMES

if sys.version_info >= (3, 11):
    import tomllib as _toml  # novermin (guarded: 3.11+ only)
else:  # pragma: no cover - exercised on the device (py3.8)
    try:
        import tomli as _toml
    except ImportError:  # tomli is a dependency below 3.11; a broken install gets one line
        _toml = None

KINDS = ("jetson", "host")
# What meter-edge can export and build (INT8 would need calibration), the variants and datasets
# a profile's paper_fps may name: the cards' and variants' own tables.
BUILD_PRECISIONS = PRECISIONS
KNOWN_VARIANTS = VARIANT_NAMES
KNOWN_DATASETS = DATASET_NAMES

_STR = (str,)
_INT = (int,)
_NUM = (int, float)

# The schema: section -> key -> (accepted types, required). ``None`` section = top level.
_SCHEMA = {
    None: {"name": (_STR, True), "description": (_STR, True), "kind": (_STR, True)},
    "cpu": {"cores": ((int, str), True), "type": (_STR, True), "max_mhz": (_INT, False)},
    "gpu": {"arch": (_STR, True), "cuda_cores": (_INT, True), "compute_capability": (_STR, True),
            "max_mhz": (_NUM, False)},
    "memory": {"total_mb": ((int, str), True), "budget_mb": (_INT, True), "budget_note": (_STR, False)},
    "power": {"mode": (_STR, True), "nvpmodel_id": (_INT, False), "paper_power": (_STR, False)},
    "software": {"jetpack": (_STR, True), "l4t": (_STR, True), "tensorrt": (_STR, True), "cuda": (_STR, True),
                 "cudnn": (_STR, True), "os": (_STR, True), "python_system": (_STR, True),
                 "python_runtime": (_STR, True)},
    "onnx": {"max_opset": (_INT, True)},
    "precision": {"supported": ((list,), True), "default": (_STR, True), "int8": ((bool,), True)},
    "detect": {"device_tree_model": ((list,), True)},
    "paper_fps": {"nyu": ((dict,), False), "kitti": ((dict,), False)},
}


@dataclass(frozen=True)
class Profile:
    """One target board (or the host), parsed from a TOML file.

    cpu_cores: cores a model process may use ("auto" resolved at load time).
    memory_budget_mb: the resident memory a model process may use on the board.
    precisions: what meter-edge can build for it, e.g. ("fp32", "fp16"); default_precision is used
    on the device. paper_fps: ((dataset, ((variant, fps), ...)), ...), see :meth:`paper_fps`.
    paper_power: the board's power consumption as the paper lists it (``power.paper_power``, e.g.
    "5 W" for the Nano; METER.tex says the TX1 and the Nano "have a power consumption of 10W and
    5W"), or None. It is not the setting the paper's fps were measured at: the paper does not say
    which nvpmodel mode it used, and ``power_mode`` (MAXN on the boards) is what the profile emulates.
    """

    name: str
    description: str
    kind: str
    source: str
    cpu_cores: int
    cpu_cores_auto: bool
    cpu_type: str
    cpu_max_mhz: Optional[int]
    gpu_arch: str
    cuda_cores: int
    compute_capability: str
    gpu_max_mhz: Optional[float]
    memory_total_mb: int
    memory_budget_mb: int
    budget_note: str
    power_mode: str
    nvpmodel_id: Optional[int]
    jetpack: str
    l4t: str
    tensorrt: str
    cuda: str
    cudnn: str
    os_name: str
    python_system: str
    python_runtime: str
    max_opset: int
    precisions: Tuple[str, ...]
    default_precision: str
    int8: bool
    device_tree_model: Tuple[str, ...]
    paper_fps_table: Tuple[Tuple[str, Tuple[Tuple[str, float], ...]], ...]
    paper_power: Optional[str] = None

    @property
    def is_jetson(self) -> bool:
        return self.kind == "jetson"

    def paper_fps(self, variant: str, dataset: str) -> Optional[float]:
        """The paper's fps for ``variant`` on ``dataset`` on this board, or None when it has none."""
        for ds, rows in self.paper_fps_table:
            if ds == dataset:
                for v, fps in rows:
                    if v == variant:
                        return fps
        return None

    def match_length(self, device_model: Optional[str]) -> int:
        """The length of this profile's longest board name found in ``device_model`` (0: none)."""
        text = (device_model or "").lower()
        return max([len(m) for m in self.device_tree_model if m and m.lower() in text] or [0])

    def matches_device(self, device_model: Optional[str]) -> bool:
        """True when ``device_model`` (/proc/device-tree/model) is one of this profile's boards and
        no bundled profile names it more specifically ("Jetson Nano 2GB" is not the 4 GB Nano)."""
        n = self.match_length(device_model)
        if n == 0:
            return False
        best = default_profile_name(device_model)
        return best in (self.name, "host") or load_profile(best).match_length(device_model) <= n

    def to_dict(self) -> Dict[str, Any]:
        """A JSON-ready view (for `meter-edge profiles show --json`)."""
        return {
            "name": self.name, "description": self.description, "kind": self.kind, "source": self.source,
            "cpu": {"cores": self.cpu_cores, "cores_auto": self.cpu_cores_auto, "type": self.cpu_type,
                    "max_mhz": self.cpu_max_mhz},
            "gpu": {"arch": self.gpu_arch, "cuda_cores": self.cuda_cores,
                    "compute_capability": self.compute_capability, "max_mhz": self.gpu_max_mhz},
            "memory": {"total_mb": self.memory_total_mb, "budget_mb": self.memory_budget_mb,
                       "budget_note": self.budget_note},
            "power": {"mode": self.power_mode, "nvpmodel_id": self.nvpmodel_id, "paper_power": self.paper_power},
            "software": {"jetpack": self.jetpack, "l4t": self.l4t, "tensorrt": self.tensorrt, "cuda": self.cuda,
                         "cudnn": self.cudnn, "os": self.os_name, "python_system": self.python_system,
                         "python_runtime": self.python_runtime},
            "onnx": {"max_opset": self.max_opset},
            "precision": {"supported": list(self.precisions), "default": self.default_precision, "int8": self.int8},
            "detect": {"device_tree_model": list(self.device_tree_model)},
            "paper_fps": {ds: dict(rows) for ds, rows in self.paper_fps_table},
        }


def profile_dirs() -> List[Path]:
    """Folders searched for ``<name>.toml``: the installed ``meter_edge.profiles`` package data,
    then the repository's ``profiles/`` (an editable install maps the same folder)."""
    dirs = []  # type: List[Path]
    try:
        spec = importlib.util.find_spec("meter_edge.profiles")
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.submodule_search_locations:
        dirs.extend(Path(p) for p in spec.submodule_search_locations)
    repo = Path(__file__).resolve().parents[1] / "profiles"
    dirs.append(repo)
    seen = []  # type: List[Path]
    for d in dirs:
        if d.is_dir() and d.resolve() not in [s.resolve() for s in seen]:
            seen.append(d)
    return seen


def list_profiles() -> List[str]:
    """Names of the bundled profiles, sorted."""
    names = set()
    for d in profile_dirs():
        names.update(p.stem for p in d.glob("*.toml"))
    return sorted(names)


def find_profile(name_or_path: Union[str, Path]) -> Path:
    """The TOML file for a profile name or path; ProfileError listing the known names if none."""
    text = str(name_or_path).strip()
    p = Path(text).expanduser()
    if text.endswith(".toml") or os.sep in text or p.is_file():
        if p.is_dir():
            raise ProfileError("profile %s is a folder: give a bundled name (%s) or a path to a .toml file"
                               % (p, ", ".join(list_profiles())))
        if not p.is_file():
            raise ProfileError("profile file %s does not exist: give a bundled name (%s) or a path to a .toml"
                               % (p, ", ".join(list_profiles())))
        return p
    for d in profile_dirs():
        candidate = d / ("%s.toml" % text.lower())
        if candidate.is_file():
            return candidate
    if p.is_dir():  # no bundled profile of that name, and a folder of it here (`--profile profiles`)
        raise ProfileError("profile %s is a folder: give a bundled name (%s) or a path to a .toml file"
                           % (p, ", ".join(list_profiles())))
    raise ProfileError("unknown profile %r: choose one of %s, or give a path to a .toml file"
                       % (text, ", ".join(list_profiles())))


def load_profile(name_or_path: Union[str, Path, "Profile"]) -> Profile:
    """Load and validate a profile by bundled name (``jetson-nano``) or path to a ``.toml``.

    Raises ProfileError (unknown name, missing file, bad TOML, unknown/missing key, wrong type,
    negative or impossible value), naming the file, the key and the value.
    """
    if isinstance(name_or_path, Profile):
        return name_or_path
    path = find_profile(name_or_path)
    if _toml is None:
        raise ProfileError("reading profiles needs tomli on Python < 3.11: pip install tomli")
    try:
        with open(str(path), "rb") as f:
            data = _toml.load(f)
    except OSError as exc:
        raise ProfileError("profile %s cannot be read (%s)" % (path, exc.strerror or exc)) from None
    except ValueError as exc:  # tomllib.TOMLDecodeError subclasses ValueError
        raise ProfileError("profile %s is not valid TOML (%s): fix the file" % (path, str(exc).splitlines()[0])) from None
    return parse_profile(data, str(path))


def parse_profile(data: Dict[str, Any], source: str) -> Profile:
    """Validate a parsed TOML mapping into a Profile (see :func:`load_profile`)."""
    _check_schema(data, source)

    def get(section: Optional[str], key: str, default: Any = None) -> Any:
        table = data if section is None else data.get(section, {})
        return table.get(key, default)

    def bad(key: str, value: Any, why: str) -> ProfileError:
        return ProfileError("profile %s: %s = %r %s" % (source, key, value, why))

    kind = get(None, "kind")
    if kind not in KINDS:
        raise bad("kind", kind, "is not a known kind: use one of %s" % ", ".join(KINDS))

    cores_raw = get("cpu", "cores")
    if isinstance(cores_raw, str):
        if cores_raw != "auto":
            raise bad("cpu.cores", cores_raw, "must be a positive integer or \"auto\"")
        cores, cores_auto = available_cores(), True
    else:
        if cores_raw < 1:
            raise bad("cpu.cores", cores_raw, "must be a positive integer (or \"auto\")")
        cores, cores_auto = int(cores_raw), False

    total_raw = get("memory", "total_mb")
    total_auto = isinstance(total_raw, str)
    if total_auto:
        if total_raw != "auto":
            raise bad("memory.total_mb", total_raw, "must be a positive integer (MB) or \"auto\"")
        total = host_memory_mb()
    else:
        if total_raw < 1:
            raise bad("memory.total_mb", total_raw, "must be a positive number of MB")
        total = int(total_raw)
    budget = get("memory", "budget_mb")
    budget_note = get("memory", "budget_note", "")
    if budget < 1:
        raise bad("memory.budget_mb", budget, "must be a positive number of MB")
    if total_auto and total == 0:  # no /proc/meminfo: the budget is all that is known
        total = budget
        budget_note = "%s; this machine's memory could not be read" % (budget_note or "budget")
    elif budget > total and total_auto:
        # A budget for "whatever machine this is" (the host profile) cannot be a mistake in the
        # file on a smaller machine, e.g. a 4 GB board: it is held to the machine's memory.
        budget_note = "%s; held to this machine's %d MB (the file says %d)" % (budget_note or "budget", total, budget)
        budget = total
    elif budget > total:
        raise bad("memory.budget_mb", budget, "is more than memory.total_mb = %d: lower the budget" % total)

    for key, section in (("cuda_cores", "gpu"), ("max_mhz", "cpu"), ("max_mhz", "gpu"), ("nvpmodel_id", "power")):
        value = get(section, key)
        if value is not None and value < 0:
            raise bad("%s.%s" % (section, key), value, "must not be negative")

    opset = get("onnx", "max_opset")
    if not 7 <= opset <= 30:
        raise bad("onnx.max_opset", opset, "is not an ONNX opset: use e.g. 13 for TensorRT 8.2")
    if opset < MIN_OPSET:  # no METER export fits: say so here, not an impossible --opset range at export
        raise bad("onnx.max_opset", opset, "is below %d, the lowest opset a METER export needs: this target cannot "
                  "take a METER export; raise it to %d or more if the target's parser takes it" % (MIN_OPSET, MIN_OPSET))

    supported = get("precision", "supported")
    if not supported or any(p not in BUILD_PRECISIONS for p in supported):
        raise bad("precision.supported", supported, "must list some of %s" % ", ".join(BUILD_PRECISIONS))
    default = get("precision", "default")
    if default not in supported:
        raise bad("precision.default", default, "is not in precision.supported = %r" % (supported,))

    models = get("detect", "device_tree_model")
    if any(not isinstance(m, str) or not m for m in models):
        raise bad("detect.device_tree_model", models, "must be a list of non-empty strings")

    fps_rows = []
    for ds in KNOWN_DATASETS:
        table = data.get("paper_fps", {}).get(ds)
        if table is None:
            continue
        rows = []
        for variant, fps in table.items():
            key = "paper_fps.%s.%s" % (ds, variant)
            if variant not in KNOWN_VARIANTS:
                raise bad(key, fps, "names an unknown variant: use %s" % ", ".join(KNOWN_VARIANTS))
            if isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps <= 0:
                raise bad(key, fps, "must be a positive number of frames per second")
            rows.append((variant, float(fps)))
        fps_rows.append((ds, tuple(rows)))

    paper_power = get("power", "paper_power")
    if paper_power is not None and not paper_power.strip():
        raise bad("power.paper_power", paper_power, "must not be empty: give the board's power as the paper lists "
                  "it, e.g. \"5 W\"")
    if paper_power is not None and not fps_rows:
        raise bad("power.paper_power", paper_power, "is the board's power as the paper lists it beside its fps, but "
                  "the profile has no [paper_fps]: add the paper's fps or remove power.paper_power")

    name = get(None, "name")
    if not name.strip():
        raise bad("name", name, "must not be empty")
    gpu_mhz = get("gpu", "max_mhz")
    return Profile(
        name=name, description=get(None, "description"), kind=kind, source=source,
        cpu_cores=cores, cpu_cores_auto=cores_auto, cpu_type=get("cpu", "type"), cpu_max_mhz=get("cpu", "max_mhz"),
        gpu_arch=get("gpu", "arch"), cuda_cores=get("gpu", "cuda_cores"),
        compute_capability=get("gpu", "compute_capability"),
        gpu_max_mhz=float(gpu_mhz) if gpu_mhz is not None else None,
        memory_total_mb=total, memory_budget_mb=int(budget), budget_note=budget_note,
        power_mode=get("power", "mode"), nvpmodel_id=get("power", "nvpmodel_id"),
        jetpack=get("software", "jetpack"), l4t=get("software", "l4t"), tensorrt=get("software", "tensorrt"),
        cuda=get("software", "cuda"), cudnn=get("software", "cudnn"), os_name=get("software", "os"),
        python_system=get("software", "python_system"), python_runtime=get("software", "python_runtime"),
        max_opset=opset, precisions=tuple(supported), default_precision=default,
        int8=get("precision", "int8"), device_tree_model=tuple(models), paper_fps_table=tuple(fps_rows),
        paper_power=paper_power,
    )


def _type_names(types: Tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "a table",
             bool: "true/false"}
    return " or ".join(names.get(t, t.__name__) for t in types)


def _check_schema(data: Dict[str, Any], source: str) -> None:
    """Unknown keys, missing keys and wrong types, each one line naming file, key and value."""
    sections = [s for s in _SCHEMA if s is not None]
    for key in data:
        if key not in _SCHEMA[None] and key not in sections:
            raise ProfileError("profile %s: unknown key %r = %r: known keys are %s, sections [%s]" % (
                source, key, data[key], ", ".join(_SCHEMA[None]), "], [".join(sections)))
    for section, keys in _SCHEMA.items():
        if section is None:
            table = data
        else:
            table = data.get(section)
            if table is None:
                if section == "paper_fps":
                    continue
                raise ProfileError("profile %s: missing section [%s]: add it (see profiles/jetson-nano.toml)"
                                   % (source, section))
            if not isinstance(table, dict):
                raise ProfileError("profile %s: %s = %r must be a table [%s]" % (source, section, table, section))
            for key in table:
                if key not in keys:
                    raise ProfileError("profile %s: unknown key %s.%s = %r: known keys in [%s] are %s"
                                       % (source, section, key, table[key], section, ", ".join(keys)))
        for key, (types, required) in keys.items():
            full = key if section is None else "%s.%s" % (section, key)
            if key not in table:
                if required:
                    raise ProfileError("profile %s: missing key %s: add it (see profiles/jetson-nano.toml)"
                                       % (source, full))
                continue
            value = table[key]
            # bool is an int in Python; a core count of `true` is still a wrong type.
            wrong_bool = isinstance(value, bool) and bool not in types
            if wrong_bool or not isinstance(value, types):
                raise ProfileError("profile %s: %s = %r has the wrong type: it must be %s"
                                   % (source, full, value, _type_names(types)))


def available_cores() -> int:
    """Cores this process may run on (affinity mask, which containers and taskset narrow)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


# The widest vector extension a CPU flag names, widest first: onnxruntime's CPU kernels (and so
# which graph is fastest) depend on it, e.g. NCHWc convs in blocks of 16 channels on AVX-512, 8 on AVX2.
SIMD_FLAGS = (("avx512f", "AVX-512"), ("avx2", "AVX2"), ("avx", "AVX"), ("sse4_2", "SSE4.2"),
              ("sve", "SVE"), ("asimd", "NEON"))


def host_cpu(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name and its widest vector extension, e.g. "AMD EPYC, AVX2" or "Intel(R)
    Xeon(R) Platinum 8481C, AVX-512" (from ``cpuinfo``; an aarch64 board's file names no model,
    so its "CPU part" is quoted). "?" for what cannot be read."""
    name, flags, part = None, set(), None  # type: Optional[str], Set[str], Optional[str]
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if key == "model name" and name is None:
                    name = value.strip()
                elif key in ("flags", "features") and not flags:
                    flags = set(value.split())
                elif key == "cpu part" and part is None:
                    part = value.strip()
    except OSError:
        pass
    simd = next((label for flag, label in SIMD_FLAGS if flag in flags), None)
    name = name or (platform.processor() or None) or ("CPU part %s" % part if part else "?")
    return "%s, %s" % (name, simd) if simd else name


def host_memory_mb() -> int:
    """MemTotal from /proc/meminfo in MB (0 when unreadable)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) // 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


# The board's model string (as /proc/device-tree/model gives it), for where that file cannot be
# read: Docker masks /sys/firmware, so inside a container only the nv_tegra_release fallback is left.
JETSON_MODEL_ENV = "METER_EDGE_JETSON_MODEL"
# What detect_jetson returns on an L4T system whose board it cannot name (the nv_tegra_release fallback).
UNKNOWN_JETSON = "NVIDIA Jetson"


def jetson_model_env() -> Optional[str]:
    """$METER_EDGE_JETSON_MODEL as given (stripped), or None when unset or empty."""
    return os.environ.get(JETSON_MODEL_ENV, "").strip() or None


def jetson_model_env_ignored() -> bool:
    """True when $METER_EDGE_JETSON_MODEL is set on a machine that is not aarch64 (every Jetson
    is): :func:`detect_jetson` ignores it there, so an x86 host never passes for a board."""
    return jetson_model_env() is not None and platform.machine() != "aarch64"


def detect_jetson() -> Optional[str]:
    """The board's model string when this is a Jetson (L4T), else None.

    Reads $METER_EDGE_JETSON_MODEL first (:data:`JETSON_MODEL_ENV`, set where /proc/device-tree is
    hidden, as in a Docker container; honoured only on an aarch64 machine, see
    :func:`jetson_model_env_ignored`), then /proc/device-tree/model (e.g. "NVIDIA Jetson Nano
    Developer Kit"), and falls back to /etc/nv_tegra_release, which every L4T image carries (also
    inside l4t-base containers) but which does not name the board: "NVIDIA Jetson (L4T ...)", see
    :func:`jetson_model_unknown`.
    """
    override = jetson_model_env()
    if override and not jetson_model_env_ignored():
        return override
    model = None
    try:
        with open("/proc/device-tree/model", "rb") as f:
            model = f.read().decode("utf-8", "replace").strip("\x00 \n")
    except OSError:
        model = None
    if model and ("jetson" in model.lower() or "tegra" in model.lower()):
        return model
    if os.path.exists("/etc/nv_tegra_release"):
        try:
            with open("/etc/nv_tegra_release") as f:
                first = f.readline().strip()
        except OSError:
            first = ""
        release = first.lstrip("# ").split(",")[0]
        return model or ("%s (L4T %s)" % (UNKNOWN_JETSON, release) if first else UNKNOWN_JETSON)
    return None


def jetson_model_unknown(device_model: Optional[str]) -> bool:
    """True when ``device_model`` is :func:`detect_jetson`'s fallback: a Jetson whose board is not
    known (no /proc/device-tree/model and no $METER_EDGE_JETSON_MODEL)."""
    return bool(device_model) and (device_model == UNKNOWN_JETSON or
                                   device_model.startswith(UNKNOWN_JETSON + " (L4T "))


def default_profile_name(device_model: Optional[str] = None) -> str:
    """The bundled profile whose boards match ``device_model`` (detected when None), else "host"."""
    model = device_model if device_model is not None else detect_jetson()
    if model:
        # The most specific match first: "Jetson Nano 2GB" must not pick the 4 GB profile.
        best = (0, "host")
        for name in list_profiles():
            try:
                n = load_profile(name).match_length(model)
            except ProfileError:
                continue
            if n > best[0]:
                best = (n, name)
        return best[1]
    return "host"
