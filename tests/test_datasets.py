"""Dataset readers on ../shared/data and on small files each test writes."""
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from meter_edge.datasets import (FORMAT_NAMES, FORMATS, PLAUSIBLE_MEDIAN_M, DepthDataset, depth_scale_doubt,
                                 nyu_raw_to_m, open_dataset, read_pgm16, sun_depth_to_m)
from meter_edge.errors import DataError, UsageError

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
RGBD = SHARED / "data" / "rgbd"


def _raw(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def _write_rgb(path, h=8, w=10, seed=0):
    rgb = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return rgb


def _write_depth(path, values):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), values)


def _check_sample(s, shape=(480, 640)):
    assert s.rgb.dtype == np.uint8 and s.rgb.shape == shape + (3,)
    assert s.depth_m.dtype == np.float32 and s.depth_m.shape == shape
    assert (s.depth_m >= 0).all() and np.isfinite(s.depth_m).all()


# --- the shared sample data -------------------------------------------------------------------

def test_icl_reads_all_43_frames_in_millimetres():
    ds = open_dataset(RGBD / "icl_livingroom1", "icl")
    assert isinstance(ds, DepthDataset) and len(ds) == 43
    assert ds.names[:3] == ["00000", "00005", "00010"]
    s = ds[0]
    _check_sample(s)
    raw = _raw(RGBD / "icl_livingroom1" / "depth" / "00000.png")
    np.testing.assert_allclose(s.depth_m, raw.astype(np.float32) / 1000.0)
    bgr = cv2.imread(str(RGBD / "icl_livingroom1" / "rgb" / "00000.jpg"))
    np.testing.assert_array_equal(s.rgb, bgr[:, :, ::-1])          # RGB order
    assert ds[-1].name == "00210"


