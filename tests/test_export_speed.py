"""benchmarks/export_speed.py: where a run writes, and that every graph it times is the same
function (the same weights and export pipeline). Tiny settings only; never the benchmark itself."""
import json
from pathlib import Path

import pytest

from conftest import load_benchmark

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def export_speed():
    return load_benchmark("export_speed")


def test_only_the_headline_run_writes_the_headline_file(export_speed):
    name = export_speed.result_name
    assert name("xxs", (192, 256), 1) == "export_speed.json"           # the recorded runs keep their names
    assert name("xxs", (192, 256), 2) == "export_speed_t2.json"
    assert name("xxs", (192, 636), 1) == "export_speed_192x636.json"   # the KITTI-size command of export_speed.md
    assert name("s", (192, 256), 1) == "export_speed_s.json"
    assert name("xs", (192, 636), 2) == "export_speed_xs_192x636_t2.json"
    # a shorter run of the headline settings gets its own name too (the defaults are the headline's)
    assert name("xxs", (192, 256), 1, (100, 5, 6)) == "export_speed.json"
    assert name("xxs", (192, 256), 1, (1, 1, 1)) == "export_speed_r1x1x1.json"
    assert name("xxs", (192, 636), 1, (30, 3, 2)) == "export_speed_192x636_r30x3x2.json"


def test_a_random_init_run_times_graphs_of_one_function(export_speed, tmp_path, one_torch_thread):
    recorded = (REPO / "benchmarks" / "export_speed.json").read_bytes()
    out = tmp_path / "speed.json"
    assert export_speed.main(["--variant", "test", "--input-size", "64x64", "--rounds", "1", "--runs", "1",
                              "--sessions", "1", "--output", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["weights"] == "random init"
    assert set(d["max_abs_vs_plain"]) == {"plain", "optimized", "optimized_no_phase_tail",
                                          "optimized_softmax_attention", "optimized_reference_attention"}
    # the ablations have the exports' seeded weights (PyTorch's default init answers ~1e-9 and
    # would differ from the plain export by its whole output, tens of cm)
    assert max(d["max_abs_vs_plain"].values()) < 1e-2
    assert (REPO / "benchmarks" / "export_speed.json").read_bytes() == recorded
