import json

import pytest

from meter_edge.cards import CARD_METADATA_KEY, DATASETS, ModelCard, official_card
from meter_edge.errors import InputSizeError, ModelCardError, UsageError
from meter_edge.sizes import check_input_size, is_valid_side, nearest_valid_sides, output_size, parse_input_size


def test_valid_sides_are_those_whose_eighth_is_a_multiple_of_eight():
    valid = [n for n in range(1, 200) if is_valid_side(n)]
    assert valid == list(range(57, 65)) + list(range(121, 129)) + list(range(185, 193))
    assert nearest_valid_sides(100) == [64, 121]
    assert output_size((192, 636)) == (48, 160)


@pytest.mark.parametrize("text,msg", [
    ("192", "is not HxW"), ("axb", "is not HxW"), ("0x256", "must be positive"), ("-64x64", "must be positive"),
])
def test_malformed_sizes(text, msg):
    with pytest.raises(UsageError, match=msg):
        parse_input_size(text)


@pytest.mark.parametrize("value", [(192,), 192, ("a", "b"), (192.7, 256), (True, 256), None, (192, 256, 3)])
def test_every_size_form_is_checked_the_same_way(value):
    # library callers pass tuples, lists, numpy ints or "HxW" strings: one check, one message
    with pytest.raises(UsageError, match=r"is not HxW: write it like 192x256 \(height x width, whole numbers\)"):
        check_input_size(value)
    if value is not None:  # (with_overrides ignores None: no override)
        with pytest.raises(UsageError, match="is not HxW"):
            official_card("xxs", "nyu").with_overrides(input_size=value)


def test_size_forms_that_are_sizes():
    import numpy as np

    for value in ("192x256", (192, 256), [192, 256], (np.int64(192), np.int32(256)), (192.0, 256.0)):
        assert check_input_size(value) == (192, 256)
    for value in ((-192, 256), (0, 256)):
        with pytest.raises(UsageError, match="must be positive"):
            check_input_size(value)


@pytest.mark.parametrize("size", [[-200, 256], [0, 256], [200, 260], "x"])
def test_a_card_with_a_bad_size_says_re_export(size):
    data = official_card("xxs", "nyu").to_dict()
    data["input_size"] = size
    with pytest.raises(ModelCardError, match="re-export the model"):
        ModelCard.from_dict(data)


def test_impossible_size_suggests_a_valid_one():
    with pytest.raises(InputSizeError, match="try --input-size 192x256"):
        parse_input_size("200x260")
    assert parse_input_size("192X256") == (192, 256)


def test_official_cards_carry_the_checkpoints_preprocessing():
    nyu, kitti = official_card("xxs", "nyu"), official_card("xxs", "kitti")
    assert (nyu.input_size, nyu.normalization, nyu.output_unit, nyu.depth_cap_m) == ((192, 256), "standardize", "cm", 10.0)
    assert (kitti.input_size, kitti.normalization, kitti.output_unit, kitti.depth_cap_m) == ((192, 636), "unit", "dm", 80.0)
    assert nyu.interpolation == kitti.interpolation == "area"
    assert nyu.metres_per_unit == 0.01 and kitti.depth_cap_units == pytest.approx(800)


def test_card_json_round_trip_and_overrides():
    card = official_card("s", "kitti").with_overrides(opset=13, precision="fp16", depth_cap_m=50.0)
    again = ModelCard.from_json(card.to_json())
    assert again == card and again.depth_cap_m == 50.0
    assert json.loads(card.to_json())["input_size"] == [192, 636]
    assert CARD_METADATA_KEY == "meter_edge.card"


@pytest.mark.parametrize("field,value", [("output_unit", "furlong"), ("normalization", "zscore"),
                                         ("precision", "int4"), ("depth_cap_m", -1.0)])
def test_invalid_card_fields_are_refused(field, value):
    with pytest.raises(ModelCardError, match=field):
        official_card("xxs", "nyu").with_overrides(**{field: value})


def test_malformed_card_json():
    with pytest.raises(ModelCardError, match="not valid JSON"):
        ModelCard.from_json("{oops")
    with pytest.raises(ModelCardError, match="unknown field"):
        ModelCard.from_json(json.dumps(dict(official_card("xxs", "nyu").to_dict(), colour="red")))


def test_unknown_dataset():
    with pytest.raises(UsageError, match="unknown dataset 'sun': choose one of nyu, kitti"):
        official_card("xxs", "sun")
    assert set(DATASETS) == {"nyu", "kitti"}


def test_a_symlinked_checkpoint_finds_the_card_beside_its_target(tmp_path):
    import dataclasses

    from meter_edge.cards import checkpoint_card_path, read_checkpoint_card
    from meter_edge.weights import sha256_file

    (tmp_path / "runs").mkdir()
    (tmp_path / "deploy").mkdir()
    ckpt = tmp_path / "runs" / "best é.pt"
    ckpt.write_bytes(b"weights of a trained model")
    card = dataclasses.replace(official_card("xxs", "nyu").with_overrides(input_size=(64, 128)),
                               checkpoint_sha256=sha256_file(ckpt))
    checkpoint_card_path(ckpt).write_text(card.to_json())
    link = tmp_path / "deploy" / "link.pt"
    link.symlink_to(ckpt)
    assert read_checkpoint_card(link).input_size == (64, 128)        # not the default card's 192x256
    assert read_checkpoint_card(tmp_path / "deploy" / "missing.pt") is None


def test_library_numbers_are_checked_once_with_the_option_named():
    from meter_edge.bench import _check_counts
    from meter_edge.gate import resolve_tolerance
    from meter_edge.values import real_number, whole_number

    assert whole_number("5", "--runs") == 5 and whole_number(5.0, "--runs") == 5 and real_number("1e-3", "--atol") == 1e-3
    for bad in ("x", 1.5, True, None):
        with pytest.raises(UsageError, match=r"^--runs .* is not a whole number$"):
            whole_number(bad, "--runs")
    for bad in ("a", float("nan"), False, None):
        with pytest.raises(UsageError, match=r"^--atol .* is not a number$"):
            real_number(bad, "--atol")
    for bad in ("inf", float("-inf"), "1e999"):
        with pytest.raises(UsageError, match=r"^--atol .* is infinite: give a finite number$"):
            real_number(bad, "--atol")
    assert _check_counts(5.0, "2") == (5, 2)                        # was "--runs must be at least 1, got 5.0"
    with pytest.raises(UsageError, match="--atol 'a' is not a number"):
        resolve_tolerance("fp32", atol="a")
    with pytest.raises(UsageError, match="no gate tolerance for precision 'int8': choose one of fp32, fp16"):
        resolve_tolerance("int8")