def test_redwood_tum_sun_nyu_raw_on_shared_data():
    red = open_dataset(RGBD / "redwood", "redwood")
    assert len(red) == 5
    _check_sample(red[4])
    np.testing.assert_allclose(red[4].depth_m, _raw(RGBD / "redwood" / "depth" / "00004.png") / 1000.0, rtol=1e-6)

    tum = open_dataset(RGBD / "tum", "tum")
    assert len(tum) == 1
    s = tum[0]
    _check_sample(s)
    np.testing.assert_allclose(s.depth_m, _raw(RGBD / "tum" / "depth.png") / 5000.0, rtol=1e-6)

    sun = open_dataset(RGBD / "sun", "sun")
    s = sun[0]
    _check_sample(s)
    d = _raw(RGBD / "sun" / "depth.png").astype(np.int64)
    y, x = np.argwhere(d > 0)[len(np.argwhere(d > 0)) // 2]
    v = int(d[y, x])
    assert s.depth_m[y, x] == pytest.approx((((v >> 3) | (v << 13)) & 0xFFFF) / 1000.0)
    assert 0.3 < np.median(s.depth_m[s.depth_m > 0]) < 10          # an indoor scene in metres

    nyu = open_dataset(RGBD / "nyu_raw", "nyu-raw")
    s = nyu[0]
    _check_sample(s)
    valid = s.depth_m[s.depth_m > 0]
    assert 0.5 < valid.min() and valid.max() < 10 and 0.5 < (s.depth_m > 0).mean() <= 1


def test_sun_bit_rotation_by_hand():
    mm = np.array([[1234, 0, 65535 >> 3]], dtype=np.uint32)
    stored = (((mm << 3) | (mm >> 13)) & 0xFFFF).astype(np.uint16)
    np.testing.assert_allclose(sun_depth_to_m(stored), mm / 1000.0, rtol=1e-6)


def test_nyu_raw_formula_and_byte_order(tmp_path):
    r = np.array([[0, 500, 1000], [1091, 2047, 1500]], dtype=np.uint16)
    m = nyu_raw_to_m(r)
    assert m[0, 1] == pytest.approx(351.3 / (1092.5 - 500))
    assert m[1, 0] == pytest.approx(351.3 / 1.5)
    assert m[1, 1] == 0 and m[1, 2] == 0           # 2047 = no measurement; >= 1092 is behind the camera
    for order in (">u2", "<u2"):
        p = tmp_path / ("d%s.pgm" % order[0].replace(">", "big").replace("<", "little"))
        p.write_bytes(b"P5\n3 2\n65535\n" + r.astype(order).tobytes())
        np.testing.assert_array_equal(read_pgm16(p), r)
    bad = tmp_path / "trunc.pgm"
    bad.write_bytes(b"P5\n3 2\n65535\n" + b"\x00" * 5)
    with pytest.raises(DataError, match="trunc.pgm is truncated"):
        read_pgm16(bad)


# --- formats without shared data: files written here -----------------------------------------------

def test_folder_with_depth_scale_and_npy(tmp_path):
    rgb = _write_rgb(tmp_path / "rgb" / "a.png")
    _write_rgb(tmp_path / "rgb" / "b.jpg", seed=1)
    _write_rgb(tmp_path / "rgb" / "lonely.png", seed=2)              # no depth: not a pair
    _write_depth(tmp_path / "depth" / "a.png", np.full((8, 10), 2500, np.uint16))
    (tmp_path / "depth").mkdir(exist_ok=True)
    np.save(str(tmp_path / "depth" / "b.npy"), np.full((8, 10), 1.5, np.float32))
    ds = open_dataset(tmp_path, "folder")
    assert ds.names == ["a", "b"]
    s = ds[0]
    np.testing.assert_array_equal(s.rgb, rgb)
    np.testing.assert_allclose(s.depth_m, 2.5)
    # The default scale (1000 per metre) is for integer millimetres; float depth has no default
    # unit, so reading one without an explicit scale names the file and both likely scales.
    with pytest.raises(UsageError, match=r"b\.npy stores floats \(median 1\.5\).*--depth-scale 1 if they are "
                                         r"metres, --depth-scale 1000 if millimetres"):
        ds[1]
    ds = open_dataset(tmp_path, "folder", depth_scale=1.0)
    assert ds[1].depth_m[0, 0] == pytest.approx(1.5)
    # one scale cannot fit both kinds: the 16-bit millimetres would read as 2500 m (eval then
    # dropped them as "no valid depth"), so the second kind is refused, naming both files
    with pytest.raises(DataError, match=r"a\.png stores 16-bit values, but .*b\.npy stores floats: one "
                                        r"--depth-scale cannot fit both; keep one kind of depth file in "):
        ds[0]
    ds = open_dataset(tmp_path, "folder", depth_scale=1000.0)      # explicit millimetres: allowed
    assert ds[1].depth_m[0, 0] == pytest.approx(1.5 / 1000.0)
    ds = open_dataset(tmp_path, "folder")
    assert ds[0].depth_m[0, 0] == pytest.approx(2.5)                  # 16-bit first, with the default scale


def test_folder_of_8bit_depth_needs_a_scale(tmp_path):
    _write_rgb(tmp_path / "rgb" / "a.png")
    _write_depth(tmp_path / "depth" / "a.png", np.full((8, 10), 51, np.uint8))
    with pytest.raises(UsageError, match=r"a\.png stores 8-bit values \(median 51\), which have no default unit: "
                                         r"pass --depth-scale, the stored value per metre \(25.5 if 0-255 spans"):
        open_dataset(tmp_path, "folder")
    assert open_dataset(tmp_path, "folder", depth_scale=25.5)[0].depth_m[0, 0] == pytest.approx(2.0)


def test_depth_scale_doubt_flags_a_median_closer_than_any_scene(tmp_path):
    _write_rgb(tmp_path / "rgb" / "a.png")
    _write_depth(tmp_path / "depth" / "a.png", np.full((8, 10), 2500, np.uint16))
    ds = open_dataset(tmp_path, "folder")
    assert depth_scale_doubt(ds[0].depth_m, ds) is None                        # 2.5 m
    d = np.zeros((8, 10), np.float32)
    d[:, :6] = 0.0021                                                           # metres read as mm; holes ignored
    assert depth_scale_doubt(d, ds) == ("the ground truth's median depth is 0.0021 m, closer than any camera scene: "
                                        "check --depth-scale, the stored value per metre (now 1000; 1 for metres)")
    assert depth_scale_doubt(np.full((2, 2), PLAUSIBLE_MEDIAN_M, np.float32), ds) is None
    assert depth_scale_doubt(np.zeros((2, 2), np.float32), ds) is None          # no depth: another check's job
    assert depth_scale_doubt(d, open_dataset(RGBD / "sun", "sun")) is None               # a format without --depth-scale


def test_folder_of_float_depth_without_a_scale_is_refused_when_opened(tmp_path):
    _write_rgb(tmp_path / "rgb" / "a.png")
    (tmp_path / "depth").mkdir()
    np.save(str(tmp_path / "depth" / "a.npy"), np.full((8, 10), 2.25, np.float32))
    with pytest.raises(UsageError, match=r"a\.npy stores floats \(median 2\.25\), which have no default unit"):
        open_dataset(tmp_path, "folder")
    assert open_dataset(tmp_path, "folder", depth_scale=1)[0].depth_m[0, 0] == pytest.approx(2.25)


def test_tum_sequence_associates_by_timestamp(tmp_path):
    for t in ("1.000", "2.000", "3.000"):
        _write_rgb(tmp_path / "rgb" / ("%s.png" % t))
    for t, v in (("1.010", 5000), ("2.100", 10000), ("2.995", 15000)):
        _write_depth(tmp_path / "depth" / ("%s.png" % t), np.full((8, 10), v, np.uint16))
    (tmp_path / "rgb.txt").write_text("# color images\n1.000 rgb/1.000.png\n2.000 rgb/2.000.png\n3.000 rgb/3.000.png\n")
    (tmp_path / "depth.txt").write_text("1.010 depth/1.010.png\n2.100 depth/2.100.png\n2.995 depth/2.995.png\n")
    ds = open_dataset(tmp_path, "tum")
    assert ds.names == ["1.000", "3.000"]                  # 2.000 has no depth within 0.02 s
    assert ds[0].depth_m[0, 0] == pytest.approx(1.0) and ds[1].depth_m[0, 0] == pytest.approx(3.0)


def test_tum_association_is_one_to_one_closest_first(tmp_path):
    """As TUM's associate.py: two RGB frames near one depth frame do not share it; the closer one
    gets it, and the other takes its own next-closest candidate if it has one."""
    from meter_edge.datasets import _associate

    assert _associate([1.000, 1.012, 2.000], [1.010], 0.02) == [(1, 0)]          # 1.012 is closer to 1.010
    assert _associate([1.000, 1.012], [1.010, 0.995], 0.02) == [(0, 1), (1, 0)]  # each its own, b unsorted
    assert _associate([], [1.0], 0.02) == [] and _associate([1.0], [], 0.02) == []
    for t in ("1.000", "1.012"):
        _write_rgb(tmp_path / "rgb" / ("%s.png" % t))
    _write_depth(tmp_path / "depth" / "1.010.png", np.full((8, 10), 5000, np.uint16))
    (tmp_path / "rgb.txt").write_text("1.000 rgb/1.000.png\n1.012 rgb/1.012.png\n")
    (tmp_path / "depth.txt").write_text("1.010 depth/1.010.png\n")
    ds = open_dataset(tmp_path, "tum")
    assert ds.names == ["1.012"] and len(ds.pairs) == 1    # the depth frame is not duplicated


def test_nyu_mat_through_h5py(tmp_path):
    h5py = pytest.importorskip("h5py")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (2, 6, 8, 3), dtype=np.uint8)       # (N, H, W, 3)
    depth = rng.uniform(0.5, 9.0, (2, 6, 8)).astype(np.float32)
    with h5py.File(str(tmp_path / "nyu_depth_v2_labeled.mat"), "w") as f:
        f["images"] = rgb.transpose(0, 3, 2, 1)                      # MATLAB v7.3 layout: (N, 3, W, H)
        f["depths"] = depth.transpose(0, 2, 1)                       # (N, W, H)
    ds = open_dataset(tmp_path, "nyu-mat")
    assert len(ds) == 2
    np.testing.assert_array_equal(ds[1].rgb, rgb[1])
    np.testing.assert_array_equal(ds[1].depth_m, depth[1])
    sub = open_dataset(tmp_path / "nyu_depth_v2_labeled.mat", "nyu-mat", indices=[1])
    assert len(sub) == 1 and sub.names == ["00002"]                # named as MATLAB counts: image 2
    with pytest.raises(DataError, match="index 5 is outside"):
        open_dataset(tmp_path, "nyu-mat", indices=[5])
    (tmp_path / "other.mat").write_bytes(b"MATLAB 5.0 not hdf5")
    with pytest.raises(DataError, match="other.mat is not a readable MATLAB v7.3/HDF5 file"):
        open_dataset(tmp_path / "other.mat", "nyu-mat")


