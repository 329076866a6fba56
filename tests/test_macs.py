import pytest

from meter_edge import create_model
from meter_edge.paper import PAPER_MACS_G
from meter_edge.macs import count_macs

INPUT = {"nyu": (192, 256), "kitti": (192, 636)}


@pytest.mark.parametrize("dataset", ["nyu", "kitti"])
@pytest.mark.parametrize("variant", ["s", "xs", "xxs"])
def test_paper_convention_reproduces_the_paper_tables_within_0_2_percent(variant, dataset):
    report = count_macs(create_model(variant), INPUT[dataset])
    assert report.macs_paper / 1e9 == pytest.approx(PAPER_MACS_G[dataset][variant], rel=2e-3)


@pytest.mark.parametrize("variant,expected", [("s", 1.106), ("xs", 0.619), ("xxs", 0.213)])
def test_conv_and_linear_times_tokens_match_the_spec(variant, expected):
    report = count_macs(create_model(variant), INPUT["nyu"])
    conv_linear = sum(r.macs for r in report.layers if r.kind != "AttentionMatmul")
    assert conv_linear / 1e9 == pytest.approx(expected, abs=6e-4)
    # the true count adds the attention matmuls on top
    attention = sum(r.macs for r in report.layers if r.kind == "AttentionMatmul")
    assert report.macs == conv_linear + attention and attention > 0


def test_attention_matmuls_counted_by_hand():
    # xxs, 192x256: METER blocks at 1/8 (24x32), 1/16 (12x16), 1/32 (6x8); tokens per sequence
    # = (h/2)(w/2); 4 sequences; 4 heads x 8 dims; 2 matmuls of n*n*32 each.
    report = count_macs(create_model("xxs"), INPUT["nyu"])
    attention = sum(r.macs for r in report.layers if r.kind == "AttentionMatmul")
    tokens = [12 * 16, 6 * 8, 3 * 4]
    assert attention == sum(2 * 4 * n * n * 32 for n in tokens)
