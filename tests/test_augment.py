"""Augmentation invariants: consistency of image and depth, ranges, probabilities, seeding."""
from collections import Counter

import numpy as np
import pytest

from meter_edge.augment import (CHANNEL_TRIPLES, NO_AUGMENT, AugmentConfig, augment, color_shift, depth_shift,
                                make_rng)
from meter_edge.errors import UsageError

ONLY = dict(p_vflip=0.0, p_mirror=0.0, p_channel_swap=0.0, p_crop=0.0, p_shift=0.0)


def _pair(h=24, w=32, seed=0):
    rng = np.random.default_rng(seed)
    rgb = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    depth = rng.uniform(50, 500, (h, w)).astype(np.float32)
    depth[:3, :4] = 0                                            # a hole
    return rgb, depth


def _only(name, **kw):
    d = dict(ONLY)
    d[name] = 1.0
    d.update(kw)
    return AugmentConfig(**d)


def test_no_augmentation_is_identity():
    rgb, depth = _pair()
    r, d, applied = augment(rgb, depth, make_rng(0), NO_AUGMENT)
    assert applied == {}
    np.testing.assert_array_equal(r, rgb)
    np.testing.assert_array_equal(d, depth)


def test_flips_move_image_and_depth_together():
    rgb, depth = _pair()
    r, d, a = augment(rgb, depth, make_rng(0), _only("p_vflip"))
    assert a == {"vflip": True}
    np.testing.assert_array_equal(r, rgb[::-1])
    np.testing.assert_array_equal(d, depth[::-1])
    r, d, a = augment(rgb, depth, make_rng(0), _only("p_mirror"))
    np.testing.assert_array_equal(r, rgb[:, ::-1])
    np.testing.assert_array_equal(d, depth[:, ::-1])
    assert d[:3, -4:].max() == 0                                   # the hole moved with the image


def test_channel_swap_uses_the_27_triples_and_leaves_depth():
    assert len(CHANNEL_TRIPLES) == 27 and len(set(CHANNEL_TRIPLES)) == 27
    assert all(len(t) == 3 and set(t) <= {0, 1, 2} for t in CHANNEL_TRIPLES)
    rgb, depth = _pair()
    seen = set()
    for seed in range(300):
        r, d, a = augment(rgb, depth, make_rng(seed), _only("p_channel_swap"))
        t = a["channel_swap"]
        seen.add(t)
        np.testing.assert_array_equal(r, rgb[:, :, list(t)])
        np.testing.assert_array_equal(d, depth)
    assert seen == set(CHANNEL_TRIPLES)


def test_random_crop_is_the_same_window_of_both():
    rgb, depth = _pair(40, 60)
    sizes = set()
    for seed in range(50):
        r, d, a = augment(rgb, depth, make_rng(seed), _only("p_crop", crop_scale=(0.5, 1.0)))
        top, left, ch, cw = a["crop"]
        assert r.shape == (ch, cw, 3) and d.shape == (ch, cw)
        assert 20 <= ch <= 40 and 30 <= cw <= 60 and abs(ch / cw - 40 / 60) < 0.05   # aspect kept
        np.testing.assert_array_equal(r, rgb[top:top + ch, left:left + cw])
        np.testing.assert_array_equal(d, depth[top:top + ch, left:left + cw])
        sizes.add((ch, cw))
    assert len(sizes) > 5


def test_shifting_strategy_formula_and_ranges():
    rgb, depth = _pair()
    shifts = set()
    for seed in range(400):
        r, d, a = augment(rgb, depth, make_rng(seed), _only("p_shift"))
        s = a["shift"]
        assert 0.9 <= s["gamma"] <= 1.1 and 0.9 <= s["beta"] <= 1.1
        assert len(s["eta"]) == 3 and all(0.9 <= e <= 1.1 for e in s["eta"])
        assert isinstance(s["depth_shift"], int) and -10 <= s["depth_shift"] <= 10
        shifts.add(s["depth_shift"])
        expected = np.clip(s["beta"] * rgb ** s["gamma"] * np.array(s["eta"], np.float32), 0, 1)
        np.testing.assert_allclose(r, expected, rtol=1e-5, atol=1e-6)
        assert r.min() >= 0 and r.max() <= 1
        valid = depth > 0
        np.testing.assert_allclose(d[valid] - depth[valid], s["depth_shift"], atol=1e-4)   # uniform over the map
        assert (d[~valid] == 0).all()                                                      # holes stay holes
    assert shifts == set(range(-10, 11))