def test_nyu_csv_densedepth_layout(tmp_path):
    data = tmp_path / "data"
    _write_rgb(data / "nyu2_train" / "scene_a" / "1.jpg")
    _write_depth(data / "nyu2_train" / "scene_a" / "1.png", np.full((8, 10), 51, np.uint8))       # 8-bit: /255*10
    _write_rgb(data / "nyu2_test" / "00000_colors.png")
    _write_depth(data / "nyu2_test" / "00000_depth.png", np.full((8, 10), 3210, np.uint16))      # 16-bit: mm
    (data / "nyu2_train.csv").write_text("data/nyu2_train/scene_a/1.jpg,data/nyu2_train/scene_a/1.png\n")
    (data / "nyu2_test.csv").write_text("data/nyu2_test/00000_colors.png,data/nyu2_test/00000_depth.png\n\n")
    train = open_dataset(data / "nyu2_train.csv", "nyu-csv")
    assert train[0].depth_m[0, 0] == pytest.approx(51 / 255 * 10)
    test = open_dataset(data / "nyu2_test.csv", "nyu-csv")
    assert test[0].depth_m[0, 0] == pytest.approx(3.21)
    with pytest.raises(DataError, match="holds 2 CSV files"):
        open_dataset(data, "nyu-csv")
    (data / "broken.csv").write_text("only_one_column.jpg\n")
    with pytest.raises(DataError, match="broken.csv line 1 is not 'rgb,depth'"):
        open_dataset(data / "broken.csv", "nyu-csv")
    # a pair whose file is missing: the file and the list line that names it (line 3: after a blank)
    (data / "gaps.csv").write_text("data/nyu2_test/00000_colors.png,data/nyu2_test/00000_depth.png\n\n"
                                   "data/nyu2_test/00000_colors.png,data/nyu2_test/00001_depth.png\n")
    gaps = open_dataset(data / "gaps.csv", "nyu-csv")
    assert gaps[0].depth_m[0, 0] == pytest.approx(3.21)
    with pytest.raises(DataError, match=r"^depth map .*00001_depth.png does not exist \(gaps.csv line 3\): fix that line or restore the file$"):
        gaps[1]


