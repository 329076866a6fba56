"""benchmarks/mac_floor.py: its MAC counts, the chains it times and the floor arithmetic. Tiny
settings only; never the benchmark itself."""
import json
from pathlib import Path

import pytest

from conftest import load_benchmark

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mac_floor():
    return load_benchmark("mac_floor")


def test_a_tiny_run_counts_the_models_macs_and_the_floor(mac_floor, tmp_path, one_torch_thread):
    from meter_edge import create_model
    from meter_edge.macs import count_macs

    recorded = (REPO / "benchmarks" / "mac_floor.json").read_bytes()
    out = tmp_path / "floor.json"
    assert mac_floor.main(["--variant", "test", "--input-size", "64x64", "--rounds", "1", "--runs", "1",
                           "--chain", "2", "--output", str(out)]) == 0
    d = json.loads(out.read_text())
    assert d["weights"] == "random init"
    assert d["macs"]["plain"]["total"] == count_macs(create_model("test"), (64, 64)).macs
    # the chains: the optimized graph's largest group-1 conv (C -> C) and largest Gemm shapes
    c = d["conv_chain"]
    assert c["input"][0] == 1 and c["macs"] == 2 * c["input"][1] ** 2 * 9 * c["input"][2] * c["input"][3]
    assert d["gemm_chain"]["macs"] > 0 and c["gmac_per_s"] == pytest.approx(c["macs"] / c["ms"] / 1e6, rel=1e-3)
    opt = d["macs"]["optimized"]
    conv_ms = (opt["Conv"] + opt.get("ConvTranspose", 0)) / c["gmac_per_s"] / 1e6
    assert d["floor_conv_ms"] == pytest.approx(conv_ms, abs=2e-3)
    assert d["floor_ms"] == pytest.approx(d["floor_conv_ms"] + d["floor_gemm_ms"], abs=2e-3)
    assert d["required_ms"] == pytest.approx(d["plain_ms"] / 1.3, abs=2e-3)
    assert d["required_minus_floor_ms"] == pytest.approx(d["required_ms"] - d["floor_ms"], abs=2e-3)
    assert (REPO / "benchmarks" / "mac_floor.json").read_bytes() == recorded     # the recorded run stays
