"""Point clouds from depth + pinhole intrinsics: counts, back-projection, the dataset camera."""
from pathlib import Path

import numpy as np
import pytest

from meter_edge.cards import DATASETS, official_card
from meter_edge.errors import UsageError
from meter_edge.runtime.estimator import card_from_options
from meter_edge.runtime.pointcloud import (Intrinsics, backproject, default_camera_note, read_ply,
                                           resolve_intrinsics, write_pointcloud)

REPO = Path(__file__).resolve().parents[1]
STREET = REPO.parent / "shared" / "data" / "images" / "street.jpg"  # 638x235, KITTI is 1242x375

NYU = official_card("xxs", "nyu")


def test_default_camera_is_the_dataset_camera_scaled_to_the_image():
    fx, fy, cx, cy = DATASETS["nyu"].intrinsics
    cam = resolve_intrinsics(NYU, (640, 480))
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == pytest.approx((fx, fy, cx, cy))
    half = resolve_intrinsics(NYU, (320, 240))
    # Pixel centres map as (u + 0.5) * s - 0.5: (325.5824 + 0.5) / 2 - 0.5, (253.7362 + 0.5) / 2 - 0.5.
    assert (half.fx, half.fy, half.cx, half.cy) == pytest.approx((fx / 2, fy / 2, 162.5412, 126.6181))
    kitti = resolve_intrinsics(official_card("xxs", "kitti"), (1242, 375))
    assert kitti.fx == pytest.approx(721.5377)
    given = resolve_intrinsics(NYU, (640, 480), fx=500.0)
    assert (given.fx, given.fy, given.cx) == pytest.approx((500.0, 500.0, cx))  # fy follows a given fx


def test_cardless_model_needs_explicit_focal():
    card = card_from_options(None, input_size=(64, 64), normalization="unit", output_unit="m")
    with pytest.raises(UsageError, match="no default camera: pass --fx"):
        resolve_intrinsics(card, (64, 64))
    cam = resolve_intrinsics(card, (64, 48), fx=50.0)
    assert (cam.fy, cam.cx, cam.cy) == (50.0, 31.5, 23.5)
    with pytest.raises(UsageError, match="--fx -1 is not a focal length: pass a positive number of pixels"):
        resolve_intrinsics(card, (64, 48), fx=-1.0)


@pytest.mark.parametrize("kw,msg", [
    (dict(fx=-5.0), "--fx -5 is not a focal length"),
    (dict(fx=0.0), "--fx 0 is not a focal length"),
    (dict(fy=float("inf")), "--fy inf is not a focal length"),
    (dict(fx=float("nan")), "--fx nan is not a focal length"),
    (dict(cx=float("nan")), "--cx nan is not a principal point: pass a finite pixel position"),
    (dict(cy=float("-inf")), "--cy -inf is not a principal point"),
])
def test_bad_intrinsics_are_refused_before_any_work(kw, msg):
    from meter_edge.runtime.pointcloud import check_intrinsics

    with pytest.raises(UsageError, match=msg):
        check_intrinsics(**kw)
    with pytest.raises(UsageError, match=msg):
        resolve_intrinsics(NYU, (64, 48), **kw)
    check_intrinsics(fx=500.0, fy=400.0, cx=-3.0, cy=1e4)  # a principal point may lie outside the image