def test_kitti_both_list_styles(tmp_path):
    drive = "2011_09_26/2011_09_26_drive_0002_sync"
    _write_rgb(tmp_path / drive / "image_02" / "data" / "0000000069.png", 12, 40)
    _write_rgb(tmp_path / drive / "image_03" / "data" / "0000000069.png", 12, 40, seed=3)
    gt = np.zeros((12, 40), np.uint16)
    gt[6:, ::3] = 256 * 20 + 128                                    # 20.5 m, sparse like LiDAR
    _write_depth(tmp_path / "gt" / "train" / "2011_09_26_drive_0002_sync" / "proj_depth" / "groundtruth" /
                 "image_02" / "0000000069.png", gt)
    bts = tmp_path / "eigen_test_files_with_gt.txt"
    bts.write_text("%s/image_02/data/0000000069.png train/2011_09_26_drive_0002_sync/proj_depth/groundtruth/"
                   "image_02/0000000069.png 721.5377\n%s/image_03/data/0000000069.png None 721.5377\n" % (drive, drive))
    ds = open_dataset(tmp_path, "kitti", list_file=bts, depth_root=tmp_path / "gt")
    assert len(ds) == 1 and ds.dataset == "kitti"
    s = ds[0]
    assert s.depth_m[6, 0] == pytest.approx(20.5) and s.depth_m[0, 0] == 0 and s.depth_m[6, 1] == 0
    mono = tmp_path / "test_files.txt"
    mono.write_text("%s 69 l\n" % drive)
    ds2 = open_dataset(mono, "kitti", depth_root=tmp_path / "gt")
    np.testing.assert_array_equal(ds2[0].depth_m, s.depth_m)
    np.testing.assert_array_equal(ds2[0].rgb, s.rgb)
    with pytest.raises(DataError, match="holds 2 .txt file lists"):
        open_dataset(tmp_path, "kitti")


