"""Target profiles: the bundled files, lookup by name and path, and every kind of bad file."""
import dataclasses
import io
import json
import os
import platform
import re
from pathlib import Path

import pytest

import meter_edge.targets as targets
from meter_edge.errors import ProfileError
from meter_edge.targets import (Profile, available_cores, default_profile_name, host_cpu, host_memory_mb, list_profiles,
                                load_profile, profile_dirs)

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
PAPER = json.loads((SHARED / "spec" / "paper_results.json").read_text())
NANO_TOML = (REPO / "profiles" / "jetson-nano.toml").read_text()
JETSON_MD = (SHARED / "spec" / "jetson.md").read_text()


def _spec_table(heading, first_column):
    """{field: [cells]} of the markdown table under ``heading`` in spec/jetson.md (field = first cell)."""
    text = JETSON_MD[JETSON_MD.index(heading):]
    rows = {}
    for line in text.splitlines()[1:]:
        if line.startswith("#"):
            break
        if line.startswith("|") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            rows[cells[0]] = cells[1:]
    assert first_column in rows, (heading, sorted(rows))
    return rows


def _first_int(pattern, text):
    return int(re.search(pattern, text).group(1))


def test_bundled_profiles_are_listed_and_load():
    assert list_profiles() == ["host", "jetson-nano", "jetson-nano-2gb", "jetson-orin-nano", "jetson-tx1"]
    for name in list_profiles():
        p = load_profile(name)
        assert isinstance(p, Profile) and p.name == name
        assert p.memory_budget_mb <= p.memory_total_mb
        assert p.default_precision in p.precisions


def test_jetson_nano_facts_from_jetson_md():
    # The numbers are read from ../shared/spec/jetson.md (and the paper's memory note), not copied here.
    hw = _spec_table("### 1.1 Legacy targets", "CPU")                  # columns: TX1, Nano 4GB, Nano 2GB
    stack = _spec_table("## 2. Last software stack", "4.6.1")         # JetPack -> L4T, TRT, cuDNN, CUDA
    modern = _spec_table("### 1.3 Modern comparison targets", "CPU")  # columns: Xavier NX, Orin Nano
    opsets = re.search(r"parser \"supports operators up to Opset (\d+)\"; 8\.4\+ goes up to (\d+)", JETSON_MD)
    budget_mb = int(float(re.search(r"less than ([\d.]+) GB", PAPER["memory_note"]).group(1)) * 1000)
    for col, name in ((0, "jetson-tx1"), (1, "jetson-nano")):
        p = load_profile(name)
        assert p.cpu_cores == _first_int(r"^(\d+)×", hw["CPU"][col])
        assert (p.gpu_arch, p.cuda_cores) == (hw["GPU"][col].split(",")[0],
                                              _first_int(r"(\d+) CUDA cores", hw["GPU"][col]))
        assert p.compute_capability == hw["Compute capability"][col].split()[0]
        assert p.memory_total_mb == _first_int(r"RAM x/(\d+)MB", hw["Memory the OS sees"][col])  # tegrastats
        assert p.cpu_max_mhz == _first_int(r"(?:@|^)(\d{4})", hw["CPU max clock"][col])
        assert p.memory_budget_mb == budget_mb                              # the paper's "< 2.1 GB"
        assert (p.tensorrt, p.cudnn, p.cuda) == tuple(stack["4.6.1"][1:4])
        assert p.max_opset == int(opsets.group(1))
        assert p.python_system == re.search(r"System Python is \*\*3\.6\*\*, actually (3\.6\.\d+)", JETSON_MD).group(1)
        assert "**INT8 is not supported.**" in JETSON_MD and p.int8 is False
    p = load_profile("jetson-nano")
    assert (p.cpu_cores, p.cuda_cores, p.compute_capability, p.memory_total_mb) == (4, 128, "5.3", 3964)  # parsed
    assert p.precisions == ("fp32", "fp16") and p.default_precision == "fp16"   # meter-edge's choice: FP16 on sm_53
    assert p.python_runtime == "3.8"                                             # the runtime's, not a board fact
    orin = load_profile("jetson-orin-nano")
    assert orin.cpu_cores == _first_int(r"^(\d+)×", modern["CPU"][1])
    assert orin.compute_capability == modern["Compute capability"][1].split()[0]
    assert orin.max_opset == int(opsets.group(2)) and orin.int8 is modern["INT8"][1].startswith("yes")