def test_pixels_back_project_to_the_right_xyz(tmp_path):
    cam = Intrinsics(500.0, 400.0, 31.5, 23.5, (64, 48))
    depth = np.full((48, 64), 2.0, np.float32)
    depth[10, 50] = 4.0
    depth[0, 0] = np.nan  # invalid pixels are left out
    depth[0, 1] = 0.0
    pts, rc = backproject(depth, cam)
    assert pts.shape == (48 * 64 - 2, 3)
    i = int(np.flatnonzero((rc[:, 0] == 10) & (rc[:, 1] == 50))[0])
    np.testing.assert_allclose(pts[i], [(50 - 31.5) * 4.0 / 500.0, (10 - 23.5) * 4.0 / 400.0, 4.0], rtol=1e-6)
    image = np.zeros((48, 64, 3), np.uint8)
    image[10, 50] = (255, 10, 20)
    n = write_pointcloud(tmp_path / "p.ply", depth, cam, image)
    assert n == 48 * 64 - 2
    xyz, rgb = read_ply(tmp_path / "p.ply")
    assert xyz.shape == (n, 3) and rgb.shape == (n, 3)
    j = int(np.flatnonzero(xyz[:, 2] == 4.0)[0])
    assert rgb[j].tolist() == [255, 10, 20]
    np.testing.assert_allclose(xyz[j], pts[i])
    header = (tmp_path / "p.ply").read_bytes()[:200]
    assert header.startswith(b"ply\nformat binary_little_endian 1.0\n") and b"element vertex %d" % n in header
    assert write_pointcloud(tmp_path / "s.ply", depth, cam, stride=4) == 12 * 16 - 1  # (0, 0) is NaN


def _old_ply(depth, cam, image, stride):
    """The writer before it went by blocks (int64 grids, whole-image copies), kept as the reference."""
    d = np.asarray(depth, dtype=np.float32)
    rows, cols = np.mgrid[0:d.shape[0]:stride, 0:d.shape[1]:stride]
    z = d[rows, cols]
    ok = np.isfinite(z) & (z > 0)
    r, c, z = rows[ok], cols[ok], z[ok]
    x = (c.astype(np.float32) - np.float32(cam.cx)) * z / np.float32(cam.fx)
    y = (r.astype(np.float32) - np.float32(cam.cy)) * z / np.float32(cam.fy)
    pts = np.stack([x, y, z], axis=1).astype(np.float32)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", "comment written by meter-edge",
              "element vertex %d" % len(z), "property float x", "property float y", "property float z"]
    colors = None
    if image is not None:
        img = np.asarray(image)
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        if img.ndim == 2:
            img = img[:, :, None].repeat(3, axis=2)
        colors = img[r, c, :3].astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    rec = np.empty(len(z), dtype=np.dtype(fields))
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


@pytest.mark.parametrize("kind,stride", [("rgb", 1), ("rgb", 3), ("rgba", 2), ("gray16", 1), ("none", 1),
                                         ("float64", 2)])