# --- bad input: one line naming the file -------------------------------------------------------

def test_a_binary_file_given_as_a_list_is_named_not_a_traceback(tmp_path):
    png = tmp_path / "room.png"
    _write_rgb(png)
    with pytest.raises(DataError, match=r"^CSV list %s is not a text file \(not UTF-8\): give the list of "
                                        r"pairs, one per line$" % re.escape(str(png))):
        open_dataset(png, "nyu-csv")
    (tmp_path / "kd").mkdir()
    with pytest.raises(DataError, match=r"^file list %s is not a text file" % re.escape(str(png))):
        open_dataset(tmp_path / "kd", "kitti", list_file=png)
    with pytest.raises(DataError, match=r"^file list %s is a folder: give the list file in it$"
                                        % re.escape(str(tmp_path / "kd"))):
        open_dataset(tmp_path / "kd", "kitti", list_file=tmp_path / "kd")
    tum = tmp_path / "tum"
    tum.mkdir()
    (tum / "rgb.txt").write_bytes(png.read_bytes())
    (tum / "depth.txt").write_text("0.0 depth/0.png\n")
    with pytest.raises(DataError, match=r"^TUM list %s is not a text file" % re.escape(str(tum / "rgb.txt"))):
        open_dataset(tum, "tum")


def test_missing_and_empty_folders(tmp_path):
    with pytest.raises(DataError, match="data path .*nowhere does not exist"):
        open_dataset(tmp_path / "nowhere", "icl")
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    with pytest.raises(DataError, match="no RGB-D pairs in .*: expected rgb/ and depth/"):
        open_dataset(tmp_path, "icl")
    with pytest.raises(DataError, match="no RGB-D pairs"):
        open_dataset(tmp_path, "sun")


def test_size_mismatch_names_both_files(tmp_path):
    _write_rgb(tmp_path / "rgb" / "0.jpg", 8, 10)
    _write_depth(tmp_path / "depth" / "0.png", np.full((4, 5), 1000, np.uint16))
    ds = open_dataset(tmp_path, "icl")
    with pytest.raises(DataError, match=r"0.jpg is 10x8 but its depth .*0.png is 5x4"):
        ds[0]


def test_wrong_depth_dtype_and_colour_depth(tmp_path):
    _write_rgb(tmp_path / "rgb" / "0.jpg")
    _write_depth(tmp_path / "depth" / "0.png", np.full((8, 10), 100, np.uint8))
    with pytest.raises(DataError, match=r"0.png has dtype uint8: this format stores uint16 depth"):
        open_dataset(tmp_path, "icl")[0]
    _write_rgb(tmp_path / "depth" / "0.png")                           # a colour image in depth/
    with pytest.raises(DataError, match=r"0.png has shape \(8, 10, 3\): expected a single-channel"):
        open_dataset(tmp_path, "folder")[0]


def test_corrupt_files_are_named(tmp_path):
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    (tmp_path / "rgb" / "0.jpg").write_bytes(b"not a jpeg")
    _write_depth(tmp_path / "depth" / "0.png", np.full((8, 10), 1000, np.uint16))
    with pytest.raises(DataError, match=r"image .*0.jpg cannot be read"):
        open_dataset(tmp_path, "icl")[0]