@pytest.mark.parametrize("board", ["jetson-tx1", "jetson-nano"])
def test_paper_fps_match_paper_results(board):
    p = load_profile(board)
    for ds, rows in PAPER["fps"][board].items():
        for variant, fps in rows.items():
            assert p.paper_fps(variant, ds) == pytest.approx(fps)
    assert p.paper_fps("test", "nyu") is None


def test_boards_without_paper_figures():
    assert load_profile("jetson-nano-2gb").paper_fps("xxs", "nyu") is None
    assert load_profile("host").paper_fps("xxs", "nyu") is None


def test_the_papers_board_power_is_one_fact_of_each_profile_with_paper_fps():
    # METER.tex, "Performance evaluation": the TX1 and the Nano "have a power consumption of 10W and 5W".
    # That is the boards' power as the paper lists it, not the mode its fps were measured in (not given).
    powers = {n: load_profile(n).paper_power for n in list_profiles()}
    assert powers == {"host": None, "jetson-nano": "5 W", "jetson-nano-2gb": None, "jetson-orin-nano": None,
                      "jetson-tx1": "10 W"}
    assert all(bool(load_profile(n).paper_fps_table) == (m is not None) for n, m in powers.items())
    power = load_profile("jetson-nano").to_dict()["power"]
    assert power["paper_power"] == "5 W" and "paper_mode" not in power
    # The profile emulates MAXN (mode 0, 4 cores); the Nano's 5 W mode is nvpmodel mode 1 (spec/jetson.md 1.2).
    nano = load_profile("jetson-nano")
    assert nano.nvpmodel_id == 0 and nano.cpu_cores == 4 and nano.power_mode.startswith("MAXN")
    assert load_profile("jetson-tx1").nvpmodel_id == 0


def test_the_default_opset_is_the_highest_every_board_parses():
    # issue 3: "the highest opset every supported target parses" (TensorRT 8.2 on JetPack 4.6: 13)
    from meter_edge.cards import DEFAULT_OPSET

    boards = [load_profile(n) for n in list_profiles() if load_profile(n).is_jetson]
    assert len(boards) >= 3 and DEFAULT_OPSET == min(b.max_opset for b in boards) == 13


def test_host_profile_is_this_machine():
    p = load_profile("host")
    assert p.kind == "host" and not p.is_jetson
    assert p.cpu_cores_auto and p.cpu_cores == available_cores()
    assert p.memory_total_mb == host_memory_mb() > 100
    assert p.precisions == ("fp32",) and p.cuda_cores == 0


def test_host_profile_budget_is_held_to_a_smaller_machine(monkeypatch):
    # A 4 GB Jetson reports MemTotal 3964 MB: the host profile's 4096 MB budget, meant for "this
    # machine", is held to it instead of refusing the profile (and with it `profiles list`).
    import meter_edge.targets as targets

    monkeypatch.setattr(targets, "host_memory_mb", lambda: 3964)
    p = load_profile("host")
    assert (p.memory_total_mb, p.memory_budget_mb) == (3964, 3964)
    assert p.budget_note.endswith("; held to this machine's 3964 MB (the file says 4096)")
    monkeypatch.setattr(targets, "host_memory_mb", lambda: 0)       # no /proc/meminfo
    p = load_profile("host")
    assert (p.memory_total_mb, p.memory_budget_mb) == (4096, 4096)
    assert p.budget_note.endswith("; this machine's memory could not be read")
    monkeypatch.setattr(targets, "host_memory_mb", lambda: 64000)
    assert load_profile("host").memory_budget_mb == 4096


def test_profile_is_frozen_and_round_trips_to_dict():
    p = load_profile("jetson-nano")
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.memory_budget_mb = 1  # type: ignore[misc]
    d = p.to_dict()
    assert d["memory"]["budget_mb"] == 2100 and d["paper_fps"]["kitti"]["xxs"] == 15.1
    json.dumps(d)


def test_load_by_path_and_name_is_the_same(tmp_path):
    f = tmp_path / "my-board.toml"
    f.write_text(NANO_TOML.replace('name = "jetson-nano"', 'name = "my-board"'))
    p = load_profile(str(f))
    assert p.name == "my-board" and p.source == str(f)
    assert dataclasses.replace(p, name="jetson-nano", source="") == dataclasses.replace(
        load_profile("jetson-nano"), source="")