def test_depth_shift_keeps_depth_positive_and_color_shift_clips():
    d = depth_shift(np.array([[0.0, 3.0, 50.0]], np.float32), -10, min_depth=0.1)
    np.testing.assert_allclose(d, [[0.0, 0.1, 40.0]])
    out = color_shift(np.ones((2, 2, 3), np.float32), 1.0, 1.1, np.array([1.1, 1.0, 0.9]))
    np.testing.assert_allclose(out[0, 0], [1.0, 1.0, 0.99], rtol=1e-6)       # 1.21 and 1.1 clip to 1


def test_c_shift_beta_and_eta_cancel_under_the_nyu_standardization():
    from meter_edge.cards import official_card
    from meter_edge.runtime.preprocess import preprocess

    rgb = _pair(48, 64)[0] * np.float32(0.8)  # beta * eta <= 1.21: nothing clips
    nyu, kitti = official_card("xxs", "nyu"), official_card("xxs", "kitti")
    shifted = color_shift(rgb, 1.07, 1.1, np.array([0.9, 1.05, 1.1]))
    np.testing.assert_allclose(preprocess(shifted, nyu), preprocess(color_shift(rgb, 1.07, 1.0, np.ones(3)), nyu),
                               atol=2e-4)                        # only gamma is left (float32 sums)
    assert np.abs(preprocess(shifted, nyu) - preprocess(rgb, nyu)).max() > 0.01      # gamma survives
    assert np.abs(preprocess(shifted, kitti) - preprocess(color_shift(rgb, 1.07, 1.0, np.ones(3)), kitti)).max() > 0.05


def test_each_transform_fires_half_the_time():
    rgb, depth = _pair(8, 8)
    counts = Counter()
    n = 2000
    for i in range(n):
        _, _, a = augment(rgb, depth, make_rng(7, i))
        counts.update(a.keys())
    for name in ("vflip", "mirror", "channel_swap", "crop", "shift"):
        assert 0.45 < counts[name] / n < 0.55, (name, counts[name])    # seeded: deterministic


def test_seeding_reproduces_and_varies():
    rgb, depth = _pair()
    a = augment(rgb, depth, make_rng(3, 1, 5))
    b = augment(rgb, depth, make_rng(3, 1, 5))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert a[2] == b[2]
    others = [augment(rgb, depth, make_rng(3, 1, k))[2] for k in range(6, 16)]
    assert any(o != a[2] for o in others)


def test_bad_config_and_shapes():
    with pytest.raises(UsageError, match="p_shift=1.5 must be in \\[0, 1\\]"):
        AugmentConfig(p_shift=1.5)
    with pytest.raises(UsageError, match="crop_scale"):
        AugmentConfig(crop_scale=(0.0, 1.0))
    rgb, depth = _pair()
    with pytest.raises(UsageError, match="same size"):
        augment(rgb, depth[:5], make_rng(0))


def test_random_crop_reaches_every_window_position():
    # a fixed scale: top takes every value 0..h-ch and left 0..w-cw (the bottom and right edges too)
    rgb, depth = _pair(10, 20)
    tops, lefts = set(), set()
    for seed in range(300):
        _, _, a = augment(rgb, depth, make_rng(seed), _only("p_crop", crop_scale=(0.5, 0.5)))
        top, left, ch, cw = a["crop"]
        assert (ch, cw) == (5, 10)
        tops.add(top)
        lefts.add(left)
    assert tops == set(range(6)) and lefts == set(range(11))