def test_npy_depth_that_is_not_an_array_of_numbers_is_named(tmp_path):
    from meter_edge.datasets import read_depth_raw

    png = tmp_path / "png.npy"                                     # a PNG renamed: numpy would advise pickle
    _write_depth(tmp_path / "d.png", np.full((4, 4), 1000, np.uint16))
    png.write_bytes((tmp_path / "d.png").read_bytes())
    with pytest.raises(DataError) as err:
        read_depth_raw(png)
    assert str(err.value) == "depth map %s is not a readable .npy array (an array of objects, or not a .npy file)" % png
    np.save(str(tmp_path / "text.npy"), np.array(["a", "b"]))
    with pytest.raises(DataError, match=r"text\.npy holds dtype <U1, not numbers: expected a 2-D array of depth"):
        read_depth_raw(tmp_path / "text.npy")


def test_unknown_format_and_option():
    with pytest.raises(UsageError, match="unknown dataset format 'nyuv3': choose one of folder, icl"):
        open_dataset(RGBD / "icl_livingroom1", "nyuv3")
    with pytest.raises(UsageError, match="format sun does not take --depth-scale \\(it takes: none\\)"):
        open_dataset(RGBD / "sun", "sun", depth_scale=1000)
    assert set(FORMAT_NAMES) == {"folder", "icl", "redwood", "tum", "sun", "nyu-raw", "nyu-mat", "nyu-csv", "kitti"}
    assert all(f.help for f in FORMATS.values())


def test_redwood_color_folder_and_sun_sample_folders(tmp_path):
    rgb = _write_rgb(tmp_path / "red" / "color" / "000001.png")
    _write_depth(tmp_path / "red" / "depth" / "000001.png", np.full((8, 10), 1500, np.uint16))
    ds = open_dataset(tmp_path / "red", "redwood")
    np.testing.assert_array_equal(ds[0].rgb, rgb)
    assert ds[0].depth_m[0, 0] == pytest.approx(1.5)
    # SUN RGB-D's own layout: one folder per sample with image/ and depth/
    for name, mm in (("kv1/NYU0001", 2000), ("kv2/align_0002", 3000)):
        _write_rgb(tmp_path / "sun" / name / "image" / "0001.jpg")
        stored = np.uint16((((mm << 3) | (mm >> 13)) & 0xFFFF))
        _write_depth(tmp_path / "sun" / name / "depth" / "0001.png", np.full((8, 10), stored, np.uint16))
    sun = open_dataset(tmp_path / "sun", "sun")
    assert sun.names == ["kv1/NYU0001", "kv2/align_0002"]
    assert [sun[i].depth_m[0, 0] for i in range(2)] == [pytest.approx(2.0), pytest.approx(3.0)]


# --- round 4: ground truth checked when a list is opened, depth scales, NYU index files ----------

def _kitti_frames(root, frames, with_gt):
    drive = "2011_09_26/2011_09_26_drive_0002_sync"
    gt = np.zeros((12, 40), np.uint16)
    gt[6:, ::3] = 256 * 20
    for f in frames:
        _write_rgb(root / drive / "image_02" / "data" / ("%010d.png" % f), 12, 40, seed=f)
        if f in with_gt:
            _write_depth(root / "gt" / "val" / "2011_09_26_drive_0002_sync" / "proj_depth" / "groundtruth" /
                         "image_02" / ("%010d.png" % f), gt)
    return drive