def test_profiles_folder_found_as_package_data():
    dirs = profile_dirs()
    assert any((d / "jetson-nano.toml").is_file() for d in dirs)


def test_unknown_profile_lists_known_names():
    with pytest.raises(ProfileError, match=r"unknown profile 'jetson-xavier': choose one of host, jetson-nano"):
        load_profile("jetson-xavier")
    with pytest.raises(ProfileError, match=r"profile file .*nothere.toml does not exist"):
        load_profile("nothere.toml")
    with pytest.raises(ProfileError, match=r"^profile %s is a folder: give a bundled name \(host, .*\) or a path to a "
                                           r"\.toml file$" % (REPO / "profiles")):
        load_profile(str(REPO / "profiles") + "/")


def test_a_folder_named_without_a_slash_is_said_to_be_a_folder(tmp_path, monkeypatch):
    (tmp_path / "profiles").mkdir()
    monkeypatch.chdir(tmp_path)                                          # `--profile profiles` in the repo root
    with pytest.raises(ProfileError, match=r"^profile profiles is a folder: give a bundled name"):
        load_profile("profiles")
    assert load_profile("jetson-nano").name == "jetson-nano"            # a bundled name still wins


BAD = [
    # (edit of the nano file, key named in the message, value named in the message)
    (lambda t: 'board_rev = "A02"\n' + t, "unknown key 'board_rev'", "'A02'"),
    (lambda t: t.replace("[cpu]\n", "[cpu]\nthreads = 8\n"), "cpu.threads", "8"),
    (lambda t: t.replace("max_opset = 13", ""), "onnx.max_opset", "missing key"),
    (lambda t: t.replace("[onnx]\n", "[notonnx]\n"), "notonnx", "unknown key"),
    (lambda t: t.replace("cores = 4 ", 'cores = "four" '), "cpu.cores", "'four'"),
    (lambda t: t.replace("cores = 4 ", "cores = true "), "cpu.cores", "True"),
    (lambda t: t.replace("cores = 4 ", "cores = -4 "), "cpu.cores", "-4"),
    (lambda t: t.replace("budget_mb = 2100", "budget_mb = -1"), "memory.budget_mb", "-1"),
    (lambda t: t.replace("budget_mb = 2100", "budget_mb = 5000"), "memory.budget_mb", "5000"),
    (lambda t: t.replace("budget_mb = 2100", 'budget_mb = "2100"'), "memory.budget_mb", "'2100'"),
    (lambda t: t.replace('supported = ["fp32", "fp16"]', 'supported = ["fp32", "int4"]'), "precision.supported",
     "int4"),
    (lambda t: t.replace('default = "fp16"', 'default = "fp64"'), "precision.default", "'fp64'"),
    (lambda t: t.replace("max_opset = 13", "max_opset = 3"), "onnx.max_opset", "3"),
    (lambda t: t.replace("max_opset = 13", "max_opset = 10"), "onnx.max_opset = 10 is below 11, the lowest opset a "
     "METER export needs: this target cannot take a METER export", "raise it to 11"),
    (lambda t: t.replace("xxs = 23.2", "xxl = 23.2"), "paper_fps.nyu.xxl", "23.2"),
    (lambda t: t.replace("xxs = 23.2", "xxs = -23.2"), "paper_fps.nyu.xxs", "-23.2"),
    (lambda t: t.replace('kind = "jetson"', 'kind = "phone"'), "kind", "'phone'"),
    (lambda t: t.replace('paper_power = "5 W"', 'paper_power = " "'), "power.paper_power", "must not be empty"),
    (lambda t: t.replace('paper_power = "5 W"', "paper_power = 5"), "power.paper_power", "wrong type"),
    (lambda t: t[:t.index("# The paper's fps")], "power.paper_power", "has no [paper_fps]"),
    (lambda t: t.replace('paper_power = "5 W"', 'paper_mode = "5 W"'), "unknown key power.paper_mode", "'5 W'"),
]


@pytest.mark.parametrize("edit,key,value", BAD)
def test_bad_profile_names_file_key_and_value(tmp_path, edit, key, value):
    f = tmp_path / "bad.toml"
    f.write_text(edit(NANO_TOML))
    with pytest.raises(ProfileError) as err:
        load_profile(f)
    msg = str(err.value)
    assert "\n" not in msg
    assert str(f) in msg and key in msg and value in msg