def test_ply_written_by_blocks_has_the_old_writers_bytes(tmp_path, monkeypatch, kind, stride):
    import meter_edge.runtime.pointcloud as pc

    monkeypatch.setattr(pc, "BLOCK_PIXELS", 7)  # many blocks, not a whole number of rows each
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.2, 9.0, (37, 53)).astype(np.float64 if kind == "float64" else np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0.0
    depth[5, :] = np.nan
    depth[7, 3], depth[8, 9] = np.inf, -1.0
    image = {"rgb": rng.integers(0, 256, (37, 53, 3), dtype=np.uint8),
             "rgba": rng.integers(0, 256, (37, 53, 4), dtype=np.uint8),
             "gray16": rng.integers(0, 65536, (37, 53), dtype=np.uint16)}.get(kind)
    cam = Intrinsics(41.3, 47.9, 26.2, 18.1, (53, 37))
    n = write_pointcloud(tmp_path / "p.ply", depth, cam, image, stride=stride)
    data = (tmp_path / "p.ply").read_bytes()
    first = b"comment written by meter-edge\n"  # the new header line: the camera used
    assert data == _old_ply(depth, cam, image, stride).replace(
        first, first + b"comment intrinsics fx 41.3 fy 47.9 cx 26.2 cy 18.1 size 53x37\n")
    assert n > 0 and b"element vertex %d\n" % n in data
    assert list(tmp_path.iterdir()) == [tmp_path / "p.ply"]  # no temporary file left


def test_default_camera_on_another_aspect_ratio_gives_a_note():
    kitti = official_card("xxs", "kitti")
    note = default_camera_note(kitti, (638, 235))
    assert note == ("the kitti camera (1242x375) was scaled non-uniformly to this 638x235 image (fx 370.6, "
                    "fy 452.2): the point cloud is stretched unless the image is a resized kitti frame; pass "
                    "--fx/--fy/--cx/--cy (pixels of this image) for the camera that took it")
    cam = resolve_intrinsics(kitti, (638, 235))
    assert (round(cam.fx, 1), round(cam.fy, 1)) == (370.6, 452.2)  # what the note says
    assert default_camera_note(kitti, (638, 235), fx=400.0) is None  # the user's own camera
    assert default_camera_note(kitti, (1242, 375)) is None
    assert default_camera_note(kitti, (621, 188)) is None  # 0.3 % off: rounding of a half-size frame
    assert default_camera_note(NYU, (320, 240)) is None
    assert "the nyu camera (640x480) was scaled non-uniformly to this 640x360 image" in default_camera_note(
        NYU, (640, 360))
    card = card_from_options(None, input_size=(64, 64), normalization="unit", output_unit="m")
    assert default_camera_note(card, (640, 360), fx=500.0) is None  # no dataset camera


def test_infer_records_the_camera_in_the_item_and_the_ply(tmp_path):
    from tiny_onnx import carded_onnx

    from meter_edge.runtime import batch
    from meter_edge.runtime.estimator import DepthEstimator
    from meter_edge.runtime.preprocess import cv2
    from meter_edge.runtime.stream import VideoSource

    est = DepthEstimator(carded_onnx(tmp_path / "k.onnx", dataset="kitti", size=(64, 192)), threads=1)
    opts = batch.OutputOptions(npy=False, depth_png=False, color=False, pointcloud=True, ply_stride=8)
    item = batch.run_images(est, [STREET], tmp_path / "a", opts).items[0].to_dict()
    # KITTI's camera at 1242x375 scaled to 638x235: cx' = (609.5593 + 0.5) * 638 / 1242 - 0.5 = 312.87989806...,
    # cy' = (172.854 + 0.5) * 235 / 375 - 0.5 = 108.13517333...
    assert item["intrinsics"] == {"fx": 370.645, "fy": 452.1636, "cx": 312.8799, "cy": 108.1352}
    assert [n for n in item["notes"] if "scaled non-uniformly" in n] == [default_camera_note(est.card, (638, 235))]
    header = (tmp_path / "a" / "street.ply").read_bytes()[:300]
    assert b"\ncomment intrinsics fx 370.6449699 fy 452.1636253 cx 312.8798981 cy 108.1351733 size 638x235\n" in header
    own = batch.OutputOptions(npy=False, depth_png=False, color=False, pointcloud=True, ply_stride=8, fx=400.0)
    item = batch.run_images(est, [STREET], tmp_path / "b", own).items[0].to_dict()
    assert item["intrinsics"] == {"fx": 400.0, "fy": 400.0, "cx": 312.8799, "cy": 108.1352}
    assert item["notes"] == []
    plain = batch.run_images(est, [STREET], tmp_path / "c", batch.OutputOptions()).items[0].to_dict()
    assert plain["intrinsics"] is None and plain["frames"] == 0        # every key there, null without --pointcloud
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (160, 120))
    for _ in range(2):
        w.write(np.full((120, 160, 3), 128, np.uint8))
    w.release()
    frames = batch.OutputOptions(npy=False, depth_png=False, color=False, pointcloud=True, ply_stride=8, frames=True)
    item = batch.run_video(est, VideoSource(video), "clip", tmp_path / "d", frames).items[0].to_dict()
    assert item["intrinsics"] == resolve_intrinsics(est.card, (160, 120)).as_dict()
    assert item["notes"] == [default_camera_note(est.card, (160, 120)), batch.aspect_note((120, 160), (64, 192))]
    assert b"size 160x120\n" in (tmp_path / "d" / "clip_frames" / "000001.ply").read_bytes()[:300]