def test_kitti_frames_without_ground_truth_are_left_out_and_counted(tmp_path):
    # monodepth2 list: frame 70 has no annotated depth (as 45 of the 697 Eigen test frames)
    drive = _kitti_frames(tmp_path, (69, 70, 71), with_gt=(69, 71))
    mono = tmp_path / "eigen.txt"
    mono.write_text("".join("%s %d l\n" % (drive, f) for f in (69, 70, 71)))
    ds = open_dataset(mono, "kitti", depth_root=tmp_path / "gt")
    assert len(ds) == 2 and ds.default_crop == "garg"
    assert ds.names == ["%s/image_02/data/00000000%d" % (drive, f) for f in (69, 71)]
    assert ds.without_ground_truth == ["%s/image_02/data/0000000070" % drive]
    assert [ds[i].depth_m[6, 0] for i in range(2)] == [pytest.approx(20.0)] * 2     # every pair reads
    # BTS list: a None line and a listed file that is not there are both counted
    rel = "val/2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/%010d.png"
    bts = tmp_path / "bts.txt"
    bts.write_text("%s/image_02/data/0000000069.png %s 721.5\n%s/image_02/data/0000000070.png None 721.5\n"
                   "%s/image_02/data/0000000071.png %s 721.5\n" % (drive, rel % 69, drive, drive, rel % 72))
    ds = open_dataset(tmp_path, "kitti", list_file=bts, depth_root=tmp_path / "gt")
    assert len(ds) == 1 and len(ds.without_ground_truth) == 2


def test_kitti_without_any_ground_truth_fails_when_opened(tmp_path):
    drive = _kitti_frames(tmp_path, (69, 70), with_gt=())
    (tmp_path / "gt").mkdir()
    mono = tmp_path / "eigen.txt"
    mono.write_text("%s 69 l\n%s 70 l\n" % (drive, drive))
    with pytest.raises(DataError) as exc:
        open_dataset(mono, "kitti", depth_root=tmp_path / "gt")
    gt = tmp_path / "gt"
    assert str(exc.value) == (
        "none of the 2 frames in %s has a ground-truth file: looked for %s/[train/|val/]<drive>/proj_depth/"
        "groundtruth/image_0{2,3}/<frame>.png (e.g. %s); check that --depth-root %s is the folder of KITTI's "
        "annotated depth (with train/ and val/)" % (mono, gt.as_posix(), gt / "train" / "2011_09_26_drive_0002_sync" /
                                                    "proj_depth" / "groundtruth" / "image_02" / "0000000069.png", gt))
    with pytest.raises(DataError) as exc:  # no --depth-root: it is the data folder, and the advice is to pass one
        open_dataset(mono, "kitti")
    assert str(exc.value).endswith("(e.g. %s); pass --depth-root, the folder of KITTI's annotated depth (with train/ "
                                   "and val/)" % (tmp_path / "train" / "2011_09_26_drive_0002_sync" / "proj_depth" /
                                                  "groundtruth" / "image_02" / "0000000069.png"))
    # A BTS list ("<rgb> <depth> [focal]") never looks inside train/ or val/: its depth paths are taken as
    # listed, relative to --depth-root (else the data folder), and the advice says so.
    bts = tmp_path / "bts.txt"
    bts.write_text("%s/image_02/data/0000000069.png 2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/"
                   "0000000069.png 721.5\n" % drive)
    listed = Path("2011_09_26_drive_0002_sync/proj_depth/groundtruth/image_02/0000000069.png")
    with pytest.raises(DataError) as exc:
        open_dataset(tmp_path, "kitti", list_file=bts, depth_root=gt)
    assert str(exc.value) == (
        "none of the 1 frames in %s has a ground-truth file: its depth paths are taken relative to --depth-root %s "
        "(e.g. %s); check that --depth-root is the folder the list's depth paths start from" % (bts, gt, gt / listed))
    assert "train/" not in str(exc.value)
    with pytest.raises(DataError) as exc:
        open_dataset(tmp_path, "kitti", list_file=bts)
    assert str(exc.value) == (
        "none of the 1 frames in %s has a ground-truth file: its depth paths are taken relative to the data folder %s "
        "(no --depth-root) (e.g. %s); pass --depth-root, the folder the list's depth paths start from"
        % (bts, tmp_path, tmp_path / listed))
    with pytest.raises(DataError, match=r"ground-truth folder \(--depth-root\) .*nowhere does not exist"):
        open_dataset(mono, "kitti", depth_root=tmp_path / "nowhere")
    nones = tmp_path / "nones.txt"
    nones.write_text("%s/image_02/data/0000000069.png None 721.5\n" % drive)
    with pytest.raises(DataError, match="none of the 1 frames in .*nones.txt has ground truth: every line's depth "
                                        "is None"):
        open_dataset(nones, "kitti")