def test_missing_section_and_bad_toml(tmp_path):
    f = tmp_path / "nomem.toml"
    start = NANO_TOML.index("[memory]")
    end = NANO_TOML.index("[power]")
    f.write_text(NANO_TOML[:start] + NANO_TOML[end:])
    with pytest.raises(ProfileError, match=r"nomem.toml: missing section \[memory\]"):
        load_profile(f)
    g = tmp_path / "broken.toml"
    g.write_text("name = \n")
    with pytest.raises(ProfileError, match=r"broken.toml is not valid TOML"):
        load_profile(g)


@pytest.mark.parametrize("model,expected", [
    ("NVIDIA Jetson Nano Developer Kit", "jetson-nano"),
    ("NVIDIA Jetson Nano 2GB Developer Kit", "jetson-nano-2gb"),
    ("NVIDIA Jetson TX1", "jetson-tx1"),
    ("NVIDIA Jetson Orin Nano Developer Kit", "jetson-orin-nano"),
    ("", "host"),
])
def test_default_profile_from_device_tree_model(model, expected):
    assert default_profile_name(model) == expected


@pytest.mark.parametrize("model,expected", [
    ("NVIDIA Jetson Nano 2GB Developer Kit", ["jetson-nano-2gb"]),  # not also the 4 GB Nano (bench on_board)
    ("NVIDIA Jetson Nano Developer Kit", ["jetson-nano"]),
    ("NVIDIA Jetson TX1", ["jetson-tx1"]),
    ("", []),
])
def test_a_board_matches_only_its_most_specific_profile(model, expected):
    assert [n for n in list_profiles() if load_profile(n).matches_device(model)] == expected


# --- detect_jetson: /proc/device-tree/model, the nv_tegra_release fallback, METER_EDGE_JETSON_MODEL ------------

NV_TEGRA_RELEASE = ("# R32 (release), REVISION: 7.1, GCID: 29818004, BOARD: t210ref, EABI: aarch64, "
                    "DATE: Sat Feb 19 17:05:08 UTC 2022\n")


@pytest.fixture
def board_files(monkeypatch):
    """Stand-in /proc/device-tree/model and /etc/nv_tegra_release: set ``files[path] = content``
    (bytes or str); a path not in it does not exist."""
    files = {}
    real_open, real_exists = open, os.path.exists
    watched = ("/proc/device-tree/model", "/etc/nv_tegra_release")

    def fake_open(path, mode="r", *a, **k):
        if path not in watched:
            return real_open(path, mode, *a, **k)
        if path not in files:
            raise FileNotFoundError(2, "No such file or directory", path)
        data = files[path]
        return io.BytesIO(data) if "b" in mode else io.StringIO(data)

    monkeypatch.setattr(targets, "open", fake_open, raising=False)  # the module's own name, not builtins
    monkeypatch.setattr(targets.os.path, "exists", lambda p: p in files if p in watched else real_exists(p))
    monkeypatch.delenv(targets.JETSON_MODEL_ENV, raising=False)
    return files


def test_detect_jetson_reads_the_device_tree_model_without_its_nul(board_files):
    board_files["/proc/device-tree/model"] = b"NVIDIA Jetson Nano Developer Kit\x00"   # as the kernel gives it
    board_files["/etc/nv_tegra_release"] = NV_TEGRA_RELEASE
    assert targets.detect_jetson() == "NVIDIA Jetson Nano Developer Kit"
    assert not targets.jetson_model_unknown(targets.detect_jetson())
    assert default_profile_name() == "jetson-nano" and load_profile("jetson-nano").matches_device(
        targets.detect_jetson())


def test_detect_jetson_falls_back_to_nv_tegra_release_without_naming_the_board(board_files):
    # Docker masks /sys/firmware: only nv_tegra_release is left, and "t210ref" is both the Nano and the TX1.
    board_files["/etc/nv_tegra_release"] = NV_TEGRA_RELEASE
    model = targets.detect_jetson()
    assert model == "NVIDIA Jetson (L4T R32 (release))" and targets.jetson_model_unknown(model)
    assert default_profile_name() == "host" and not load_profile("jetson-nano").matches_device(model)
    board_files["/etc/nv_tegra_release"] = ""
    assert targets.detect_jetson() == "NVIDIA Jetson" and targets.jetson_model_unknown("NVIDIA Jetson")