def test_kitti_annotated_frames_without_their_image_fail_when_opened(tmp_path):
    drive = _kitti_frames(tmp_path, (69, 71), with_gt=(69, 71))
    missing = tmp_path / drive / "image_02" / "data" / "0000000071.png"
    missing.unlink()
    mono = tmp_path / "eigen.txt"
    mono.write_text("%s 69 l\n%s 71 l\n" % (drive, drive))
    with pytest.raises(DataError) as exc:
        open_dataset(mono, "kitti", depth_root=tmp_path / "gt")
    assert str(exc.value) == ("1 frame(s) of %s have ground truth but no image, e.g. %s: pass the KITTI raw data "
                              "folder as --data" % (mono, missing))


@pytest.mark.parametrize("fmt", ["folder", "icl", "redwood", "tum"])
@pytest.mark.parametrize("scale,text", [(0, "0"), (-5000, "-5000"), (float("nan"), "nan"), (float("inf"), "inf")])
def test_depth_scale_must_be_positive_and_finite(fmt, scale, text):
    data = RGBD / ("tum" if fmt == "tum" else "icl_livingroom1" if fmt != "redwood" else "redwood")
    with pytest.raises(UsageError) as exc:
        open_dataset(data, fmt, depth_scale=scale)
    assert str(exc.value) == ("--depth-scale %s is not a depth scale: pass the stored value per metre, a positive "
                              "number (1000 for millimetres, 5000 for TUM, 1 for metres)" % text)
    assert open_dataset(data, fmt, depth_scale=2000).depth_scale == 2000.0


def test_nyu_index_file_is_one_based_like_splits_mat(tmp_path):
    h5py = pytest.importorskip("h5py")
    depth = np.arange(3 * 6 * 8, dtype=np.float32).reshape(3, 6, 8) / 100 + 1
    with h5py.File(str(tmp_path / "nyu_depth_v2_labeled.mat"), "w") as f:
        f["images"] = np.zeros((3, 3, 8, 6), np.uint8)
        f["depths"] = depth.transpose(0, 2, 1)
    idx = tmp_path / "test_idx.txt"
    idx.write_text("# testNdxs\n3\n1.0, 2\n")                 # 1-based; scipy prints MATLAB's doubles as 1.0
    ds = open_dataset(tmp_path, "nyu-mat", index_file=idx)
    assert ds.names == ["00003", "00001", "00002"] and ds.default_crop == "nyu"   # the file's own numbers
    np.testing.assert_array_equal(ds[0].depth_m, depth[2])
    cases = [("4\n", "%s lists index 4, outside %s's 3 images (1-based: 1..3)"
              % (idx, tmp_path / "nyu_depth_v2_labeled.mat")),
             ("1\n0\n", "%s line 2: '0' is not an image index: the file lists 1-based indices (1, 2, ...), as "
                        "splits.mat's testNdxs" % idx),
             ("2 x\n", "%s line 1: 'x' is not an image index" % idx),
             ("1\n2\n1\n", "%s line 3: index 1 is already on line 1: list each image once" % idx),
             ("# nothing\n", "index file %s lists no image index: write one 1-based index per line" % idx)]
    for text, msg in cases:
        idx.write_text(text)
        with pytest.raises(DataError) as exc:
            open_dataset(tmp_path, "nyu-mat", index_file=idx)
        assert str(exc.value).startswith(msg), str(exc.value)
    with pytest.raises(DataError, match="index file .*missing.txt does not exist"):
        open_dataset(tmp_path, "nyu-mat", index_file=tmp_path / "missing.txt")
    with pytest.raises(UsageError, match="format icl does not take --indices \\(it takes: --depth-scale\\)"):
        open_dataset(RGBD / "icl_livingroom1", "icl", index_file=idx)


def test_default_crops_follow_the_standard_protocols():
    assert {n: f.reader.default_crop for n, f in FORMATS.items()} == {
        "folder": None, "icl": None, "redwood": None, "tum": None, "sun": None, "nyu-raw": None,
        "nyu-mat": "nyu", "nyu-csv": "nyu", "kitti": "garg"}