def test_the_environment_names_the_board_first(board_files, monkeypatch):
    monkeypatch.setattr(targets.platform, "machine", lambda: "aarch64")   # every Jetson
    board_files["/etc/nv_tegra_release"] = NV_TEGRA_RELEASE          # the container: no device tree
    monkeypatch.setenv("METER_EDGE_JETSON_MODEL", "NVIDIA Jetson Nano Developer Kit")
    assert targets.JETSON_MODEL_ENV == "METER_EDGE_JETSON_MODEL"
    assert targets.detect_jetson() == "NVIDIA Jetson Nano Developer Kit"
    assert default_profile_name() == "jetson-nano" and not targets.jetson_model_unknown(targets.detect_jetson())
    board_files["/proc/device-tree/model"] = b"NVIDIA Jetson TX1\x00"   # read first even where the file exists
    assert targets.detect_jetson() == "NVIDIA Jetson Nano Developer Kit"
    monkeypatch.setenv("METER_EDGE_JETSON_MODEL", "NVIDIA Jetson TX1\n")
    assert targets.detect_jetson() == "NVIDIA Jetson TX1"
    monkeypatch.setenv("METER_EDGE_JETSON_MODEL", "")                 # empty: not set
    assert targets.detect_jetson() == "NVIDIA Jetson TX1"


@pytest.mark.parametrize("machine", ["x86_64", "AMD64", "armv7l", ""])
def test_the_environment_is_ignored_on_a_machine_that_is_not_aarch64(board_files, monkeypatch, machine):
    monkeypatch.setattr(targets.platform, "machine", lambda: machine)
    monkeypatch.setenv("METER_EDGE_JETSON_MODEL", "NVIDIA Jetson Nano Developer Kit")
    assert targets.detect_jetson() is None and default_profile_name() == "host"
    assert targets.jetson_model_env_ignored()
    monkeypatch.setattr(targets.platform, "machine", lambda: "aarch64")
    assert targets.detect_jetson() == "NVIDIA Jetson Nano Developer Kit" and not targets.jetson_model_env_ignored()
    monkeypatch.setattr(targets.platform, "machine", lambda: machine)
    monkeypatch.delenv("METER_EDGE_JETSON_MODEL")
    assert not targets.jetson_model_env_ignored()


def test_detect_jetson_on_a_host(board_files):
    assert targets.detect_jetson() is None and default_profile_name() == "host"
    assert not targets.jetson_model_unknown(None)
    board_files["/proc/device-tree/model"] = b"Raspberry Pi 4 Model B Rev 1.4\x00"   # a device tree, not a Jetson
    assert targets.detect_jetson() is None


def test_host_cpu_names_the_model_and_the_widest_vector_extension(tmp_path):
    # benchmark results quote it: which graph is fastest under onnxruntime depends on it
    xeon = tmp_path / "xeon"
    xeon.write_text("processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz\n"
                    "flags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512bw\n\nprocessor\t: 1\n"
                    "model name\t: Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz\nflags\t\t: fpu\n")
    epyc = tmp_path / "epyc"
    epyc.write_text("model name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx fma avx2\n")
    nano = tmp_path / "nano"   # an aarch64 board's file: no model name, "Features", "CPU part"
    nano.write_text("processor\t: 0\nBogoMIPS\t: 38.40\nFeatures\t: fp asimd evtstrm aes crc32\n"
                    "CPU implementer\t: 0x41\nCPU part\t: 0xd07\n")
    assert host_cpu(str(xeon)) == "Intel(R) Xeon(R) Platinum 8481C CPU @ 2.70GHz, AVX-512"
    assert host_cpu(str(epyc)) == "AMD EPYC, AVX2"
    assert host_cpu(str(nano)) in ("CPU part 0xd07, NEON", platform.processor() + ", NEON")
    assert host_cpu(str(tmp_path / "missing")) in ("?", platform.processor())


def test_host_cpu_prefers_sve_over_neon(tmp_path):
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd sve sve2\nCPU part\t: 0xd40\n")
    assert host_cpu(str(arm)).endswith(", SVE")
